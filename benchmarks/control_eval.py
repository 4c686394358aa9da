"""Closed-loop evaluation of the controllers in the twin: baseline vs ff vs proposed.

What it runs (decided for a 2-core machine; docs/control-services.md):

1. **Seed sweep, pure-core twin.** For each scenario (``ramp-3mw``, ``ramp-6mw``,
   ``leak-persistent``, ``leak-onset``) and seed, the scenario is simulated on the
   high-fidelity plant under the plant's DCS and exported like ``hrsg simulate`` does
   (long CSV, tag map, truth). Each export is then replayed through the twin *without the
   bus*: the same per-tick objects the services run (``services.stages.plant.TwinCore``,
   ``services.stages.gains.GainsCore``, ``services.stages.controller.ControllerCore``), on
   the ticks the
   replay's own reader gives, in the same lock-step (the plant applies the command of tick
   k-1 over ``[t_k-1, t_k)``). The leak estimate for ``proposed`` is the true leak by
   default (``--leak-source truth``; ``none`` for no compensation).
2. **The real path, over Zenoh.** ``hrsg replay FILE --mode twin --controller proposed
   --afap --record ...`` (default FILE: ``recordings/demo/demo-leak-ramp6.csv``, 2 h) as a
   subprocess: its wall time is the cost figure (goal <= 10 s); then the pure-core twin is
   run again on the same file with the leak estimates the estimator published in that run,
   and the recorded ``sample``, ``gains`` and ``command`` streams must equal it message for
   message. So the sweep's numbers are what the services compute.
3. **Robustness.** The same on plants with the valve's gain and the time constants
   (metal heat capacity, DSH-SH transport mass, thermocouple lags) 30 % off the
   nominal plant the PINN was trained on, started in their own steady state.

KPIs (``pipeline.kpi``) on the plant's true SH outlet temperature: RMSE of e, peak overshoot
above the setpoint, time above the 523 degC high-high limit, steady-state error where spray
can reach the setpoint (the undershoot a leak causes with the valve shut, which no spray
controller can remove, is reported apart as ``leak-``), spray used, valve travel; for
``proposed`` also the largest |dKp/dt|, max |theta| (bound 1), max and final V and the
max of its parameter part |theta - theta0|^2/2 (``drift``), and a count
of non-finite numbers in every stream.

    .venv/bin/python benchmarks/control_eval.py [--seeds 5] [--scenarios ...]
        [--controllers baseline ff proposed] [--leak-source truth|none]
        [--no-zenoh] [--zenoh-file FILE] [--no-robustness] [--robust-seeds 1]
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import runs  # noqa: E402
from pipeline import kpi  # noqa: E402
from pipeline.control import ControllerConfig  # noqa: E402
from pipeline.messages import ControlCommand, Gains, PlantSample, StateEstimate  # noqa: E402
from pipeline.plant.hifi import HifiParams, HifiPlant  # noqa: E402
from pipeline.scenarios import simulate_scenario  # noqa: E402
from pipeline.scenarios.export import write_export  # noqa: E402
from pipeline.scenarios.sim import steady_spray  # noqa: E402
from pipeline.signals import QUALITIES  # noqa: E402
from services.stages.controller import ControllerCore  # noqa: E402
from services.stages.gains import DEFAULT_CHECKPOINT, GainsCore  # noqa: E402
from services.stages.plant import LeakTruth, TwinCore  # noqa: E402
from services.storage.sources import open_source  # noqa: E402

HH_C = 523.0  # high-high alarm limit [degC]
SCENARIOS = ("ramp-3mw", "ramp-6mw", "leak-persistent", "leak-onset")
CONTROLLERS = ("baseline", "ff", "proposed")
DEMO = ROOT / "recordings" / "demo" / "demo-leak-ramp6.csv"
STEADY_AFTER_S = 600.0  # steady state: this long after the start and every load change [s]

# The paper's figures (DESIGN section 1): simulation RMSE 4.8 -> 1.7 degC, peak 523 -> 518
# at setpoint 517 (overshoot 6 -> 1), steady-state error 2.2 -> 1.1; field overshoot on a
# +25 MW ramp 1.2 degC at 3 MW/min and 2.2 at 6 MW/min against about 6 with the old PI.
PAPER = {
    ("baseline", "rmse_c"): 4.8, ("proposed", "rmse_c"): 1.7,
    ("baseline", "sse_c"): 2.2, ("proposed", "sse_c"): 1.1,
    ("baseline", "peak_overshoot_c"): 6.0, ("proposed", "peak_overshoot_c"): 1.0,
}
FIELD_PEAK = {("ramp-3mw", "proposed"): 1.2, ("ramp-6mw", "proposed"): 2.2,
              ("ramp-3mw", "baseline"): 6.0, ("ramp-6mw", "baseline"): 6.0}
PEAK_GOAL = {"ramp-3mw": 1.5, "ramp-6mw": 2.5}  # proposed, degC


# ---------------------------------------------------------------------------------------
# Inputs


def export_scenario(name: str, seed: int, folder: Path, hours: float | None = None) -> Path:
    """``hrsg simulate --scenario NAME --seed S`` into ``folder`` (CSV, tag map, truth)."""
    out = folder / f"{name}-s{seed}.csv"
    write_export(simulate_scenario(name, hours=hours, seed=seed), out)
    return out


def read_ticks(path: Path) -> list[PlantSample]:
    """The ticks the replay publishes for ``path`` (its own reader; NaN -> None)."""
    src = open_source(str(path), None, "u1")
    reader = src.open()
    qn = np.array(QUALITIES, dtype=object)
    out: list[PlantSample] = []
    try:
        for b in reader.iter_batches(4096):
            v = b.values
            vals = (np.where(np.isnan(v), None, v).tolist()  # type: ignore[call-overload]
                    if np.isnan(v).any() else v.tolist())
            quals = qn[b.quality].tolist()
            for i, t in enumerate(b.t_ns.tolist()):
                out.append(PlantSample(
                    t_ns=t, seq=len(out), values=dict(zip(b.signals, vals[i], strict=True)),
                    quality=dict(zip(b.signals, quals[i], strict=True))))
    finally:
        close = getattr(reader, "close", None)
        if close is not None:
            close()
        src.close()
    return out


def truth_of(path: Path) -> LeakTruth | None:
    p = path.with_name(path.name + ".truth.csv")
    return LeakTruth.read(p) if p.is_file() else None


# ---------------------------------------------------------------------------------------
# The pure-core twin


@dataclass
class Run:
    """Per-tick arrays of one closed-loop twin run, and its messages (for comparisons)."""

    t_s: np.ndarray
    T: np.ndarray  # SH outlet: true when the plant exposes it, else measured [degC]
    T_meas: np.ndarray
    T_sp: np.ndarray
    u: np.ndarray  # commanded spray [kg/s]
    P_gt: np.ndarray
    kp: np.ndarray  # gains used (NaN for the baseline cascade)
    V: np.ndarray  # Lyapunov-style V (proposed), NaN otherwise
    wmax: np.ndarray  # max |theta| (proposed)
    nonfinite: int  # non-finite numbers in any message
    us: dict[str, float]  # CPU microseconds per tick: plant, gains, controller
    samples: list[PlantSample] = field(default_factory=list)
    gains: list[Gains] = field(default_factory=list)
    commands: list[ControlCommand] = field(default_factory=list)


def _nonfinite(xs: Sequence[float | None]) -> int:
    return sum(1 for x in xs if x is not None and not math.isfinite(x))


def twin_run(ticks: Sequence[PlantSample], controller: str, plant: Any,
             truth: LeakTruth | None, leak_fn: Callable[[int], float | None],
             keep: bool = False) -> Run:
    """The services' lock-step, without the bus (module docstring, point 1)."""
    twin = TwinCore(plant, truth)
    gains = GainsCore(DEFAULT_CHECKPOINT) if controller == "proposed" else None
    ctrl = ControllerCore(ControllerConfig.from_dict({"controller": controller}), "twin")
    n = len(ticks)
    a = {k: np.full(n, np.nan) for k in ("T", "Tm", "sp", "u", "P", "kp", "V", "w")}
    cpu = {"plant": 0.0, "gains": 0.0, "controller": 0.0}
    bad = 0
    S, G, C = [], [], []
    has_truth = hasattr(plant, "x1")
    clock = time.thread_time
    u = 0.0
    for k, d in enumerate(ticks):
        c0 = clock()
        s = twin.first(d) if k == 0 else twin.step(d, u)
        c1 = clock()
        leak = leak_fn(s.t_ns) if controller == "proposed" else None
        gm = None
        if gains is not None:
            gm = gains.step(s, leak).message(k)
        c2 = clock()
        cmd = ctrl.step(s, gm, leak).message(k)
        c3 = clock()
        cpu["plant"] += c1 - c0
        cpu["gains"] += c2 - c1
        cpu["controller"] += c3 - c2
        u = cmd.u_kg_s
        v = s.values
        a["T"][k] = plant.x1 if has_truth else (v["T_sh_out"] or np.nan)
        a["Tm"][k] = v["T_sh_out"] if v.get("T_sh_out") is not None else np.nan
        a["sp"][k] = v["T_sp"] if v.get("T_sp") is not None else np.nan
        a["u"][k] = u
        a["P"][k] = v["P_gt"] if v.get("P_gt") is not None else np.nan
        a["kp"][k] = cmd.kp if cmd.kp is not None else np.nan
        bad += _nonfinite(list(v.values())) + _nonfinite([cmd.u_kg_s, cmd.p, cmd.i, cmd.ff,
                                                          cmd.e_c, cmd.kp, cmd.ki, cmd.kff])
        if gm is not None:
            a["V"][k] = gm.lyapunov_v if gm.lyapunov_v is not None else np.nan
            a["w"][k] = gm.weight_max_abs
            bad += _nonfinite([gm.kp, gm.ki, gm.kff, gm.loss, gm.weight_norm,
                               gm.weight_max_abs, gm.lyapunov_v, gm.tracking_loss,
                               gm.physics_loss])
        if keep:
            S.append(s)
            C.append(cmd)
            if gm is not None:
                G.append(gm)
    t = np.array([d.t_ns for d in ticks], dtype=np.int64)
    return Run(t_s=(t - t[0]) / 1e9, T=a["T"], T_meas=a["Tm"], T_sp=a["sp"], u=a["u"],
               P_gt=a["P"], kp=a["kp"], V=a["V"], wmax=a["w"], nonfinite=bad,
               us={k: 1e6 * v / max(n, 1) for k, v in cpu.items()},
               samples=S, gains=G, commands=C)


