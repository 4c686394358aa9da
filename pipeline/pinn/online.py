"""Online PINN gain adaptation, one step per plant tick (the core of the ``gains`` service).

    state = initial_state(cfg, net)           # net: a pretrained GainNet (checkpoint) or None
    state, out = step(cfg, state, PinnInputs(t_ns, ...))
    out.message(seq) -> pipeline.messages.Gains;  out.events -> what to publish

Each tick: the inputs become one row of a sliding history of ``window_s`` seconds
(:mod:`pipeline.pinn.series`); the network gives the gains from the row's features, which are
low-passed (``gain_tau_s``) and published. Every ``adapt_every`` ticks one Adam step runs on
the loss of :mod:`pipeline.pinn.loss` over the valid rollout windows of the history (spaced
``window_stride_s``), with the gradient norm clipped to ``grad_clip`` and every parameter
projected to ``|theta| <= weight_bound`` after the step.

A tick with a missing, non-finite or implausible input is held (the last valid values enter
the history, marked invalid): the gains are held and no window containing it is learned
from; with no valid window, adaptation is frozen (``frozen``, a ``gains.frozen`` event on
entry and ``gains.resumed`` on exit). Reported every tick: the loss terms of the last step,
``weight_norm`` = |theta|_2, ``weight_max_abs`` = max |theta|, and the Lyapunov-style

    V = e^2 / 2 + |theta - theta0|^2 / 2,      e = T_sh_out - T_sp [degC]

with theta0 the parameters at the start. ``PinnState`` holds the torch module and optimiser
and is updated in place (and returned). Deterministic: same config, weights and inputs give
the same outputs (call ``torch.set_num_threads(1)`` in the service). The optimiser is
:class:`pipeline.pinn.adam.Adam` (torch's Adam, bit for bit, without importing
``torch._dynamo``, which ``torch.optim`` does: 1-3 s of the service's start-up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from pipeline.control.controller import ControlEvent
from pipeline.control.law import PiffGains
from pipeline.messages import Gains
from pipeline.pinn.adam import Adam, Stepper
from pipeline.pinn.config import PinnConfig
from pipeline.pinn.loss import LossParts, WindowBatch, loss, make_batch, valid_starts
from pipeline.pinn.network import GainNet, NumpyMirror, flat_parameters, project
from pipeline.pinn.series import COLUMNS, U, features, features_one, residual_one, water
from pipeline.plant.model import dsh_inlet

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PinnInputs:
    """One tick. ``None`` = missing or not usable (bad quality); see :meth:`row`."""

    t_ns: int  # tick time, UTC ns
    T_sh_out_c: float | None  # SH outlet temperature x1 [degC]
    T_dsh_out_c: float | None  # DSH outlet temperature x2 [degC]
    T_gt_c: float | None  # GT exhaust temperature [degC]
    m_steam_kg_s: float | None  # steam flow into the DSH [kg/s]
    u_kg_s: float | None  # spray demand applied to the plant on this tick [kg/s]
    leak_kg_s: float | None  # leak estimate [kg/s]
    T_sp_c: float | None = None  # setpoint [degC] (ignored when the config fixes one)
    T_dsh_in_c: float | None = None  # DSH inlet temperature [degC]; None = model relation
    T_spray_c: float | None = None  # spray water temperature [degC]; None = config default

    def row(self, cfg: PinnConfig) -> tuple[Array, str | None]:
        """The history row (``COLUMNS`` order) and why it is invalid (None when valid)."""
        sp = cfg.setpoint_c if cfg.setpoint_c is not None else self.T_sp_c
        checks = (
            ("T_sh_out", self.T_sh_out_c, 200.0, 800.0),
            ("T_dsh_out", self.T_dsh_out_c, 100.0, 800.0),
            ("T_gt", self.T_gt_c, 200.0, 900.0),
            ("m_steam", self.m_steam_kg_s, 1.0, 1000.0),
            ("u", self.u_kg_s, -0.5, cfg.u_max_kg_s + 0.5),
            ("leak", self.leak_kg_s, -0.5, 50.0),
            ("T_sp", sp, 200.0, 800.0),
        )
        for name, x, lo, hi in checks:
            if x is None or not math.isfinite(x) or not lo <= x <= hi:
                return np.full(len(COLUMNS), np.nan), f"{name} bad or missing"
        assert self.T_gt_c is not None
        t_in = self.T_dsh_in_c
        if t_in is None or not math.isfinite(t_in):
            t_in = float(dsh_inlet(cfg.params, self.T_gt_c))
        t_spray = self.T_spray_c
        if t_spray is None or not math.isfinite(t_spray):
            t_spray = cfg.T_spray_default_c
        row = np.array([
            self.T_sh_out_c, self.T_dsh_out_c,
            min(max(float(self.u_kg_s), 0.0), cfg.u_max_kg_s),  # type: ignore[arg-type]
            max(float(self.leak_kg_s), 0.0),  # type: ignore[arg-type]
            self.T_gt_c, self.m_steam_kg_s, t_in, t_spray, sp,
        ], dtype=np.float64)
        return row, None


class History:
    """The last ``L`` rows in order, without copying: every row is written twice into a
    buffer of 2L, so the window is always one contiguous slice."""

    def __init__(self, L: int) -> None:
        self.L = L
        self.values = np.zeros((2 * L, len(COLUMNS)))
        self.resid = np.zeros((2 * L, 2))
        self.valid = np.zeros(2 * L, dtype=bool)
        self.pos = 0
        self.n = 0

    def push(self, row: Array, resid: Array, valid: bool) -> None:
        for j in (self.pos, self.pos + self.L):
            self.values[j] = row
            self.resid[j] = resid
            self.valid[j] = valid
        self.pos = (self.pos + 1) % self.L
        self.n = min(self.n + 1, self.L)

    def window(self) -> tuple[Array, Array, NDArray[np.bool_]]:
        """(values (n, 9), resid (n, 2), valid (n,)) of the last n rows, oldest first."""
        a, b = self.pos + self.L - self.n, self.pos + self.L
        return self.values[a:b], self.resid[a:b], self.valid[a:b]

    def last(self, k: int) -> tuple[Array, NDArray[np.bool_]]:
        """The last ``k`` rows (fewer at the start) and their flags."""
        k = min(k, self.n)
        a, b = self.pos + self.L - k, self.pos + self.L
        return self.values[a:b], self.valid[a:b]


@dataclass(frozen=True)
class GainsOut:
    """The gain service's output of one tick: the Gains fields (less ``seq``) and more."""

    t_ns: int
    kp: float  # published (low-passed) gains
    ki: float
    kff: float
    loss: float | None  # last adaptation loss, None before the first step
    weight_norm: float  # |theta|_2
    weight_max_abs: float  # max |theta| (<= weight_bound)
    adapting: bool  # an adaptation step ran on this tick
    tracking_loss: float | None
    physics_loss: float | None
    lyapunov_v: float | None  # V = e^2/2 + |theta - theta0|^2/2; None on a bad tick
    frozen: bool  # inputs bad (gains held) or no valid window to learn from
    reason: str | None  # why frozen
    steps: int  # adaptation steps so far
    raw: PiffGains  # the network's gains of this tick before the low-pass
    events: tuple[ControlEvent, ...] = ()

    @property
    def gains(self) -> PiffGains:
        return PiffGains(kp=self.kp, ki=self.ki, kff=self.kff)

    def message(self, seq: int) -> Gains:
        return Gains(
            t_ns=self.t_ns, kp=self.kp, ki=self.ki, kff=self.kff, loss=self.loss,
            weight_norm=self.weight_norm, weight_max_abs=self.weight_max_abs,
            adapting=self.adapting, seq=seq, tracking_loss=self.tracking_loss,
            physics_loss=self.physics_loss, lyapunov_v=self.lyapunov_v, frozen=self.frozen,
            reason=self.reason, steps=self.steps,
        )


