"""The PINN's loss: closed-loop tracking under the network's gains + mu * physics residual.

For a batch of ``B`` windows cut from a series (:func:`make_batch`), window ``b`` starting at
row ``s_b``:

* gains ``g_b = net(features(s_b))`` (Kp, Ki, Kff, in their safe ranges);
* **physics residual** over the rows the window spans (its lead-in and its horizon): the
  error of the DESIGN section 5 equations, with the learned correction ``c``, predicting
  each measured state M = ``physics_horizon_s`` ticks ahead from the measured state, the
  measured inputs held tick by tick, integrated with the RK4 step of
  :func:`pipeline.plant.model.rk4_step` (composed as affine maps, vectorised)::

      R = mean_k || (x_{k+M} - RK4_c^M(x_k; w, d)) / s_r ||^2

  Predicting M ticks ahead rather than one keeps measurement noise on the starting state
  from biasing the fitted time constants (errors in variables). The measured rows were
  produced in closed loop under the gains in force, so this is the residual of the
  equations along trajectories of the controlled plant; it is zero for trajectories of the
  model itself and grows with model error. It trains ``c``.
* **tracking**: from the measured state at ``s_b`` the law of :mod:`pipeline.control.law`
  (PI + FF, leak compensation, valve range, rate limit, back-calculation, cut-off) drives the
  corrected model (``c`` held fixed here: the model is fitted by the physics term only, never
  to make control look easy) over ``horizon_steps`` exact steps of ``rollout_dt_s``, with the
  spray's effect delayed by ``spray_delay_s``, the integral started bumplessly from the demand
  applied at ``s_b``, and the measured disturbances, leak and setpoint of each step::

      T = mean_j ((x1_j - T_sp_j) / s_e)^2 + du_weight mean_j ((u_j - u_{j-1}) / s_du)^2
          + gain_weight mean ((g - g0) / (hi - lo))^2

* **loss** ``L = T + mu R``.

Everything is batched over windows; the rollout's only Python loop is over its steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from pipeline.pinn.config import PinnConfig
from pipeline.pinn.model import (
    Dist,
    HeldStepper,
    coeffs,
    compose_ahead,
    rk4_affine,
    valve_flow,
)
from pipeline.pinn.network import DTYPE, GainNet
from pipeline.pinn.series import MST, SP, TGT, TIN, TSPR, X1, X2, F, U, features

Array = NDArray[np.float64]


@dataclass(frozen=True)
class WindowBatch:
    """Tensors of B windows (:func:`make_batch`). H = horizon_steps, S = rows spanned."""

    feats: Tensor  # (B, 8) features at the window starts
    samp: Tensor  # (B, H + 1, 9) series values at the rollout points s + j * stride
    w_pre: Tensor  # (B, D) water entering at the first D rollout points (past demands) [kg/s]
    span: Tensor  # (B, S, 9) every row of the window (physics residual)
    w_span: Tensor  # (B, S) water entering at each of those rows [kg/s]


@dataclass(frozen=True)
class LossParts:
    """The loss and its terms (tensors, so ``total`` can be back-propagated)."""

    total: Tensor
    tracking: Tensor
    physics: Tensor


def valid_starts(cfg: PinnConfig, valid: NDArray[np.bool_], starts: NDArray[np.int64]
                 ) -> NDArray[np.int64]:
    """The starts whose whole window (lead-in, spray delay and horizon) is inside the series
    and valid."""
    n = len(valid)
    s = np.asarray(starts, dtype=np.int64)
    s = s[(s >= cfg.first_start) & (s + cfg.rollout_ticks < n)]
    bad = np.concatenate([[0], np.cumsum(~valid)])
    lo = s - cfg.first_start
    hi = s + cfg.rollout_ticks + 1
    out: NDArray[np.int64] = s[(bad[hi] - bad[lo]) == 0]
    return out


def make_batch(
    cfg: PinnConfig, values: Array, resid: Array, w_data: Array, starts: NDArray[np.int64]
) -> WindowBatch:
    """Cut windows starting at rows ``starts`` (each a valid start, :func:`valid_starts`).
    ``resid`` from :func:`pipeline.pinn.series.residual`, ``w_data`` from
    :func:`pipeline.pinn.series.water`."""
    s = np.asarray(starts, dtype=np.int64)[:, None]
    H = cfg.horizon_steps
    pts = s + cfg.stride_ticks * np.arange(H + 1)[None, :]
    D = cfg.spray_delay_steps
    rows = s - cfg.lead_ticks + np.arange(cfg.lead_ticks + cfg.rollout_ticks + 1)[None, :]
    return WindowBatch(
        feats=torch.from_numpy(features(cfg, values, resid, s[:, 0])),
        samp=torch.from_numpy(values[pts]),
        w_pre=torch.from_numpy(w_data[pts[:, :D]]),
        span=torch.from_numpy(values[rows]),
        w_span=torch.from_numpy(w_data[rows]),
    )


def physics_residual(cfg: PinnConfig, corr: Tensor | None, span: Tensor, w: Tensor) -> Tensor:
    """M-tick-ahead residuals x_{k+M} - RK4_c^M(x_k; w, d) [degC], shape (..., S - M, 2),
    M = ``physics_ticks``: the corrected model's RK4 steps (per-tick inputs held) composed
    over M ticks from each measured state (:func:`pipeline.pinn.model.compose_ahead`)."""
    p = cfg.params
    k = coeffs(p, cfg, corr)
    m = min(cfg.physics_ticks, span.shape[-2] - 1)
    a = span[..., :-1, :]
    d = Dist(T_gt=a[..., TGT], m_steam=a[..., MST], T_dsh_in=a[..., TIN], T_spray=a[..., TSPR])
    f = compose_ahead(rk4_affine(p, k, w[..., :-1], d, cfg.period_s), m)
    n = span.shape[-2] - m
    x1, x2 = f.apply(span[..., :n, X1], span[..., :n, X2])
    return torch.stack([span[..., m:, X1] - x1, span[..., m:, X2] - x2], dim=-1)


def rollout(
    cfg: PinnConfig, gains: Tensor, corr: Tensor | None, batch: WindowBatch
) -> tuple[Tensor, Tensor]:
    """Closed-loop rollout of the law under ``gains`` (B, 3) through the corrected model.
    Returns (e, u), each (B, H): the error x1 - T_sp after each step [degC] and the
    demand applied over each step [kg/s]."""
    p = cfg.params
    h = cfg.rollout_dt_s
    H = cfg.horizon_steps
    samp = batch.samp
    kp, ki, kff = gains.unbind(1)
    sp = samp[..., SP] if cfg.setpoint_c is None else torch.full_like(samp[..., SP],
                                                                       cfg.setpoint_c)
    leak = samp[..., F]
    comp = leak if cfg.leak_comp else torch.zeros_like(leak)
    ff = kff[:, None] * (samp[:, :H, TGT] - cfg.t_gt0_c) - comp[:, :H]  # (B, H)
    plant = HeldStepper(p, cfg, corr, Dist(T_gt=samp[:, :H, TGT], m_steam=samp[:, :H, MST],
                                           T_dsh_in=samp[:, :H, TIN],
                                           T_spray=samp[:, :H, TSPR]), h)
    ff_j = ff.unbind(1)
    sp_j = sp.unbind(1)
    f_j = leak.unbind(1)
    w_pre = batch.w_pre.unbind(1)
    valve = _valve(cfg)
    x1 = samp[:, 0, X1]
    x2 = samp[:, 0, X2]
    u = samp[:, 0, U].clamp(0.0, cfg.u_max_kg_s)
    e = x1 - sp_j[0]
    i = u - kp * e - ff_j[0]  # bumpless: the demand at the start equals the applied one
    ki_h = ki * h
    a = 1.0 if cfg.tt_s <= h else h / cfg.tt_s
    du_max = cfg.rate_kg_s2 * h
    gate = math.isfinite(cfg.cutoff_c)
    zero = torch.zeros_like(u)
    D = cfg.spray_delay_steps
    queue: list[Tensor] = []
    es: list[Tensor] = []
    us: list[Tensor] = []
    for j in range(H):
        if j:
            e = x1 - sp_j[j]
        v = kp * e + i + ff_j[j]
        target = v.clamp(0.0, cfg.u_max_kg_s)
        if gate:
            target = torch.where(e <= -cfg.cutoff_c, zero, target)
        u = torch.clamp(target, u - du_max, u + du_max)
        i = i + ki_h * e + a * (u - v)
        w_new = valve(u) + f_j[j]
        if D:
            queue.append(w_new)
            w = w_pre[j] if j < D else queue[j - D]
        else:
            w = w_new
        x1, x2 = plant.step(j, x1, x2, w)
        es.append(x1 - sp_j[j + 1])
        us.append(u)
    return torch.stack(es, dim=1), torch.stack(us, dim=1)


def _valve(cfg: PinnConfig) -> Callable[[Tensor], Tensor]:
    """The valve curve as a function of a demand tensor (>= 0); a straight line through
    the origin costs one multiplication (or nothing)."""
    d, q = cfg.valve_demand, cfg.valve_flow
    if len(d) == 2 and abs(q[0] - (q[1] - q[0]) / (d[1] - d[0]) * d[0]) < 1e-15:
        slope = (q[1] - q[0]) / (d[1] - d[0])
        if slope == 1.0:
            return lambda u: u
        return lambda u: slope * u
    demand = torch.tensor(d, dtype=DTYPE)
    flow = torch.tensor(q, dtype=DTYPE)
    return lambda u: valve_flow(demand, flow, u)


def loss(cfg: PinnConfig, net: GainNet, batch: WindowBatch) -> LossParts:
    """L = T + mu R for a batch (module docstring)."""
    gains = net(batch.feats)
    r = physics_residual(cfg, net.corr, batch.span, batch.w_span)
    physics = torch.mean((r / cfg.scale_resid_c) ** 2)
    e, u = rollout(cfg, gains, net.corr.detach(), batch)
    u0 = batch.samp[:, :1, U].clamp(0.0, cfg.u_max_kg_s)
    du = torch.diff(torch.cat([u0, u], dim=1), dim=1)
    g0 = torch.tensor([cfg.kp0, cfg.ki0, cfg.kff0], dtype=DTYPE)
    tracking = (
        torch.mean((e / cfg.scale_e_c) ** 2)
        + cfg.du_weight * torch.mean((du / cfg.scale_du_kg_s) ** 2)
        + cfg.gain_weight * torch.mean(((gains - g0) / net.span) ** 2)
    )
    return LossParts(total=tracking + cfg.mu * physics, tracking=tracking, physics=physics)
