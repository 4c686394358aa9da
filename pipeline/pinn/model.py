"""Differentiable torch twin of the paper's model (DESIGN section 5), vectorised over a batch.

Same equations as :func:`pipeline.plant.model.derivatives`, with the water into the DSH
``w = valve(u) + f`` as one input, and a learned correction ``c`` (5 numbers in [-1, 1],
zero = the paper's model exactly)::

    K2' = K2 exp(0.7 c0)          SH inertia          K3' = K3 exp(0.7 c1)   DSH inertia
    s   = exp(0.7 c2)             spray effectiveness (e.g. heat of evaporation left out)
    dx1/dt = K2' [ K1 d1 + H c3 - ua ((x1 + x2)/2 - t_ref) + d7 (x2 - x1) - d3 ]
    dx2/dt = K3' [ d7 (d4 - x2) - s w (d4 - d5 + h_evap) + m_in d6 + d7 B c4 ]
    d7 = d2 + w,   d1 = d1_0 + g1 (T_gt - T_gt0)

with H = ``corr_heat`` (kg/s degC) and B = ``corr_dsh_c`` (degC). Two integrators:

* :func:`rk4_step`: the classical RK4 step of :func:`pipeline.plant.model.rk4_step`, used for
  the physics residual so that trajectories of the numpy model give a zero residual;
* :func:`exact_step`: the exact solution over a step with the inputs held. For held inputs
  the model is linear in the state with an upper-triangular matrix::

      x2(t) = x2s + (x2 - x2s) exp(-l2 t),            l2 = K3' d7
      x1(t) = x1s + (x1 - x1s) exp(-l1 t) + b (x2 - x2s) (exp(-l2 t) - exp(-l1 t)) / (l1 - l2)
      l1 = K2' (d7 + ua/2),  b = K2' (d7 - ua/2),  x1s = (b x2s + c) / l1,
      x2s = d4 - s w (d4 - d5 + h_evap) / d7 + m_in d6 / d7 + B c4,
      c = K2' (K1 d1 + H c3 + ua t_ref - d3)

  so the closed-loop rollout can take long steps at a few tensor operations each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from pipeline.pinn.config import PinnConfig
from pipeline.plant.model import PaperParams

LOG_RANGE = 0.7  # correction factors span exp(+-0.7) = [0.50, 2.0]


@dataclass(frozen=True)
class Dist:
    """Disturbances as tensors (any broadcastable shape): T_gt, d2 = m_steam, d4 = T_dsh_in,
    d5 = T_spray [degC, kg/s]; d6 = dT_dsh_in/dt [degC/s]."""

    T_gt: Tensor
    m_steam: Tensor
    T_dsh_in: Tensor
    T_spray: Tensor
    dT_dsh_in_dt: Tensor | float = 0.0


@dataclass(frozen=True)
class Coeffs:
    """Correction applied to the paper's parameters (see module docstring)."""

    K2: Tensor | float
    K3: Tensor | float
    spray: Tensor | float
    heat: Tensor | float  # H c3 [kg/s degC]
    dsh: Tensor | float  # B c4 [degC]


def coeffs(p: PaperParams, cfg: PinnConfig, corr: Tensor | None) -> Coeffs:
    """Corrected coefficients; ``corr`` None or zero gives the paper's parameters exactly."""
    if corr is None:
        return Coeffs(K2=p.K2, K3=p.K3, spray=1.0, heat=0.0, dsh=0.0)
    f = torch.exp(LOG_RANGE * corr[:3])
    return Coeffs(
        K2=p.K2 * f[0],
        K3=p.K3 * f[1],
        spray=f[2],
        heat=cfg.corr_heat * corr[3],
        dsh=cfg.corr_dsh_c * corr[4],
    )