@dataclass
class PinnState:
    """Mutable: the network, its optimiser, the history and the published gains."""

    net: GainNet
    mirror: NumpyMirror  # numpy copy of net's forward pass, refreshed after each step
    opt: Stepper  # pipeline.pinn.adam.Adam (or a torch.optim.Optimizer)
    theta0: Tensor  # parameters at the start (flat)
    hist: History
    gains: Array  # published (low-passed) gains (3,)
    raw: Array  # last network gains (3,)
    t_ns: int | None = None  # last tick
    since: int = 0  # ticks since the last adaptation step
    steps: int = 0  # adaptation steps done
    last: tuple[float, float, float] | None = None  # (loss, tracking, physics) of the last step
    frozen: bool = False
    reason: str | None = None
    blocked: str | None = None  # why the last adaptation attempt found nothing to learn from
    weight_norm: float = 0.0
    weight_max_abs: float = 0.0
    drift2: float = 0.0  # |theta - theta0|^2


def initial_state(cfg: PinnConfig, net: GainNet | None = None) -> PinnState:
    """Fresh state around ``net`` (a new seeded network when None); theta0 = its weights."""
    net = net if net is not None else GainNet(cfg)
    project(net, cfg.weight_bound)
    opt = Adam(net.parameters(), lr=cfg.lr)
    theta = flat_parameters(net)
    g0 = np.array([cfg.kp0, cfg.ki0, cfg.kff0])
    return PinnState(
        net=net, mirror=NumpyMirror(net), opt=opt, theta0=theta.clone(),
        hist=History(cfg.window_ticks),
        gains=g0.copy(), raw=g0.copy(), weight_norm=float(theta.norm()),
        weight_max_abs=float(theta.abs().max()),
    )


def network_gains(cfg: PinnConfig, net: GainNet, values: Array, resid: Array,
                  idx: NDArray[np.int64]) -> Array:
    """The network's gains (len(idx), 3) at rows ``idx`` of a series (no gradient)."""
    with torch.no_grad():
        g = net(torch.from_numpy(features(cfg, values, resid, idx)))
    out: Array = g.numpy()
    return out


