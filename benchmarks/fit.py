"""Model identification benchmark: time to fit 24 h of 1 s data (goal < 60 s), and the fit's
held-out figures on the high-fidelity plant (issue 7).

A named scenario (default ``training``: ramps of 1-10 MW/min both ways, setpoint changes,
leak episodes) is simulated with the high-fidelity plant under the DCS, written as a
PI-style historian export (exception reporting and swinging-door compression, as
``hrsg simulate`` does) and read back through the historian reader, exactly the path of
``hrsg fit FILE``. Prints the reading time, the fit time per stage, the ratio to the 60 s
goal, and the held-out (last 20 % by time) one-step and free-run errors with and without
the NARX term.

    .venv/bin/python benchmarks/fit.py [--hours 24] [--seed 1] [--scenario training]
        [--in-memory]   (skip the export: the simulated measurements, no compression)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hrsg.commands.fit import read_ticks  # noqa: E402
from pipeline.historian import default_tagmap_for  # noqa: E402
from pipeline.historian.types import Q_BAD, Q_GOOD, Q_STALE  # noqa: E402
from pipeline.identify import FitOptions, fit_ticks, report_text  # noqa: E402
from pipeline.scenarios import simulate_scenario  # noqa: E402
from pipeline.scenarios.export import historian_view, write_export  # noqa: E402

GOAL_S = 60.0


def in_memory(res):  # type: ignore[no-untyped-def]
    view = historian_view(res)
    sig = tuple(view.values)
    values = np.column_stack([view.values[s] for s in sig])
    quality = np.full(values.shape, Q_GOOD, dtype=np.int8)
    for j, s in enumerate(sig):
        quality[view.state[s] > 0, j] = Q_BAD
    quality[~view.present] = Q_STALE
    values[~view.present] = np.nan
    return sig, res.t_ns, values, quality


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenario", default="training")
    ap.add_argument("--in-memory", action="store_true")
    ap.add_argument("--report", action="store_true", help="print the whole fit report")
    args = ap.parse_args()

    t0 = time.perf_counter()
    res = simulate_scenario(args.scenario, hours=args.hours, seed=args.seed)
    t_sim = time.perf_counter() - t0
    t_read = 0.0
    if args.in_memory:
        sig, t_ns, v, q = in_memory(res)
        source = f"{args.scenario} (in memory)"
    else:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "bench.csv"
            write_export(res, path, "long")
            t1 = time.perf_counter()
            sig, t_ns, v, q, _ = read_ticks(str(path), default_tagmap_for(path), None, 0.0,
                                            None)
            t_read = time.perf_counter() - t1
        source = f"{args.scenario} (export + reader)"

    stages: dict[str, float] = {}
    mark = [None, time.perf_counter()]

    def progress(stage: str, frac: float) -> None:
        now = time.perf_counter()
        if mark[0] is not None:
            stages[mark[0]] = stages.get(mark[0], 0.0) + now - mark[1]
        mark[0], mark[1] = stage, now

    t2 = time.perf_counter()
    result = fit_ticks(sig, t_ns, v, q, FitOptions(), progress, source=source)
    t_fit = time.perf_counter() - t2
    progress("end", 1.0)

    rep = result.report
    n = len(t_ns)
    print(f"model identification: {args.hours:g} h of {rep['period_s']:g} s data ({n:,} ticks), "
          f"scenario {args.scenario}, seed {args.seed}, {source}")
    print(f"  simulate            {t_sim:7.2f} s   (not part of the fit)")
    if not args.in_memory:
        print(f"  read (reader)       {t_read:7.2f} s")
    for stage, dt in stages.items():
        print(f"    {stage:<28} {dt:7.2f} s")
    print(f"  fit                 {t_fit:7.2f} s   goal < {GOAL_S:g} s: ratio {t_fit / GOAL_S:.2f}"
          f"  ({'met' if t_fit < GOAL_S else 'NOT met'})")
    print(f"  read + fit          {t_read + t_fit:7.2f} s   ratio {(t_read + t_fit) / GOAL_S:.2f}")
    ho = rep["held_out"]
    ph, nx = ho["physics"], ho.get("narx") or {}
    print("held-out (last 20 % by time), RMSE degC:")
    print(f"  physics        one-step x1 {ph['one_step_x1_rmse']:.3f}  free-run x1 "
          f"{ph['free_run_x1_rmse']:.3f}  x2 {ph.get('free_run_x2_rmse', float('nan')):.3f}")
    if nx:
        imp = rep["narx"]["improvement_free_run_x1"]
        print(f"  physics + NARX one-step x1 {nx['one_step_x1_rmse']:.3f}  free-run x1 "
              f"{nx['free_run_x1_rmse']:.3f}  x2 {nx.get('free_run_x2_rmse', float('nan')):.3f}"
              f"   x1 {100 * imp:.1f} % lower (goal >= 30 %, x1 <= 0.5)")
    else:
        print(f"  NARX: {rep['narx']['status']}")
    if args.report:
        print()
        print(report_text(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
