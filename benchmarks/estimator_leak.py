"""Cost per tick of the estimator and the leak detector steps (goal: both <= 200 us per tick).

Feeds the same precomputed ticks (PlantSample-like ``values``/``quality`` dicts) to
``pipeline.estimator.step`` and ``pipeline.leakage.step``, timing each call, and for
reference runs filterpy's own UnscentedKalmanFilter on the same model (per-point ``fx``).
Data: the ``leak-onset`` scenario (high-fidelity plant, 1 s ticks) when pipeline.scenarios
is there, else a paper-model run; ``--xinan`` adds the real 30 s export.

    .venv/bin/python benchmarks/estimator_leak.py [--hours 1] [--seed 0] [--xinan]
    .venv/bin/python benchmarks/estimator_leak.py --services [--services-file FILE]

``--services`` (the services' part of issue 4) times the whole shell instead: ``hrsg
replay --afap --record`` of a bundled recording (default ``recordings/normal-day``, 6 h of
1 s ticks) with replay + estimator + leakage + recorder (controller and gains left out),
threads and ``--processes``, against replay + recorder alone: real-time factor, wall time per
tick, what the two services add per tick, each service's CPU time per tick, and the time
the run's model identification took before the services started.

Prints figures only; asserts nothing about time.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import runs  # noqa: E402
from pipeline import estimator as est  # noqa: E402
from pipeline import leakage  # noqa: E402
from pipeline.signals import QUALITIES  # noqa: E402

GOAL_US = 200.0
Tick = tuple[int, dict[str, float | None], dict[str, str]]


def scenario_ticks(hours: float, seed: int) -> tuple[list[Tick], str]:
    """Ticks of the leak-onset scenario as the historian would deliver them (faults applied)."""
    from pipeline.scenarios import simulate_scenario
    from pipeline.scenarios.export import historian_view

    res = simulate_scenario("leak-onset", hours=hours, seed=seed)
    view = historian_view(res)
    names = list(view.values)
    ticks: list[Tick] = []
    for k in range(res.n):
        vals = {n: (None if math.isnan(view.values[n][k]) else float(view.values[n][k]))
                for n in names}
        qual = {n: ("good" if view.state[n][k] == 0 else "bad") for n in names}
        if not view.present[k]:
            qual = dict.fromkeys(names, "stale")
        ticks.append((int(res.t_ns[k]), vals, qual))
    return ticks, f"leak-onset scenario, {hours:g} h, seed {seed}, 1 s ticks"


def xinan_ticks() -> tuple[list[Tick], str]:
    from pipeline.historian import load_tagmap, open_historian

    csv = REPO.parent / "shared" / "data" / "xinan-cfb-boiler" / "subset_C_30s.csv"
    tagmap = load_tagmap(REPO / "recordings" / "tagmaps" / "xinan-cfb.toml")
    qn = np.array(QUALITIES)
    ticks: list[Tick] = []
    with open_historian(csv, tagmap) as reader:
        for b in reader.iter_batches():
            names = list(b.signals)
            for k in range(len(b)):
                row = b.values[k]
                vals = {n: (None if math.isnan(row[i]) else float(row[i]))
                        for i, n in enumerate(names)}
                ticks.append((int(b.t_ns[k]), vals,
                              dict(zip(names, qn[b.quality[k]].tolist(), strict=True))))
    return ticks, "real Xin'an export, 30 s ticks"


def configs(ticks: list[Tick], period_s: float) -> tuple[est.EstimatorConfig,
                                                          leakage.LeakConfig]:
    """Identify the valve from the first half of the data (as a site would)."""
    half = ticks[: len(ticks) // 2]
    u = np.array([np.nan if t[1].get("u_cmd") is None else t[1]["u_cmd"] for t in half])
    m = np.array([np.nan if t[1].get("m_spray") is None else t[1]["m_spray"] for t in half])
    fit = leakage.fit_valve_curve(u, m, np.isfinite(u) & np.isfinite(m), period_s=period_s)
    lcfg = leakage.LeakConfig.from_fit(fit, period_s=period_s, standing_flow_is_fault=False)
    ecfg = est.EstimatorConfig(valve=lcfg.valve, valve_lag_s=fit.lag_s)
    return ecfg, lcfg


def summary(ns: list[int]) -> tuple[float, float, float]:
    us = sorted(x / 1000.0 for x in ns)
    p99 = us[min(len(us) - 1, int(0.99 * len(us)))]
    return statistics.fmean(us), statistics.median(us), p99


def bench(ticks: list[Tick], period_s: float, label: str, reps: int) -> None:
    ecfg, lcfg = configs(ticks, period_s)
    clock = time.perf_counter_ns
    best: dict[str, tuple[float, float, float]] = {}
    for _ in range(reps):  # best of reps: the machine is shared
        t_est: list[int] = []
        t_det: list[int] = []
        es = est.init(ecfg)
        ls = leakage.init(lcfg)
        for t_ns, vals, qual in ticks:
            a = clock()
            es, eo = est.step(ecfg, es, t_ns, vals, qual)
            b = clock()
            ls, _ = leakage.step(lcfg, ls, t_ns, vals, qual, eo.leak_kg_s, eo.var_leak)
            c = clock()
            t_est.append(b - a)
            t_det.append(c - b)
        both = [x + y for x, y in zip(t_est, t_det, strict=True)]
        for name, xs in (("estimator", t_est), ("detector", t_det), ("both", both)):
            s = summary(xs)
            if name not in best or s[0] < best[name][0]:
                best[name] = s
    print(f"\n{label}: {len(ticks)} ticks, best of {reps}")
    print(f"{'step':<26}{'mean us':>10}{'median us':>11}{'p99 us':>10}")
    for name in ("estimator", "detector", "both"):
        m, med, p99 = best[name]
        print(f"{name:<26}{m:>10.1f}{med:>11.1f}{p99:>10.1f}")
    m = best["both"][0]
    print(f"estimator + detector: {m:.1f} us per tick, goal {GOAL_US:.0f} us: "
          f"ratio {m / GOAL_US:.2f} ({'meets' if m <= GOAL_US else 'misses'} the goal)")


def filterpy_reference(ticks: list[Tick], n: int) -> float:
    """Mean us per tick of filterpy's UKF (predict + update of the usable rows), same model."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from pipeline.estimator.model import MEASUREMENTS, constants, fx, hx, substeps

    cfg = est.EstimatorConfig()
    state = est.init(cfg)
    state, _ = est.step(cfg, state, *ticks[0])
    pts = MerweScaledSigmaPoints(3, alpha=cfg.alpha, beta=cfg.beta, kappa=cfg.kappa)
    ukf = UnscentedKalmanFilter(dim_x=3, dim_z=3, dt=1.0, hx=None, fx=None, points=pts)
    ukf.x, ukf.P = state.x.copy(), state.P.copy()
    r2 = np.array(cfg.r_std) ** 2
    held = state.held
    assert held is not None
    prev_t = ticks[0][0]
    total = 0
    for t_ns, vals, qual in ticks[1 : n + 1]:
        a = time.perf_counter_ns()
        dt = (t_ns - prev_t) * 1e-9
        k = substeps(constants(cfg.params, held), float(ukf.x[2]), dt, cfg.courant)
        ukf.Q = np.diag([cfg.q_x1, cfg.q_x2, cfg.q_leak]) * dt
        ukf.predict(dt=dt, fx=lambda x, dt, h=held, k=k: fx(cfg.params, x, dt, h, k))
        held = est.held_inputs(cfg, held, vals, qual, dt)
        rows = tuple(i for i, m in enumerate(MEASUREMENTS)
                     if vals.get(m) is not None and qual.get(m, "good") == "good")
        if rows:
            z = np.array([vals[MEASUREMENTS[i]] for i in rows], dtype=float)
            ukf.update(z, R=np.diag(r2[list(rows)]),
                       hx=lambda x, q=held.q_valve, rows=rows: hx(x, q, rows))
        total += time.perf_counter_ns() - a
        prev_t = t_ns
    return total / n / 1000.0


