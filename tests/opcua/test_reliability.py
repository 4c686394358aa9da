"""Faults between the OPC UA source and the simulated DCS, under ``hrsg up`` (slow:
``make reliability``). Each case: dcs-sim at 10x, the source through a TCP relay, a fault
in the middle of the run, and the recorded MCAP read with the mcap package's reader.

- ``sigkill``: the DCS's server process is SIGKILLed and restarted 5 s later with the same
  epoch (the plant ran on; its history holds the ticks it missed);
- ``restart``: the same with SIGTERM (a clean stop: the server's sessions are gone);
- ``blackhole``: the relay stops forwarding for 30 s without closing anything.

Must hold: one outage reported, with its range; the source back within 10 s of the
server's return (measured from the simulator's clock: the first value after the outage
was written at ``epoch + (t - t0) / speed``); with history no tick missing and seq
contiguous; without history the ticks missing counted exactly (the source's count, the
seq jumps, the ticks absent from the grid and the controller's input.gap all agree).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from tests.opcua import helpers as h
from tests.opcua.relay import BlackholeRelay

pytestmark = [pytest.mark.slow, pytest.mark.zenoh]

SPEED = 10.0
HOURS = 0.25  # 900 s of plant time: 90 s of wall time
SEC = 1_000_000_000


@pytest.mark.parametrize(("fault", "history"), [("sigkill", True), ("sigkill", False),
                                                ("restart", True), ("blackhole", True)])
def test_fault_is_reported_recovered_and_counted(tmp_path: Path, fault: str,
                                                 history: bool) -> None:
    from pipeline.scenarios import build_spec

    t0 = build_spec("normal-day", HOURS, 0).start_ns
    port, relay_port = h.free_port(), h.free_port()
    relay = BlackholeRelay(relay_port, port)
    tags = h.tagmap(tmp_path / "dcs.tags.toml", relay_port, max_gap_s=5.0)
    end_ns = t0 + 850 * SEC
    end = datetime.fromtimestamp(end_ns / SEC, UTC).isoformat()
    site = h.site(tmp_path, tags, controller="baseline",
                  opcua={"end": end, "stop_after_idle_s": 30.0},
                  extra="\n[services.estimator]\nenabled = false\n"
                        "[services.leakage]\nenabled = false\n")
    epoch = time.time() + 8.0  # tick 0 in 8 s: hrsg up is connected by then
    args = ["--scenario", "normal-day", "--hours", str(HOURS), "--speed", str(SPEED),
            "--epoch", str(epoch), "--hold-s", "200", *(["--history"] if history else [])]
    sim = h.start_sim(port, *args, log=tmp_path / "sim.log")
    up = subprocess.Popen([sys.executable, "-m", "hrsg.cli", "-q", "up", "--config",
                           str(site)], cwd=h.REPO, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT)
    try:
        time.sleep(max(0.0, epoch + 25.0 - time.time()))  # 250 s of plant time in
        if fault == "blackhole":
            relay.blackhole()
            time.sleep(30.0)
            relay.restore()
        else:
            h.stop(sim, signal.SIGKILL if fault == "sigkill" else signal.SIGTERM)
            time.sleep(5.0)
            sim = h.start_sim(port, *args, log=tmp_path / "sim2.log")
        t_return = time.time()
        text, _ = up.communicate(timeout=240)
    finally:
        if up.poll() is None:
            up.kill()
        h.stop(sim)
        relay.close()
    assert up.returncode == 0, text.decode()[-3000:]

    msgs = h.read_mcap(tmp_path / "run.mcap")
    ev = [e for e in msgs["hrsg/u1/event"] if e["source"] == "opcua"]
    outages = [e for e in ev if e["kind"] == "opcua.outage"]
    restored = [e for e in ev if e["kind"] == "opcua.restored"]
    assert len(outages) == 1 and len(restored) == 1, [(e["kind"], e["text"]) for e in ev]
    back_wall = epoch + (restored[0]["data"]["until_t_ns"] - t0) / SEC / SPEED
    assert back_wall - t_return <= 10.0, back_wall - t_return
    assert restored[0]["data"]["after_t_ns"] == outages[0]["data"]["after_t_ns"]

    samples = msgs["hrsg/u1/sample"]
    t = np.array([m["t_ns"] for m in samples])
    seq = np.array([m["seq"] for m in samples])
    assert t[-1] == end_ns and np.all(np.diff(t) > 0) and np.all(t % SEC == 0)
    end_ev = next(e for e in ev if e["kind"] == "replay.end")
    missing = end_ev["data"]["missing_ticks"]
    grid_absent = int((t[-1] - t[0]) // SEC + 1 - len(t))
    jumps = int(np.sum(np.diff(seq) - 1))
    if history:
        assert missing == 0 and grid_absent == 0 and jumps == 0
        assert restored[0]["data"]["backfilled"] > 0
    else:
        hole = (restored[0]["data"]["until_t_ns"] - outages[0]["data"]["after_t_ns"]) // SEC
        assert missing == hole - 1 > 0  # every tick strictly inside the hole
        assert grid_absent == jumps == missing
        gaps = [e for e in msgs["hrsg/u1/event"]
                if e["kind"] == "input.gap" and e["source"] == "controller"]
        assert sum(e["data"]["missing"] for e in gaps) == missing
    commands = {m["t_ns"] for m in msgs["hrsg/u1/command"]}
    assert commands == set(t.tolist())  # the controller had every published tick
    print(f"{fault} history={history}: back {back_wall - t_return:.1f} s after the server's "
          f"return, {missing} ticks missing, {len(samples)} samples")