def kpis(r: Run) -> dict[str, float | None]:
    """The table's KPIs of one run (module docstring)."""
    dist = kpi.load_changes(r.t_s, r.P_gt)
    k = kpi.control_kpis(r.t_s, r.T, r.T_sp, r.u, HH_C, disturbances_t_s=dist,
                         steady_after_s=STEADY_AFTER_S)
    e = r.T - r.T_sp
    steady = kpi.steady_mask(r.t_s, dist, STEADY_AFTER_S)
    shut = r.u <= 1e-6
    reach = steady & ~(shut & (e < 0))  # spray can reach the setpoint here
    cold = steady & shut & (e < 0)  # a leak cools the steam with the valve shut
    kp = r.kp
    dkp = np.abs(np.diff(kp)) / np.diff(r.t_s) if np.isfinite(kp).all() else np.array([])
    finite_v = r.V[np.isfinite(r.V)]
    em = r.T_meas - r.T_sp  # the PINN's own error (measured), for V's parameter part
    drift = (r.V - 0.5 * em * em)[np.isfinite(r.V)]  # |theta - theta0|^2 / 2
    act = ~(shut & (e < 0)) & np.isfinite(e)  # everywhere but where spray cannot act
    return {
        "rmse_c": k["rmse_c"],
        "rmse_act_c": float(np.sqrt(np.mean(e[act] ** 2))) if act.any() else None,
        "peak_overshoot_c": k["peak_overshoot_c"],
        "time_above_hh_s": k["time_above_hh_s"],
        "sse_c": float(np.mean(np.abs(e[reach]))) if reach.any() else None,
        "leak_undershoot_c": float(-np.mean(e[cold])) if cold.any() else None,
        "spray_used_kg": k["spray_used_kg"],
        "valve_travel_kg": k["valve_travel_kg"],
        "max_dkp_dt": float(dkp.max()) if len(dkp) else None,
        "max_V": float(finite_v.max()) if len(finite_v) else None,
        "end_V": float(finite_v[-1]) if len(finite_v) else None,
        "max_drift": float(drift.max()) if len(drift) else None,
        "max_wabs": float(np.nanmax(r.wmax)) if np.isfinite(r.wmax).any() else None,
        "nonfinite": float(r.nonfinite),
        "us_plant": r.us["plant"], "us_gains": r.us["gains"],
        "us_controller": r.us["controller"],
    }


