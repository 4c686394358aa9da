"""Pure parts of the OPC UA shadow-mode path (issue 17): no asyncua, no sockets, no clock.

- :mod:`pipeline.opcua.status`: OPC UA StatusCode -> the reader's quality codes;
- :mod:`pipeline.opcua.config`: ``[source] format = "opcua"`` options of a tag map
  (endpoint, security, credentials, intervals) and per-signal node references;
- :mod:`pipeline.opcua.records`: data-change values -> the reader's RECORD rows (unit,
  scale, offset; a value that is not a number is a bad record, counted);
- :mod:`pipeline.opcua.outage`: outages in plant time, which published ticks they leave
  without data (skipped and counted exactly), and the paging of a HistoryRead back-fill;
- :mod:`pipeline.opcua.dcs`: the simulated DCS's tag table (a scenario run in export
  units, with OPC UA status codes and the scenario's faults), served by ``hrsg serve
  dcs-sim``.

The shell (asyncua client and servers) is in ``services/stages/opcua.py`` (the source),
``services/stages/opcua_out.py`` (the advisory server), ``services/ops/dcs_sim.py`` and
``services/transport/opcua.py`` (what they share).
"""
