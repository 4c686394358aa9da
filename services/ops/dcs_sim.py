"""``hrsg serve dcs-sim``: a simulated DCS behind an OPC UA server, to try shadow mode on.

The scenario (:mod:`pipeline.scenarios`: the high-fidelity plant in closed loop with the
DCS's cascade PI, as ``hrsg simulate`` runs it, with the same seed the same numbers) is
computed at start-up and released tick by tick in real time, or ``--speed`` times faster:
tick ``k`` is written at wall time ``epoch + k * period / speed``. Every plant tag
(:data:`pipeline.scenarios.tags.TAGS`) is a Double variable ``ns=<ns>;s=<KKS tag>`` under
``Objects/DCS`` (browse name ``<ns>:<tag>``; ``<ns>`` is 2 on a fresh server; beside them the String
``ns=<ns>;s=DCS.scenario``, the scenario's name), in the
units a DCS shows (t/h, %, MPa; the tag map written by :func:`write_tagmap` says so), with
its StatusCode and the tick's plant time as source timestamp. Faults
(:mod:`pipeline.opcua.dcs`): the scenario's own (bad values with Bad StatusCodes -- an I/O
timeout is ``BadTimeout`` --, a frozen meter, spikes, a gap in which the server updates
nothing) and ``--fault KIND:SIGNAL:START_S:DURATION_S[:MAGNITUDE]`` (``offset``, ``frozen``,
``bad``, ``gap``); ``--leak-onset-s`` moves the scenario's leak (an early onset for a short
run).

``--history``: the server keeps raw history of every tag (in memory) and serves HistoryRead
(AccessLevel CurrentRead | HistoryRead), paged by ``--history-page`` values with
continuation points. A restarted simulator given the same ``--epoch`` (Unix seconds of tick
0) resumes where the plant is by then, its history holding every tick before (the plant ran
on while its OPC UA server was down, as a real one does).

Security: ``--security`` lists the endpoints offered (``None``, ``Basic256Sha256,Sign``,
``Basic256Sha256,SignAndEncrypt``), with ``--certificate``/``--private-key``; ``--trust DIR``
accepts only client certificates in DIR; ``--users FILE`` (lines ``name:password``)
refuses anonymous logins and every other account. Nothing can be written: every variable is
read-only.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
import time
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.errors import UsageError
from pipeline.opcua.config import parse_security

if TYPE_CHECKING:  # numpy, asyncio, asyncua, the scenarios: imported when a simulator
    #              runs, not with the command line
    from pipeline.opcua.dcs import DcsTable, ExtraFault
    from pipeline.scenarios.spec import ScenarioSpec

log = logging.getLogger(__name__)

NAMESPACE = "urn:hrsg:dcs-sim"  # the tags' namespace (index 2 on a fresh server)
APP_URI = "urn:hrsg:dcs-sim:server"  # the server application's URI (namespace 1)
DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840/"


@dataclass(frozen=True)
class DcsSimOptions:
    """What ``hrsg serve dcs-sim`` serves and how (its command-line options)."""

    scenario: str  # pipeline.scenarios name
    hours: float | None = None  # run length [h]; None = the scenario's default
    seed: int = 0  # scenario seed
    speed: float = 1.0  # plant seconds per wall second
    endpoint: str = DEFAULT_ENDPOINT  # where the server listens
    history: bool = False  # keep and serve raw history (HistoryRead)
    history_page: int = 1000  # values per HistoryRead answer before a continuation point
    faults: tuple[ExtraFault, ...] = ()  # --fault
    leak_onset_s: float | None = None  # move the scenario's leak to start here [s]
    epoch_s: float | None = None  # wall time of tick 0 [Unix s]; None = now
    wait_client: bool = False  # tick 0 when the first subscription is made
    start: str = "scenario"  # scenario: its own timestamps; now: tick 0 at the epoch
    security: tuple[str, ...] = ("None",)  # endpoints offered
    certificate: str | None = None  # server certificate (DER/PEM)
    private_key: str | None = None  # its key (PEM)
    trust: str | None = None  # folder of trusted client certificates; None = any
    users: str | None = None  # file of name:password lines; None = anonymous allowed
    hold_s: float | None = None  # after the last tick, serve this long then exit; None: on


def shift_leak(spec: ScenarioSpec, onset_s: float) -> ScenarioSpec:
    """``spec`` with its leak moved to start at ``onset_s`` (same size and rise time)."""
    import numpy as np

    leak = spec.leak_kg_s
    if not (np.max(leak) > 0):
        raise UsageError(f"--leak-onset-s: scenario {spec.name} has no leak to move")
    f = float(np.max(leak))
    rise = float(spec.notes.get("leak_rise_s", 45.0))
    t = np.arange(spec.n) * spec.period_s
    new = f * np.clip((t - onset_s) / max(rise, 1e-9), 0.0, 1.0)
    notes = {**spec.notes, "leak_onset_s": float(onset_s), "leak_kg_s": f}
    return replace(spec, leak_kg_s=new, notes=notes)


def build_dcs(opts: DcsSimOptions) -> DcsTable:
    """The scenario computed in closed loop, its faults applied (pipeline.opcua.dcs)."""
    from pipeline.opcua.dcs import build_table
    from pipeline.scenarios import build_spec, run

    spec = build_spec(opts.scenario, opts.hours, opts.seed)
    if opts.leak_onset_s is not None:
        spec = shift_leak(spec, opts.leak_onset_s)
    table = build_table(run(spec), opts.faults)
    return table


def write_tagmap(endpoint: str, path: Path, ns: int = 2, max_gap_s: float | None = None,
                 unit_model: str | Path | None = None, **source: Any) -> str:
    """An OPC UA tag map (format = "opcua") for the simulator's tags; ``source`` adds keys
    to ``[source]`` (security, certificate, ...); ``unit_model``: its ``[unit] model`` (the
    unit's reference model). Returns the text written."""
    from pipeline.scenarios.export import MAX_GAP_S
    from pipeline.scenarios.tags import TAGS

    lines = ["# OPC UA tag map of hrsg serve dcs-sim (written by services.ops.dcs_sim)",
             "[source]", 'format = "opcua"', f'endpoint = "{endpoint}"', "period_s = 1.0",
             f"max_gap_s = {MAX_GAP_S if max_gap_s is None else max_gap_s}"]
    for k, v in source.items():
        lines.append(f"{k} = {_toml(v)}")
    for t in TAGS:
        lines += ["", f"[signals.{t.signal}]", f'node = "ns={ns};s={t.tag}"',
                  f'tag = "{t.tag}"', f'unit = "{t.unit}"']
        if t.full_scale_kg_s is not None:
            lines.append(f"full_scale_kg_s = {t.full_scale_kg_s}")
    if unit_model is not None:
        lines += ["", "[unit]", f"model = {_toml(str(unit_model))}"]
    text = "\n".join(lines) + "\n"
    path.write_text(text, encoding="utf-8")
    return text


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


class DcsSim:
    """The OPC UA server and the loop that writes the ticks (module docstring)."""

    def __init__(self, opts: DcsSimOptions, table: DcsTable) -> None:
        self.opts = opts
        self.table = table
        self.server: Any = None
        self.nodes: list[Any] = []
        self.ns = 2
        self.tick = 0  # next tick to write
        self.epoch_s = opts.epoch_s
        import asyncio

        self.started = asyncio.Event()
        self.done = asyncio.Event()
        self.writes = 0
        import numpy as np

        period = float(np.median(np.diff(table.t_ns))) / 1e9 if table.n > 1 else 1.0
        self.period_s = period
        shift = 0
        if opts.start == "now":
            ep = opts.epoch_s if opts.epoch_s is not None else time.time()
            t0 = int(math.ceil(ep / period) * period * 1e9)
            shift = t0 - int(table.t_ns[0])
        self.t_ns = table.t_ns + shift

    async def start(self) -> None:
        from asyncua import Server, ua
        from asyncua.server.history import HistoryDict

        from services.transport.opcua import Users, secure_server

        o = self.opts
        srv = Server(user_manager=Users(o.users))
        await srv.init()
        srv.set_endpoint(o.endpoint)
        srv.set_server_name(f"hrsg dcs-sim ({o.scenario})")
        await srv.set_application_uri(APP_URI)
        try:
            await secure_server(srv, o.security, o.certificate, o.private_key, o.trust, o.users)
        except UsageError as exc:
            raise UsageError(f"--security: {exc} (--certificate, --private-key)") from None
        self.ns = await srv.register_namespace(NAMESPACE)
        if o.history:
            srv.iserver.history_manager.set_storage(
                HistoryDict(max_history_data_response_size=o.history_page))
        dcs = await srv.nodes.objects.add_object(ua.NodeId("DCS", self.ns),
                                                 ua.QualifiedName("DCS", self.ns))
        info = await dcs.add_variable(ua.NodeId("DCS.scenario", self.ns),
                                      ua.QualifiedName("scenario", self.ns),
                                      ua.Variant(o.scenario, ua.VariantType.String))
        await info.write_attribute(ua.AttributeIds.Description, ua.DataValue(ua.Variant(
            ua.LocalizedText("the scenario this simulator runs (a String)"))))
        access = ua.AccessLevel.CurrentRead.mask | (ua.AccessLevel.HistoryRead.mask
                                                    if o.history else 0)
        for t in self.table.tags:
            v = await dcs.add_variable(ua.NodeId(t.tag, self.ns),
                                       ua.QualifiedName(t.tag, self.ns),
                                       ua.Variant(0.0, ua.VariantType.Double))
            for attr in (ua.AttributeIds.AccessLevel, ua.AttributeIds.UserAccessLevel):
                await v.write_attribute(attr, ua.DataValue(ua.Variant(access, ua.VariantType.Byte)))
            await v.write_attribute(ua.AttributeIds.Historizing,
                                    ua.DataValue(ua.Variant(o.history, ua.VariantType.Boolean)))
            await v.write_attribute(ua.AttributeIds.Description, ua.DataValue(
                ua.Variant(ua.LocalizedText(f"{t.description} [{t.unit}]"))))
            if o.history:
                await srv.iserver.history_manager.storage.new_historized_node(v.nodeid, None, 0)
            self.nodes.append(v)
        self.server = srv
        k0 = self._first_tick()
        if k0 < self.table.n:  # the values before the clock runs: those of the first tick
            await self._write(k0, history=False)
        await srv.start()

    start_tick: int | None = None  # tests: the tick the plant is at when the server starts

    def _first_tick(self) -> int:
        """Tick the plant is at now (0 before its clock runs; later for a restart)."""
        if self.start_tick is not None:
            return self.start_tick
        if self.epoch_s is None:
            return 0
        dt = self.period_s / self.opts.speed
        return max(0, min(self.table.n, math.floor((time.time() - self.epoch_s) / dt)))

    def _dv(self, k: int, j: int, now: datetime) -> Any:
        from asyncua import ua

        x = float(self.table.values[k, j])
        code = int(self.table.status[k, j])
        var = ua.Variant(None if math.isnan(x) else x,
                         ua.VariantType.Null if math.isnan(x) else ua.VariantType.Double)
        return ua.DataValue(var, ua.StatusCode(code), SourceTimestamp=_dt(int(self.t_ns[k])),
                            ServerTimestamp=now)

    async def _write(self, k: int, history_only: bool = False, history: bool = True) -> None:
        srv = self.server
        now = datetime.now(UTC)
        store = srv.iserver.history_manager.storage if self.opts.history and history else None
        for j, node in enumerate(self.nodes):
            dv = self._dv(k, j, now)
            if not history_only:
                await srv.write_attribute_value(node.nodeid, dv)
                self.writes += 1
            if store is not None:
                await store.save_node_value(node.nodeid, dv)

    async def run(self) -> None:
        """Write the ticks at their wall times; then hold (``hold_s``) and return."""
        import asyncio

        o = self.opts
        if o.wait_client and self.epoch_s is None:
            while not self.server.iserver.subscription_service.subscriptions:
                await asyncio.sleep(0.01)
        if self.epoch_s is None:
            self.epoch_s = time.time()
        dt = self.period_s / o.speed
        # a restart with an older epoch: the plant has run on; its history holds the ticks
        k0 = self._first_tick()
        if k0 and o.history:
            for k in range(k0):
                if self.table.updates[k]:
                    await self._write(k, history_only=True)
        self.tick = k0
        self.started.set()
        log.info("dcs-sim: ticks from %d of %d, %.3g x real time", k0, self.table.n, o.speed)
        for k in range(k0, self.table.n):
            wait = self.epoch_s + k * dt - time.time()
            if wait > 0:
                await asyncio.sleep(wait)
            if self.table.updates[k]:
                await self._write(k)
            self.tick = k + 1
        self.done.set()
        if o.hold_s is not None:
            await asyncio.sleep(o.hold_s)
        else:
            await asyncio.Event().wait()

    async def stop(self) -> None:
        if self.server is not None:
            # The listening socket first: asyncua closes the open connections and then
            # the listener, and on Python 3.11 waits for every accepted connection to go;
            # a client that reconnects in between (ours do, within 0.5 s) held that wait
            # for ever (the restart tests' server stop hung 30 s).
            bs = self.server.bserver
            listener = getattr(bs, "_server", None) if bs is not None else None
            if listener is not None:
                listener.close()
            with contextlib.suppress(Exception):
                await self.server.stop()


def _dt(t_ns: int) -> datetime:
    return datetime(1970, 1, 1, tzinfo=UTC) + timedelta(microseconds=t_ns // 1000)


# ---------------------------------------------------------------------------------------
# Command line (hrsg serve dcs-sim)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``hrsg serve dcs-sim`` (a group of ``hrsg serve``)."""
    g = p.add_argument_group("dcs-sim (hrsg serve dcs-sim)")
    g.add_argument("--scenario", metavar="NAME", help="a scenario of hrsg simulate")
    g.add_argument("--hours", type=float, default=None, help="run length (default: the "
                   "scenario's)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--speed", type=float, default=1.0, help="times real time (default 1)")
    g.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help=f"default {DEFAULT_ENDPOINT}")
    g.add_argument("--history", action="store_true", help="keep and serve raw history")
    g.add_argument("--history-page", type=int, default=1000, metavar="N",
                   help="values per HistoryRead answer (then a continuation point)")
    g.add_argument("--fault", action="append", default=[], metavar="KIND:SIGNAL:START:DUR[:MAG]",
                   help="extra fault: offset, frozen, bad (BadTimeout) or gap (repeatable)")
    g.add_argument("--leak-onset-s", type=float, default=None, metavar="S",
                   help="move the scenario's leak to start at S seconds")
    g.add_argument("--epoch", type=float, default=None, metavar="UNIX_S",
                   help="wall time of tick 0 (a restart with the same epoch resumes)")
    g.add_argument("--wait-client", action="store_true",
                   help="start the plant clock when the first subscription is made")
    g.add_argument("--start", choices=("scenario", "now"), default="scenario",
                   help="source timestamps: the scenario's own (default), or from now")
    g.add_argument("--security", action="append", default=None, metavar="POLICY",
                   help="endpoint offered (repeatable): None, Basic256Sha256,Sign, "
                   "Basic256Sha256,SignAndEncrypt (default None)")
    g.add_argument("--certificate", default=None, help="server certificate (DER or PEM)")
    g.add_argument("--private-key", default=None, help="its private key (PEM)")
    g.add_argument("--trust", default=None, metavar="DIR", help="trusted client certificates")
    g.add_argument("--users", default=None, metavar="FILE",
                   help="name:password lines; anonymous logins are then refused")
    g.add_argument("--hold-s", type=float, default=None, metavar="S",
                   help="after the last tick, serve S seconds more, then exit (default: "
                   "until stopped)")
    g.add_argument("--write-tags", default=None, metavar="MAP.toml",
                   help="write an OPC UA tag map for this server and go on")


def options_from_args(args: argparse.Namespace) -> DcsSimOptions:
    from pipeline.opcua.dcs import parse_fault
    from pipeline.scenarios import scenario_names

    if not args.scenario:
        raise UsageError("hrsg serve dcs-sim needs --scenario NAME (one of "
                         f"{', '.join(scenario_names())})")
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise UsageError("--speed must be a positive number")
    if args.history_page < 1:
        raise UsageError("--history-page must be >= 1")
    try:
        faults = tuple(parse_fault(f) for f in args.fault)
        sec = tuple(args.security or ("None",))
        for s in sec:
            parse_security(s)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return DcsSimOptions(
        scenario=args.scenario, hours=args.hours, seed=args.seed, speed=args.speed,
        endpoint=args.endpoint, history=args.history, history_page=args.history_page,
        faults=faults, leak_onset_s=args.leak_onset_s, epoch_s=args.epoch,
        wait_client=args.wait_client, start=args.start, security=sec,
        certificate=args.certificate, private_key=args.private_key, trust=args.trust,
        users=args.users, hold_s=args.hold_s)


def serve(args: argparse.Namespace) -> int:
    """``hrsg serve dcs-sim``: until the run (and ``--hold-s``) is over, or Ctrl-C."""
    import asyncio

    from services.runtime.stop import StopControl, stop_on_signals
    from services.transport.opcua import quiet_asyncua

    opts = options_from_args(args)
    quiet_asyncua()
    t0 = time.monotonic()
    table = build_dcs(opts)
    print(f"hrsg dcs-sim: {opts.scenario} ({table.n} ticks, computed in "
          f"{time.monotonic() - t0:.1f} s), {opts.speed:g} x real time on {opts.endpoint}"
          f"{', with history' if opts.history else ''}; Ctrl-C to stop",
          file=sys.stderr, flush=True)
    if args.write_tags:
        write_tagmap(opts.endpoint, Path(args.write_tags))
    stop = StopControl()

    async def main() -> None:
        sim = DcsSim(opts, table)
        try:
            await sim.start()
        except OSError as exc:
            raise UsageError(f"cannot listen on {opts.endpoint}: {exc.strerror or exc}") \
                from None
        task = asyncio.create_task(sim.run())
        try:
            while not task.done() and not stop.soft.is_set():
                await asyncio.sleep(0.1)
            if task.done() and task.exception() is not None:
                raise task.exception()  # type: ignore[misc]
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            await sim.stop()

    with stop_on_signals(stop.signal):
        asyncio.run(main())
    return 0


__all__ = ["DcsSim", "DcsSimOptions", "add_arguments", "build_dcs", "serve", "shift_leak",
           "write_tagmap"]
