"""End to end: dcs-sim (leak-onset, early onset, 10x) -> hrsg up with the OPC UA source ->
the recorded MCAP, read with the mcap package's own reader (independent of ours).

Checked against what must hold, not against our own output: samples on the 1 s grid and
seq contiguous; their values equal the simulator's table (the same scenario computed
here: the plant values through OPC UA, unit conversion and resampling unchanged); the leak
confirmed within 120 s of plant time after its onset; an advisory command on >= 99 % of
the ticks; the advisory variables readable by asyncua's own command-line client.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.scenarios.tags import TAGS
from tests.opcua import helpers as h

pytestmark = pytest.mark.zenoh

ONSET_S = 60.0
HOURS = 0.07  # 252 s of plant time
SPEED = 10.0  # the speed: the whole run lasts about 25 s


def test_leak_onset_through_opcua_and_hrsg_up(tmp_path: Path) -> None:
    port, out_port = h.free_port(), h.free_port()
    tags = h.tagmap(tmp_path / "dcs.tags.toml", port)
    # the run ends at its last tick in plant time, not after a wall-clock idle (a busy
    # host can hold the simulator back longer than a short idle); the idle end stays
    # as the backstop should the end never come
    site = h.site(tmp_path, tags, out_port=out_port,
                  opcua={"end": f"+{round(HOURS * 3600) - 1}s", "stop_after_idle_s": 20.0})
    args = ("--scenario", "leak-onset", "--hours", str(HOURS), "--leak-onset-s", str(ONSET_S),
            "--speed", str(SPEED), "--history", "--wait-client", "--hold-s", "120")
    t0 = time.monotonic()
    with h.sim(port, *args, log=tmp_path / "sim.log"):
        # while it runs: an independent OPC UA client (asyncua's uasubscribe) follows our
        # advisory variables; started first, it connects as soon as our server listens
        subs = [_uasubscribe(out_port, f"u1.{name}", tmp_path / f"{name}.txt")
                for name in ("advisory.u_kg_s", "leak.state")]
        up = subprocess.Popen([sys.executable, "-m", "hrsg.cli", "-q", "up", "--config",
                               str(site)], cwd=h.REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT)
        text, _ = up.communicate(timeout=150)
        for p in subs:
            h.stop(p)
    wall = time.monotonic() - t0
    assert up.returncode == 0, text.decode()[-3000:]
    demands = [float(x) for x in re.findall(r"value=([-+0-9.e]+),",
                                            (tmp_path / "advisory.u_kg_s.txt").read_text())]
    states = re.findall(r"value='(\w*)'", (tmp_path / "leak.state.txt").read_text())
    assert demands and all(0.0 <= u <= 10.0 for u in demands)  # kg/s, the valve's range
    assert "confirmed" in states, states[-5:]

    msgs = h.read_mcap(tmp_path / "run.mcap")
    samples = msgs["hrsg/u1/sample"]
    t = np.array([m["t_ns"] for m in samples])
    seq = np.array([m["seq"] for m in samples])
    assert len(samples) == round(HOURS * 3600), len(samples)  # every tick of the run
    assert np.all(np.diff(t) == 1_000_000_000) and np.all(t % 1_000_000_000 == 0)
    assert np.array_equal(seq, np.arange(len(seq)))
    assert all(m["source"] == "opcua" for m in samples)

    # the values are the simulator's: the same scenario computed here
    from services.ops.dcs_sim import DcsSimOptions, build_dcs

    table = build_dcs(DcsSimOptions(scenario="leak-onset", hours=HOURS,
                                    leak_onset_s=ONSET_S))
    k = (t - table.t_ns[0]) // 1_000_000_000
    for j, tag in enumerate(TAGS):
        got = np.array([m["values"][tag.signal] for m in samples], dtype=float)
        want = table.values[k, j] / tag.factor
        np.testing.assert_allclose(got, want, rtol=1e-9, err_msg=tag.signal)

    leak = msgs["hrsg/u1/leak"]
    onset_ns = int(table.t_ns[0]) + round(ONSET_S * 1e9)
    confirmed = [m["t_ns"] for m in leak if m["state"] == "confirmed"]
    assert confirmed, "the leak was never confirmed"
    assert confirmed[0] - onset_ns <= 120e9, (confirmed[0] - onset_ns) / 1e9
    assert not [m for m in leak if m["state"] == "confirmed" and m["t_ns"] < onset_ns]

    commands = {m["t_ns"] for m in msgs["hrsg/u1/command"]}
    assert len(commands & set(t.tolist())) >= 0.99 * len(t)
    kinds = [m["kind"] for m in msgs["hrsg/u1/event"]]
    assert "opcua.start" in kinds and "replay.end" in kinds
    # the model is the unit's reference model, named by the OPC UA tag map ([unit] model)
    ready = [m["data"] for m in msgs["hrsg/u1/event"] if m["kind"] == "model.ready"]
    assert ready and all(d["source"] == "file" and d["origin"] == str(h.MODEL) for d in ready)
    print(f"end to end: {len(samples)} ticks, leak confirmed "
          f"{(confirmed[0] - onset_ns) / 1e9:.0f} s after onset, {wall:.1f} s wall")


# asyncua's ``uasubscribe`` command (the function its console script calls), started once
# the port listens: imported ahead, since a fast run lasts seconds (6 s at 40x) and a tool
# started after our server came up missed it on a loaded host.
_UASUBSCRIBE = """
import socket, sys, time
from asyncua.tools import uasubscribe
port = int(sys.argv[1])
deadline = time.monotonic() + 120.0
while time.monotonic() < deadline:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        break
    except OSError:
        time.sleep(0.02)
sys.argv = ["uasubscribe", *sys.argv[2:]]
sys.exit(uasubscribe())
"""


def _uasubscribe(port: int, ident: str, out: Path) -> subprocess.Popen[bytes]:
    """asyncua's ``uasubscribe`` on one of our advisory variables, printing to ``out``."""
    return subprocess.Popen([sys.executable, "-u", "-c", _UASUBSCRIBE, str(port),
                             "-u", h.endpoint(port), "-n", f"ns=2;s={ident}"],
                            stdout=open(out, "wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)