def derivatives(
    p: PaperParams, k: Coeffs, x1: Tensor, x2: Tensor, w: Tensor, d: Dist
) -> tuple[Tensor, Tensor]:
    """(dx1/dt, dx2/dt) [degC/s] of the corrected model (module docstring)."""
    d1 = p.d1_0 + p.g1 * (d.T_gt - p.T_gt0)
    d7 = d.m_steam + w
    pickup = p.K1 * d1 + k.heat - p.ua * (0.5 * (x1 + x2) - p.t_ref)
    dx1 = k.K2 * (pickup + d7 * (x2 - x1) - p.d3)
    mix = d7 * (d.T_dsh_in - x2) - k.spray * w * (d.T_dsh_in - d.T_spray + p.h_evap_c)
    dx2 = k.K3 * (mix + p.m_in * d.dT_dsh_in_dt + d7 * k.dsh)
    return dx1, dx2


def rk4_step(
    p: PaperParams, k: Coeffs, x1: Tensor, x2: Tensor, w: Tensor, d: Dist, dt_s: float
) -> tuple[Tensor, Tensor]:
    """Classical RK4 step with the inputs held, as :func:`pipeline.plant.model.rk4_step`."""
    k1a, k1b = derivatives(p, k, x1, x2, w, d)
    k2a, k2b = derivatives(p, k, x1 + 0.5 * dt_s * k1a, x2 + 0.5 * dt_s * k1b, w, d)
    k3a, k3b = derivatives(p, k, x1 + 0.5 * dt_s * k2a, x2 + 0.5 * dt_s * k2b, w, d)
    k4a, k4b = derivatives(p, k, x1 + dt_s * k3a, x2 + dt_s * k3b, w, d)
    return (
        x1 + dt_s / 6.0 * (k1a + 2 * k2a + 2 * k3a + k4a),
        x2 + dt_s / 6.0 * (k1b + 2 * k2b + 2 * k3b + k4b),
    )


def rk4_held(
    p: PaperParams, k: Coeffs, x1: Tensor, x2: Tensor, w: Tensor, d: Dist, dt_s: float
) -> tuple[Tensor, Tensor]:
    """:func:`rk4_step` with the state-independent terms computed once: for held inputs the
    model is ``dx1 = K2' c1 + b x2 - l1 x1``, ``dx2 = K3' a2 - l2 x2`` with
    ``b = K2'(d7 - ua/2)``, ``l1 = K2'(d7 + ua/2)``, ``l2 = K3' d7``,
    ``c1 = K1 d1 + H c3 + ua t_ref - d3`` and
    ``a2 = d7 (d4 + B c4) - s w (d4 - d5 + h_evap) + m_in d6``.
    The same RK4 stages; equal to :func:`rk4_step` up to rounding (about 1e-13 relative),
    in a third of the tensor operations."""
    d1 = p.d1_0 + p.g1 * (d.T_gt - p.T_gt0)
    d7 = d.m_steam + w
    f1 = k.K2 * (p.K1 * d1 + k.heat + (p.ua * p.t_ref - p.d3))
    b = k.K2 * (d7 - 0.5 * p.ua) if p.ua else k.K2 * d7
    l1 = k.K2 * (d7 + 0.5 * p.ua) if p.ua else b
    a2 = d7 * (d.T_dsh_in + k.dsh) - k.spray * w * (d.T_dsh_in - d.T_spray + p.h_evap_c)
    if p.m_in:
        a2 = a2 + p.m_in * d.dT_dsh_in_dt
    f2 = k.K3 * a2
    l2 = k.K3 * d7
    h = 0.5 * dt_s
    k1a = f1 + b * x2 - l1 * x1
    k1b = f2 - l2 * x2
    y1, y2 = x1 + h * k1a, x2 + h * k1b
    k2a = f1 + b * y2 - l1 * y1
    k2b = f2 - l2 * y2
    y1, y2 = x1 + h * k2a, x2 + h * k2b
    k3a = f1 + b * y2 - l1 * y1
    k3b = f2 - l2 * y2
    y1, y2 = x1 + dt_s * k3a, x2 + dt_s * k3b
    k4a = f1 + b * y2 - l1 * y1
    k4b = f2 - l2 * y2
    c = dt_s / 6.0
    return (x1 + c * (k1a + 2 * (k2a + k3a) + k4a), x2 + c * (k1b + 2 * (k2b + k3b) + k4b))