# ---------------------------------------------------------------------------------------
# Plants


def plant_variant(valve_gain: float, time_scale: float) -> HifiParams:
    """The high-fidelity plant with its process gain (valve flow) and time constants (SH
    metal, DSH-SH transport mass, thermocouple lags) scaled."""
    p = HifiParams()
    v = p.valve
    return p.with_(
        valve=type(v)(v.demand, tuple(valve_gain * q for q in v.flow)),
        metal_kj_k=p.metal_kj_k * time_scale, pipe_steam_kg=p.pipe_steam_kg * time_scale,
        tc_sh_tau_s=p.tc_sh_tau_s * time_scale, tc_dsh_tau_s=p.tc_dsh_tau_s * time_scale)


class SettledPlant(HifiPlant):
    """A plant unlike the one in the historian, started in its own steady state at the
    first tick's setpoint (the spray it would have needed), not at the historian's spray."""

    def reset(self, first: Any) -> dict[str, float]:
        sp = first.get("T_sp", 517.0)
        probe = HifiPlant(self.params)  # the bisection resets a plant many times
        u0 = steady_spray(probe, dict(first), sp, first.get("leak_kg_s", 0.0))
        return super().reset({**first, "u_cmd": u0})


# ---------------------------------------------------------------------------------------
# Tables


