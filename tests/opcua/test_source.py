"""The OPC UA source against a real asyncua server (the simulated DCS, in process).

What must hold: every value served reaches the raw stream and its tick, converted by the
tag map's units (the server's values are the trusted side); an outage is reported with its
range; with history the outage's ticks are all published, without it the ticks without any
data are skipped and counted exactly (seq jumps by as many); a value that is not a number
marks its tick's signal bad, says so in an event, and nothing stops.

The restart cases take 15 s each (an asyncua server stops in seconds): `make reliability`.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.scenarios.tags import TAGS
from services.ops.dcs_sim import write_tagmap
from services.transport.zenoh_bus import free_tcp_port
from tests.opcua.inproc import SEC, T0, Dcs, Run, source_cfg, table


def _tags(tmp: Path, port: int, **kw: object) -> Path:
    p = tmp / "t.tags.toml"
    write_tagmap(f"opc.tcp://127.0.0.1:{port}/", p, sampling_interval_ms=20.0,
                 publishing_interval_ms=20.0, **kw)  # type: ignore[arg-type]
    return p


def _write(dcs: Dcs, ks: range, pause_s: float = 0.005) -> None:
    for k in ks:
        dcs.write(k)
        time.sleep(pause_s)


@pytest.mark.slow
def test_values_reach_raw_and_ticks_in_canonical_units(tmp_path: Path) -> None:
    port = free_tcp_port()
    tbl = table(40)
    dcs = Dcs(tbl, port)
    try:
        dcs.start()
        run = Run(source_cfg(_tags(tmp_path, port), stop_after_idle_s=1.0)).start()
        time.sleep(1.0)
        _write(dcs, range(40))
        samples, raws, events, res = run.finish()
    finally:
        dcs.close()
    # tick 0 was served before the source subscribed (its initial value): 40 ticks
    assert [s.t_ns for s in samples] == [T0 + k * SEC for k in range(40)]
    assert [s.seq for s in samples] == list(range(40))
    for j, tag in enumerate(TAGS):
        got = np.array([s.values[tag.signal] for s in samples])
        np.testing.assert_allclose(got, tbl.values[:40, j] / tag.factor, rtol=1e-12)
        assert {s.quality[tag.signal] for s in samples} == {"good"}
    assert len(raws) == 40 * len(TAGS) == res["values"]
    assert [r.seq for r in raws] == list(range(len(raws)))
    assert {r.status for r in raws} == {"Good"}
    assert res["missing_ticks"] == 0 and not [e for e in events if e.kind == "opcua.outage"]


@pytest.mark.slow
@pytest.mark.parametrize("history", [True, False])
def test_server_restart_is_backfilled_or_counted_exactly(tmp_path: Path, history: bool) -> None:
    """The server goes away (its sessions with it) while the plant runs on: with history
    every tick is published; without, the ticks with no data at all are counted."""
    port = free_tcp_port()
    tbl = table(90)
    dcs = Dcs(tbl, port, history=history, history_page=7)  # small pages: paging exercised
    tags = _tags(tmp_path, port, max_gap_s=5.0)
    try:
        dcs.start()
        run = Run(source_cfg(tags, end="+89s")).start()  # ends with tick 89
        time.sleep(1.0)
        _write(dcs, range(30))
        time.sleep(0.3)
        dcs.stop()  # down: ticks 30..59 happen without the server
        _lost(run, 20.0)
        dcs.start(history_upto=60)  # back (a new server: new sessions), history to tick 59
        _connected(run, 20.0)
        _write(dcs, range(61, 90))
        samples, _raws, events, res = run.finish()
    finally:
        dcs.close()
    kinds = [e.kind for e in events]
    outage = next(e for e in events if e.kind == "opcua.outage")
    restored = next(e for e in events if e.kind == "opcua.restored")
    assert outage.data["after_t_ns"] == T0 + 29 * SEC
    assert restored.data["until_t_ns"] == T0 + 60 * SEC
    seqs = [s.seq for s in samples]
    ts = [s.t_ns for s in samples]
    if history:
        assert ts == [T0 + k * SEC for k in range(90)] and seqs == list(range(90))
        assert res["missing_ticks"] == 0 and restored.data["backfilled"] == 30 * len(TAGS)
        assert restored.data["pages"] >= 30 * len(TAGS) // 7
    else:
        # ticks 30..59: no value of any signal, the hole (29 -> 60) longer than max_gap_s
        assert ts == [T0 + k * SEC for k in (*range(30), *range(60, 90))]
        assert seqs == [*range(30), *range(60, 90)]  # the seq jumps by the ticks missing
        assert res["missing_ticks"] == 30
        gap = next(e for e in events if e.kind == "opcua.gap")
        assert gap.data["missing_ticks"] == 30
    end = next(e for e in events if e.kind == "replay.end")
    assert end.data["missing_ticks"] == res["missing_ticks"]
    assert end.data["last_seq"] == 89
    assert kinds.index("opcua.outage") < kinds.index("opcua.restored")


def _lost(run: Run, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and run.svc.link.connected:
        time.sleep(0.02)
    assert not run.svc.link.connected


def _connected(run: Run, timeout_s: float) -> None:
    """Until the source has its fresh session back (values written later reach it live)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not (run.svc.link.connected
                                          and run.svc.link._buffer is None):
        time.sleep(0.02)
    import socket

    with socket.socket() as so:
        listening = so.connect_ex(("127.0.0.1", int(run.svc.conn.endpoint.rsplit(":", 1)[1]
                                                    .strip("/")))) == 0
    assert run.svc.link.connected, (listening, run.svc.link.connects, run.svc.link.crashed,
                                    run.svc.link._task)
