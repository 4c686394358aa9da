"""The estimator's fast path against filterpy's own UnscentedKalmanFilter on the same model.

filterpy runs its predict (sigma points through the per-point ``fx``) and update (sigma
points through ``hx``) with the same Q, R and the rows our filter used; the two posterior
means, covariances and NIS must agree to rounding. The leak clip ``f >= 0`` is applied to
filterpy's mean the same way.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from pipeline.estimator import MEASUREMENTS, EstimatorConfig, fx, hx, init, step
from pipeline.estimator.model import constants, substeps
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve
from tests.estimator.paper_sim import SimSpec, simulate

CFG = EstimatorConfig(
    params=PaperParams(h_evap_c=600.0, ua=30.0),
    valve=ValveCurve((0.0, 2.0, 6.0, 10.0), (0.0, 1.5, 6.2, 9.0)),
    valve_lag_s=3.0,
    r_T_sh_out_c=0.4,
    r_T_dsh_out_c=0.6,
    r_m_spray_kg_s=0.08,
)


def _samples(n: int, period_s: float, seed: int) -> list[tuple[int, dict, dict]]:
    """A closed-loop paper-model run, then random bad qualities, gaps and outliers."""
    sim = simulate(SimSpec(n=n, period_s=period_s, seed=seed, params=CFG.params,
                           valve=CFG.valve, leak_kg_s=0.4, leak_on_s=0.0, sigma_T=0.4,
                           sigma_m=0.08, gt_period_s=120.0 * period_s))
    rng = np.random.default_rng(seed + 100)
    out = []
    for k in range(n):
        t_ns, vals, _ = sim.sample(k)
        if rng.random() < 0.03:  # an isolated outlier, to exercise the gate
            vals["T_dsh_out"] = float(vals["T_dsh_out"] or 0.0) + 25.0
        qual = {name: ("bad" if rng.random() < 0.25 else "good") for name in vals}
        qual["u_cmd"] = "good"
        if rng.random() < 0.1:
            vals["T_sh_out"] = None
        out.append((t_ns, vals, qual))
    return out


@pytest.mark.parametrize("period_s", [1.0, 30.0])
def test_fast_path_matches_filterpy_ukf(period_s: float) -> None:
    cfg = CFG
    samples = _samples(300, period_s, seed=int(period_s))
    state = init(cfg)
    state, _ = step(cfg, state, *samples[0])
    points = MerweScaledSigmaPoints(3, alpha=cfg.alpha, beta=cfg.beta, kappa=cfg.kappa)
    ukf = UnscentedKalmanFilter(dim_x=3, dim_z=3, dt=period_s, hx=None, fx=None, points=points)
    ukf.x = state.x.copy()
    ukf.P = state.P.copy()
    r2 = np.array(cfg.r_std) ** 2
    n_rejected = n_updates = 0
    for t_ns, vals, qual in samples[1:]:
        held_prev = state.held
        assert held_prev is not None
        dt = period_s
        n = substeps(constants(cfg.params, held_prev), float(state.x[2]), dt, cfg.courant)
        ukf.Q = np.diag([cfg.q_x1, cfg.q_x2, cfg.q_leak]) * dt
        ukf.predict(dt=dt, fx=lambda x, dt, h=held_prev, n=n: fx(cfg.params, x, dt, h, n))

        state, out = step(cfg, state, t_ns, vals, qual)
        assert not out.inflated and not out.reinitialised
        assert state.held is not None
        rows = tuple(i for i, m in enumerate(MEASUREMENTS)
                     if m not in out.skipped and m not in out.rejected)
        n_rejected += len(out.rejected)
        if rows:
            z = np.array([vals[MEASUREMENTS[i]] for i in rows], dtype=float)
            q_valve = state.held.q_valve
            ukf.update(z, R=np.diag(r2[list(rows)]),
                       hx=lambda x, q=q_valve, rows=rows: hx(x, q, rows))
            nis = float(ukf.y @ ukf.SI @ ukf.y)
            assert out.nis == pytest.approx(nis, rel=1e-9, abs=1e-12)
            assert out.nis_dof == len(rows)
            n_updates += 1
        else:
            assert out.nis is None
        if ukf.x[2] < 0:
            ukf.x[2] = 0.0
        np.testing.assert_allclose(state.x, ukf.x, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(state.P, ukf.P, rtol=1e-8, atol=1e-12)
    assert n_updates > 250 and n_rejected > 0  # the gate was exercised
