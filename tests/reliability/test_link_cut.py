"""Cut the link between two hosts' services and restore it: the far side reconnects,
the run completes, and the loss is counted from seq gaps and reported, never silent.

Host A (replay + recorder) connects straight to the router; host B (the pipeline
services) connects through a TCP proxy that drops every connection for a while."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.storage.mcap_store import verify
from services.transport import keys
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port
from tests.reliability.helpers import REPO, Recorded, finish, site_services, write_site
from tests.reliability.proxy import CuttableProxy
from tests.services.export import write_export

pytestmark = pytest.mark.zenoh
HRSG = [sys.executable, "-m", "hrsg.cli"]


def _client_file(path: Path, port: int) -> Path:
    """A host's Zenoh file: a client of the router at ``port``, retrying a lost link every
    20 ms. Every session of a host (its supervisor, each service) reconnects on its own;
    with Zenoh's default back-off (1 s doubling to 4 s) they may come back seconds apart,
    and the supervisor's count of the samples *it* missed would then not be what its
    services missed. With a short retry they share the link's fate to about 20 ms."""
    conf = {"mode": "client",
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"],
                        "retry": {"period_init_ms": 20, "period_max_ms": 20,
                                  "period_increase_factor": 1.0}},
            "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    path.write_text(json.dumps(conf))  # JSON is JSON5
    return path


def test_link_cut_and_restored_loss_is_counted(tmp_path: Path) -> None:
    # 12 min at 100x: the cut starts 2 s after the first tick, lasts 2 s, and host B has
    # about 3 s of ticks after it has reconnected.
    ex = write_export(tmp_path / "unit1.csv", hours=0.2, seed=41)
    site = write_site(tmp_path / "site.toml", """
unit = "u1"
startup_timeout_s = 60.0
[replay]
file = "unit1.csv"
speed = 100.0
[record]
out = "run.mcap"
[services.supervisor]
heartbeat_timeout_s = 20.0
""")
    pipeline = [n for n in site_services(site) if n not in ("replay", "recorder")]
    if not pipeline:
        pytest.skip("no pipeline service registered to put on the far side")
    hub_port, proxy_port = free_tcp_port(), free_tcp_port()
    hub = ZenohBus.open(ZenohOptions(mode="router", listen=(f"tcp/127.0.0.1:{hub_port}",)))
    proxy = CuttableProxy(proxy_port, hub_port)
    samples = hub.subscribe(keys.sample(), capacity=100_000)
    procs: list[subprocess.Popen[str]] = []
    try:
        for only, port in (("replay,recorder", hub_port), (",".join(pipeline), proxy_port)):
            procs.append(subprocess.Popen(
                [*HRSG, "-q", "up", "--config", str(site), "--only", only, "--zenoh-config",
                 str(_client_file(tmp_path / f"host-{port}.json5", port))], cwd=REPO,
                stderr=subprocess.PIPE, text=True))
        assert samples.recv(90.0) is not None
        time.sleep(2.0)
        proxy.cut()  # host B loses the router
        time.sleep(2.0)
        proxy.restore()
        results = [finish(p, 120.0) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        proxy.close()
        hub.close()
    for rc, err in results:
        assert rc == 0, err
    assert proxy.accepted > len(pipeline) + 1  # host B's sessions connected again
    out = tmp_path / "run.mcap"
    assert verify(out).ok
    rec = Recorded.read([out])
    ticks = [t for t, _ in rec.heads("sample")]
    assert len(ticks) == ex.ticks  # host A saw everything
    gaps = rec.events_of("supervisor.gap")  # host B's supervisor: samples it never got
    sample_gaps = [e for e in gaps if e.data["key"] == keys.sample()]
    assert sample_gaps, "the loss on host B was not reported"
    lost = sum(e.data["missing"] for e in sample_gaps)
    # 2 s cut at 100x, plus the client's reconnection delay (retry period about 1 s)
    assert 100 <= lost <= 700
    # Every tick without a command is accounted for: the controller never got its sample
    # (the controller itself counted the seq gap: input.gap), or its command was lost on the
    # way back (host A's supervisor counted the command seq gap). Host B's supervisor is a
    # session of its own: it reconnects on its own schedule, so its count is a report of
    # the cut, not the controller's loss.
    if "controller" in pipeline:
        have = {t for t, _ in rec.heads("command")}
        no_cmd = sum(t not in have for t in ticks)
        ctrl_gaps = [e for e in rec.events_of("input.gap") if e.source == "controller"]
        assert ctrl_gaps, "the controller did not report the samples it missed"
        ctrl_lost = sum(e.data["missing"] for e in ctrl_gaps)
        # Commands lost on the way to the recorder: the seqs missing from the recording.
        # Each is in a supervisor's report (host A's sees what the recorder sees; host B's
        # may name more: its own session lost the link at a slightly different moment).
        seqs = sorted(q for _, q in rec.heads("command"))
        missing_cmds = set(range(seqs[0], seqs[-1] + 1)) - set(seqs)
        reported = {q for e in gaps if e.data["key"] == keys.command()
                    for q in range(e.data["from_seq"] + 1, e.data["to_seq"])}
        assert missing_cmds <= reported, sorted(missing_cmds - reported)
        cmd_lost = len(missing_cmds)
        assert no_cmd > 0
        assert no_cmd == ctrl_lost + cmd_lost, (no_cmd, ctrl_lost, cmd_lost, lost)
