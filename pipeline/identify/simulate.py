"""Simulation of the fitted model over the data: chunked, free-run and one-step.

Everything is vectorised across trajectories: a batch of ``c`` stretches of data is carried
as arrays ``(c, L)`` and the model's RK4 step (:func:`pipeline.plant.model.rk4_step`) runs
once per tick on arrays of ``c``. Inputs are held over each tick (zero-order hold, the
model's convention); the model's water input ``u`` is the measured total water, the leak
``f`` is zero (a leak is part of the measured water).

A tick of length ``T`` is cut into ``n_sub`` RK4 sub-steps with ``T/n_sub * rate <= 0.5``,
``rate`` the fastest eigenvalue of the model (``K3 d7`` or ``K2 (d7 + ua/2)``), so a 30 s
historian is simulated as stably as a 1 s one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.identify.data import FitData
from pipeline.identify.narx import LaggedDisturbances, NarxLags, NarxModel
from pipeline.plant.model import PaperParams, rk4_step

FloatArray = NDArray[np.float64]


@dataclass
class Inputs:
    """Per-tick model inputs and measured states, (n,) arrays on the data's grid.

    NaN where the tick is not usable. ``x2``/``T_dsh_in`` are None when not measured.
    """

    period_s: float
    x1: FloatArray  # measured T_sh_out [degC]
    x2: FloatArray | None  # measured T_dsh_out [degC]
    w: FloatArray  # water sprayed, u + f [kg/s]
    m_steam: FloatArray  # d2 [kg/s]
    T_gt: FloatArray  # [degC]
    T_spray: FloatArray  # d5 [degC]
    T_dsh_in: FloatArray | None  # d4 [degC]
    d6: FloatArray  # dT_dsh_in/dt [degC/s]


def inputs_from(data: FitData, T_gt_fill: float, T_spray_fill: float, use_d6: bool) -> Inputs:
    """Model inputs of a cleaned window; absent T_gt / T_spray take constant fill values."""
    c = data.columns
    n = len(data.t_ns)
    nan_mask = ~data.usable

    def fill(name: str, value: float) -> FloatArray:
        if name in c:
            return c[name]
        return np.where(nan_mask, np.nan, np.full(n, value))

    tin = c.get("T_dsh_in")
    d6 = np.zeros(n)
    if use_d6 and tin is not None:
        for a, b in data.train + data.test:
            if b - a > 2:
                d6[a:b] = np.gradient(tin[a:b], data.period_s)
    w = np.maximum(c[data.water_signal], 0.0)
    return Inputs(
        period_s=data.period_s,
        x1=c["T_sh_out"],
        x2=c.get("T_dsh_out"),
        w=w,
        m_steam=c["m_steam"],
        T_gt=fill("T_gt", T_gt_fill),
        T_spray=fill("T_spray", T_spray_fill),
        T_dsh_in=tin,
        d6=d6,
    )


@dataclass
class Chunks:
    """A batch of ``c`` stretches of ``L`` ticks, padded at the end (``mask`` False there)."""

    index: NDArray[np.int64]  # (c, L) grid index of each entry (padding repeats the last)
    mask: NDArray[np.bool_]  # (c, L) real data
    x1: FloatArray
    x2: FloatArray | None
    w: FloatArray
    m_steam: FloatArray
    T_gt: FloatArray
    T_spray: FloatArray
    T_dsh_in: FloatArray | None
    d6: FloatArray
    hist_x2: FloatArray | None  # (H, c) measured x2 before each start (for the NARX)
    hist_w: FloatArray | None  # (H, c)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.index.shape[0]), int(self.index.shape[1]))


def cut(
    segments: list[tuple[int, int]], length: int | None, min_len: int = 2
) -> list[tuple[int, int]]:
    """Cut segments into pieces of at most ``length`` ticks (None: whole segments)."""
    out = []
    for a, b in segments:
        if length is None:
            out.append((a, b))
            continue
        for s in range(a, b, length):
            e = min(b, s + length)
            if e - s >= min_len:
                out.append((s, e))
    return out


def chunks(inp: Inputs, pieces: list[tuple[int, int]], history: int = 0) -> Chunks:
    """Gather pieces into a padded batch. ``history`` ticks of measured x2 and w before each
    start (within the data; the first value repeated where the data has none)."""
    L = max(b - a for a, b in pieces)
    idx = np.empty((len(pieces), L), dtype=np.int64)
    mask = np.zeros((len(pieces), L), dtype=bool)
    for i, (a, b) in enumerate(pieces):
        idx[i, : b - a] = np.arange(a, b)
        idx[i, b - a :] = b - 1
        mask[i, : b - a] = True

    def take(v: FloatArray | None) -> FloatArray | None:
        return None if v is None else v[idx]

    hist_x2 = hist_w = None
    if history > 0:
        starts = idx[:, 0]
        back = starts[None, :] - np.arange(1, history + 1)[:, None]  # (H, c)
        back = np.maximum(back, 0)
        x2src = inp.x2 if inp.x2 is not None else inp.x1
        hx = x2src[back]
        hw = inp.w[back]
        bad = ~(np.isfinite(hx) & np.isfinite(hw))
        # Use the history only up to the first missing tick looking back; repeat the start.
        bad = np.maximum.accumulate(bad, axis=0)
        hx = np.where(bad, x2src[starts][None, :], hx)
        hw = np.where(bad, inp.w[starts][None, :], hw)
        hist_x2, hist_w = hx, hw

    x2 = take(inp.x2)
    return Chunks(
        index=idx,
        mask=mask,
        x1=inp.x1[idx],
        x2=x2,
        w=inp.w[idx],
        m_steam=inp.m_steam[idx],
        T_gt=inp.T_gt[idx],
        T_spray=inp.T_spray[idx],
        T_dsh_in=take(inp.T_dsh_in),
        d6=inp.d6[idx],
        hist_x2=hist_x2,
        hist_w=hist_w,
    )


def substeps(p: PaperParams, m_max: float, w_max: float, period_s: float) -> int:
    """RK4 sub-steps per tick so that h * rate <= 0.5 at the largest flow."""
    d7 = m_max + w_max
    rate = max(abs(p.K3) * d7, abs(p.K2) * (d7 + 0.5 * abs(p.ua)), 1e-9)
    return max(1, math.ceil(period_s * rate / 0.5))


def x2_steady(
    p: PaperParams, w: FloatArray, m: FloatArray, T_gt: FloatArray, T_spray: FloatArray,
    T_dsh_in: FloatArray | None,
) -> FloatArray:
    """DSH equilibrium x2 = d4 - w (d4 - d5 + h_evap_c) / (d2 + w), vectorised."""
    d4 = p.d4_0 + p.g4 * (T_gt - p.T_gt0) if T_dsh_in is None else T_dsh_in
    out: FloatArray = d4 - w * (d4 - T_spray + p.h_evap_c) / (m + w)
    return out


def simulate_chunks(
    p: PaperParams, ch: Chunks, period_s: float, narx: NarxModel | None = None
) -> tuple[FloatArray, FloatArray]:
    """Free-run each chunk from its first measured state; returns x1, x2 of shape (c, L).

    x2 starts at the measured value, or at the DSH equilibrium when x2 is not measured.
    """
    c, L = ch.shape
    n_sub = substeps(p, float(np.nanmax(ch.m_steam)), float(np.nanmax(ch.w)), period_s)
    h = period_s / n_sub
    x1 = ch.x1[:, 0].copy()
    if ch.x2 is not None:
        x2 = ch.x2[:, 0].copy()
    else:
        x2 = x2_steady(
            p, ch.w[:, 0], ch.m_steam[:, 0], ch.T_gt[:, 0], ch.T_spray[:, 0],
            None if ch.T_dsh_in is None else ch.T_dsh_in[:, 0],
        )
    lags: NarxLags | None = None
    if narx is not None:
        H = narx.depth
        if ch.hist_x2 is not None and ch.hist_w is not None and ch.hist_x2.shape[0] >= H:
            lags = NarxLags(x2=ch.hist_x2[:H].copy(), w=ch.hist_w[:H].copy())
        else:
            lags = narx.initial_lags(x2, ch.w[:, 0])
    out1 = np.empty((c, L))
    out2 = np.empty((c, L))
    tin = ch.T_dsh_in
    for k in range(L):
        out1[:, k] = x1
        out2[:, k] = x2
        if k == L - 1:
            break
        d = LaggedDisturbances(
            T_gt=ch.T_gt[:, k],
            m_steam=ch.m_steam[:, k],
            T_spray=ch.T_spray[:, k],
            T_dsh_in=None if tin is None else tin[:, k],
            dT_dsh_in_dt=ch.d6[:, k],
            narx_lags=lags,
        )
        wk = ch.w[:, k]
        x2_prev = x2
        for _ in range(n_sub):
            x1, x2 = rk4_step(p, x1, x2, wk, 0.0, d, h, narx)
        if narx is not None and lags is not None:
            lags = narx.push(lags, x2_prev, wk)
    return out1, out2


def stack_params(ps: list[PaperParams]) -> Any:
    """A batch of parameter sets: every field an (m, 1) array, broadcasting over chunks."""
    return SimpleNamespace(
        **{f.name: np.array([float(getattr(p, f.name)) for p in ps])[:, None] for f in fields(
            PaperParams)}
    )


def linear_terms(p: Any, ch: Chunks, k: int) -> tuple[Any, Any, Any, Any, Any]:
    """a11, a12, a22, b1, b2 at tick k of the model written as ``dx/dt = A x + b``::

        dx1/dt = a11 x1 + a12 x2 + b1,  a11 = -K2 (d7 + ua/2),  a12 = K2 (d7 - ua/2),
                                          b1 = K2 (K1 d1 + ua t_ref - d3)
        dx2/dt = a22 x2 + b2,            a22 = -K3 d7,
                                          b2 = K3 (d7 d4 - w (d4 - d5 + h_evap_c) + m_in d6)

    (the equations of :func:`pipeline.plant.model.derivatives`, regrouped: for inputs held
    over a tick the model is linear in its state). ``p`` is a PaperParams or a batch from
    :func:`stack_params`; results broadcast to (c,) or (m, c).
    """
    w = ch.w[:, k]
    d2 = ch.m_steam[:, k]
    d7 = d2 + w
    Tg = ch.T_gt[:, k]
    d1 = p.d1_0 + p.g1 * (Tg - p.T_gt0)
    d4 = p.d4_0 + p.g4 * (Tg - p.T_gt0) if ch.T_dsh_in is None else ch.T_dsh_in[:, k]
    d5 = ch.T_spray[:, k]
    a11 = -p.K2 * (d7 + 0.5 * p.ua)
    a12 = p.K2 * (d7 - 0.5 * p.ua)
    a22 = -p.K3 * d7
    b1 = p.K2 * (p.K1 * d1 + p.ua * p.t_ref - p.d3)
    b2 = p.K3 * (d7 * d4 - w * (d4 - d5 + p.h_evap_c) + p.m_in * ch.d6[:, k])
    return a11, a12, a22, b1, b2


def rk4_linear(
    x1: Any, x2: Any, a11: Any, a12: Any, a22: Any, b1: Any, b2: Any, h: float
) -> tuple[Any, Any]:
    """One RK4 step of dx1 = a11 x1 + a12 x2 + b1, dx2 = a22 x2 + b2 (broadcasting): the
    arithmetic of :func:`pipeline.plant.model.rk4_step` on the linear form."""
    k1a = a11 * x1 + a12 * x2 + b1
    k1b = a22 * x2 + b2
    y1, y2 = x1 + 0.5 * h * k1a, x2 + 0.5 * h * k1b
    k2a = a11 * y1 + a12 * y2 + b1
    k2b = a22 * y2 + b2
    y1, y2 = x1 + 0.5 * h * k2a, x2 + 0.5 * h * k2b
    k3a = a11 * y1 + a12 * y2 + b1
    k3b = a22 * y2 + b2
    y1, y2 = x1 + h * k3a, x2 + h * k3b
    k4a = a11 * y1 + a12 * y2 + b1
    k4b = a22 * y2 + b2
    return (
        x1 + h / 6.0 * (k1a + 2 * k2a + 2 * k3a + k4a),
        x2 + h / 6.0 * (k1b + 2 * k2b + 2 * k3b + k4b),
    )


def linear_ok(narx: NarxModel | None) -> bool:
    """The fast path applies: no network, or one whose x2 inputs are all delayed (then its
    output is constant over a tick)."""
    return narx is None or 0 not in narx.x2_lags


def simulate_linear(
    p: Any, ch: Chunks, period_s: float, narx: NarxModel | None = None
) -> tuple[FloatArray, FloatArray]:
    """:func:`simulate_chunks` by the linear form (:func:`linear_terms`), several times
    faster; ``p`` may be a batch (:func:`stack_params`), then results are (m, c, L).
    The network, when given, is evaluated once per tick (needs :func:`linear_ok`)."""
    if not linear_ok(narx):
        raise ValueError("the linear path needs NARX x2 lags >= 1")
    c, L = ch.shape
    K2 = np.max(np.abs(np.asarray(p.K2)))
    K3 = np.max(np.abs(np.asarray(p.K3)))
    ua = np.max(np.abs(np.asarray(p.ua)))
    n_sub = substeps(PaperParams(K2=float(K2), K3=float(K3), ua=float(ua)),
                     float(np.nanmax(ch.m_steam)), float(np.nanmax(ch.w)), period_s)
    h = period_s / n_sub
    batch = np.ndim(p.K2) > 0
    shape = (np.shape(p.K2)[0], c) if batch else (c,)
    x1 = np.broadcast_to(ch.x1[:, 0], shape).copy()
    if ch.x2 is not None:
        x2 = np.broadcast_to(ch.x2[:, 0], shape).copy()
    else:
        d4 = (p.d4_0 + p.g4 * (ch.T_gt[:, 0] - p.T_gt0)) if ch.T_dsh_in is None else (
            ch.T_dsh_in[:, 0])
        w0 = ch.w[:, 0]
        x2 = np.broadcast_to(
            d4 - w0 * (d4 - ch.T_spray[:, 0] + p.h_evap_c) / (ch.m_steam[:, 0] + w0), shape
        ).copy()
    lags: NarxLags | None = None
    if narx is not None:
        H = narx.depth
        if ch.hist_x2 is not None and ch.hist_w is not None and ch.hist_x2.shape[0] >= H:
            lags = NarxLags(x2=np.broadcast_to(ch.hist_x2[:H], (H, *shape)).copy(),
                            w=np.broadcast_to(ch.hist_w[:H], (H, *shape)).copy())
        else:
            lags = narx.initial_lags(x2, np.broadcast_to(ch.w[:, 0], shape))
    out1 = np.empty((*shape, L))
    out2 = np.empty((*shape, L))
    for k in range(L):
        out1[..., k] = x1
        out2[..., k] = x2
        if k == L - 1:
            break
        a11, a12, a22, b1, b2 = linear_terms(p, ch, k)
        wk = ch.w[:, k]
        if narx is not None and lags is not None:
            b2 = b2 + narx.evaluate(narx.features(x2, wk, lags))
            lags = narx.push(lags, x2, np.broadcast_to(wk, shape))
        for _ in range(n_sub):
            x1, x2 = rk4_linear(x1, x2, a11, a12, a22, b1, b2, h)
    return out1, out2


def one_step(
    p: PaperParams,
    inp: Inputs,
    pieces: list[tuple[int, int]],
    narx: NarxModel | None = None,
    x2_state: FloatArray | None = None,
) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
    """One-tick-ahead predictions from the measured states at every tick of ``pieces`` that
    has a successor inside its piece. Returns (index k of the predicted tick k + 1, x1, x2).

    ``x2_state`` (n,) replaces x2 where it is not measured (e.g. a free-run estimate).
    """
    ks = np.concatenate([np.arange(a, b - 1) for a, b in pieces])
    x2src = inp.x2 if inp.x2 is not None else x2_state
    if x2src is None:
        raise ValueError("one_step needs x2: measured, or a state estimate")
    x1 = inp.x1[ks]
    x2 = x2src[ks]
    n_sub = substeps(p, float(np.nanmax(inp.m_steam[ks])), float(np.nanmax(inp.w[ks])),
                     inp.period_s)
    h = inp.period_s / n_sub
    lags = None
    if narx is not None:
        # Measured history, clamped at each piece's start.
        start_of = np.concatenate([np.full(b - 1 - a, a) for a, b in pieces])
        back = ks[None, :] - np.arange(1, narx.depth + 1)[:, None]
        back = np.maximum(back, start_of[None, :])
        lags = NarxLags(x2=x2src[back], w=inp.w[back])
    d = LaggedDisturbances(
        T_gt=inp.T_gt[ks],
        m_steam=inp.m_steam[ks],
        T_spray=inp.T_spray[ks],
        T_dsh_in=None if inp.T_dsh_in is None else inp.T_dsh_in[ks],
        dT_dsh_in_dt=inp.d6[ks],
        narx_lags=lags,
    )
    a1, a2 = x1, x2
    for _ in range(n_sub):
        a1, a2 = rk4_step(p, a1, a2, inp.w[ks], 0.0, d, h, narx)
    return ks + 1, a1, a2
