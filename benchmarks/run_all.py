"""The whole pipeline's figures in one table (issue 6): speed, latency, bus cost, memory.

1. Real-time factor of the full pipeline (every registered service: online PINN adaptation
   included when the gains service is installed) on a 1 s ``normal-day`` export, with
   recording, as fast as possible: threads in one process, and ``--processes``.
   RTF = plant seconds / wall seconds from the first tick published to the recording
   finished (``services.pipeline_run.RunSummary``).
2. End-to-end latency at 1x and 10x: an observer on the run's Zenoh session timestamps each
   ``sample`` and the ``command`` of the same ``t_ns`` on arrival (wall clock, one process
   clock): latency = command received - sample received; p50 and p99.
3. Pipeline / loop ratio: ticks per second of the Zenoh pipeline (threads) over ticks per
   second of the same core steps called in one Python loop on the same ticks (the
   services' own cores: ``GainsCore``, ``ControllerCore``, and any other that exposes one),
   no bus, no JSON, no recording.
4. Peak memory: largest resident set of the run (threads: this process; processes: the sum
   over the children, sampled every 0.2 s).

Goals: RTF >= 1000x (24 h of 1 s data in <= 90 s) on the 2-core machine; p99 latency at
1x <= 20 ms; pipeline/loop ratio >= 0.5. Prints figures and which services ran; asserts
nothing. Other benchmarks' headline figures are listed as commands at the end.

    .venv/bin/python benchmarks/run_all.py            # 24 h input (a few minutes)
    .venv/bin/python benchmarks/run_all.py --hours 2 --latency-s 20 --skip-processes
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import msgspec  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

from benchmarks.replay import make_input  # noqa: E402
from pipeline.messages import PlantSample  # noqa: E402
from pipeline.signals import QUALITIES  # noqa: E402
from services import keys, registry  # noqa: E402
from services.config import RecordOptions, ReplayOptions, RunConfig  # noqa: E402
from services.pipeline_run import RunSummary, run_replay  # noqa: E402
from services.sources import open_source  # noqa: E402
from services.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port  # noqa: E402


class _Head(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0


_head = msgspec.json.Decoder(_Head)


class PeakRss:
    """Largest RSS of this process (or of its children, summed), sampled in a thread."""

    def __init__(self, children: bool) -> None:
        self.children = children
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        while not self._stop.wait(0.2):
            try:
                procs = me.children(recursive=True) if self.children else [me]
                rss = sum(p.memory_info().rss for p in procs)
            except psutil.Error:
                continue
            self.peak = max(self.peak, rss)

    def __enter__(self) -> PeakRss:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()


def full_run(csv: Path, processes: bool, out_dir: Path) -> tuple[RunSummary, int]:
    cfg = RunConfig(replay=ReplayOptions(file=str(csv), afap=True, progress=False),
                    record=RecordOptions(out=str(out_dir / f"bench-{int(processes)}.mcap")),
                    processes=processes)
    with PeakRss(children=processes) as mem:
        s = run_replay(cfg, quiet=True)
    return s, mem.peak


def latency(csv: Path, speed: float, seconds: float) -> dict[str, Any]:
    """Observer on the run's session: sample received -> command received, by t_ns."""
    port = free_tcp_port()
    cfg = RunConfig(replay=ReplayOptions(file=str(csv), speed=speed, end=f"+{seconds * speed:g}s",
                                         progress=False),
                    zenoh=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    obs = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    s_sub = obs.subscribe(keys.sample(), capacity=100_000)
    c_sub = obs.subscribe(keys.command(), capacity=100_000)
    got_s: dict[int, int] = {}
    got_c: dict[int, int] = {}
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            idle = True
            for sub, into in ((s_sub, got_s), (c_sub, got_c)):
                while (r := sub.try_recv()) is not None:
                    into.setdefault(_head.decode(r.payload).t_ns, time.perf_counter_ns())
                    idle = False
            if idle:
                time.sleep(20e-6)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    try:
        summary = run_replay(cfg, quiet=True)
        time.sleep(0.3)
    finally:
        done.set()
        th.join()
        obs.close()
    lat = np.array([(got_c[t] - got_s[t]) / 1e6 for t in got_s if t in got_c])
    return {"ticks": summary.ticks, "joined": len(lat), "commands": len(got_c),
            "p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
            "p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
            "max_ms": float(lat.max()) if len(lat) else None}


@dataclass
class CoreLoop:
    names: list[str]
    ticks: int
    wall_s: float


def core_loop(csv: Path, services: tuple[str, ...]) -> CoreLoop:
    """The services' core steps on the same ticks, in one loop (no bus, no JSON)."""
    src = open_source(str(csv), None, "u1")
    cores: list[tuple[str, Any]] = []
    gains_core = ctrl_core = None
    if "gains" in services:
        from services.gains import GainsCore

        gains_core = GainsCore()
        cores.append(("gains", gains_core))
    if "controller" in services:
        from pipeline.control import ControllerConfig
        from services.controller import ControllerCore

        ctrl_core = ControllerCore(ControllerConfig(), "shadow")
        cores.append(("controller", ctrl_core))
    ticks = 0
    t0 = time.perf_counter()
    reader = src.open()
    qn = np.array(QUALITIES, dtype=object)
    for b in reader.iter_batches(4096):
        vals = np.where(np.isnan(b.values), None, b.values).tolist()  # type: ignore[call-overload]
        quals = qn[b.quality].tolist()
        for i, t in enumerate(b.t_ns.tolist()):
            s = PlantSample(t_ns=t, seq=ticks, values=dict(zip(b.signals, vals[i], strict=True)),
                            quality=dict(zip(b.signals, quals[i], strict=True)))
            g = None
            if gains_core is not None:
                g = gains_core.step(s, None).message(ticks)
            if ctrl_core is not None:
                ctrl_core.step(s, g, None)
            ticks += 1
    close = getattr(reader, "close", None)
    if close is not None:
        close()
    return CoreLoop([n for n, _ in cores], ticks, time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=24.0, help="input length (default 24 h)")
    ap.add_argument("--latency-s", type=float, default=30.0,
                    help="wall seconds of each latency run (1x and 10x; default 30)")
    ap.add_argument("--skip-processes", action="store_true")
    args = ap.parse_args()
    csv = make_input(args.hours)
    out_dir = REPO / "runs" / "bench"
    services = registry.selected(RunConfig(replay=ReplayOptions(file=str(csv)),
                                           record=RecordOptions(out="x.mcap")))
    print(f"input {csv.name}: {args.hours:g} h at 1 s; services: {', '.join(services)}",
          flush=True)
    rows: list[tuple[str, str, str]] = []
    th, th_mem = full_run(csv, False, out_dir)
    rows.append(("full pipeline, threads: real-time factor", f"{th.realtime_factor:,.0f}x",
                 f"{th.sim_s / 3600:.1f} h in {th.stream_wall_s:.1f} s (goal >= 1000x)"))
    rows.append(("  peak memory (this process)", f"{th_mem / 1e6:,.0f} MB", ""))
    if not args.skip_processes:
        pr, pr_mem = full_run(csv, True, out_dir)
        rows.append(("full pipeline, --processes: real-time factor",
                     f"{pr.realtime_factor:,.0f}x",
                     f"{pr.stream_wall_s:.1f} s streaming, {pr.wall_s:.1f} s with start-up"))
        rows.append(("  peak memory (all children)", f"{pr_mem / 1e6:,.0f} MB", ""))
    loop = core_loop(csv, services)
    loop_rate = loop.ticks / loop.wall_s
    pipe_rate = th.ticks / th.stream_wall_s
    rows.append(("core steps in one loop", f"{loop_rate:,.0f} ticks/s",
                 f"{', '.join(loop.names) or 'none'} on {loop.ticks:,} ticks"))
    rows.append(("pipeline / loop ratio", f"{pipe_rate / loop_rate:.2f}",
                 f"{pipe_rate:,.0f} ticks/s over Zenoh with recording (goal >= 0.5)"))
    if "controller" in services:
        for speed in (1.0, 10.0):
            lat = latency(csv, speed, args.latency_s)
            if lat["p50_ms"] is None:
                rows.append((f"latency at {speed:g}x", "n/a", "no command joined"))
                continue
            rows.append((f"latency sample -> command at {speed:g}x",
                         f"p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms",
                         f"max {lat['max_ms']:.1f} ms over {lat['joined']} ticks"
                         + (" (goal p99 <= 20 ms)" if speed == 1.0 else "")))
    else:
        rows.append(("latency sample -> command", "n/a", "no controller service registered"))
    w = max(len(r[0]) for r in rows)
    v = max(len(r[1]) for r in rows)
    print()
    for a, b, c in rows:
        print(f"{a:<{w}}  {b:>{v}}  {c}")
    print("\nother benchmarks (headline figures; run them on their own):")
    for cmd in ("benchmarks/replay.py", "benchmarks/historian.py", "benchmarks/pinn_step.py",
                "benchmarks/estimator_leak.py", "benchmarks/closed_loop.py",
                "benchmarks/leak_eval.py", "benchmarks/fit.py"):
        if (REPO / cmd).exists():
            print(f"  .venv/bin/python {cmd}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
