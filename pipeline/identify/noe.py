"""Output-error (simulation) training of the NARX correction, with exact sensitivities.

Equation-error training (:func:`pipeline.identify.narx.train_lm`) fits the one-tick change of
x2; what the model is judged on is the free-run of x1. This module refines a network by
Levenberg-Marquardt on the free-run residuals of chunks of data::

    r = [x1_sim - x1 ; w2 (x2_sim - x2) ; sqrt(decay) theta]

For fixed inputs the paper model is linear in the state, and with x2 lags >= 1 the network's
output ``c_k`` is constant over tick k, so over one tick::

    dx/dt = A_k x + b_k + e2 c_k,   A_k = [[-K2 (d7 + ua/2), K2 (d7 - ua/2)], [0, -K3 d7]]
    b_k = [K2 (K1 d1 + ua t_ref - d3), K3 ((d2 + w) d4 - w (d4 - d5 + h_evap_c) + m_in d6)]

RK4 on it is exactly a linear map per tick (:class:`pipeline.identify.simulate.TickMaps`,
``x' = P x + r + g c_k``), which propagates the state and its sensitivities
``S = dx/dtheta`` alike::

    S' = P S + g (dc_k/dtheta),   dc_k/dtheta = dy/dtheta + sum_i dy/dz_i S2(k - a_i)

so the Jacobian of the residuals is exact, at the cost of one simulation of a (c, P) array.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from pipeline.identify.narx import NarxModel, _ro, _unpack
from pipeline.identify.simulate import (
    Chunks,
    NarxEval,
    simulate_linear,
    tick_maps,
    x2_start,
)
from pipeline.plant.model import PaperParams

FloatArray = NDArray[np.float64]


def simulate_sensitivities(
    p: PaperParams, ch: Chunks, period_s: float, net: NarxModel, theta: FloatArray,
    keep: NDArray[np.bool_] | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Free-run of the chunks with the network of weights ``theta`` and the sensitivities.

    Returns x1, x2 (c, L) and S1, S2 (c, kept, P) at the ticks where ``keep`` (L,) is True
    (all ticks by default).
    """
    if 0 in net.x2_lags:
        raise ValueError("output-error training needs x2 lags >= 1")
    c, L = ch.shape
    n_in = net.n_inputs
    hidden = net.hidden
    P = theta.size
    W1, b1, W2, b2 = _unpack(theta, n_in, hidden)
    mp = tick_maps(p, ch, period_s)
    x1 = ch.x1[:, 0].copy()
    x2 = np.asarray(x2_start(p, ch), dtype=float).copy()
    ev = NarxEval(net, ch, x2)
    H = ev.H
    hS = np.zeros((H, c, P))  # ring buffer beside ev's: sensitivities of the x2 history
    S1 = np.zeros((c, P))
    S2 = np.zeros((c, P))
    keep = np.ones(L, dtype=bool) if keep is None else keep
    out1 = np.empty((c, L))
    out2 = np.empty((c, L))
    kept = int(keep.sum())
    oS1 = np.zeros((c, kept, P))
    oS2 = np.zeros((c, kept, P))
    j = 0
    x2_rows = [lag - 1 for lag in net.x2_lags]
    nx = len(net.x2_lags)
    i_W1 = hidden * n_in
    osc = net.out_scale
    dz_scale = osc / net.scale[:nx, None]
    dth = np.empty((c, P))
    for k in range(L):
        out1[:, k] = x1
        out2[:, k] = x2
        if keep[k]:
            oS1[:, j] = S1
            oS2[:, j] = S2
            j += 1
        if k == L - 1:
            break
        wk = ch.w[:, k]
        s = ev.inputs(wk)
        hid = np.tanh(W1 @ s + b1[:, None])  # (hidden, c)
        y = osc * (W2 @ hid + b2[0])  # (c,)
        g = (1.0 - hid * hid) * W2[:, None]  # dy/d(pre-activation) / osc, (hidden, c)
        # dy/dtheta (c, P)
        dth[:, :i_W1] = (g[:, None, :] * s[None, :, :]).reshape(i_W1, c).T
        dth[:, i_W1 : i_W1 + hidden] = g.T
        dth[:, i_W1 + hidden : i_W1 + 2 * hidden] = hid.T
        dth[:, -1] = 1.0
        dth *= osc
        # through the x2 history: dy/dz_i = osc sum_j g_j W1_ji / scale_i
        dz = (W1[:, :nx].T @ g) * dz_scale  # (nx, c)
        if ev.inside is not None:
            dz = dz * ev.inside[:nx]  # a clipped input does not move with x2
        for i, r in enumerate(x2_rows):
            dth += dz[i][:, None] * hS[(ev.head + r) % H]
        P11, P12, P22 = mp.P11[:, k], mp.P12[:, k], mp.P22[:, k]
        g1, g2 = mp.g1[:, k], mp.g2[:, k]
        n1 = P11 * x1 + P12 * x2 + mp.r1[:, k] + g1 * y
        n2 = P22 * x2 + mp.r2[:, k] + g2 * y
        nS1 = P11[:, None] * S1 + P12[:, None] * S2 + g1[:, None] * dth
        nS2 = P22[:, None] * S2 + g2[:, None] * dth
        ev.push(x2, wk)
        hS[ev.head] = S2
        x1, x2, S1, S2 = n1, n2, nS1, nS2
    return out1, out2, oS1, oS2


