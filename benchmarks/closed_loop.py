"""Pure-core closed loop: scenario -> GT/HRSG chain -> high-fidelity plant <- controller (+ PINN).

For each scenario (``pipeline.scenarios``: GT load, setpoint and true leak profiles) and each
controller (``baseline`` = the plant's DCS cascade PI, ``ff`` = fixed-gain PI + FF,
``proposed`` = PINN gains + FF + leak compensation), the loop runs per 1 s tick ``k``::

    measured m_k (plant sensors; disturbances with the scenario's sensor noise)
    gains_k = PINN online step (proposed only)
    u_k = controller step (mode twin), leak estimate = the true leak (for now)
    GT/HRSG chain and plant advanced over [t_k, t_k+1) with u_k

and prints, per scenario and controller (mean over seeds): RMSE of e, peak overshoot, time
above the 523 degC high-high limit, steady-state error (where spray can reach the setpoint),
the undershoot a leak causes with the valve shut, spray used, valve travel, the largest
|dKp/dt| and max V. KPIs are on the true SH outlet temperature (pipeline.kpi).

    .venv/bin/python benchmarks/closed_loop.py [--seeds 2] [--scenarios ramp-3mw ramp-6mw]
        [--controllers baseline ff proposed] [--model recordings/models/pinn-small.pt]
        [--valve-gain 1.3] [--time-scale 0.7]   (a plant unlike the one trained on)
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline import kpi  # noqa: E402
from pipeline.control import ControllerConfig, ControllerInputs, PiffGains  # noqa: E402
from pipeline.control import initial_state as ctrl_initial  # noqa: E402
from pipeline.control import step as ctrl_step  # noqa: E402
from pipeline.pinn import checkpoint, online  # noqa: E402
from pipeline.pinn.config import PinnConfig  # noqa: E402
from pipeline.pinn.network import GainNet  # noqa: E402
from pipeline.plant import gt  # noqa: E402
from pipeline.plant.hifi import HifiParams, HifiPlant  # noqa: E402
from pipeline.scenarios import build_spec  # noqa: E402
from pipeline.scenarios.sim import steady_spray, stream_seed  # noqa: E402
from pipeline.scenarios.spec import ScenarioSpec  # noqa: E402

HH_C = 523.0  # high-high alarm limit [degC]
DEFAULT_MODEL = ROOT / "recordings" / "models" / "pinn-small.pt"
SCENARIOS = ("ramp-3mw", "ramp-6mw", "leak-persistent", "leak-onset")
CONTROLLERS = ("baseline", "ff", "proposed")
# Measurement noise (1 sigma) and lags of the disturbance signals, as pipeline.scenarios.sim.
DIST_NOISE = {"T_gt": 0.8, "m_steam": 0.25, "T_dsh_in": 0.2, "T_spray": 0.3}
DIST_LAG_S = {"T_dsh_in": 8.0, "T_spray": 5.0, "m_steam": 1.0}


@dataclass
class Trace:
    """Per-tick arrays of one closed-loop run."""

    t_s: np.ndarray
    T_true: np.ndarray  # true SH outlet [degC]
    T_meas: np.ndarray  # measured SH outlet [degC]
    T_sp: np.ndarray
    u: np.ndarray  # spray demand [kg/s]
    leak: np.ndarray  # true leak [kg/s]
    P_gt: np.ndarray
    kp: np.ndarray
    ki: np.ndarray
    kff: np.ndarray
    V: np.ndarray  # Lyapunov-style V (proposed), NaN otherwise
    weight_max_abs: np.ndarray
    frozen: int = 0  # ticks the controller held its output
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def _boundary(o: gt.GTOutputs) -> dict[str, float]:
    return {"T_gt": o.T_gt_c, "m_gas_kg_s": o.m_gas_kg_s, "m_steam": o.m_steam_kg_s,
            "T_dsh_in": o.T_dsh_in_c, "T_spray": o.T_spray_c, "p_steam": o.p_steam_bar,
            "P_gt": o.P_gt_mw}


def simulate(
    spec: ScenarioSpec,
    ctrl_cfg: ControllerConfig,
    pinn: tuple[PinnConfig, GainNet] | None = None,
    plant_params: HifiParams | None = None,
    gt_params: gt.GTParams | None = None,
) -> Trace:
    """One closed-loop run (module docstring). ``pinn`` is needed for ``proposed``."""
    n, dt = spec.n, spec.period_s
    gp = gt_params or gt.GTParams()
    noise_seed = int(stream_seed(spec.name, spec.seed, 1).generate_state(1)[0])
    plant = HifiPlant((plant_params or HifiParams()).with_(seed=noise_seed))
    rng = np.random.default_rng(stream_seed(spec.name, spec.seed, 2))
    P, sp, leak = spec.P_gt, spec.T_sp, spec.leak_kg_s
    gs = gt.initial_state(gp, float(P[0]))
    bnd = _boundary(gt.outputs(gp, gs, float(P[0])))
    u0 = steady_spray(plant, bnd, float(sp[0]), float(leak[0]))
    m = plant.reset({**bnd, "u_cmd": u0, "leak_kg_s": float(leak[0])})
    cs = ctrl_initial(ctrl_cfg)
    ps = None
    pcfg = None
    if ctrl_cfg.controller == "proposed":
        assert pinn is not None, "proposed needs a PINN"
        pcfg, net = pinn
        clone = GainNet(pcfg)
        clone.load_state_dict(net.state_dict())
        ps = online.initial_state(pcfg, clone)
    noise = {k: s * rng.standard_normal(n) for k, s in DIST_NOISE.items()}
    lagged = {k: bnd[k] for k in DIST_LAG_S}
    out = {k: np.full(n, np.nan) for k in
           ("T_true", "T_meas", "u", "kp", "ki", "kff", "V", "wmax")}
    u_prev = u0
    frozen = 0
    t0 = time.perf_counter()
    for k in range(n):
        for name, tau in DIST_LAG_S.items():
            lagged[name] += (bnd[name] - lagged[name]) * (1.0 - math.exp(-dt / tau))
        meas_d = {
            "T_gt": bnd["T_gt"] + noise["T_gt"][k],
            "m_steam": lagged["m_steam"] + noise["m_steam"][k],
            "T_dsh_in": lagged["T_dsh_in"] + noise["T_dsh_in"][k],
            "T_spray": lagged["T_spray"] + noise["T_spray"][k],
        }
        t_ns = int(spec.start_ns + round(k * dt * 1e9))
        gains = None
        if ps is not None and pcfg is not None:
            ps, g = online.step(pcfg, ps, online.PinnInputs(
                t_ns=t_ns, T_sh_out_c=m["T_sh_out"], T_dsh_out_c=m["T_dsh_out"],
                T_gt_c=meas_d["T_gt"], m_steam_kg_s=meas_d["m_steam"], u_kg_s=u_prev,
                leak_kg_s=float(leak[k]), T_sp_c=float(sp[k]), T_dsh_in_c=meas_d["T_dsh_in"],
                T_spray_c=meas_d["T_spray"]))
            gains = g.gains
            out["V"][k] = g.lyapunov_v if g.lyapunov_v is not None else np.nan
            out["wmax"][k] = g.weight_max_abs
        cs, cmd = ctrl_step(ctrl_cfg, cs, ControllerInputs(
            t_ns=t_ns, T_sh_out_c=m["T_sh_out"], T_sp_c=float(sp[k]), T_gt_c=meas_d["T_gt"],
            T_dsh_out_c=m["T_dsh_out"], u_dcs_kg_s=u0 if k == 0 else None,
            leak_kg_s=float(leak[k]), gains=gains, mode="twin"))
        frozen += cmd.frozen
        u = cmd.u_kg_s
        out["T_true"][k] = plant.x1
        out["T_meas"][k] = m["T_sh_out"]
        out["u"][k] = u
        g_used = cmd.gains or PiffGains(math.nan, math.nan, math.nan)
        out["kp"][k], out["ki"][k], out["kff"][k] = g_used.kp, g_used.ki, g_used.kff
        gs, go = gt.step(gp, gs, float(P[k]), dt)
        bnd = _boundary(go)
        bnd["leak_kg_s"] = float(leak[k + 1] if k + 1 < n else leak[k])
        m = plant.step(u, bnd, dt)
        u_prev = u
    wall = time.perf_counter() - t0
    return Trace(
        t_s=np.arange(n) * dt, T_true=out["T_true"], T_meas=out["T_meas"], T_sp=sp.copy(),
        u=out["u"], leak=leak.copy(), P_gt=P.copy(), kp=out["kp"], ki=out["ki"],
        kff=out["kff"], V=out["V"], weight_max_abs=out["wmax"], frozen=frozen, wall_s=wall,
    )


def kpis(tr: Trace) -> dict[str, float | None]:
    """The benchmark's KPIs of one run (pipeline.kpi plus the leak-undershoot split)."""
    dist = kpi.load_changes(tr.t_s, tr.P_gt)
    k = kpi.control_kpis(tr.t_s, tr.T_true, tr.T_sp, tr.u, HH_C, disturbances_t_s=dist,
                         steady_after_s=600.0)
    e = tr.T_true - tr.T_sp
    steady = kpi.steady_mask(tr.t_s, dist, 600.0)
    shut = tr.u <= 1e-6
    # Spray can reach the setpoint unless the valve is shut and the steam is still too cold.
    reach = steady & ~(shut & (e < 0))
    cold = steady & shut & (e < 0)
    kp_rate = np.abs(np.diff(tr.kp)) / np.diff(tr.t_s) if np.isfinite(tr.kp).all() else []
    everywhere = ~(shut & (e < 0))
    return {
        "rmse_c": k["rmse_c"],
        "rmse_reach_c": float(np.sqrt(np.mean(e[everywhere] ** 2))) if everywhere.any() else None,
        "peak_overshoot_c": k["peak_overshoot_c"],
        "time_above_hh_s": k["time_above_hh_s"],
        "sse_c": float(np.mean(np.abs(e[reach]))) if reach.any() else None,
        "leak_undershoot_c": float(-np.mean(e[cold])) if cold.any() else None,
        "spray_used_kg": k["spray_used_kg"],
        "valve_travel_kg": k["valve_travel_kg"],
        "max_dkp_dt": float(np.max(kp_rate)) if len(kp_rate) else None,
        "max_V": float(np.nanmax(tr.V)) if np.isfinite(tr.V).any() else None,
        "max_wabs": float(np.nanmax(tr.weight_max_abs)) if np.isfinite(
            tr.weight_max_abs).any() else None,
        "frozen": float(tr.frozen),
        "us_per_tick": 1e6 * tr.wall_s / len(tr.t_s),
    }


