"""OPC UA source under load: 600 monitored items (50 units x 12 tags) at 1x real time.

1. A server process (asyncua) serves 50 units' tags (the 11 KKS tags of the simulated
   unit plus a fuel flow, 12 Double variables per unit) and writes every one of them once
   a second, at the whole wall-clock second, with that second as source timestamp.
2. One process runs 50 OPC UA sources (``services.opcua_source``, one per unit, each its
   own client, session and subscription: 12 monitored items) on an in-memory bus, in
   threads as ``hrsg replay`` runs services, for ``--seconds`` seconds.

Figures (one run, this machine):

- notification -> sample latency, p50 / p99 / max over every tick of every unit: from the
  moment the last value of a tick is handed to the source by the client library (the
  subscription's data-change callback) to the moment its PlantSample is published
  (``[services.opcua] measure_latency``); goal p99 <= 100 ms at 1x;
- write -> sample latency: from the server's write (its ServerTimestamp) to the sample,
  which adds the publishing interval and the transport;
- lost notifications: values written by the server - values received (goal 0), and ticks
  published vs expected;
- with a thread per source (as the service runs), or (``--threads shared|both``) with the
  50 sources in one shared thread (the runner's shared loop): on a loaded host that layout
  counted values missing without any outage (an open question);
- CPU per wall second of the sources' process and of the server process (``psutil``), and
  per item.

    .venv/bin/python benchmarks/opcua.py                 # 50 units, 60 s
    .venv/bin/python benchmarks/opcua.py --units 10 --seconds 20 --publishing-ms 100
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from pipeline.scenarios.tags import TAGS  # noqa: E402

EXTRA = ("10HFB10CF001", "m_fuel", "kg/s", 9.0)  # a 12th tag per unit: fuel flow [kg/s]
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


# The run of each unit: the OPC UA source alone, on an in-memory bus (issue 20: a benchmark
# names the services of its runs; tests/test_benchmarks.py checks it).
DECLARED: dict[str, tuple[str, ...]] = {"sources": ("opcua",)}


def source_config(tags: str | Path, unit: str) -> Any:
    """The RunConfig of one unit's source (``tags``: its OPC UA tag map)."""
    from services.runtime.config import RunConfig

    return RunConfig(unit=unit, services=(), select=DECLARED["sources"],
                     services_cfg={"opcua": {"tags": str(tags), "measure_latency": True,
                                             "raw": True}})


def declared_runs(file: Path) -> dict[str, Any]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {"sources": source_config(file, "u0")}


def tags_of_unit() -> list[tuple[str, str, str, float]]:
    """(tag, signal, unit, typical value) of one unit's 12 tags."""
    base = {"T_sh_out": 517.0, "T_dsh_out": 400.0, "T_dsh_in": 420.0, "T_spray": 165.0,
            "m_steam": 230.0, "u_cmd": 20.0, "m_spray": 6.0, "T_gt": 597.0, "P_gt": 147.0,
            "T_sp": 517.0, "p_steam": 10.0}
    return [(t.tag, t.signal, t.unit, base[t.signal]) for t in TAGS] + [EXTRA]


# ---------------------------------------------------------------------------------------
# The server process