def adapt(cfg: PinnConfig, state: PinnState) -> LossParts | None:
    """One Adam step on the valid windows of the history; None when there is none."""
    values, resid, valid = state.hist.window()
    n = len(values)
    last = n - 1 - cfg.rollout_ticks
    cand = last - cfg.window_stride_ticks * np.arange(max(1, n // cfg.window_stride_ticks + 1))
    starts = valid_starts(cfg, valid, cand)
    if len(starts) == 0:
        return None
    batch = make_batch(cfg, values, resid, water(cfg, values), starts)
    return adam_step(cfg, state.net, state.opt, batch)


def adam_step(cfg: PinnConfig, net: GainNet, opt: Stepper, batch: WindowBatch,
              grad_clip: float | None = None) -> LossParts:
    """One optimiser step on ``batch``: loss, backward, gradient-norm clip, step, then the
    projection |theta| <= weight_bound. Returns the loss before the step."""
    opt.zero_grad(set_to_none=True)
    parts = loss(cfg, net, batch)
    parts.total.backward()  # type: ignore[no-untyped-call]
    clip = cfg.grad_clip if grad_clip is None else grad_clip
    torch.nn.utils.clip_grad_norm_(net.parameters(), clip, foreach=True)
    opt.step()
    project(net, cfg.weight_bound)
    return parts


def step(cfg: PinnConfig, state: PinnState, inp: PinnInputs) -> tuple[PinnState, GainsOut]:
    """One tick (module docstring). ``state`` is updated in place and returned."""
    events: list[ControlEvent] = []
    dt_s = cfg.period_s if state.t_ns is None else (inp.t_ns - state.t_ns) / 1e9
    row, reason = inp.row(cfg)
    if reason is None and dt_s <= 0.0:
        reason = f"tick out of order ({dt_s:g} s after the previous)"
    h = state.hist
    ok = reason is None
    if not ok:  # (a valid row is finite: every input was checked)
        prev, _ = h.last(1)
        row = prev[-1].copy() if len(prev) else row
        if not np.all(np.isfinite(row)):  # nothing valid yet to hold
            row = np.zeros(len(COLUMNS))
    # Residual of the new row against the previous one (its water from D ticks before).
    rows, flags = h.last(cfg.spray_delay_ticks + 1)
    r = (0.0, 0.0)
    if len(rows) and ok and bool(flags[-1]):
        r = residual_one(cfg, rows[-1], row, float(rows[0, U]))
    h.push(row, np.array(r), ok)
    if ok:
        values, resid, _ = h.window()
        raw = state.mirror(features_one(cfg, values, resid))
        state.raw = raw
        a = 1.0 if cfg.gain_tau_s <= dt_s else dt_s / cfg.gain_tau_s
        state.gains = state.gains + a * (raw - state.gains)
        state.t_ns = inp.t_ns
    elif dt_s > 0.0:
        state.t_ns = inp.t_ns

    adapting = False
    state.since += 1
    if cfg.adapt_every > 0 and state.since >= cfg.adapt_every and ok:
        state.since = 0
        parts = adapt(cfg, state)
        if parts is None:
            # Sticky until a step succeeds; not frozen while the history is still filling.
            blocked = h.n >= cfg.min_window_ticks
            state.blocked = "no valid window to learn from" if blocked else None
        else:
            state.blocked = None
            adapting = True
            state.steps += 1
            state.last = (parts.total.item(), parts.tracking.item(), parts.physics.item())
            state.mirror = NumpyMirror(state.net)
            theta = flat_parameters(state.net)
            state.weight_norm = float(theta.norm())
            state.weight_max_abs = float(theta.abs().max())
            state.drift2 = float(((theta - state.theta0) ** 2).sum())
    if reason is None:
        reason = state.blocked
    frozen = reason is not None
    if frozen and not state.frozen:
        events.append(ControlEvent("gains.frozen", "warning", f"adaptation held: {reason}",
                                   {"reason": reason}))
    elif not frozen and state.frozen:
        events.append(ControlEvent("gains.resumed", "info",
                                   f"adaptation resumed after: {state.reason}",
                                   {"after": state.reason}))
    state.frozen, state.reason = frozen, reason
    V = None
    if ok:
        e = float(row[0] - row[8])
        V = 0.5 * e * e + 0.5 * state.drift2
    g = state.gains
    last = state.last
    return state, GainsOut(
        t_ns=inp.t_ns,
        kp=float(g[0]),
        ki=float(g[1]),
        kff=float(g[2]),
        loss=last[0] if last else None,
        weight_norm=state.weight_norm,
        weight_max_abs=state.weight_max_abs,
        adapting=adapting,
        tracking_loss=last[1] if last else None,
        physics_loss=last[2] if last else None,
        lyapunov_v=V,
        frozen=frozen,
        reason=reason,
        steps=state.steps,
        raw=PiffGains(kp=float(state.raw[0]), ki=float(state.raw[1]), kff=float(state.raw[2])),
        events=tuple(events),
    )
