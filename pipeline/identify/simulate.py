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
    """A batch of parameter sets: every field an (m, 1, 1) array, broadcasting over
    (chunks, ticks)."""
    return SimpleNamespace(
        **{f.name: np.array([float(getattr(p, f.name)) for p in ps])[:, None, None]
           for f in fields(PaperParams)}
    )


def linear_terms(p: Any, ch: Chunks) -> tuple[Any, Any, Any, Any, Any]:
    """a11, a12, a22, b1, b2 of the model written as ``dx/dt = A x + b`` for every tick::

        dx1/dt = a11 x1 + a12 x2 + b1,  a11 = -K2 (d7 + ua/2),  a12 = K2 (d7 - ua/2),
                                          b1 = K2 (K1 d1 + ua t_ref - d3)
        dx2/dt = a22 x2 + b2,            a22 = -K3 d7,
                                          b2 = K3 (d7 d4 - w (d4 - d5 + h_evap_c) + m_in d6)

    (the equations of :func:`pipeline.plant.model.derivatives`, regrouped: with the inputs
    held over a tick the model is linear in its state). ``p`` is a PaperParams or a batch
    from :func:`stack_params`; results are (c, L) or (m, c, L).
    """
    w = ch.w
    d7 = ch.m_steam + w
    dT = ch.T_gt - p.T_gt0
    d1 = p.d1_0 + p.g1 * dT
    d4 = p.d4_0 + p.g4 * dT if ch.T_dsh_in is None else ch.T_dsh_in
    a11 = -p.K2 * (d7 + 0.5 * p.ua)
    a12 = p.K2 * (d7 - 0.5 * p.ua)
    a22 = -p.K3 * d7
    b1 = p.K2 * (p.K1 * d1 + p.ua * p.t_ref - p.d3)
    b2 = p.K3 * (d7 * d4 - w * (d4 - ch.T_spray + p.h_evap_c) + p.m_in * ch.d6)
    return a11, a12, a22, b1, b2


@dataclass
class TickMaps:
    """The exact effect of one tick of RK4 on the linear form (arrays (c, L) or (m, c, L))::

        x1' = P11 x1 + P12 x2 + r1 + g1 y
        x2' =          P22 x2 + r2 + g2 y

    ``y`` is an extra dx2 term held over the tick (the NARX output). For one RK4 step of
    length h, with Z = h A: ``P = I + Z + Z^2/2 + Z^3/6 + Z^4/24`` and ``r = h Q b``,
    ``Q = I + Z/2 + Z^2/6 + Z^3/24`` (RK4 on a linear system is exactly this polynomial);
    ``n`` sub-steps compose the map ``n`` times.
    """

    P11: FloatArray
    P12: FloatArray
    P22: FloatArray
    r1: FloatArray
    r2: FloatArray
    g1: FloatArray
    g2: FloatArray


def tick_maps(p: Any, ch: Chunks, period_s: float) -> TickMaps:
    """:class:`TickMaps` of every tick (RK4 sub-steps as :func:`substeps` chooses)."""
    K2 = float(np.max(np.abs(np.asarray(p.K2))))
    K3 = float(np.max(np.abs(np.asarray(p.K3))))
    ua = float(np.max(np.abs(np.asarray(p.ua))))
    n = substeps(PaperParams(K2=K2, K3=K3, ua=ua), float(np.nanmax(ch.m_steam)),
                 float(np.nanmax(ch.w)), period_s)
    h = period_s / n
    a11, a12, a22, b1, b2 = linear_terms(p, ch)
    za, zc, zd = h * a11, h * a12, h * a22
    za2, zd2, zad = za * za, zd * zd, za * zd
    s1 = za + zd  # sums of a^i d^j for the off-diagonal of Z^n
    s2 = za2 + zad + zd2
    s3 = za2 * za + za2 * zd + za * zd2 + zd2 * zd
    P11 = 1 + za + za2 / 2 + za2 * za / 6 + za2 * za2 / 24
    P22 = 1 + zd + zd2 / 2 + zd2 * zd / 6 + zd2 * zd2 / 24
    P12 = zc * (1 + s1 / 2 + s2 / 6 + s3 / 24)
    Q11 = 1 + za / 2 + za2 / 6 + za2 * za / 24
    Q22 = 1 + zd / 2 + zd2 / 6 + zd2 * zd / 24
    Q12 = zc * (0.5 + s1 / 6 + s2 / 24)
    # one sub-step: x' = P x + h Q (b + e2 y)
    r1 = h * (Q11 * b1 + Q12 * b2)
    r2 = h * (Q22 * b2)
    g1 = h * Q12 + 0 * za
    g2 = h * Q22 + 0 * za
    if n > 1:
        # compose: after j sub-steps (M, s, g) -> (P M, P s + r, P g + gq)
        M11, M12, M22, R1, R2, G1, G2 = P11, P12, P22, r1, r2, g1, g2
        for _ in range(n - 1):
            M11, M12, M22 = P11 * M11, P11 * M12 + P12 * M22, P22 * M22
            R1, R2 = P11 * R1 + P12 * R2 + r1, P22 * R2 + r2
            G1, G2 = P11 * G1 + P12 * G2 + g1, P22 * G2 + g2
        P11, P12, P22, r1, r2, g1, g2 = M11, M12, M22, R1, R2, G1, G2
    return TickMaps(P11, P12, P22, r1, r2, g1, g2)