@dataclass(frozen=True)
class StepConsts:
    """The state-independent part of :func:`exact_step` for one rollout step."""

    d1_c: Tensor  # K1 d1 + ua t_ref - d3 [kg/s degC]
    mix_c: Tensor  # d4 - d5 + h_evap [degC]
    d4: Tensor  # DSH inlet temperature [degC]
    m_in_d6: Tensor | float  # m_in d6 [kg/s degC]
    m_steam: Tensor  # d2 [kg/s]


def step_consts(p: PaperParams, d: Dist) -> StepConsts:
    d1 = p.d1_0 + p.g1 * (d.T_gt - p.T_gt0)
    return StepConsts(
        d1_c=p.K1 * d1 + p.ua * p.t_ref - p.d3,
        mix_c=d.T_dsh_in - d.T_spray + p.h_evap_c,
        d4=d.T_dsh_in,
        m_in_d6=p.m_in * d.dT_dsh_in_dt,
        m_steam=d.m_steam,
    )


def exact_step(
    p: PaperParams, k: Coeffs, x1: Tensor, x2: Tensor, w: Tensor, s: StepConsts, h_s: float
) -> tuple[Tensor, Tensor]:
    """Exact solution of the corrected model over ``h_s`` seconds with inputs held (module
    docstring); ``s`` from :func:`step_consts`."""
    d7 = s.m_steam + w
    l2 = k.K3 * d7
    x2s = s.d4 - (k.spray * w * s.mix_c - s.m_in_d6) / d7 + k.dsh
    l1 = k.K2 * (d7 + 0.5 * p.ua)
    b = k.K2 * (d7 - 0.5 * p.ua)
    x1s = (b * x2s + k.K2 * (s.d1_c + k.heat)) / l1
    e1 = torch.exp(-l1 * h_s)
    e2 = torch.exp(-l2 * h_s)
    dl = l1 - l2
    close = dl.abs() < 1e-12
    safe = torch.where(close, torch.ones_like(dl), dl)
    g = torch.where(close, h_s * e1, (e2 - e1) / safe)
    D = x2 - x2s
    return x1s + (x1 - x1s) * e1 + b * D * g, x2s + D * e2


def valve_flow(demand: Tensor, flow: Tensor, u: Tensor) -> Tensor:
    """Piecewise-linear valve curve (linear beyond the ends, never negative), as
    :meth:`pipeline.plant.valve.ValveCurve.flow_at`; differentiable in ``u``."""
    n = demand.shape[0]
    if n == 2:
        slope = (flow[1] - flow[0]) / (demand[1] - demand[0])
        return torch.clamp(flow[0] + slope * (u - demand[0]), min=0.0)
    i = torch.clamp(torch.searchsorted(demand, u.detach(), right=True) - 1, 0, n - 2)
    d0, d1 = demand[i], demand[i + 1]
    q0, q1 = flow[i], flow[i + 1]
    return torch.clamp(q0 + (q1 - q0) / (d1 - d0) * (u - d0), min=0.0)