async def serve(port: int, units: int, seconds: float, report: Path) -> None:
    from asyncua import Server, ua

    from services.transport.opcua import quiet_asyncua

    quiet_asyncua()
    srv = Server()
    await srv.init()
    srv.set_endpoint(f"opc.tcp://127.0.0.1:{port}/")
    await srv.set_application_uri("urn:hrsg:bench:server")
    ns = await srv.register_namespace("urn:hrsg:bench")
    root = await srv.nodes.objects.add_object(ua.NodeId("Plant", ns), ua.QualifiedName("Plant", ns))
    nodes = []
    for u in range(units):
        for tag, _sig, _unit, v in tags_of_unit():
            n = await root.add_variable(ua.NodeId(f"u{u}.{tag}", ns),
                                        ua.QualifiedName(f"u{u}.{tag}", ns),
                                        ua.Variant(v, ua.VariantType.Double))
            nodes.append((n.nodeid, v))
    await srv.start()
    print("serving", flush=True)
    rng = np.random.default_rng(0)
    writes = 0
    seconds_written: list[int] = []
    lag: list[float] = []
    t_end = time.time() + seconds
    try:
        while True:
            nxt = np.floor(time.time()) + 1.0
            await asyncio.sleep(max(0.0, nxt - time.time()))
            if nxt > t_end:
                break
            src = _EPOCH + timedelta(seconds=float(nxt))
            noise = rng.normal(0.0, 0.1, len(nodes))
            t_w = time.time()
            for (nid, v), e in zip(nodes, noise, strict=True):
                now = datetime.now(UTC)
                await srv.write_attribute_value(nid, ua.DataValue(
                    ua.Variant(v + float(e), ua.VariantType.Double), SourceTimestamp=src,
                    ServerTimestamp=now))
                writes += 1
            lag.append(time.time() - t_w)
            seconds_written.append(int(nxt))
    finally:
        report.write_text(json.dumps({"writes": writes, "write_pass_s": lag,
                                      "seconds": seconds_written}))
        await srv.stop()


# ---------------------------------------------------------------------------------------
# The sources