def linear_ok(narx: NarxModel | None) -> bool:
    """The fast path applies: no network, or one whose x2 inputs are all delayed (then its
    output is constant over a tick)."""
    return narx is None or 0 not in narx.x2_lags


def x2_start(p: Any, ch: Chunks) -> Any:
    """Initial x2 of each chunk, (c,) or (m, c) for a batch: measured, or the DSH
    equilibrium ``d4 - w (d4 - d5 + h_evap_c) / (d2 + w)`` when not measured."""
    if ch.x2 is not None:
        return ch.x2[:, 0]
    Tg = ch.T_gt[:, :1]  # (c, 1): broadcasts like a tick column against (m, 1, 1) batches
    d4 = (p.d4_0 + p.g4 * (Tg - p.T_gt0)) if ch.T_dsh_in is None else ch.T_dsh_in[:, :1]
    w0 = ch.w[:, :1]
    x2 = d4 - w0 * (d4 - ch.T_spray[:, :1] + p.h_evap_c) / (ch.m_steam[:, :1] + w0)
    return x2[..., 0]


class NarxEval:
    """The network of a :class:`NarxModel` evaluated on a ring buffer of its inputs for a
    batch of c trajectories (the inner loop of the simulations)."""

    def __init__(self, net: NarxModel, ch: Chunks, x2_0: FloatArray) -> None:
        self.net = net
        c = ch.shape[0]
        H = net.depth
        self.H = H
        if ch.hist_x2 is not None and ch.hist_w is not None and ch.hist_x2.shape[0] >= H:
            self.hx = ch.hist_x2[:H].copy()
            self.hw = ch.hist_w[:H].copy()
        else:
            self.hx = np.broadcast_to(x2_0, (H, c)).copy()
            self.hw = np.broadcast_to(ch.w[:, 0], (H, c)).copy()
        self.head = 0  # row (head + j) % H holds the value j + 1 ticks ago
        self.nx = len(net.x2_lags)
        self.z = np.empty((net.n_inputs, c))
        self.mean = net.mean[:, None]
        self.scale = net.scale[:, None]
        self.lo = None if net.lo is None else net.lo[:, None]
        self.hi = None if net.hi is None else net.hi[:, None]
        self.inside: NDArray[np.bool_] | None = None  # z strictly inside [lo, hi]

    def inputs(self, wk: FloatArray) -> FloatArray:
        """Scaled inputs s (n_in, c) at this tick."""
        H, head, z = self.H, self.head, self.z
        for i, lag in enumerate(self.net.x2_lags):
            z[i] = self.hx[(head + lag - 1) % H]
        for i, lag in enumerate(self.net.w_lags):
            z[self.nx + i] = wk if lag == 0 else self.hw[(head + lag - 1) % H]
        if self.lo is not None and self.hi is not None:
            self.inside = (z > self.lo) & (z < self.hi)
            out: FloatArray = (np.clip(z, self.lo, self.hi) - self.mean) / self.scale
            return out
        self.inside = None
        out = (z - self.mean) / self.scale
        return out

    def push(self, x2: FloatArray, wk: FloatArray) -> None:
        """The tick just simulated started at x2 with water wk."""
        self.head = (self.head - 1) % self.H
        self.hx[self.head] = x2
        self.hw[self.head] = wk


def simulate_linear(
    p: Any, ch: Chunks, period_s: float, narx: NarxModel | None = None
) -> tuple[FloatArray, FloatArray]:
    """:func:`simulate_chunks` through :class:`TickMaps`: the same RK4 arithmetic regrouped,
    several times faster. ``p`` may be a batch (:func:`stack_params`, then results are
    (m, c, L), no network). The network, when given, is evaluated once per tick (its x2
    lags >= 1, :func:`linear_ok`)."""
    if not linear_ok(narx):
        raise ValueError("the linear path needs NARX x2 lags >= 1")
    c, L = ch.shape
    mp = tick_maps(p, ch, period_s)
    batch = np.ndim(p.K2) > 0
    if batch and narx is not None:
        raise ValueError("a parameter batch cannot carry a network")
    shape = (int(np.shape(p.K2)[0]), c) if batch else (c,)
    x1 = np.broadcast_to(ch.x1[:, 0], shape).copy()
    x2 = np.broadcast_to(x2_start(p, ch), shape).copy()
    out1 = np.empty((*shape, L))
    out2 = np.empty((*shape, L))
    ev = NarxEval(narx, ch, x2) if narx is not None else None
    if narx is not None:
        W1, b1, W2 = narx.W1, narx.b1[:, None], narx.W2
        b2, osc = narx.b2, narx.out_scale
    for k in range(L):
        out1[..., k] = x1
        out2[..., k] = x2
        if k == L - 1:
            break
        n1 = mp.P11[..., k] * x1 + mp.P12[..., k] * x2 + mp.r1[..., k]
        n2 = mp.P22[..., k] * x2 + mp.r2[..., k]
        if ev is not None:
            wk = ch.w[:, k]
            y = osc * (W2 @ np.tanh(W1 @ ev.inputs(wk) + b1) + b2)
            n1 = n1 + mp.g1[..., k] * y
            n2 = n2 + mp.g2[..., k] * y
            ev.push(x2, wk)
        x1, x2 = n1, n2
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
