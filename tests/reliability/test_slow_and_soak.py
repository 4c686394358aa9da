"""A slow consumer (backpressure: the source slows down, nothing is lost, no false hang),
and the 24 h soak at high speed (resident memory flat, p99 latency steady; slow)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import psutil
import pytest

from services.storage.mcap_store import verify
from services.transport import keys
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port
from tests.reliability.helpers import REPO, Recorded, finish, site_services, write_site
from tests.services.export import write_export
from tests.services.fakes import pipeline_off_toml

pytestmark = pytest.mark.zenoh
HRSG = [sys.executable, "-m", "hrsg.cli"]


def test_slow_consumer_backpressure_no_loss_no_false_hang(tmp_path: Path) -> None:
    ex = write_export(tmp_path / "unit1.csv", hours=0.1, seed=61)
    delay_s = 0.006  # the consumer takes 6 ms a tick: at most ~170 ticks/s
    site = write_site(tmp_path / "site.toml", f"""
unit = "u1"
[replay]
file = "unit1.csv"
speed = 1000.0
[record]
out = "run.mcap"
[services.extra]
echo = "tests.services.fakes:build"
[services.echo]
delay_s = {delay_s}
capacity = 16
{pipeline_off_toml()}""")
    assert set(site_services(site)) == {"recorder", "echo", "replay"}  # echo: the estimate
    t0 = time.monotonic()
    up = subprocess.Popen([*HRSG, "-q", "up", "--config", str(site)], cwd=REPO,
                          stderr=subprocess.PIPE, text=True)
    rc, err = finish(up, 120.0)
    wall = time.monotonic() - t0
    assert rc == 0, err
    out = tmp_path / "run.mcap"
    assert verify(out).ok
    rec = Recorded.read([out])
    samples = rec.heads("sample")
    assert len(samples) == ex.ticks
    assert rec.heads("estimate") == samples  # the slow one answered every tick, in order
    assert not rec.events_of("message.rejected")
    assert not rec.events_of("supervisor.restart")  # waiting is not hanging
    assert not rec.events_of("supervisor.gap")
    # the source was held back (speed 1000 would take 0.4 s): backpressure, not loss
    assert wall > ex.ticks * delay_s


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_24h_at_full_speed_memory_flat_latency_steady(tmp_path: Path) -> None:
    # Full speed here is the fastest pace this 2-core machine carries under hrsg up with
    # room to spare, not afap. Measured on 2026-12-16: paced at 100x, p50 latency 6 ms;
    # at 300x, 0.8 s (queues). At afap every link is full, and the supervisor's session is
    # also the hub every stream passes through: a child's heartbeats wait behind the data
    # and it is taken for hung. SOAK_SPEED overrides (e.g. on a faster machine).
    write_export(tmp_path / "unit1.csv", hours=24.0, seed=71)
    speed = float(os.environ.get("SOAK_SPEED", "150"))
    site = write_site(tmp_path / "site.toml", f"""
unit = "u1"
[zenoh]
block_close_s = 120.0
[replay]
file = "unit1.csv"
speed = {speed}
[record]
out = "run.mcap"
split_duration_s = 21600.0
""")
    if "controller" not in site_services(site):
        pytest.skip("no controller: no sample -> command latency to watch")
    port = free_tcp_port()
    obs = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    s_sub = obs.subscribe(keys.sample(), capacity=200_000)
    c_sub = obs.subscribe(keys.command(), capacity=200_000)
    got_s: dict[int, int] = {}
    got_c: dict[int, int] = {}
    rss: list[dict[str, int]] = []  # per service: resident set [bytes]
    up = subprocess.Popen([*HRSG, "-q", "up", "--config", str(site), "--listen",
                           f"tcp/127.0.0.1:{port}"], cwd=REPO, stderr=subprocess.PIPE, text=True)
    done = threading.Event()

    def watch() -> None:
        head = msgspec.json.Decoder(dict)
        next_mem = 0.0
        while not done.is_set():
            for sub, into in ((s_sub, got_s), (c_sub, got_c)):
                while (r := sub.try_recv()) is not None:
                    into.setdefault(head.decode(r.payload)["t_ns"], time.perf_counter_ns())
            if time.monotonic() > next_mem:
                next_mem = time.monotonic() + 2.0
                try:
                    kids = psutil.Process(up.pid).children(recursive=False)
                    rss.append({k.cmdline()[-5]: k.memory_info().rss for k in kids})
                except (psutil.Error, IndexError):
                    pass
            time.sleep(50e-6)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    try:
        rc, err = finish(up, 300.0 + 1.5 * 86_400 / speed)
    finally:
        done.set()
        th.join()
        obs.close()
    print(err[-3000:])  # hrsg up's summary (and Zenoh's log with RUST_LOG set)
    assert rc == 0, err
    ts = sorted(t for t in got_s if t in got_c)
    lat = np.array([(got_c[t] - got_s[t]) / 1e6 for t in ts])
    first, last = lat[: len(lat) // 6], lat[-len(lat) // 6:]
    p99_first, p99_last = np.percentile(first, 99), np.percentile(last, 99)
    warm = rss[len(rss) // 4: -2]  # after start-up and the first hours, before the end
    growth = {n: max(m.get(n, 0) for m in warm) - min(m.get(n, 0) for m in warm)
              for n in warm[0]}
    for n in sorted(warm[0]):  # resident set at each tenth of the run [MB]
        print(f"rss {n:<11}", " ".join(f"{rss[k * (len(rss) - 1) // 10].get(n, 0) / 1e6:4.0f}"
                                       for k in range(11)))
    print(f"soak: {len(ts)} commands matched; p99 latency first 4 h {p99_first:.1f} ms, "
          f"last 4 h {p99_last:.1f} ms; resident growth [MB] "
          + ", ".join(f"{n} {g / 1e6:.0f}" for n, g in sorted(growth.items())))
    assert len(ts) > 80_000
    assert p99_last <= 2 * p99_first + 5.0, (p99_first, p99_last)
    assert all(g < 50e6 for g in growth.values()), growth
    rec = Recorded.read(sorted(tmp_path.glob("run*.mcap")))
    assert not rec.events_of("supervisor.restart")  # nothing taken for hung, nothing lost
    assert not rec.events_of("supervisor.gap")