def controller_configs(pcfg: PinnConfig) -> dict[str, ControllerConfig]:
    """The three controllers, the proposed one's law matching the PINN's assumptions."""
    law = dict(t_gt0_c=pcfg.t_gt0_c, u_max_kg_s=pcfg.u_max_kg_s, rate_kg_s2=pcfg.rate_kg_s2,
               tt_s=pcfg.tt_s, cutoff_c=pcfg.cutoff_c)
    return {
        "baseline": ControllerConfig(controller="baseline"),
        "ff": ControllerConfig(controller="ff", kp=pcfg.kp0, ki=pcfg.ki0, kff=pcfg.kff0,
                               **law),  # type: ignore[arg-type]
        "proposed": ControllerConfig(controller="proposed", leak_comp=pcfg.leak_comp,
                                     **law),  # type: ignore[arg-type]
    }


def load_pinn(path: Path | None) -> tuple[PinnConfig, GainNet]:
    if path is not None and path.exists():
        ck = checkpoint.load(path)
        return ck.config, ck.net
    cfg = PinnConfig()
    return cfg, GainNet(cfg)


def evaluate(
    scenarios: Sequence[str], controllers: Sequence[str], seeds: Sequence[int],
    pinn: tuple[PinnConfig, GainNet], hours: float | None = None,
    plant_params: HifiParams | None = None,
) -> dict[tuple[str, str], list[dict[str, float | None]]]:
    cfgs = controller_configs(pinn[0])
    res: dict[tuple[str, str], list[dict[str, float | None]]] = {}
    for sc in scenarios:
        for seed in seeds:
            spec = build_spec(sc, hours, seed)
            for c in controllers:
                tr = simulate(spec, cfgs[c], pinn if c == "proposed" else None, plant_params)
                res.setdefault((sc, c), []).append(kpis(tr))
    return res