def _mean(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.mean(v)) if v else None


def _max(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.max(v)) if v else None


def _cell(x: float | None, nd: int, w: int = 7) -> str:
    return f"{'-':>{w}s}" if x is None else f"{x:{w}.{nd}f}"


COLS = (  # key, header, decimals, paper column?, aggregate
    ("rmse_c", "RMSE", 2, True, _mean), ("rmse_act_c", "RMSE*", 2, False, _mean),
    ("peak_overshoot_c", "peak+", 2, True, _mean),
    ("time_above_hh_s", ">HH s", 0, False, _max), ("sse_c", "SSE", 2, True, _mean),
    ("leak_undershoot_c", "leak-", 2, False, _mean),
    ("spray_used_kg", "spray kg", 0, False, _mean),
    ("valve_travel_kg", "travel", 1, False, _mean),
    ("max_dkp_dt", "|dKp/dt|", 4, False, _max), ("max_wabs", "max|th|", 3, False, _max),
    ("max_V", "max V", 1, False, _max), ("end_V", "end V", 2, False, _mean),
    ("max_drift", "drift", 3, False, _max),
    ("nonfinite", "NaN", 0, False, _max),
)


def paper_value(sc: str, ctrl: str, key: str) -> float | None:
    if key == "peak_overshoot_c" and (sc, ctrl) in FIELD_PEAK:
        return FIELD_PEAK[(sc, ctrl)]
    return PAPER.get((ctrl, key))


Results = dict[tuple[str, str], list[dict[str, float | None]]]


def print_table(res: Results, title: str, paper: bool = True) -> None:
    print(f"\n{title}")
    w = max([16, *(len(sc) for sc, _ in res)])
    head = f"{'scenario':{w}s} {'ctrl':8s} {'n':>2s} "
    for _, h, _, pc, _ in COLS:
        head += f"{h:>8s} " + (f"{'paper':>6s} " if pc and paper else "")
    print(head)
    print("-" * len(head))
    last = None
    for (sc, c), done in res.items():
        if last is not None and sc != last:
            print()
        last = sc
        line = f"{sc:{w}s} {c:8s} {len(done):2d} "
        for key, _, nd, pc, agg in COLS:
            line += _cell(agg([r[key] for r in done]), nd, 8) + " "
            if pc and paper:
                line += _cell(paper_value(sc, c, key), 1, 6) + " "
        print(line)