def train_output_error(
    net: NarxModel,
    p: PaperParams,
    ch: Chunks,
    period_s: float,
    *,
    x2_weight: float = 0.5,
    weight_decay: float = 1e-3,
    max_nfev: int = 30,
    stride: int = 5,
) -> NarxModel:
    """Refine ``net`` by LM on chunk free-run residuals (module docstring). Residuals are
    taken every ``stride`` ticks (the simulation still runs every tick)."""
    L = ch.shape[1]
    keep = np.zeros(L, dtype=bool)
    keep[1::stride] = True
    mk = ch.mask[:, keep]
    m2 = mk & np.isfinite(ch.x2[:, keep]) if ch.x2 is not None else None
    n1 = int(mk.sum())
    n2 = int(m2.sum()) if m2 is not None else 0
    sq = np.sqrt(max(1, n1 + n2))
    theta0 = np.concatenate([net.W1.ravel(), net.b1, net.W2, [net.b2]])
    lam = np.sqrt(weight_decay)
    x1k = ch.x1[:, keep]
    x2k = None if ch.x2 is None else ch.x2[:, keep]

    def resid(theta: FloatArray) -> FloatArray:
        W1, b1, W2, b2 = _unpack(theta, net.n_inputs, net.hidden)
        trial = replace(net, W1=W1, b1=b1, W2=W2, b2=float(b2[0]))
        s1, s2 = simulate_linear(p, ch, period_s, trial)
        r = [(s1[:, keep] - x1k)[mk]]
        if x2k is not None and m2 is not None:
            r.append(x2_weight * (s2[:, keep] - x2k)[m2])
        res = np.concatenate(r) / sq
        res = np.where(np.isfinite(res), res, 1e3)
        return np.concatenate([res, lam * theta])

    def jac(theta: FloatArray) -> FloatArray:
        _, _, S1, S2 = simulate_sensitivities(p, ch, period_s, net, theta, keep)
        J = [S1[mk]]
        if x2k is not None and m2 is not None:
            J.append(x2_weight * S2[m2])
        jm = np.concatenate(J, axis=0) / sq
        jm = np.where(np.isfinite(jm), jm, 0.0)
        return np.concatenate([jm, lam * np.eye(theta.size)], axis=0)

    from scipy.optimize import least_squares  # lazily: scipy is heavy to import

    res = least_squares(resid, theta0, jac=jac, method="lm", max_nfev=max_nfev)
    W1, b1, W2, b2 = _unpack(res.x, net.n_inputs, net.hidden)
    info = dict(net.info)
    r0 = resid(theta0)[: n1 + n2] * sq
    r1 = resid(res.x)[: n1 + n2] * sq
    info.update({
        "oe_rms_before_degc": float(np.sqrt(np.mean(r0**2))),
        "oe_rms_after_degc": float(np.sqrt(np.mean(r1**2))),
        "oe_nfev": float(res.nfev),
    })
    return replace(net, W1=_ro(W1), b1=_ro(b1), W2=_ro(W2), b2=float(b2[0]), info=info)
