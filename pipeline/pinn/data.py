"""Training data for the PINN: series from historian ticks or scenario simulations, and
closed-loop simulations of the paper's model; the valve curve fitted from such data.

The ``training`` scenario of :mod:`pipeline.scenarios` (high-fidelity plant) is the intended
source (:func:`series_from_sim`); :func:`paper_model_series` is the fallback and the test
fixture: the paper's model (DESIGN
section 5, :func:`pipeline.plant.model.rk4_step`) under the plant's DCS cascade PI
(:mod:`pipeline.plant.dcs`), driven by random GT load moves (ramps of 1-8 MW/min between
100 and 200 MW, holds of 5-20 min), with leak episodes. Deterministic under its seed.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

from pipeline.pinn.series import COLUMNS, Series
from pipeline.plant import dcs
from pipeline.plant.model import Disturbances, PaperParams, dsh_inlet, rk4_step, steady_state
from pipeline.plant.valve import ValveCurve
from pipeline.scenarios.spec import SimResult
from pipeline.signals import usable_codes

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



def series_from_ticks(
    signals: Sequence[str],
    values: NDArray[np.float64],
    quality: NDArray[np.int8] | None,
    leak_kg_s: NDArray[np.float64] | None = None,
    period_s: float = 1.0,
    *,
    params: PaperParams | None = None,
    T_spray_default_c: float = 165.0,
    setpoint_c: float | None = None,
) -> Series:
    """A Series from resampled ticks (the historian reader's ``TickBatch`` columns).

    signals: (k,) canonical names; values: (n, k) canonical units, NaN = null; quality:
    (n, k) ``Q_*`` codes (None = all good); leak_kg_s: (n,) the true leak when known (a
    simulation's truth file), else 0. A missing ``T_dsh_in`` column uses the model relation
    ``d4_0 + g4 (T_gt - T_gt0)``; a missing ``T_spray`` the default; a missing ``T_sp`` the
    fixed ``setpoint_c``. Values of unusable quality make their row invalid.
    """
    idx = {s: i for i, s in enumerate(signals)}
    n = len(values)
    ok = np.ones(values.shape, dtype=bool) if quality is None else usable_codes(quality)

    def col(name: str) -> NDArray[np.float64] | None:
        if name not in idx:
            return None
        j = idx[name]
        return np.where(ok[:, j], values[:, j], np.nan)

    missing = [s for s in ("T_sh_out", "T_dsh_out", "u_cmd", "T_gt", "m_steam")
               if s not in idx]
    if missing:
        raise ValueError(f"training data lack signal(s): {', '.join(missing)}")
    cols: dict[str, NDArray[np.float64]] = {
        "x1": col("T_sh_out"), "x2": col("T_dsh_out"), "u": col("u_cmd"),  # type: ignore[dict-item]
        "T_gt": col("T_gt"), "m_steam": col("m_steam"),  # type: ignore[dict-item]
        "f": np.zeros(n) if leak_kg_s is None else np.asarray(leak_kg_s, dtype=float),
    }
    t_in = col("T_dsh_in")
    cols["T_dsh_in"] = (np.asarray(dsh_inlet(params or PaperParams(), cols["T_gt"]))
                        if t_in is None else t_in)
    t_spray = col("T_spray")
    cols["T_spray"] = np.full(n, T_spray_default_c) if t_spray is None else t_spray
    sp = col("T_sp")
    if sp is None:
        if setpoint_c is None:
            raise ValueError("training data lack T_sp and no fixed setpoint was given")
        sp = np.full(n, setpoint_c)
    cols["T_sp"] = sp
    return Series.from_columns(cols, period_s)


def series_from_sim(result: SimResult) -> Series:
    """A Series from a scenario simulation: its measured signals and the true leak."""
    names = tuple(result.measured)
    values = np.column_stack([result.measured[s] for s in names])
    return series_from_ticks(names, values, None, result.truth["leak_kg_s"],
                             result.spec.period_s)


def fit_valve(
    u: NDArray[np.float64], flow: NDArray[np.float64], u_max: float = 10.0, knots: int = 8
) -> ValveCurve:
    """Installed characteristic from demand ``u`` and valve flow (measured spray minus the
    leak) [kg/s]: a monotone piecewise-linear least-squares fit on knots at quantiles of
    the demand, ``flow = q0 + sum_j s_j clip(u - d_j, 0, d_{j+1} - d_j)``, ``s_j >= 0``
    (scipy ``lsq_linear``), extended linearly to ``[0, u_max]``."""
    ok = np.isfinite(u) & np.isfinite(flow)
    u, flow = u[ok], flow[ok]
    if len(u) < 10 or np.ptp(u) < 0.2:
        raise ValueError("too little demand movement to fit the valve curve")
    d = np.unique(np.round(np.quantile(u, np.linspace(0.0, 1.0, knots + 1)), 2))
    d = np.unique(np.concatenate([[0.0], d]))
    d = d[d <= u_max]
    if len(d) < 2:
        d = np.array([0.0, float(u.max())])
    A = np.column_stack([np.ones_like(u)] + [np.clip(u - a, 0.0, b - a)
                                              for a, b in itertools.pairwise(d)])
    lo = np.r_[-np.inf, np.zeros(len(d) - 1)]
    sol = lsq_linear(A, flow, bounds=(lo, np.full(len(d), np.inf)))
    q = sol.x[0] + np.concatenate([[0.0], np.cumsum(sol.x[1:] * np.diff(d))])
    if d[-1] < u_max:
        slope = (q[-1] - q[-2]) / (d[-1] - d[-2])
        d = np.r_[d, u_max]
        q = np.r_[q, q[-1] + slope * (u_max - d[-2])]
    q = np.maximum.accumulate(np.maximum(q, 0.0))
    return ValveCurve(tuple(float(x) for x in d), tuple(float(x) for x in q))
