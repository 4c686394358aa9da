"""``make demo-live``: shadow mode beside a (simulated) DCS over OPC UA, then the report.

1. ``hrsg serve dcs-sim --scenario leak-onset --speed 10 --history``: the high-fidelity
   plant and its cascade PI behind an OPC UA server, a spray valve starting to leak 5 min
   into the run (plant time), ten times real time;
2. ``hrsg up --config recordings/site/site-opcua.toml`` (with free ports instead of 4840 and
   4841, written to ``runs/demo-live/``) for two minutes (``--seconds``): the OPC UA source,
   estimator, leak detector, PINN gains, controller, the advisory OPC UA server and the
   recorder, supervised; then a clean stop (SIGINT), the recording closed;
3. ``hrsg verify`` and ``hrsg analyze runs/demo-live.mcap --report
   runs/demo-live-report.html``.

While it runs, the advisory variables can be read with any OPC UA client, e.g.
``.venv/bin/uasubscribe -u opc.tcp://127.0.0.1:PORT/ -n "ns=2;s=u1.leak.state"`` (the port
is printed).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from hrsg.cli import main as hrsg

REPO = Path(__file__).resolve().parent.parent
SITE = REPO / "recordings" / "site"
RUNS = Path("runs")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make demo-live", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="how long hrsg up runs")
    ap.add_argument("--speed", type=float, default=10.0)
    a = ap.parse_args(argv)
    out = RUNS / "demo-live"
    out.mkdir(parents=True, exist_ok=True)
    dcs_port, hmi_port = _free_port(), _free_port()
    tags = (SITE / "unit1-opcua.tags.toml").read_text().replace(
        "opc.tcp://127.0.0.1:4840/", f"opc.tcp://127.0.0.1:{dcs_port}/").replace(
        'model = "unit1.model.toml"', f'model = "{SITE / "unit1.model.toml"}"')
    (out / "unit1-opcua.tags.toml").write_text(tags)
    site = (SITE / "site-opcua.toml").read_text()
    local_tags = (out / "unit1-opcua.tags.toml").resolve()
    site = site.replace('tags = "unit1-opcua.tags.toml"', f'tags = "{local_tags}"')
    site = site.replace("opc.tcp://127.0.0.1:4841/", f"opc.tcp://127.0.0.1:{hmi_port}/")
    mcap = (RUNS / "demo-live.mcap").resolve()
    site = site.replace('out = "../../runs/site-opcua.mcap"', f'out = "{mcap}"')
    (out / "site.toml").write_text(site)
    hours = max(0.2, a.seconds * a.speed / 3600.0 * 1.5)
    sim_cmd = [sys.executable, "-m", "hrsg.commands.serve", "dcs-sim", "--scenario",
               "leak-onset", "--hours", f"{hours:.3f}", "--leak-onset-s", "300", "--speed",
               str(a.speed), "--endpoint", f"opc.tcp://127.0.0.1:{dcs_port}/", "--history",
               "--wait-client"]
    print(f"== demo-live 1: the simulated DCS\n$ hrsg serve dcs-sim {' '.join(sim_cmd[4:])}",
          flush=True)
    sim = subprocess.Popen(sim_cmd, start_new_session=True)
    try:
        if not _wait_port(dcs_port, 60.0):
            print("demo-live: the simulated DCS did not come up", file=sys.stderr)
            return 1
        print(f"\n== demo-live 2: shadow mode beside it for {a.seconds:g} s (advisory on "
              f"opc.tcp://127.0.0.1:{hmi_port}/)\n$ hrsg up --config {out / 'site.toml'}",
              flush=True)
        up = subprocess.Popen([sys.executable, "-m", "hrsg.cli", "up", "--config",
                               str(out / "site.toml")])
        try:
            up.wait(timeout=a.seconds)
        except subprocess.TimeoutExpired:
            up.send_signal(signal.SIGINT)  # a clean stop: the recording is finished
            up.wait(timeout=120)
        if up.returncode not in (0, 130):
            print(f"demo-live: hrsg up failed ({up.returncode})", file=sys.stderr)
            return int(up.returncode)
    finally:
        if sim.poll() is None:
            os.killpg(sim.pid, signal.SIGTERM)
            sim.wait(timeout=30)
    report = RUNS / "demo-live-report.html"
    for i, argv_ in enumerate((["verify", str(mcap)],
                               ["analyze", str(mcap), "--report", str(report), "--json",
                                str(RUNS / "demo-live-kpis.json")]), 3):
        print(f"\n== demo-live {i}\n$ hrsg {' '.join(argv_)}", flush=True)
        rc = hrsg(argv_)
        if rc != 0:
            return rc
    print(f"\ndemo-live done: {mcap} (the recording), {report} (the report)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