class HeldStepper:
    """:func:`exact_step` specialised for a rollout: the correction is a constant (no
    gradient), and everything that does not depend on the state or the water is computed
    once for all steps, so each step costs about 20 tensor operations.

    Built from the disturbances of the H steps (tensors (B, H)); ``step(j, x1, x2, w)``
    advances step ``j`` by ``h_s`` seconds.
    """

    def __init__(self, p: PaperParams, cfg: PinnConfig, corr: Tensor | None, d: Dist,
                 h_s: float) -> None:
        c = [0.0] * 5 if corr is None else [float(x) for x in corr.detach().tolist()]
        K2 = p.K2 * math.exp(LOG_RANGE * c[0])
        K3 = p.K3 * math.exp(LOG_RANGE * c[1])
        s = math.exp(LOG_RANGE * c[2])
        sc = step_consts(p, d)
        self.ua = p.ua
        self.K2, self.K3, self.h = K2, K3, h_s
        self.M = sc.m_steam.unbind(1)
        self.C1 = (sc.d1_c + cfg.corr_heat * c[3]).unbind(1)  # K1 d1 + H c3 + ua t_ref - d3
        self.SM = (s * sc.mix_c).unbind(1)  # s (d4 - d5 + h_evap)
        self.D4 = (sc.d4 + cfg.corr_dsh_c * c[4]).unbind(1)  # d4 + B c4
        md = sc.m_in_d6
        self.MD = md.unbind(1) if isinstance(md, Tensor) and p.m_in else None
        dk = K2 - K3
        self.close = abs(dk) < 1e-12 * K3
        self.coef = K2 / dk if not self.close else 0.0
        # With ua: l1 - l2 = (K2 - K3) d7 + K2 ua/2 is linear in d7 = m + w. When it keeps
        # one sign, well away from zero, over every d7 the rollout can reach (the DSH much
        # faster than the SH, as in any real plant), the guarded division is not needed.
        m = sc.m_steam.detach()
        lo = float(m.min()) if m.numel() else 0.0
        hi = float(m.max()) + cfg.u_max_kg_s * 2.0 + 50.0 if m.numel() else 0.0
        ends = [dk * d7 + 0.5 * K2 * p.ua for d7 in (lo, hi)]
        scale = K3 * max(hi, 1.0)
        self.guard = not (min(ends) > 1e-9 * scale or max(ends) < -1e-9 * scale)

    def step(self, j: int, x1: Tensor, x2: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        h = self.h
        d7 = self.M[j] + w
        if self.MD is None:
            x2s = self.D4[j] - self.SM[j] * w / d7
        else:
            x2s = self.D4[j] - (self.SM[j] * w - self.MD[j]) / d7
        D = x2 - x2s
        e2 = torch.exp(d7 * (-self.K3 * h))
        if self.ua == 0.0:
            e1 = torch.exp(d7 * (-self.K2 * h))
            x1s = x2s + self.C1[j] / d7
            # b (e2 - e1) / (l1 - l2) = K2/(K2 - K3) (e2 - e1); its limit when K2 = K3
            cross = (self.K2 * h) * d7 * e1 if self.close else self.coef * (e2 - e1)
        else:
            l1 = self.K2 * (d7 + 0.5 * self.ua)
            b = self.K2 * (d7 - 0.5 * self.ua)
            e1 = torch.exp(-h * l1)
            x1s = (b * x2s + self.K2 * self.C1[j]) / l1
            dl = l1 - self.K3 * d7
            if self.guard:
                small = dl.abs() < 1e-12
                cross = b * torch.where(small, h * e1, (e2 - e1) / torch.where(small, 1.0, dl))
            else:
                cross = b * (e2 - e1) / dl
        return x1s + (x1 - x1s) * e1 + cross * D, x2s + D * e2


@dataclass(frozen=True)
class Affine:
    """Per-tick affine maps x' = A x + c with A upper triangular, tensors of one shape:
    ``A = [[a11, a12], [0, a22]]``, ``c = (c1, c2)``."""

    a11: Tensor
    a12: Tensor
    a22: Tensor
    c1: Tensor
    c2: Tensor

    def shift(self, lo: int, hi: int | None = None) -> Affine:
        """The maps of ticks lo..hi along the last axis."""
        s = slice(lo, hi)
        return Affine(self.a11[..., s], self.a12[..., s], self.a22[..., s], self.c1[..., s],
                      self.c2[..., s])

    def then(self, later: Affine) -> Affine:
        """``later`` applied after ``self``: (A2, c2) o (A1, c1) = (A2 A1, A2 c1 + c2)."""
        return Affine(
            a11=later.a11 * self.a11,
            a12=later.a11 * self.a12 + later.a12 * self.a22,
            a22=later.a22 * self.a22,
            c1=later.a11 * self.c1 + later.a12 * self.c2 + later.c1,
            c2=later.a22 * self.c2 + later.c2,
        )

    def apply(self, x1: Tensor, x2: Tensor) -> tuple[Tensor, Tensor]:
        return self.a11 * x1 + self.a12 * x2 + self.c1, self.a22 * x2 + self.c2


def rk4_affine(p: PaperParams, k: Coeffs, w: Tensor, d: Dist, dt_s: float) -> Affine:
    """The RK4 step of :func:`rk4_held` as the affine map it is for held inputs: with
    ``dx/dt = M x + f``, ``M = [[-l1, b], [0, -l2]]``, the stages give
    ``x' = P(hM) x + h Q(hM) f``, ``P(Z) = I + Z + Z^2/2 + Z^3/6 + Z^4/24``,
    ``Q(Z) = I + Z/2 + Z^2/6 + Z^3/24``. For upper-triangular ``Z = [[z1, z12], [0, z2]]``
    the off-diagonal of ``Z^n`` is ``z12 S_n``, ``S_n = sum_i z1^i z2^(n-1-i)``."""
    d1 = p.d1_0 + p.g1 * (d.T_gt - p.T_gt0)
    d7 = d.m_steam + w
    f1 = k.K2 * (p.K1 * d1 + k.heat + (p.ua * p.t_ref - p.d3))
    b = k.K2 * (d7 - 0.5 * p.ua) if p.ua else k.K2 * d7
    l1 = k.K2 * (d7 + 0.5 * p.ua) if p.ua else b
    a2 = d7 * (d.T_dsh_in + k.dsh) - k.spray * w * (d.T_dsh_in - d.T_spray + p.h_evap_c)
    if p.m_in:
        a2 = a2 + p.m_in * d.dT_dsh_in_dt
    f2 = k.K3 * a2
    h = dt_s
    z1 = -h * l1
    z2 = -h * (k.K3 * d7)
    z12 = h * b
    s2 = z1 + z2
    z1s, z2s = z1 * z1, z2 * z2
    s3 = z1s + z1 * z2 + z2s
    s4 = s2 * (z1s + z2s)
    # P and Q on the diagonal (Horner) and off it (z12 times sums of S_n).
    p1 = 1 + z1 * (1 + z1 * (0.5 + z1 * (1 / 6 + z1 / 24)))
    p2 = 1 + z2 * (1 + z2 * (0.5 + z2 * (1 / 6 + z2 / 24)))
    p12 = z12 * (1 + s2 / 2 + s3 / 6 + s4 / 24)
    q1 = 1 + z1 * (0.5 + z1 * (1 / 6 + z1 / 24))
    q2 = 1 + z2 * (0.5 + z2 * (1 / 6 + z2 / 24))
    q12 = z12 * (0.5 + s2 / 6 + s3 / 24)
    return Affine(a11=p1, a12=p12, a22=p2, c1=h * (q1 * f1 + q12 * f2), c2=h * (q2 * f2))


def compose_ahead(f: Affine, m: int) -> Affine:
    """Maps over ``m`` ticks from every start: ``F_m(k) = F(k + m - 1) o ... o F(k)``, for
    k = 0..n-m along the last axis (n ticks in ``f``), by binary doubling: about 12 tensor
    operations per bit of ``m`` instead of ``m`` steps."""
    if m < 1:
        raise ValueError("m must be >= 1")
    result: Affine | None = None
    span = 0  # ticks covered by result
    power, plen = f, 1  # maps over plen ticks
    while m:
        if m & 1:
            if result is None:
                result, span = power, plen
            else:
                n = result.a11.shape[-1] - plen
                result = result.shift(0, n).then(power.shift(span, span + n))
                span += plen
        m >>= 1
        if m:
            n = power.a11.shape[-1] - plen
            power = power.shift(0, n).then(power.shift(plen, plen + n))
            plen *= 2
    assert result is not None
    n = f.a11.shape[-1] - span + 1
    return result.shift(0, n)