DECLARED: dict[str, tuple[str, ...]] = {
    "record-only": runs.RECORD_ONLY,
    "with ours": (*runs.RECORD_ONLY, "estimator", "leakage"),
}


def declared_runs(path: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {"record-only": _service_config(path, None, Path("x.mcap"), False, False),
            "with ours": _service_config(path, None, Path("x.mcap"), False, True)}


def _service_config(path: Path, tags: str | None, out: Path, processes: bool, with_ours: bool
                    ) -> Any:
    return runs.run_config(path, DECLARED["with ours" if with_ours else "record-only"],
                           out=out, tags=tags, processes=processes)


def _service_run(path: Path, tags: str | None, out: Path, processes: bool, with_ours: bool
                 ) -> tuple[Any, float]:
    from services.runtime.pipeline_run import run_replay
    from services.stages import model as model_setup

    cfg = _service_config(path, tags, out, processes, with_ours)
    cfg, _, fit_s = model_setup.prepare_run_model(cfg)
    return run_replay(cfg, quiet=True), fit_s


def bench_services(path: Path, tags: str | None, reps: int) -> None:
    """Per-tick cost through the services (module docstring)."""
    import tempfile

    print(f"\nservices: hrsg replay --afap --record {path.name} "
          f"(best of {reps}; controller and gains off)")
    print(f"{'layout':<11}{'services':<36}{'RTF':>9}{'us/tick':>9}{'+ours us':>10}"
          f"{'fit s':>7}  CPU us/tick per service")
    with tempfile.TemporaryDirectory(prefix="hrsg-bench-") as tmp:
        for processes in (False, True):
            base_us: float | None = None
            for with_ours in (False, True):
                best: Any = None
                fit_s = 0.0
                for i in range(reps):
                    out = Path(tmp) / f"run-{processes}-{with_ours}-{i}.mcap"
                    summ, fit_s = _service_run(path, tags, out, processes, with_ours)
                    if best is None or summ.stream_wall_s < best.stream_wall_s:
                        best = summ
                us = best.stream_wall_s / max(best.ticks, 1) * 1e6
                cpu = "  ".join(
                    f"{r['name']} {r.get('cpu_s', 0.0) / max(best.ticks, 1) * 1e6:.0f}"
                    for r in best.results if r.get("cpu_s"))
                names = "replay+estimator+leakage+recorder" if with_ours else \
                    "replay+recorder"
                extra = "" if base_us is None else f"{us - base_us:>10.0f}"
                print(f"{'processes' if processes else 'threads':<11}{names:<36}"
                      f"{best.realtime_factor:>9,.0f}{us:>9.0f}{extra:>10}"
                      f"{fit_s if with_ours else 0.0:>7.2f}  {cpu}")
                if not with_ours:
                    base_us = us
    print("RTF: plant seconds per wall second, first tick published to recording finished; "
          "+ours: wall us per tick the estimator and leak detector add")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="scenario length [h]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reps", type=int, default=3, help="repetitions (best is kept)")
    ap.add_argument("--xinan", action="store_true", help="also time the real 30 s export")
    ap.add_argument("--services", action="store_true",
                    help="time replay + estimator + leakage + recorder through the services")
    ap.add_argument("--services-file", type=Path,
                    default=REPO / "recordings" / "normal-day" / "normal-day-6h.csv",
                    help="historian file for --services (its FILE.tags.toml beside it)")
    ap.add_argument("--services-tags", default=None, help="tag map for --services-file")
    args = ap.parse_args()
    if args.services:
        bench_services(args.services_file, args.services_tags, max(1, args.reps - 1))
        return 0
    ticks, label = scenario_ticks(args.hours, args.seed)
    bench(ticks, 1.0, label, args.reps)
    ref = filterpy_reference(ticks, min(2000, len(ticks) - 1))
    print(f"filterpy UKF reference (same model, per-point fx): {ref:.1f} us per tick")
    if args.xinan:
        xt, xl = xinan_ticks()
        bench(xt, 30.0, xl, 1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