def _mean(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None


COLS = (
    ("rmse_c", "RMSE", 2), ("rmse_reach_c", "RMSE*", 2), ("peak_overshoot_c", "peak+", 2),
    ("time_above_hh_s", ">HH s", 0), ("sse_c", "SSE", 2), ("leak_undershoot_c", "leak-", 2),
    ("spray_used_kg", "spray kg", 0), ("valve_travel_kg", "travel", 1),
    ("max_dkp_dt", "|dKp/dt|", 4), ("max_V", "max V", 1), ("max_wabs", "max|th|", 3),
    ("us_per_tick", "us/tick", 0),
)


def print_table(res: dict[tuple[str, str], list[dict[str, float | None]]]) -> None:
    head = f"{'scenario':16s} {'controller':10s} " + " ".join(f"{h:>9s}" for _, h, _ in COLS)
    print(head)
    print("-" * len(head))
    last = None
    for (sc, c), runs in res.items():
        if last is not None and sc != last:
            print()
        last = sc
        cells = []
        for key, _, nd in COLS:
            m = _mean([r[key] for r in runs])
            cells.append(f"{'-':>9s}" if m is None else f"{m:9.{nd}f}")
        print(f"{sc:16s} {c:10s} " + " ".join(cells))
    print()
    print("RMSE* excludes the ticks where spray cannot act (valve shut, steam below the "
          "setpoint); leak- is the mean undershoot there.")
    for sc in dict.fromkeys(s for s, _ in res):
        for key in ("rmse_c", "rmse_reach_c"):
            b = _mean([r[key] for r in res.get((sc, "baseline"), [])])
            p = _mean([r[key] for r in res.get((sc, "proposed"), [])])
            if b and p is not None:
                print(f"{sc:16s} {'RMSE ' if key == 'rmse_c' else 'RMSE*'} proposed vs "
                      f"baseline: {100 * (1 - p / b):5.1f} % lower (goal >= 65 %)")


def plant_variant(valve_gain: float = 1.0, time_scale: float = 1.0) -> HifiParams | None:
    """The high-fidelity plant with its process gain and time constants scaled (the
    robustness check: the PINN was trained on the nominal plant)."""
    if valve_gain == 1.0 and time_scale == 1.0:
        return None
    p = HifiParams()
    v = p.valve
    return p.with_(
        valve=type(v)(v.demand, tuple(valve_gain * q for q in v.flow)),
        metal_kj_k=p.metal_kj_k * time_scale, pipe_steam_kg=p.pipe_steam_kg * time_scale,
        tc_sh_tau_s=p.tc_sh_tau_s * time_scale, tc_dsh_tau_s=p.tc_dsh_tau_s * time_scale,
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    ap.add_argument("--seeds", type=int, default=2, help="seeds 0..N-1 per scenario")
    ap.add_argument("--hours", type=float, default=None, help="override scenario length")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL,
                    help="PINN checkpoint (default recordings/models/pinn-small.pt; an "
                    "untrained network when missing)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a PinnConfig field (float), e.g. --set adapt_every=60")
    ap.add_argument("--valve-gain", type=float, default=1.0,
                    help="plant variant: scale the valve's flow (the process gain) by this")
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="plant variant: scale the SH metal heat capacity, the DSH-SH "
                    "transport mass and the thermocouple lags (the time constants) by this")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    pcfg, net = load_pinn(a.model)
    if a.set:
        pcfg = replace(pcfg, **{k: float(v) if "." in v or "e" in v else int(v)
                                for k, v in (s.split("=", 1) for s in a.set)})
    print(f"PINN: {a.model if a.model and a.model.exists() else 'untrained'}; "
          f"adapt every {pcfg.adapt_every} ticks; torch threads 1")
    plant = plant_variant(a.valve_gain, a.time_scale)
    if plant is not None:
        print(f"plant variant: valve gain x{a.valve_gain:g}, time constants x{a.time_scale:g}")
    res = evaluate(a.scenarios, a.controllers, range(a.seeds), (pcfg, net), a.hours, plant)
    print_table(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