def goal_lines(res: Results) -> list[str]:
    """The issue's goals for proposed against baseline, each PASS or FAIL."""
    out = []
    w = max([16, *(len(sc) for sc, _ in res)])
    for sc in dict.fromkeys(s for s, _ in res):
        b, p = res.get((sc, "baseline")), res.get((sc, "proposed"))
        if not b or not p:
            continue
        rb, rp = _mean([r["rmse_c"] for r in b]), _mean([r["rmse_c"] for r in p])
        ab, ap_ = _mean([r["rmse_act_c"] for r in b]), _mean([r["rmse_act_c"] for r in p])
        if rb and rp is not None and ab and ap_ is not None:
            red, red_act = 100 * (1 - rp / rb), 100 * (1 - ap_ / ab)
            cold = _mean([r["leak_undershoot_c"] for r in p])
            if cold is None:
                out.append(f"{sc:{w}s} RMSE {red:5.1f} % lower than baseline (goal >= 65 %): "
                           f"{'PASS' if red >= 65 else 'FAIL'}")
            else:  # a leak with the valve shut: judged where spray can act (RMSE*)
                out.append(f"{sc:{w}s} RMSE* {red_act:5.1f} % lower than baseline where spray "
                           f"can act (goal >= 65 %): {'PASS' if red_act >= 65 else 'FAIL'}; "
                           f"whole-run RMSE {red:.1f} % lower, set by the {cold:.1f} degC "
                           "leak undershoot with the valve shut")
        if sc in PEAK_GOAL:
            pk = _max([r["peak_overshoot_c"] for r in p])
            ok = pk is not None and pk <= PEAK_GOAL[sc]
            out.append(f"{sc:{w}s} worst peak overshoot {pk:.2f} degC (goal <= "
                       f"{PEAK_GOAL[sc]} degC): {'PASS' if ok else 'FAIL'}")
        sse = _max([r["sse_c"] for r in p])
        if sse is not None:
            out.append(f"{sc:{w}s} worst steady-state error where spray can reach the setpoint "
                       f"{sse:.2f} degC (goal <= 0.5): {'PASS' if sse <= 0.5 else 'FAIL'}")
        hh = _max([r["time_above_hh_s"] for r in p])
        out.append(f"{sc:{w}s} time above 523 degC {hh or 0:.0f} s (goal 0): "
                   f"{'PASS' if not hh else 'FAIL'}")
    return out


# ---------------------------------------------------------------------------------------
# The real path


DECLARED: dict[str, tuple[str, ...]] = {"twin": runs.TWIN}  # the real path's command


