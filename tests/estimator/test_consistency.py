"""Filter consistency on simulated data with known truth (Bar-Shalom, Li, Kirubarajan, 5.4).

The truth follows the filter's own assumptions: the paper's model (``pipeline.plant.model``
``rk4_step``, not the estimator's code) with white process noise of the configured Q, a
leak random walk of density ``q_leak``, and measurement noise of the configured R. Then the
time-averaged NIS of an n-dof update is chi-square(N n)/N and the NEES of the 3-state error
chi-square(3 N)/N: both means must lie in their two-sided 95 % bands.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from pipeline.estimator import EstimatorConfig, init, step
from pipeline.plant.model import Disturbances, PaperParams, rk4_step, steady_state
from pipeline.plant.valve import ValveCurve

CFG = EstimatorConfig(
    params=PaperParams(h_evap_c=500.0),
    valve=ValveCurve((0.0, 4.0, 10.0), (0.0, 3.6, 10.5)),
    q_x1=0.004, q_x2=0.02, q_leak=2e-6,
    r_T_sh_out_c=0.3, r_T_dsh_out_c=0.4, r_m_spray_kg_s=0.06,
)


def _run(seed: int, n: int) -> tuple[list[float], list[int], list[float]]:
    rng = np.random.default_rng(seed)
    p = CFG.params
    f = 0.5
    x1, x2 = steady_state(p, 2.5, f, Disturbances(T_gt=600.0, m_steam=65.0, T_spray=150.0))
    # Initial estimate error drawn from the initial covariance the filter will assume.
    r = CFG.r_std
    state = init(CFG)
    nis: list[float] = []
    dof: list[int] = []
    nees: list[float] = []
    for k in range(n):
        u = 2.5 + 1.2 * math.sin(k / 90.0) + 0.4 * math.sin(k / 17.0)
        T_gt = 600.0 + 8.0 * math.sin(k / 400.0)
        q = CFG.valve.flow_of(u)
        vals = {
            "u_cmd": u, "T_gt": T_gt, "m_steam": 65.0, "T_spray": 150.0,
            "T_sh_out": x1 + r[0] * rng.standard_normal(),
            "T_dsh_out": x2 + r[1] * rng.standard_normal(),
            "m_spray": q + f + r[2] * rng.standard_normal(),
        }
        state, out = step(CFG, state, k * 10**9, vals, {})
        if k >= 50:  # after the start-up transient of the initial covariance
            if out.nis is not None:
                nis.append(out.nis)
                dof.append(out.nis_dof)
            e = np.array([x1, x2, f]) - state.x
            nees.append(float(e @ np.linalg.solve(state.P, e)))
        d = Disturbances(T_gt=T_gt, m_steam=65.0, T_spray=150.0)
        x1, x2 = rk4_step(p, x1, x2, q, f, d, 1.0)
        x1 += math.sqrt(CFG.q_x1) * rng.standard_normal()
        x2 += math.sqrt(CFG.q_x2) * rng.standard_normal()
        f = abs(f + math.sqrt(CFG.q_leak) * rng.standard_normal())
    return nis, dof, nees


def test_mean_nis_and_nees_inside_the_95_percent_band() -> None:
    nis: list[float] = []
    dof: list[int] = []
    nees: list[float] = []
    for seed in range(3):
        a, b, c = _run(seed, 1200)
        nis += a
        dof += b
        nees += c
    N = len(nis)
    total_dof = sum(dof)
    lo, hi = chi2.ppf([0.025, 0.975], total_dof) / N
    assert lo <= np.mean(nis) <= hi, (np.mean(nis), lo, hi)
    M = len(nees)
    lo3, hi3 = chi2.ppf([0.025, 0.975], 3 * M) / M
    # NEES samples are correlated in time (the state error is), so the band of the mean is
    # wider than for independent samples: use the effective count from the lag-1 correlation.
    x = np.array(nees)
    rho = float(np.corrcoef(x[:-1], x[1:])[0, 1])
    m_eff = max(int(M * (1 - rho) / (1 + rho)), 10)
    lo3, hi3 = chi2.ppf([0.025, 0.975], 3 * m_eff) / m_eff
    assert lo3 <= np.mean(nees) <= hi3, (np.mean(nees), lo3, hi3, m_eff)


def test_nis_per_update_is_chi_square_shaped() -> None:
    # Beyond the mean: the fraction of updates above the 95 % quantile is about 5 %.
    nis, dof, _ = _run(7, 1500)
    q95 = chi2.ppf(0.95, np.array(dof))
    frac = float(np.mean(np.array(nis) > q95))
    assert 0.03 <= frac <= 0.07
