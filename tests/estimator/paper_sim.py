"""Paper-model simulations with known parameters, noise, leaks and meter faults (test data).

The truth follows DESIGN section 5 integrated by RK4 (``pipeline.plant.model``) with the
water ``valve(u) + f``; a small PI loop on the measured SH outlet temperature plays the DCS.
Measurements get white Gaussian noise of known std; meter faults act on the reading only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.plant.model import Disturbances, PaperParams, rk4_step, steady_state
from pipeline.plant.valve import ValveCurve

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class SimSpec:
    n: int = 1800  # ticks
    period_s: float = 1.0
    seed: int = 0
    params: PaperParams = field(default_factory=PaperParams)
    valve: ValveCurve = field(default_factory=ValveCurve)
    setpoint_c: float = 517.0
    kp: float = 0.3  # PI on x1 [(kg/s)/degC]
    ti_s: float = 120.0
    gt_amp_c: float = 8.0  # GT exhaust swing amplitude [degC]
    gt_period_s: float = 900.0
    m_steam: float = 65.0
    T_spray: float = 150.0
    leak_kg_s: float = 0.0
    leak_on_s: float = math.inf
    leak_off_s: float = math.inf
    leak_ramp_s: float = 0.0  # the leak grows linearly to leak_kg_s over this time [s]
    offset_kg_s: float = 0.0  # meter offset (reading only)
    offset_on_s: float = math.inf
    frozen_on_s: float = math.inf  # meter reading frozen from then
    bad_on_s: float = math.inf  # meter quality bad from then ...
    bad_off_s: float = math.inf  # ... until then
    sigma_T: float = 0.3  # temperature sensors [degC]
    sigma_m: float = 0.05  # flow meter [kg/s]
    q_x: tuple[float, float] = (0.0, 0.0)  # process noise densities [degC^2/s]


@dataclass
class Sim:
    t_ns: NDArray[np.int64]
    values: dict[str, Vec]
    quality: dict[str, list[str]]
    x1: Vec
    x2: Vec
    leak: Vec

    def sample(self, k: int) -> tuple[int, dict[str, float | None], dict[str, str]]:
        vals: dict[str, float | None] = {}
        for name, arr in self.values.items():
            v = float(arr[k])
            vals[name] = v if math.isfinite(v) else None
        return int(self.t_ns[k]), vals, {n: q[k] for n, q in self.quality.items()}


def simulate(spec: SimSpec) -> Sim:
    rng = np.random.default_rng(spec.seed)
    p = spec.params
    dt = spec.period_s
    n = spec.n
    t_s = np.arange(n) * dt
    T_gt = 600.0 + spec.gt_amp_c * np.sin(2 * math.pi * t_s / spec.gt_period_s)
    d0 = Disturbances(T_gt=600.0, m_steam=spec.m_steam, T_spray=spec.T_spray)
    # Start at equilibrium with the spray that holds the setpoint.
    u = 2.5
    for _ in range(50):
        x1s, _ = steady_state(p, spec.valve.flow_of(u), 0.0, d0)
        u = min(max(u + (x1s - spec.setpoint_c) / 6.0, 0.0), 10.0)
    x1, x2 = steady_state(p, spec.valve.flow_of(u), 0.0, d0)
    integ = u
    out = {k: np.empty(n) for k in ("T_sh_out", "T_dsh_out", "m_spray", "u_cmd", "T_gt",
                                    "m_steam", "T_spray", "T_dsh_in")}
    X1 = np.empty(n)
    X2 = np.empty(n)
    F = np.empty(n)
    mq = ["good"] * n
    frozen_val: float | None = None
    for k in range(n):
        f = spec.leak_kg_s if spec.leak_on_s <= t_s[k] < spec.leak_off_s else 0.0
        if f > 0.0 and spec.leak_ramp_s > 0.0:
            f *= min((t_s[k] - spec.leak_on_s) / spec.leak_ramp_s, 1.0)
        X1[k], X2[k], F[k] = x1, x2, f
        y1 = x1 + spec.sigma_T * rng.standard_normal()
        y2 = x2 + spec.sigma_T * rng.standard_normal()
        e = y1 - spec.setpoint_c
        integ = min(max(integ + spec.kp * e * dt / spec.ti_s, 0.0), 10.0)
        u = min(max(spec.kp * e + integ, 0.0), 10.0)
        q = spec.valve.flow_of(u)
        m = q + f + spec.sigma_m * rng.standard_normal()
        if t_s[k] >= spec.offset_on_s:
            m += spec.offset_kg_s
        if t_s[k] >= spec.frozen_on_s:
            frozen_val = m if frozen_val is None else frozen_val
            m = frozen_val
        if spec.bad_on_s <= t_s[k] < spec.bad_off_s:
            mq[k] = "bad"
        d4 = p.d4_0 + p.g4 * (T_gt[k] - p.T_gt0)
        out["T_sh_out"][k] = y1
        out["T_dsh_out"][k] = y2
        out["m_spray"][k] = m
        out["u_cmd"][k] = u
        out["T_gt"][k] = T_gt[k]
        out["m_steam"][k] = spec.m_steam
        out["T_spray"][k] = spec.T_spray
        out["T_dsh_in"][k] = d4 + spec.sigma_T * rng.standard_normal()
        d = Disturbances(T_gt=float(T_gt[k]), m_steam=spec.m_steam, T_spray=spec.T_spray)
        n_sub = max(1, math.ceil(dt / 0.5))  # RK4 substeps of at most 0.5 s
        for _ in range(n_sub):
            x1, x2 = rk4_step(p, x1, x2, q, f, d, dt / n_sub)
        if spec.q_x != (0.0, 0.0):
            x1 += math.sqrt(spec.q_x[0] * dt) * rng.standard_normal()
            x2 += math.sqrt(spec.q_x[1] * dt) * rng.standard_normal()
    quality = {name: ["good"] * n for name in out}
    quality["m_spray"] = mq
    t_ns = (np.arange(n, dtype=np.int64) * int(dt * 1e9)) + 1_700_000_000 * 10**9
    return Sim(t_ns, out, quality, X1, X2, F)
