"""Training data for the PINN: closed-loop simulations of the paper's model.

The ``training`` scenario of :mod:`pipeline.scenarios` (high-fidelity plant) is the intended
source; this module is the fallback and the test fixture: the paper's model (DESIGN
section 5, :func:`pipeline.plant.model.rk4_step`) under the plant's DCS cascade PI
(:mod:`pipeline.plant.dcs`), driven by random GT load moves (ramps of 1-8 MW/min between
100 and 200 MW, holds of 5-20 min), with leak episodes. Deterministic under its seed.
"""

from __future__ import annotations

import numpy as np

from pipeline.pinn.series import COLUMNS, Series
from pipeline.plant import dcs
from pipeline.plant.model import Disturbances, PaperParams, dsh_inlet, rk4_step, steady_state

T_GT_PER_MW = 0.5  # GT exhaust rise per MW of load [degC/MW] (as pipeline.plant.gt)
STEAM_PER_MW = 0.22  # HP steam flow per MW [kg/s/MW]


def load_profile(hours: float, seed: int, period_s: float = 1.0,
                 hold_s: tuple[float, float] = (300.0, 1200.0)) -> np.ndarray:
    """GT load [MW] per tick: holds (``hold_s`` range) and ramps at random rates between
    random levels."""
    rng = np.random.default_rng(seed)
    n = round(hours * 3600.0 / period_s)
    out = np.empty(n)
    P = 150.0
    k = 0
    while k < n:
        hold = int(rng.uniform(*hold_s) / period_s)
        out[k:k + hold] = P
        k += hold
        target = float(rng.uniform(100.0, 200.0))
        rate = float(rng.uniform(1.0, 8.0)) / 60.0  # MW/s
        ramp = max(1, int(abs(target - P) / rate / period_s))
        out[k:k + ramp] = np.linspace(P, target, ramp + 1)[1:][: max(0, min(ramp, n - k))]
        k += ramp
        P = target
    return out


def paper_model_series(
    hours: float,
    seed: int = 0,
    params: PaperParams | None = None,
    setpoint_c: float = 517.0,
    period_s: float = 1.0,
    leak_kg_s: float = 0.8,
    pi: dcs.CascadePIConfig | None = None,
    hold_s: tuple[float, float] = (300.0, 1200.0),
    first_leak_s: tuple[float, float] = (600.0, 3600.0),
) -> tuple[Series, dict[str, np.ndarray]]:
    """A closed-loop run of the paper's model; returns the series and its truth columns
    (``P_gt``, ``leak_kg_s``). Load holds last ``hold_s`` (range, s); leak episodes of up
    to ``leak_kg_s`` start at random, the first within ``first_leak_s``."""
    p = params or PaperParams()
    pi = pi or dcs.CascadePIConfig()
    rng = np.random.default_rng(seed + 7919)
    P = load_profile(hours, seed, period_s, hold_s)
    n = len(P)
    T_gt = p.T_gt0 + T_GT_PER_MW * (P - 150.0)
    m = 65.0 + STEAM_PER_MW * (P - 150.0)
    T_spray = np.full(n, 165.0)
    leak = np.zeros(n)
    k = int(rng.uniform(*first_leak_s) / period_s)
    while k < n:
        dur = int(rng.uniform(600, 2400) / period_s)
        leak[k:k + dur] = rng.uniform(0.2, 1.0) * leak_kg_s
        k += dur + int(rng.uniform(1200, 5400) / period_s)
    values = np.empty((n, len(COLUMNS)))
    d0 = Disturbances(T_gt=float(T_gt[0]), m_steam=float(m[0]), T_spray=165.0)
    # Start at the steady state with the spray that holds the setpoint.
    lo, hi = 0.0, p.u_max
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        x1, _ = steady_state(p, mid, float(leak[0]), d0)
        lo, hi = (mid, hi) if x1 > setpoint_c else (lo, mid)
    u = 0.5 * (lo + hi)
    x1, x2 = steady_state(p, u, float(leak[0]), d0)
    b = dcs.initial_state(pi, x1, x2, u, setpoint_c)
    for k in range(n):
        d = Disturbances(T_gt=float(T_gt[k]), m_steam=float(m[k]), T_spray=float(T_spray[k]))
        b, out = dcs.step(pi, b, dcs.CascadePIInputs(x1, x2, setpoint_c, period_s))
        u = out.u_kg_s
        values[k] = (x1, x2, u, leak[k], T_gt[k], m[k], float(dsh_inlet(p, float(T_gt[k]))),
                     T_spray[k], setpoint_c)
        x1, x2 = rk4_step(p, x1, x2, u, float(leak[k]), d, period_s)
    return Series.from_values(values, period_s), {"P_gt": P, "leak_kg_s": leak}