def run_sources(port: int, units: int, seconds: float, pub_ms: float, tmp: Path,
                shared_thread: bool = True) -> dict[str, Any]:
    import msgspec
    import psutil

    from pipeline.messages import PlantSample
    from services.runtime.stop import StopControl
    from services.runtime.threads import run_in_threads
    from services.stages.opcua import OpcuaSource
    from services.transport import keys
    from services.transport.bus import InMemoryBus
    from services.transport.clock import WallClock

    bus = InMemoryBus()
    services = []
    subs = []
    for u in range(units):
        lines = ["[source]", 'format = "opcua"', f'endpoint = "opc.tcp://127.0.0.1:{port}/"',
                 f"sampling_interval_ms = {pub_ms}", f"publishing_interval_ms = {pub_ms}",
                 "max_gap_s = 30.0"]
        for tag, sig, unit, _ in tags_of_unit():
            lines += [f"[signals.{sig}]", f'node = "ns=2;s=u{u}.{tag}"', f'unit = "{unit}"']
            if unit == "%":
                lines.append("full_scale_kg_s = 10.0")
        p = tmp / f"u{u}.tags.toml"
        p.write_text("\n".join(lines) + "\n")
        svc = OpcuaSource(source_config(p, f"u{u}"), bus, WallClock())
        svc.name = f"opcua-u{u}"
        svc.shares_thread = shared_thread
        services.append(svc)
        subs.append(bus.subscribe(keys.sample(f"u{u}"), capacity=1_000_000))
    stop = StopControl()
    arrivals: list[tuple[int, float]] = []  # (t_ns, wall time received) of every sample
    done = False

    def drain() -> None:
        while not done:
            for sub in subs:
                while (r := sub.try_recv()) is not None:
                    s = msgspec.json.decode(r.payload, type=PlantSample)
                    arrivals.append((s.t_ns, time.time()))
            time.sleep(0.002)

    import threading

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    proc = psutil.Process()
    cpu0 = proc.cpu_times()
    w0 = time.time()
    threading.Timer(seconds, stop.soft.set).start()
    out = run_in_threads(bus, services, barrier=(), stop=stop)  # units differ: no barrier
    wall = time.time() - w0
    cpu1 = proc.cpu_times()
    done = True
    th.join(2.0)
    warm = 5  # the first ticks of each source (connecting, initial values) are not counted
    lat = np.concatenate([np.asarray(r.get("latency_ns", [])[warm:], dtype=np.float64)
                          for r in out.results]) / 1e6
    return {"errors": out.errors, "results": out.results, "wall_s": wall,
            "cpu_s": (cpu1.user + cpu1.system) - (cpu0.user + cpu0.system),
            "latency_ms": lat, "arrivals": arrivals}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--units", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--publishing-ms", type=float, default=100.0)
    ap.add_argument("--threads", choices=("shared", "own", "both"), default="own",
                    help="the sources in one shared thread (the runner's shared loop), a "
                    "thread each (default: what the service runs with), or both one after "
                    "the other")
    ap.add_argument("--serve", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--report", type=Path, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.serve is not None:
        asyncio.run(serve(a.serve, a.units, a.seconds, a.report))
        return 0
    import psutil

    items = a.units * len(tags_of_unit())
    print(f"OPC UA source load: {a.units} units x {len(tags_of_unit())} tags = {items} "
          f"monitored items, 1 write/s each, publishing interval {a.publishing_ms:g} ms, "
          f"{a.seconds:g} s; load average before: {os.getloadavg()[0]:.1f} "
          f"({psutil.cpu_count()} cores)")
    for mode in (("shared", "own") if a.threads == "both" else (a.threads,)):
        one_run(a, mode == "shared", items)
    return 0


def one_run(a: argparse.Namespace, shared: bool, items: int) -> None:
    import psutil

    from services.transport.zenoh_bus import free_tcp_port

    port = free_tcp_port()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        report = tmp / "server.json"
        server_s = a.seconds + 20.0
        srv = subprocess.Popen([sys.executable, __file__, "--serve", str(port), "--units",
                                str(a.units), "--seconds", str(server_s), "--report",
                                str(report)], stdout=subprocess.PIPE, text=True)
        assert srv.stdout is not None
        srv.stdout.readline()  # "serving"
        sp = psutil.Process(srv.pid)
        s_cpu0 = sp.cpu_times()
        s_w0 = time.time()
        r = run_sources(port, a.units, a.seconds, a.publishing_ms, tmp, shared)
        s_cpu1 = sp.cpu_times()
        s_wall = time.time() - s_w0
        srv.wait(timeout=server_s + 30)
        server = json.loads(report.read_text())
    res = r["results"]
    values = sum(x["values"] for x in res)
    ticks = sum(x["ticks"] for x in res)
    written = np.array(server["seconds"], dtype=np.int64) * 1_000_000_000
    per_unit = len(tags_of_unit())
    expected_values = 0
    expected_ticks = 0
    for x in res:
        if x["first_t_ns"] and x["last_t_ns"]:
            expected_ticks += (x["last_t_ns"] - x["first_t_ns"]) // 1_000_000_000 + 1
            expected_values += per_unit * int(np.count_nonzero(
                (written >= x["first_t_ns"]) & (written <= x["last_t_ns"])))
    lat = r["latency_ms"]
    t_first = min((x["first_t_ns"] for x in res if x["first_t_ns"]), default=0)
    e2e = np.array([wall - t_ns / 1e9 for t_ns, wall in r["arrivals"]
                    if t_ns >= t_first + 5_000_000_000]) * 1e3
    late = sum(x["late"] for x in res)
    outages = sum(len(x["outages"]) for x in res)
    print(f"-- sources in {'one shared thread' if shared else 'a thread each'}:")
    if r["errors"]:
        print("  errors:", r["errors"])
    print(f"  ticks published {ticks} of {expected_ticks} expected; values received {values} of "
          f"{expected_values} the server wrote in each unit's span: "
          f"{expected_values - values} lost; late {late}; outages {outages}")
    print(f"  server: write pass per second p50 {np.median(server['write_pass_s']) * 1e3:.0f} ms"
          f", max {max(server['write_pass_s']) * 1e3:.0f} ms")
    if len(lat):
        print(f"  notification -> sample latency: p50 {np.percentile(lat, 50):.1f} ms, "
              f"p99 {np.percentile(lat, 99):.1f} ms, max {lat.max():.1f} ms "
              f"({len(lat)} ticks; goal p99 <= 100 ms)")
    if len(e2e):
        print(f"  server write -> sample latency: p50 {np.percentile(e2e, 50):.0f} ms, "
              f"p99 {np.percentile(e2e, 99):.0f} ms")
    s_cpu = (s_cpu1.user + s_cpu1.system) - (s_cpu0.user + s_cpu0.system)
    print(f"  CPU: sources {r['cpu_s'] / r['wall_s']:.2f} s per s "
          f"({r['cpu_s'] / r['wall_s'] / items * 1e3:.2f} ms per item-second), server "
          f"{s_cpu / s_wall:.2f} s per s; load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    sys.exit(main())
