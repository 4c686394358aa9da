"""The physics residual: zero (to float tolerance) on trajectories of the model itself, and
growing with model error; the closed-loop rollout reproduces the law and the model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.control.law import LawLimits, LawState, PiffGains, bumpless_integral, law_step
from pipeline.pinn.config import PinnConfig
from pipeline.pinn.loss import make_batch, physics_residual, rollout, valid_starts
from pipeline.pinn.series import (
    MST,
    SP,
    TGT,
    TIN,
    TSPR,
    X1,
    X2,
    F,
    Series,
    U,
    masked_residual,
    residual,
    water,
)
from pipeline.plant.model import Disturbances, PaperParams
from pipeline.plant.model import rk4_step as np_rk4

from .conftest import EXTENDED, SMALL, busy_series


def torch_residual(cfg: PinnConfig, s: Series, corr: torch.Tensor | None = None) -> np.ndarray:
    span = torch.from_numpy(s.values)[None]
    w = torch.from_numpy(water(cfg, s.values))[None]
    r: np.ndarray = physics_residual(cfg, corr, span, w)[0].numpy()
    return r


@pytest.mark.parametrize("params", [PaperParams(), EXTENDED], ids=["paper", "extended"])
def test_residual_is_zero_on_trajectories_of_the_model(params: PaperParams) -> None:
    s = busy_series(0.3, seed=11, params=params)
    cfg = PinnConfig(params=params, **SMALL)  # type: ignore[arg-type]
    x = s.values
    assert np.ptp(x[:, X1]) > 0.5 and np.ptp(x[:, U]) > 0.2 and x[:, F].max() > 0  # it moves
    assert np.abs(torch_residual(cfg, s)).max() < 1e-9
    assert np.abs(residual(cfg, x)).max() < 1e-9


def test_residual_grows_with_model_error() -> None:
    # Data from plants whose SH inertia, DSH inertia and spray heat differ more and more
    # from the model the PINN assumes.
    cfg = PinnConfig(**SMALL)  # type: ignore[arg-type]
    p = cfg.params
    rms = []
    for err in (0.0, 0.1, 0.2, 0.4):
        plant = p.with_(K2=p.K2 * (1 + err), K3=p.K3 * (1 - 0.5 * err), h_evap_c=300.0 * err)
        s = busy_series(0.3, seed=12, params=plant)
        rms.append(float(np.sqrt(np.mean(torch_residual(cfg, s) ** 2))))
    assert rms[0] < 1e-9 and rms[1] > 1e-3
    assert rms[1] < rms[2] < rms[3], rms


def test_correction_can_absorb_a_parameter_error() -> None:
    # A plant with a 2x slower DSH: the correction c1 = -ln(2)/0.7 gives the right K3, so
    # the residual at that correction is zero again while at zero it is not.
    cfg = PinnConfig(**SMALL)  # type: ignore[arg-type]
    p = cfg.params
    s = busy_series(0.2, seed=13, params=p.with_(K3=p.K3 / 2))
    corr = torch.tensor([0.0, -math.log(2.0) / 0.7, 0.0, 0.0, 0.0], dtype=torch.float64)
    assert np.abs(torch_residual(cfg, s)).max() > 1e-3
    assert np.abs(torch_residual(cfg, s, corr)).max() < 1e-9


def test_masked_residual_ignores_invalid_rows(paper_series: Series, cfg: PinnConfig) -> None:
    v = paper_series.values.copy()
    v[100, X1] = np.nan
    s = Series.from_values(v)
    assert not s.valid[100] and s.values[100, X1] == s.values[99, X1]  # held
    r = masked_residual(cfg, s.values, s.valid)
    assert np.all(r[100:102] == 0.0) and np.all(np.isfinite(r))


def test_rollout_reproduces_the_law_and_the_model(paper_series: Series) -> None:
    # One window rolled out by the torch code against a scalar loop of the numpy law
    # (pipeline.control.law) and the numpy model integrated finely (RK4, 0.1 s).
    cfg = PinnConfig(**{**SMALL, "cutoff_c": 3.0, "rate_kg_s2": 0.05})  # type: ignore[arg-type]
    v = paper_series.values
    resid = masked_residual(cfg, v, paper_series.valid)
    starts = valid_starts(cfg, paper_series.valid, np.array([600, 900]))
    batch = make_batch(cfg, v, resid, water(cfg, v), starts)
    gains = torch.tensor([[0.6, 0.01, 0.1], [0.3, 0.004, 0.2]], dtype=torch.float64)
    e, u = rollout(cfg, gains, None, batch)
    h = cfg.rollout_dt_s
    lim = LawLimits(u_max_kg_s=10.0, rate_kg_s2=cfg.rate_kg_s2, tt_s=cfg.tt_s,
                    cutoff_c=cfg.cutoff_c)
    for b, s0 in enumerate(starts):
        g = PiffGains(*gains[b].tolist())
        rows = [v[s0 + j * cfg.stride_ticks] for j in range(cfg.horizon_steps + 1)]
        x1, x2 = rows[0][X1], rows[0][X2]
        e0 = x1 - rows[0][SP]
        dgt0 = rows[0][TGT] - cfg.t_gt0_c
        st = LawState(bumpless_integral(g, e0, dgt0, rows[0][F], rows[0][U]), rows[0][U])
        for j in range(cfg.horizon_steps):
            r = rows[j]
            st, out = law_step(lim, g, st, x1 - r[SP], r[TGT] - cfg.t_gt0_c, r[F], h)
            assert u[b, j].item() == pytest.approx(out.u_kg_s, abs=1e-9)
            d = Disturbances(T_gt=r[TGT], m_steam=r[MST], T_spray=r[TSPR], T_dsh_in=r[TIN])
            for _ in range(100):
                x1, x2 = np_rk4(cfg.params, x1, x2, out.u_kg_s, r[F], d, h / 100)
            assert e[b, j].item() == pytest.approx(x1 - rows[j + 1][SP], abs=1e-6)
