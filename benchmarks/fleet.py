"""Fleet batch: engines, scaling, per-task overhead, batch vs streaming ticks per core.

A simulated fleet (``pipeline.fleet.synth.BENCH_FLEET``: 8 units, each its own plant
parameters; u2, u5, u8 leak, u4 and u7 read a spray-meter offset), ``--hours`` of data per
unit in one export per UTC day, is run by ``hrsg fleet``'s driver:

1. ``local`` with 2 workers and ``ray`` (a local cluster, 2 CPUs): the two datasets must be
   identical (table and bytes);
2. ``local`` with 1 worker: scaling efficiency from 1 to 2 workers,
   ``T(1) / (2 T(2))`` on the task phase (goal >= 0.85);
3. per-task overhead: what the engine adds to the tasks' own time,
   ``(workers x T - sum of task times) / sum of task times`` (goal <= 2 %);
4. unit-ticks per second per core: the batch path's lock-step (the four cores, plus the
   plant in twin runs; thread CPU time of the loop), the whole task (reading, identifying,
   MCAP, analysis, reports: process CPU time), against the streaming path, ``hrsg replay
   --afap`` of one unit's first day file (the same services over Zenoh; CPU time of the
   process) in the same run (goal 10,000 per core on the batch path);
5. sizing: CPU-hours per unit-year of the whole task (every run of the fleet file).

    .venv/bin/python benchmarks/fleet.py [--units 8] [--hours 72] [--split 1d]
        [--warmup 30m] [--runs shadow twin:proposed twin:baseline] [--data DIR] [--no-ray]
        [--no-scaling]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import runs  # noqa: E402
from pipeline.fleet.spec import load_fleet  # noqa: E402
from pipeline.fleet.synth import BENCH_FLEET, fleet_toml, write_unit  # noqa: E402
from services.fleet.driver import FleetOutcome, run_fleet  # noqa: E402
from services.fleet.engines import LocalEngine, RayEngine  # noqa: E402


def make_data(folder: Path, units: int, hours: float) -> list[Any]:
    us = list(BENCH_FLEET[:units])
    stamp = folder / f".simulated-{units}x{hours:g}h"
    if not stamp.exists():
        t0 = time.perf_counter()
        for u in us:
            write_unit(u, hours, folder, per_day=True)
            print(f"  simulated {u.name} ({hours:g} h)", file=sys.stderr, flush=True)
        stamp.write_text("ok\n")
        print(f"simulated {len(us)} units x {hours:g} h in {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)
    return us


def unit_models(folder: Path, units: list[Any], hours: float = 12.0) -> dict[str, Path]:
    """Each unit's reference model (``hrsg fit``) from a healthy commissioning run of its
    own plant (no leak, no meter offset, another seed): what the fleet file's ``model``
    is for (a model identified from the replayed slice learns that slice's fault)."""
    from dataclasses import replace

    out: dict[str, Path] = {}
    for u in units:
        m = folder / "models" / f"{u.name}.model.toml"
        if not m.exists():
            healthy = replace(u, seed=u.seed + 100, leak_kg_s=0.0, meter_offset_kg_s=0.0)
            (f,) = write_unit(healthy, hours, folder / "commissioning", per_day=False)
            m.parent.mkdir(parents=True, exist_ok=True)
            p = subprocess.run([sys.executable, "-m", "hrsg.cli", "-q", "fit", str(f), "--out",
                                str(m)], cwd=ROOT, capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(f"hrsg fit failed for {u.name}: {p.stderr.strip()}")
            print(f"  fitted {m.name} on {hours:g} h of healthy operation", file=sys.stderr,
                  flush=True)
        out[u.name] = m
    return out


def with_models(text: str, models: dict[str, Path]) -> str:
    """The fleet file with ``model = ...`` in each unit's table."""
    lines = []
    for line in text.splitlines():
        lines.append(line)
        if line.startswith("name = "):
            name = line.split('"')[1]
            if name in models:
                lines.append(f'model = "{models[name]}"')
    return "\n".join(lines) + "\n"


def fleet_run(fleet: Path, out: Path, engine: Any) -> tuple[FleetOutcome, float]:
    t0 = time.perf_counter()
    try:
        res = run_fleet(load_fleet(fleet), out, engine, quiet=True)
    finally:
        engine.close()
    return res, time.perf_counter() - t0


def results(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted(out.glob("tasks/*/*/result.json"))]


def dispatch(res: list[dict[str, Any]], run: FleetOutcome) -> tuple[float, float, float]:
    """From the workers' own clocks: the sum of the gaps between consecutive tasks on one
    worker (the engine's per-task cost: result back, next task out), the workers' start
    (task phase begun to each worker's first task, summed) and the tail (each worker's last
    task to the end of the phase, summed) [s]."""
    by: dict[int, list[tuple[float, float]]] = {}
    for r in res:
        by.setdefault(int(r["pid"]), []).append((float(r["wall_start"]),
                                                 float(r["wall_end"])))
    end = run.run_wall0 + run.run_s
    gaps = start = tail = 0.0
    for spans in by.values():
        spans.sort()
        start += spans[0][0] - run.run_wall0
        tail += end - spans[-1][1]
        gaps += sum(max(0.0, b[0] - a[1]) for a, b in itertools.pairwise(spans))
    return gaps, start, tail


# the streaming reference: a recorded shadow replay, every service a task's shadow run has
# plus the recorder (the task writes its MCAP itself)
DECLARED: dict[str, tuple[str, ...]] = {"streaming": runs.FULL}


def streaming_argv(file: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "hrsg.cli", "replay", str(file), "--afap", "--record",
            str(out), *runs.cli_services(DECLARED["streaming"])]


def declared_runs(file: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {"streaming": streaming_argv(file, Path("stream.mcap"))}


def streaming(file: Path, folder: Path) -> tuple[int, float, float]:
    """``hrsg replay FILE --afap --record`` as a child: (ticks, wall stream s, CPU s)."""
    out = folder / "stream.mcap"
    t0 = time.perf_counter()
    p = subprocess.Popen(streaming_argv(file, out), cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    text = p.stdout.read() if p.stdout else ""
    if status != 0:
        raise SystemExit(f"hrsg replay failed: {text}")
    first = text.splitlines()[0]  # "replay: N ticks, ... in S s (...)"
    ticks = int(first.split()[1].replace(",", ""))
    stream_s = float(first.split(" in ")[1].split(" s")[0])
    print(f"  streaming: {first}", file=sys.stderr)
    return ticks, stream_s if stream_s > 0 else wall, ru.ru_utime + ru.ru_stime


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--units", type=int, default=8)
    ap.add_argument("--hours", type=float, default=72.0, help="data per unit [h]")
    ap.add_argument("--split", default="1d")
    ap.add_argument("--warmup", default="30m")
    ap.add_argument("--runs", nargs="+", default=["shadow", "twin:proposed", "twin:baseline"])
    ap.add_argument("--data", type=Path, default=None, help="keep the simulated fleet here")
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--no-scaling", action="store_true", help="skip the 1-worker run")
    ap.add_argument("--models", action="store_true",
                    help="give each unit a reference model fitted on a healthy commissioning "
                    "run of its plant (fleet file: model = ...)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hrsg-fleet-bench-") as tmp:
        data = a.data or Path(tmp) / "data"
        data.mkdir(parents=True, exist_ok=True)
        us = make_data(data, a.units, a.hours)
        fleet = data / "fleet.toml"
        text = fleet_toml(us, split=a.split, warmup=a.warmup, runs=tuple(a.runs))
        if a.models:
            text = with_models(text, unit_models(data, us))
        fleet.write_text(text)
        work = Path(tmp)
        print(f"fleet: {len(us)} units x {a.hours:g} h, split {a.split}, warm-up {a.warmup}, "
              f"runs {', '.join(a.runs)}; machine: {os.cpu_count()} cores, load "
              f"{os.getloadavg()[0]:.1f}")
        r2, w2 = fleet_run(fleet, work / "local2", LocalEngine(2, 1))
        n = r2.planned
        print(f"local, 2 workers: {n} tasks, {r2.failed} failed; index {r2.index_s:.1f} s, "
              f"tasks {r2.run_s:.1f} s (whole run {w2:.1f} s)")
        if not a.no_ray:
            rr, wr = fleet_run(fleet, work / "ray2", RayEngine(2, 1))
            import pyarrow.parquet as pq

            same = pq.read_table(work / "local2" / "fleet.parquet").equals(
                pq.read_table(work / "ray2" / "fleet.parquet"))
            same_b = (work / "local2" / "fleet.parquet").read_bytes() == \
                (work / "ray2" / "fleet.parquet").read_bytes()
            print(f"ray, 2 CPUs (local cluster): tasks {rr.run_s:.1f} s (whole run {wr:.1f} s, "
                  f"cluster start included); datasets local vs ray: "
                  f"{'IDENTICAL' if same and same_b else 'DIFFER'} (table {same}, bytes "
                  f"{same_b})")
        if not a.no_scaling:
            r1, _ = fleet_run(fleet, work / "local1", LocalEngine(1, 1))
            eff = r1.run_s / (2 * r2.run_s)
            print(f"local, 1 worker: tasks {r1.run_s:.1f} s; scaling 1 -> 2 workers: speed-up "
                  f"{r1.run_s / r2.run_s:.2f}, efficiency {eff:.2f} (goal >= 0.85)")
        print("findings per unit (truth: " + ", ".join(
            f"{u.name} " + (f"leak {u.leak_kg_s:.2g} kg/s from {u.leak_from_h:g} h"
                            if u.leak_kg_s else f"meter +{u.meter_offset_kg_s:.2g} kg/s"
                            if u.meter_offset_kg_s else "healthy") for u in us) + ")")
        for line in r2.summary:
            print("  " + line.replace("\n", "\n  "))
        res = results(work / "local2")
        task_s = sum(float(r["timings"]["task_s"]) for r in res)
        over = (2 * r2.run_s - task_s) / task_s
        gaps, start, tail = dispatch(res, r2)
        print(f"per-task overhead (2 workers): between one task's end and the next one's "
              f"start on the same worker {1000 * gaps / max(n, 1):.0f} ms a task = "
              f"{100 * gaps / task_s:.2f} % of task time (goal <= 2 %); all told, with the "
              f"workers' start ({start:.1f} s) and the last tasks' tail ({tail:.1f} s): "
              f"{100 * over:.1f} % (mean task {task_s / max(n, 1):.1f} s)")
        runs = len(a.runs)
        ticks = sum(int(r.get("ticks_replayed", 0)) for r in res) * runs
        lock = sum(float(r.get("lockstep_cpu_s", 0.0)) for r in res)
        cpu = sum(float(r["timings"]["cpu_s"]) for r in res)
        parts: dict[str, float] = {}
        for r in res:
            for k, v in r["timings"].items():
                parts[k] = parts.get(k, 0.0) + float(v)
        first_day = sorted((data / us[0].name).glob("*.csv"))[0]
        s_ticks, s_wall, s_cpu = streaming(first_day, work)
        print(f"unit-ticks per second per core: batch lock-step {ticks / lock:,.0f} "
              f"({runs} runs x {ticks // runs:,} ticks, warm-ups included), whole task "
              f"{ticks / cpu:,.0f}; streaming (hrsg replay --afap, shadow) "
              f"{s_ticks / s_cpu:,.0f} per CPU-second, {s_ticks / s_wall:,.0f} per wall "
              f"second; batch lock-step / streaming {ticks / lock / (s_ticks / s_cpu):.2f} "
              "(goal 10,000 on the batch path)")
        print("task time by phase (sum over tasks, s): " + ", ".join(
            f"{k} {v:.1f}" for k, v in sorted(parts.items()) if k not in ("task_s", "cpu_s")))
        days = a.hours / 24.0 * len(us)
        print(f"sizing: {cpu / 3600 / days * 365:.2f} CPU-hours per unit-year for "
              f"{', '.join(a.runs)} ({cpu:.0f} CPU-s for {days:g} unit-days, warm-ups "
              "included)")
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        print(f"largest child resident set {peak:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
