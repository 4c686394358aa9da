"""A slow consumer (backpressure: the source slows down, nothing is lost, no false hang),
and the 24 h soak at high speed (resident memory flat, p99 latency steady; slow)."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import psutil
import pytest

from services import keys
from services.mcap_store import verify
from services.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port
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


SOAK_MAX_SPEED = 1500.0  # the goal's speed; capped by what this machine carries
SOAK_SHARE = 0.5  # of the measured --processes capacity (the supervisor, an observer)


def measured_capacity(tmp_path: Path) -> float:
    """Real-time factor of a 2 h ``hrsg replay --afap --processes --record`` of the same
    kind of export, as the replay reports it. A paced soak above it only queues: puts held
    for seconds, latency that grows with the queues, and nothing learnt about memory."""
    cal = tmp_path / "cal.csv"
    write_export(cal, hours=2.0, seed=72)
    p = subprocess.run([*HRSG, "replay", str(cal), "--afap", "--processes", "--record",
                        str(tmp_path / "cal.mcap")], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    m = re.search(r"\(([\d,]+)x real time", p.stdout + p.stderr)
    assert m is not None, p.stdout + p.stderr
    return float(m.group(1).replace(",", ""))


@pytest.mark.slow
def test_24h_at_full_speed_memory_flat_latency_steady(tmp_path: Path) -> None:
    # "Full speed": the most this machine carries with room to spare, up to 1,500x.
    speed = min(SOAK_MAX_SPEED, SOAK_SHARE * measured_capacity(tmp_path))
    print(f"soak speed {speed:.0f}x")
    write_export(tmp_path / "unit1.csv", hours=24.0, seed=71)
    site = write_site(tmp_path / "site.toml", f"""
unit = "u1"
[replay]
file = "unit1.csv"
speed = {speed:.1f}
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
        rc, err = finish(up, 120.0 + 86_400 / speed * 1.5)
    finally:
        done.set()
        th.join()
        obs.close()
    assert rc == 0, err
    ts = sorted(t for t in got_s if t in got_c)
    lat = np.array([(got_c[t] - got_s[t]) / 1e6 for t in ts])
    first, last = lat[: len(lat) // 6], lat[-len(lat) // 6:]
    p99_first, p99_last = np.percentile(first, 99), np.percentile(last, 99)
    warm = rss[len(rss) // 4: -2]  # after start-up and the first hours, before the end
    growth = {n: max(m.get(n, 0) for m in warm) - min(m.get(n, 0) for m in warm)
              for n in warm[0]}
    print(f"soak: {len(ts)} commands matched; p99 latency first 4 h {p99_first:.1f} ms, "
          f"last 4 h {p99_last:.1f} ms; resident growth [MB] "
          + ", ".join(f"{n} {g / 1e6:.0f}" for n, g in sorted(growth.items())))
    assert len(ts) > 80_000
    assert p99_last <= 2 * p99_first + 5.0, (p99_first, p99_last)
    assert all(g < 50e6 for g in growth.values()), growth
    rec = Recorded.read(sorted(tmp_path.glob("run*.mcap")))
    assert not rec.events_of("supervisor.restart")  # nothing taken for hung, nothing lost
    assert not rec.events_of("supervisor.gap")