def declared_runs(file: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    from benchmarks.twin_wall import twin_argv

    return {"twin": twin_argv(file, Path("twin.mcap"), ROOT)}


def zenoh_check(path: Path, folder: Path) -> list[str]:
    """``hrsg replay PATH --mode twin --controller proposed --afap --record`` as a
    subprocess; its wall time; then its streams against the pure-core twin."""
    from benchmarks.twin_wall import timed_twin
    from services.storage.mcap_store import iter_messages

    out = folder / "twin.mcap"
    p, wall, stream = timed_twin(ROOT, path, out)
    if p.returncode != 0:
        return [f"hrsg replay failed ({p.returncode}): {p.stderr.strip()}"]
    first = p.stdout.splitlines()[0] if p.stdout else ""
    lines = [f"$ hrsg replay {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path} "
             "--mode twin --controller proposed --afap --record twin.mcap",
             f"  {first}",
             f"  wall time of the whole command {wall:.2f} s (goal <= 10 s for 2 h); stream "
             f"{'?' if stream is None else f'{stream:.2f}'} s"]

    def read(key: str, typ: type[Any]) -> list[Any]:
        return [msgspec.json.decode(x.payload, type=typ)
                for x in iter_messages(out, [f"hrsg/u1/{key}"])]

    smp, gains, cmds = read("sample", PlantSample), read("gains", Gains), \
        read("command", ControlCommand)
    est = {e.t_ns: e.leak_kg_s for e in read("estimate", StateEstimate)}
    ticks = read_ticks(path)
    if est:
        def leak_fn(t: int) -> float | None:
            return est.get(t)
        src = "the estimator's leak estimate (recorded stream)"
    else:
        def leak_fn(t: int) -> float | None:
            return 0.0
        src = "none (no estimator in the run)"
    r = twin_run(ticks, "proposed", HifiPlant(), truth_of(path), leak_fn, keep=True)
    same = (r.samples == smp, r.gains == gains, r.commands == cmds)
    lines.append(f"  pure-core twin on the same ticks, leak estimate = {src}: sample, gains, "
                 f"command streams {'identical' if all(same) else 'DIFFER ' + str(same)} "
                 f"({len(smp)} ticks)")
    k = kpis(r)
    lines.append(f"  this run (true SH outlet): RMSE {k['rmse_c']:.2f}, peak+ "
                 f"{k['peak_overshoot_c']:.2f}, SSE {_cell(k['sse_c'], 2, 0)}, leak- "
                 f"{_cell(k['leak_undershoot_c'], 2, 0)} degC, travel "
                 f"{k['valve_travel_kg']:.1f} kg/s, max|th| {k['max_wabs']:.3f}, max V "
                 f"{k['max_V']:.1f}, non-finite {k['nonfinite']:.0f}")
    return lines


# ---------------------------------------------------------------------------------------


def sweep(scenarios: Sequence[str], controllers: Sequence[str], seeds: Sequence[int],
          folder: Path, leak_source: str, plant_factory: Callable[[], Any],
          label: str) -> Results:
    res: Results = {}
    for sc in scenarios:
        for seed in seeds:
            path = folder / f"{sc}-s{seed}.csv"
            if not path.exists():
                export_scenario(sc, seed, folder)
            ticks = read_ticks(path)
            truth = truth_of(path)

            def leak_fn(t: int, truth: LeakTruth | None = truth) -> float | None:
                if leak_source == "none" or truth is None:
                    return 0.0
                return truth.at(t)

            for c in controllers:
                r = twin_run(ticks, c, plant_factory(), truth, leak_fn)
                res.setdefault((sc, c), []).append(kpis(r))
            print(f"  {label}: {sc} seed {seed} done ({len(ticks)} ticks)", file=sys.stderr,
                  flush=True)
    return res


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per scenario")
    ap.add_argument("--leak-source", choices=("truth", "none"), default="truth",
                    help="leak estimate of proposed in the sweep (default: the true leak)")
    ap.add_argument("--no-zenoh", action="store_true", help="skip the run over Zenoh")
    ap.add_argument("--zenoh-file", type=Path, default=DEMO,
                    help="historian export for the run over Zenoh (default: the 2 h demo)")
    ap.add_argument("--no-robustness", action="store_true")
    ap.add_argument("--robust-seeds", type=int, default=1)
    ap.add_argument("--robust-scenarios", nargs="+", default=["ramp-6mw", "leak-onset"])
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    t_start = time.perf_counter()
    print(f"PINN {DEFAULT_CHECKPOINT.relative_to(ROOT)}; twin plant: high-fidelity "
          f"(pipeline.plant.hifi); leak estimate of proposed in the sweep: {a.leak_source}")
    with tempfile.TemporaryDirectory(prefix="hrsg-eval-") as tmp:
        folder = Path(tmp)
        if not a.no_zenoh:
            print("\nThe real path: the services over Zenoh, one process, recorded")
            for line in zenoh_check(a.zenoh_file.resolve(), folder):
                print(line)
        res = sweep(a.scenarios, a.controllers, range(a.seeds), folder, a.leak_source,
                    HifiPlant, "sweep")
        print_table(res, f"Seed sweep ({a.seeds} seeds, means; >HH, |dKp/dt|, max|th|, max V, "
                    "NaN: worst); high-fidelity plant in the pure-core twin")
        print("RMSE and peak+ over the whole run; RMSE*: where spray can act (not where "
              "the valve is shut and the steam below the setpoint);\nSSE: mean |e| in steady "
              "state where spray can reach the setpoint; leak-: mean undershoot in steady "
              "state with the valve shut\n(a leak: spray cannot remove it). paper: RMSE "
              "4.8 -> 1.7, peak 523 -> 518 (+6 -> +1), SSE 2.2 -> 1.1; ramps: the field\n"
              "overshoot (about 6 -> 1.2 at 3 MW/min, 2.2 at 6 MW/min).")
        print("\nGoals (proposed vs baseline)")
        for line in goal_lines(res):
            print("  " + line)
        us = {k: _mean([r[k] for r in res.get((sc, "proposed"), [])])
              for k in ("us_plant", "us_gains", "us_controller") for sc in a.scenarios}
        print("\nCPU per tick in the pure-core twin (proposed, mean): plant "
              f"{_cell(us.get('us_plant'), 0, 0)} us, gains (PINN online step) "
              f"{_cell(us.get('us_gains'), 0, 0)} us, controller "
              f"{_cell(us.get('us_controller'), 0, 0)} us")
        if not a.no_robustness:
            rob: Results = {}
            for vg, ts in ((0.7, 0.7), (0.7, 1.3), (1.3, 0.7), (1.3, 1.3)):
                factory = functools.partial(SettledPlant, plant_variant(vg, ts))
                part = sweep(a.robust_scenarios, a.controllers, range(a.robust_seeds), folder,
                             a.leak_source, factory, f"plant gain x{vg} tau x{ts}")
                for (sc, c), v in part.items():
                    rob[(f"{sc} g{vg} t{ts}", c)] = v
            print_table(rob, "Robustness: plants with 30 % different gain (g, valve flow) and "
                        f"time constants (t), {a.robust_seeds} seed(s), started in their own "
                        "steady state", paper=False)
            print("\nRobustness goals (proposed vs baseline)")
            for line in goal_lines({k: v for k, v in rob.items()}):
                if "RMSE" in line:
                    print("  " + line)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
