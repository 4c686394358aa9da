"""Leak detector evaluation over the scenario suite: delay, false alarms, magnitude, faults.

For every (scenario, seed) the high-fidelity plant runs in closed loop with its DCS
(``pipeline.scenarios``); the measurements the historian would receive (sensor faults
applied: ``pipeline.scenarios.export.historian_view``) feed the estimator and the leak
detector tick by tick. The detector's valve curve and noise levels, and the estimator's
model parameters, are identified once from separate leak-free runs (``ramp-3mw`` and
``ramp-6mw``, seeds 10000/10001: "a window of normal operation"), never from the truth.
With ``--fit-hours H`` each run is instead set up from its own first H hours, as ``hrsg
replay`` does by default (``services.stages.model.identify_window``: physics, valve curve and
lag, noise; the standing flow judged when credible): a normal day's first hours are a night
with the valve shut and one opening ramp, a harder window than the training ramps.

Per run:

* onset: ``leak_onset_s`` of leak-onset and leak-persistent; for leak-growing (which starts
  at zero size) the first tick at which the true leak reaches 0.3 kg/s;
* detection delay: first ``confirmed`` tick while the leak is present, minus the onset
  (negative for leak-growing when confirmed before the leak reached 0.3 kg/s);
* false alarm: an activation of ``confirmed`` while the true leak is below 0.05 kg/s;
  false alarms per day = count / leak-free hours * 24;
* magnitude error: ``|leak_kg_s - truth| / truth`` 10 minutes after the onset;
* sensor-faults: the frozen spray-flow meter reported as ``meter_fault`` within 60 s of
  freezing, and every tick of a bad/missing meter reading reported ``meter_fault``.

Goals (issue 4): leak >= 0.3 kg/s confirmed within 120 s of onset (median within 60 s); zero
false confirmed alarms over 10 seeds of 24 h normal-day; magnitude within 10 % after 10 min;
sensor-faults: no leak alarm, the meter fault reported instead.

    .venv/bin/python benchmarks/leak_eval.py                 # the whole suite (about 1 h CPU)
    .venv/bin/python benchmarks/leak_eval.py --quick         # 3 seeds, short runs
    .venv/bin/python benchmarks/leak_eval.py --scenarios leak-onset --seeds 20 --jobs 2
    .venv/bin/python benchmarks/leak_eval.py --scenarios normal-day --fit-hours 6

Simulations are cached (``--cache``, default ``runs/leak_eval_cache``), so a rerun with
another detector setting only replays. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass, field, replace
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pipeline import estimator as est  # noqa: E402
from pipeline import leakage  # noqa: E402
from pipeline.plant.model import PaperParams  # noqa: E402

# scenario -> (seeds, hours; None = the scenario's default length)
SUITE: dict[str, tuple[int, float | None]] = {
    "leak-onset": (20, None),
    "leak-persistent": (20, None),
    "leak-growing": (20, None),
    "sensor-faults": (20, None),
    "meter-offset": (20, None),
    "ramp-3mw": (20, None),
    "ramp-6mw": (20, None),
    "normal-day": (10, None),
}
QUICK_HOURS = {"leak-onset": 1.0, "leak-persistent": 1.0, "leak-growing": 2.0,
               "sensor-faults": 1.0, "meter-offset": 1.0, "ramp-3mw": 1.0, "ramp-6mw": 1.0,
               "normal-day": 4.0}
LEAK_SCENARIOS = ("leak-onset", "leak-persistent", "leak-growing")
TRAIN = (("ramp-3mw", 10000), ("ramp-6mw", 10001))
MIN_LEAK = 0.3  # kg/s: the goal's smallest leak
NO_LEAK = 0.05  # kg/s: below this the plant has no leak (false-alarm accounting)
STATE_CODE = {"normal": 0, "suspected": 1, "confirmed": 2}


@dataclass
class Run:
    """One simulated run as the historian delivers it."""

    t_ns: np.ndarray
    values: dict[str, np.ndarray]
    bad: dict[str, np.ndarray]  # signal -> (n,) bool, digital state / bad quality
    present: np.ndarray  # (n,) bool, False inside a collector gap
    leak: np.ndarray  # (n,) true leak [kg/s]
    notes: dict[str, float]


def load_run(name: str, seed: int, hours: float | None, cache: Path) -> Run:
    if name == "meter-offset":
        return meter_offset_run(seed, hours, cache)
    key = f"{name}-s{seed}-h{'default' if hours is None else f'{hours:g}'}.npz"
    path = cache / key
    if path.exists():
        z = np.load(path, allow_pickle=False)
        sigs = json.loads(str(z["signals"]))
        return Run(z["t_ns"], {s: z[f"v_{s}"] for s in sigs}, {s: z[f"b_{s}"] for s in sigs},
                   z["present"], z["leak"], json.loads(str(z["notes"])))
    from pipeline.scenarios import simulate_scenario
    from pipeline.scenarios.export import historian_view

    res = simulate_scenario(name, hours=hours, seed=seed)
    view = historian_view(res)
    sigs = list(view.values)
    run = Run(res.t_ns, view.values, {s: view.state[s] != 0 for s in sigs}, view.present,
              res.truth["leak_kg_s"], dict(res.spec.notes))
    cache.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {f"v_{s}": run.values[s] for s in sigs}
    arrays.update({f"b_{s}": run.bad[s] for s in sigs})
    np.savez_compressed(path, t_ns=run.t_ns, present=run.present, leak=run.leak,
                        signals=json.dumps(sigs), notes=json.dumps(run.notes), **arrays)
    return run


def meter_offset_run(seed: int, hours: float | None, cache: Path) -> Run:
    """A healthy ramp-6mw run (seeds 500+) whose spray-flow meter gains an offset of
    0.3-1.0 kg/s, either sign, at 10-25 min (historian side: the plant is untouched)."""
    run = load_run("ramp-6mw", 500 + seed, hours, cache)
    rng = np.random.default_rng(seed)
    t_off = float(rng.uniform(600.0, 1500.0))
    b = float(rng.uniform(0.3, 1.0) * rng.choice([-1.0, 1.0]))
    k0 = round(t_off)
    m = run.values["m_spray"].copy()
    m[k0:] += b
    values = dict(run.values)
    values["m_spray"] = m
    notes = dict(run.notes)
    notes.update(offset_start_s=t_off, offset_kg_s=b)
    return Run(run.t_ns, values, run.bad, run.present, run.leak, notes)


def ticks(run: Run) -> list[tuple[int, dict[str, float | None], dict[str, str]]]:
    names = list(run.values)
    out = []
    for k in range(len(run.t_ns)):
        vals = {n: (None if math.isnan(run.values[n][k]) else float(run.values[n][k]))
                for n in names}
        if run.present[k]:
            qual = {n: ("bad" if run.bad[n][k] else "good") for n in names}
        else:
            qual = dict.fromkeys(names, "stale")
            vals = dict.fromkeys(names)
        out.append((int(run.t_ns[k]), vals, qual))
    return out


@dataclass(frozen=True)
class Setup:
    """What the site identified from normal operation, shared by every run."""

    leak: leakage.LeakConfig
    estimator: est.EstimatorConfig | None
    note: str
    fit_hours: float | None = None  # set up each run from its own first hours instead


def identify_from_run(run: Run, hours: float, use_estimator: bool
                      ) -> tuple[leakage.LeakConfig, est.EstimatorConfig | None, float | None]:
    """The run's own model from its first ``hours``, as ``hrsg replay`` resolves it
    (``services.stages.model.identify_window``): (detector, estimator, valve lag [s])."""
    from pipeline.signals import QUALITIES
    from services.stages.model import ModelOptions, identify_window

    n = min(len(run.t_ns), round(hours * 3600.0) + 1)
    sigs = tuple(run.values)
    V = np.column_stack([run.values[s][:n] for s in sigs])
    code = {q: i for i, q in enumerate(QUALITIES)}
    Q = np.full(V.shape, code["good"], dtype=np.int8)
    for j, s in enumerate(sigs):
        Q[run.bad[s][:n], j] = code["bad"]
    Q[~run.present[:n], :] = code["stale"]
    rm = identify_window(sigs, run.t_ns[:n], V, Q, ModelOptions(fit_hours=hours),
                         origin="leak_eval run")
    lag = rm.valve_fit.lag_s if rm.valve_fit is not None else None
    return rm.leak_config(), rm.estimator_config() if use_estimator else None, lag


def identify(cache: Path, use_estimator: bool) -> Setup:
    runs = [load_run(name, seed, 1.0, cache) for name, seed in TRAIN]
    u = np.concatenate([r.values["u_cmd"] for r in runs])
    m = np.concatenate([r.values["m_spray"] for r in runs])
    ok = np.isfinite(u) & np.isfinite(m)
    fit = leakage.fit_valve_curve(u, m, ok, period_s=1.0)
    params = PaperParams()
    note = "model parameters: paper defaults"
    try:
        from pipeline.identify import fit_ticks

        r = runs[0]
        sigs = tuple(r.values)
        V = np.column_stack([r.values[s] for s in sigs])
        Q = np.column_stack([r.bad[s] for s in sigs]).astype(np.int8)
        params = fit_ticks(sigs, r.t_ns, V, Q).model.params
        note = "model parameters: pipeline.identify.fit_ticks on ramp-3mw seed 10000"
    except Exception as exc:  # identification is another component, still in progress
        note = f"model parameters: paper defaults (pipeline.identify failed: {exc})"
    lcfg = leakage.LeakConfig.from_fit(fit, standing_flow_is_fault=False, params=params)
    ecfg = None
    if use_estimator:
        noise = {s: max(est.measurement_noise_std(np.concatenate([r.values[s] for r in runs])),
                        1e-3) for s in ("T_sh_out", "T_dsh_out", "m_spray")}
        ecfg = est.EstimatorConfig(params=params, valve=lcfg.valve, valve_lag_s=fit.lag_s,
                                   r_T_sh_out_c=noise["T_sh_out"],
                                   r_T_dsh_out_c=noise["T_dsh_out"],
                                   r_m_spray_kg_s=noise["m_spray"])
    note += (f"; valve: fit_valve_curve on {len(u)} ticks (lag {fit.lag_s:g} s, residual "
             f"sigma {fit.residual_std_kg_s:.3f}, long-run {fit.residual_lr_std_kg_s:.3f} "
             f"kg/s); CUSUM h = {lcfg.threshold():.3f} kg/s, nu = {lcfg.nu:.3f} kg/s")
    return Setup(lcfg, ecfg, note)


@dataclass
class Result:
    scenario: str
    seed: int
    hours: float
    onset_s: float | None = None
    delay_s: float | None = None  # None: not confirmed after the onset
    leak_at_confirm: float | None = None  # true leak when confirmed [kg/s]
    mag_err: float | None = None  # relative, 10 min after the onset
    false_alarms: int = 0
    suspected_no_leak: int = 0  # suspected episodes begun while no leak
    leak_free_h: float = 0.0
    frozen_reported_s: float | None = None  # sensor-faults: delay of meter_fault [s]
    bad_meter_ticks: int = 0
    bad_meter_reported: int = 0
    offset_reported_s: float | None = None  # meter-offset: delay of cause meter_offset [s]
    offset_err: float | None = None  # relative error of meter_offset_kg_s after 10 min
    us_per_tick: float = 0.0
    causes: dict[str, int] = field(default_factory=dict)
    valve_lag_s: float | None = None  # --fit-hours: the valve lag identified for the run


def evaluate(job: tuple[str, int, float | None, Setup, Path]) -> Result:
    name, seed, hours, setup, cache = job
    run = load_run(name, seed, hours, cache)
    tk = ticks(run)
    n = len(tk)
    period = 1.0
    lcfg, ecfg = setup.leak, setup.estimator
    lag: float | None = None
    if setup.fit_hours is not None:
        lcfg, ecfg, lag = identify_from_run(run, setup.fit_hours, ecfg is not None)
    es = est.init(ecfg) if ecfg is not None else None
    ls = leakage.init(lcfg)
    state = np.zeros(n, dtype=np.int8)
    leak_out = np.zeros(n)
    fault = np.zeros(n, dtype=bool)
    offset_cause = np.zeros(n, dtype=bool)
    offset_out = np.full(n, np.nan)
    res = Result(name, seed, n * period / 3600.0, valve_lag_s=lag)
    t0 = time.perf_counter()
    prev = "normal"
    for k, (t_ns, vals, qual) in enumerate(tk):
        f = var = None
        if es is not None and ecfg is not None:
            es, eo = est.step(ecfg, es, t_ns, vals, qual)
            f, var = eo.leak_kg_s, eo.var_leak
        ls, out = leakage.step(lcfg, ls, t_ns, vals, qual, f, var)
        s = out.status
        state[k] = STATE_CODE[s.state]
        leak_out[k] = s.leak_kg_s
        fault[k] = s.cause == "meter_fault"
        offset_cause[k] = s.cause == "meter_offset"
        if s.meter_offset_kg_s is not None:
            offset_out[k] = s.meter_offset_kg_s
        res.causes[s.cause] = res.causes.get(s.cause, 0) + 1
        if run.leak[k] < NO_LEAK:
            if s.state == "confirmed" and prev != "confirmed":
                res.false_alarms += 1
            if s.state == "suspected" and prev == "normal":
                res.suspected_no_leak += 1
        prev = s.state
    res.us_per_tick = (time.perf_counter() - t0) / n * 1e6
    res.leak_free_h = float(np.sum(run.leak < NO_LEAK)) * period / 3600.0

    if name in LEAK_SCENARIOS:
        if name == "leak-growing":
            above = np.nonzero(run.leak >= MIN_LEAK)[0]
            k_on = int(above[0]) if len(above) else None
        else:
            k_on = round(run.notes.get("leak_onset_s", 0.0) / period)
        if k_on is not None:
            res.onset_s = k_on * period
            # first confirmation of this leak (a growing leak may be confirmed before it
            # reaches 0.3 kg/s: a negative delay)
            conf = np.nonzero((state == 2) & (run.leak >= NO_LEAK))[0]
            if len(conf):
                res.delay_s = float(conf[0] - k_on) * period
                res.leak_at_confirm = float(run.leak[int(conf[0])])
            k_mag = k_on + round(600.0 / period)
            if k_mag < n and run.leak[k_mag] > 0:
                res.mag_err = abs(leak_out[k_mag] - run.leak[k_mag]) / run.leak[k_mag]
    if name == "meter-offset":
        k0 = round(run.notes["offset_start_s"] / period)
        rep_k = np.nonzero(offset_cause[k0:])[0]
        if len(rep_k):
            res.offset_reported_s = float(rep_k[0]) * period
        k_mag = k0 + round(600.0 / period)
        b = run.notes["offset_kg_s"]
        if k_mag < n and np.isfinite(offset_out[k_mag]):
            res.offset_err = abs(offset_out[k_mag] - b) / abs(b)
    if name == "sensor-faults":
        k_fr = round(run.notes["frozen_start_s"] / period)
        rep = np.nonzero(fault[k_fr:])[0]
        if len(rep):
            res.frozen_reported_s = float(rep[0]) * period
        badm = run.bad["m_spray"] | ~run.present
        res.bad_meter_ticks = int(badm.sum())
        res.bad_meter_reported = int((badm & fault).sum())
    return res


def _fmt(x: float | None, spec: str = ".0f", unit: str = "") -> str:
    return "-" if x is None else f"{x:{spec}}{unit}"


def report(results: list[Result], setup: Setup, wall_s: float) -> bool:
    by: dict[str, list[Result]] = {}
    for r in results:
        by.setdefault(r.scenario, []).append(r)
    print(f"\nleak_eval: {len(results)} runs, {sum(r.hours for r in results):.0f} h simulated, "
          f"{wall_s:.0f} s wall")
    print(setup.note)
    lags = sorted({r.valve_lag_s for r in results if r.valve_lag_s is not None})
    if setup.fit_hours is not None:
        print(f"each run set up from its own first {setup.fit_hours:g} h (--fit-hours): valve "
              f"lags identified {', '.join(f'{x:g}' for x in lags) or '-'} s")
    hdr = (f"{'scenario':<16}{'seeds':>6}{'hours':>7}{'detected':>10}{'delay med':>11}"
           f"{'delay max':>11}{'FA/day':>8}{'susp/day':>9}{'mag err med':>12}"
           f"{'mag err max':>12}{'us/tick':>9}")
    print(hdr)
    print("-" * len(hdr))
    ok = True
    total_fa = 0
    total_free_h = 0.0
    for name in [s for s in SUITE if s in by] + [s for s in by if s not in SUITE]:
        rs = by[name]
        free_h = sum(r.leak_free_h for r in rs)
        fa = sum(r.false_alarms for r in rs)
        susp = sum(r.suspected_no_leak for r in rs)
        total_fa += fa
        total_free_h += free_h
        delays = [r.delay_s for r in rs if r.delay_s is not None]
        mags = [r.mag_err for r in rs if r.mag_err is not None]
        leaky = name in LEAK_SCENARIOS
        det = f"{len(delays)}/{len(rs)}" if leaky else "-"
        print(f"{name:<16}{len(rs):>6}{statistics.fmean(r.hours for r in rs):>7.1f}{det:>10}"
              f"{_fmt(statistics.median(delays) if delays else None, '.0f', ' s'):>11}"
              f"{_fmt(max(delays) if delays else None, '.0f', ' s'):>11}"
              f"{(fa / free_h * 24 if free_h else 0.0):>8.2f}"
              f"{(susp / free_h * 24 if free_h else 0.0):>9.2f}"
              f"{_fmt(100 * statistics.median(mags) if mags else None, '.1f', ' %'):>12}"
              f"{_fmt(100 * max(mags) if mags else None, '.1f', ' %'):>12}"
              f"{statistics.fmean(r.us_per_tick for r in rs):>9.0f}")
    print()
    leak_rs = [r for r in results if r.scenario in LEAK_SCENARIOS and r.onset_s is not None]
    step_rs = [r for r in leak_rs if r.scenario != "leak-growing"]
    if leak_rs:
        g1 = True
        if step_rs:  # leaks that appear at >= 0.3 kg/s: the delay goal
            delays = [r.delay_s if r.delay_s is not None else math.inf for r in step_rs]
            med = statistics.median(delays)
            g1 = max(delays) <= 120.0 and med <= 60.0
            print(f"goal: leak >= 0.3 kg/s confirmed within 120 s (median 60 s): max "
                  f"{max(delays):.0f} s, median {med:.0f} s over {len(step_rs)} runs of "
                  f"leak-onset/leak-persistent -> {'PASS' if g1 else 'FAIL'}")
        grow = [r for r in leak_rs if r.scenario == "leak-growing"]
        if grow:
            late = [r for r in grow if r.delay_s is None or r.delay_s > 120.0]
            print(f"goal: leak-growing confirmed by 120 s after reaching 0.3 kg/s in "
                  f"{len(grow) - len(late)}/{len(grow)} runs -> {'PASS' if not late else 'FAIL'}")
            g1 &= not late
        mags = [r.mag_err for r in leak_rs if r.mag_err is not None]
        g3 = bool(mags) and max(mags) <= 0.10
        print(f"goal: magnitude within 10 % after 10 min: max {100 * max(mags):.1f} % over "
              f"{len(mags)} runs -> {'PASS' if g3 else 'FAIL'}" if mags else
              "goal: magnitude after 10 min: no run long enough")
        ok &= g1 and g3
    nd = by.get("normal-day", [])
    if nd:
        fa = sum(r.false_alarms for r in nd)
        g2 = fa == 0
        print(f"goal: zero false confirmed alarms over {len(nd)} seeds x "
              f"{statistics.fmean(r.hours for r in nd):.0f} h normal-day: {fa} -> "
              f"{'PASS' if g2 else 'FAIL'}")
        ok &= g2
    sf = by.get("sensor-faults", [])
    if sf:
        fa = sum(r.false_alarms for r in sf)
        frozen = [r.frozen_reported_s for r in sf]
        caught = sum(1 for x in frozen if x is not None and x <= 60.0)
        bad_t = sum(r.bad_meter_ticks for r in sf)
        bad_r = sum(r.bad_meter_reported for r in sf)
        g4 = fa == 0 and caught == len(sf) and bad_r == bad_t
        print(f"goal: sensor-faults: {fa} leak alarms; frozen meter reported within 60 s in "
              f"{caught}/{len(sf)} runs; bad/missing meter ticks reported {bad_r}/{bad_t} -> "
              f"{'PASS' if g4 else 'FAIL'}")
        ok &= g4
    mo = by.get("meter-offset", [])
    if mo:
        fa = sum(r.false_alarms for r in mo)
        rep_s = [r.offset_reported_s for r in mo]
        told = sum(1 for x in rep_s if x is not None and x <= 300.0)
        errs = [r.offset_err for r in mo if r.offset_err is not None]
        told_s = [x for x in rep_s if x is not None]
        print(f"meter-offset (not a goal of the issue; the cause test on the plant): {fa} leak "
              f"alarms; offset reported within 5 min in {told}/{len(mo)} runs (median "
              f"{_fmt(statistics.median(told_s) if told_s else None, '.0f', ' s')}); size error "
              f"after 10 min max {_fmt(100 * max(errs) if errs else None, '.1f', ' %')}")
    conf_sizes = [r.leak_at_confirm for r in results if r.leak_at_confirm is not None
                  and r.scenario == "leak-growing"]
    if conf_sizes:
        print(f"leak-growing: true leak when confirmed: median {statistics.median(conf_sizes):.2f}"
              f", min {min(conf_sizes):.2f}, max {max(conf_sizes):.2f} kg/s")
    print(f"false confirmed alarms over all leak-free time: {total_fa} in {total_free_h:.0f} h")
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=",".join(SUITE),
                    help="comma-separated scenario names (default: the suite)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per scenario (override)")
    ap.add_argument("--hours", type=float, default=None, help="run length for every scenario")
    ap.add_argument("--quick", action="store_true", help="3 seeds, short runs")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--no-estimator", action="store_true",
                    help="detector only (no estimator f in the magnitude)")
    ap.add_argument("--fit-hours", type=float, default=None,
                    help="set up each run from its own first hours (as hrsg replay does) "
                         "instead of the training ramps")
    ap.add_argument("--cache", type=Path, default=REPO / "runs" / "leak_eval_cache")
    ap.add_argument("--json", type=Path, default=None, help="write per-run results here")
    args = ap.parse_args()
    names = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    t0 = time.perf_counter()
    setup = identify(args.cache, not args.no_estimator)
    if args.fit_hours is not None:
        if not args.fit_hours > 0:
            ap.error("--fit-hours must be > 0")
        setup = replace(setup, fit_hours=args.fit_hours)
    jobs = []
    for name in names:
        seeds, hours = SUITE.get(name, (20, None))
        if args.quick:
            seeds, hours = 3, QUICK_HOURS.get(name, 1.0)
        if args.seeds is not None:
            seeds = args.seeds
        if args.hours is not None:
            hours = args.hours
        jobs += [(name, seed, hours, setup, args.cache) for seed in range(seeds)]
    if args.jobs > 1:
        with Pool(args.jobs) as pool:
            results = pool.map(evaluate, jobs, chunksize=1)
    else:
        results = []
        for i, j in enumerate(jobs):
            results.append(evaluate(j))
            print(f"\r{i + 1}/{len(jobs)} runs", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
    ok = report(results, setup, time.perf_counter() - t0)
    if args.json:
        args.json.write_text(json.dumps([r.__dict__ for r in results], indent=1))
    del ok  # the PASS/FAIL lines say it; a benchmark does not fail the build
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
