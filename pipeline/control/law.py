"""The paper's PI + feedforward spray law, one tick at a time (DESIGN section 5).

With the control error ``e = T_sh_out - setpoint`` (degC; positive = too hot, so more spray)
and ``dT_gt = T_gt - T_gt0`` (degC)::

    e_n = e - (1 - r) clip(e, -g, g)              gap action: the error the PI acts on has
                                                 slope r inside the gap |e| <= g (0 <= r <= 1)
                                                 and 1 outside it, continuous; g = 0 (the
                                                 paper, the default) is e_n = e
    p  = Kp e_n                                  proportional term, kg/s
    ff = Kff dT_gt                              feedforward term, kg/s
    v  = p + i + ff - f_hat                     unsaturated demand, kg/s (f_hat: leak compensation)
    u* = 0                       if e <= -cutoff     (the paper's rule, cutoff = 0: no spray when
                                                      the steam is not too hot)
         clip(v, 0, u_max)       otherwise           (spray only cools; valve range)
    u  = clip(u*, u_prev - r dt, u_prev + r dt)      rate limit r (kg/s per s)
    i <- i + Ki e_n dt + a (u_ref - v),  a = min(dt / Tt, 1)
                                                     back-calculation anti-windup: the integral
                                                     term is pulled toward the value that makes
                                                     v equal the applied output u_ref
    i <- min(i, f_hat - ff_ref)  if shut_hold, u_ref <= 0 and e < 0
                                                     shut and too cold: the integral holds no
                                                     more than zero demand at the setpoint,
                                                     less the feedforward's rise ff - ff_ref

Gap action (Shinskey's "gap" controller) keeps measurement noise, which lives inside a band
a few sigma wide around the setpoint, from moving the valve through the proportional term
at full gain every tick, while an error outside the band (a load ramp, a leak) meets the
full Kp. The integral acts on the same e_n: inside the gap the whole PI is scaled by r
(the same phase, a slower loop), where a P cut alone would leave an integral-dominated loop
that cycles inside the gap; e_n is odd and strictly increasing, so the integral settles
only at e = 0 (no offset).

Shut hold (``shut_hold``): with the valve shut and the outlet below setpoint, plain
back-calculation leaves ``i = -p - ff + f_hat``, a memory of ``-Kp e``: as the outlet warms
back the demand rises by Kp times the recovered error and the valve opens while the steam
is still too cold (spray that can only cool it further). Spray only cools, so the DCS
cascade sits its slave integrator on the limit there (:mod:`pipeline.plant.dcs`); here the
integral is held at most at the value that makes the demand zero at the setpoint with the
feedforward at ``ff_ref`` (the caller's slow reference of it; None = this tick's ff): the
valve opens when the outlet reaches the setpoint, or earlier by the feedforward's rise
above its reference (a load ramp coming, which will heat the outlet).

Output characterizer (``char``, :class:`Characterizer`): the loop gain is proportional to
the installed valve's slope. With a characterizer the terms, the limit and the
back-calculation act on the level ``c(u)`` (the valve's flow, over the slope the gains
take, where the valve is steeper than that; the demand elsewhere), ``u* = c^-1(...)``, and
the rate limit acts on the demand; without one, ``c(u) = u``.

The integral is stored as a term in kg/s (``i = Ki int(e)``), not as ``int(e)``, so a change of
Ki by the PINN moves only the future slope of the term, never its present value (no bump).
``u_ref`` is the output actually applied: our own ``u`` when we drive the valve, the DCS's
output when we only shadow it (see :mod:`pipeline.control.controller`).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class LawLimits:
    """Limits and anti-windup of the law. Units in the comments."""

    u_max_kg_s: float = 10.0  # upper spray limit [kg/s]; the lower limit is 0 (spray only cools)
    rate_kg_s2: float = 0.5  # output rate limit |du/dt| [kg/s per s]; math.inf = none
    tt_s: float = 10.0  # back-calculation tracking time constant Tt [s]; > 0; <= dt resets fully
    cutoff_c: float = 0.0  # u = 0 when e <= -cutoff_c [degC]; 0 = the paper; math.inf = never
    gap_c: float = 0.0  # half-width g of the proportional gap [degC]; 0 = none (the paper)
    gap_gain: float = 1.0  # r: the fraction of Kp inside the gap [-], in [0, 1]
    shut_hold: bool = False  # shut and too cold: i <= f_hat - ff (module docstring)

    def __post_init__(self) -> None:
        if not self.u_max_kg_s > 0:
            raise ValueError("u_max_kg_s must be > 0")
        if not self.rate_kg_s2 > 0:
            raise ValueError("rate_kg_s2 must be > 0 (math.inf for no rate limit)")
        if not self.tt_s > 0:
            raise ValueError("tt_s must be > 0")
        if not self.cutoff_c >= 0:
            raise ValueError("cutoff_c must be >= 0 (math.inf to disable the cut-off)")
        if not (math.isfinite(self.gap_c) and self.gap_c >= 0):
            raise ValueError("gap_c must be finite and >= 0")
        if not 0.0 <= self.gap_gain <= 1.0:
            raise ValueError("gap_gain must be in [0, 1]")


@dataclass(frozen=True)
class Characterizer:
    """The output characterizer of the law: the demand the PI + FF terms are in (level
    ``c``) -> the plant's valve demand ``u``, piecewise linear and strictly increasing.

    The loop gain from the demand to the outlet is proportional to the installed valve's
    slope ``s(u) = dflow/du``; the gains (the PINN's, the fixed ones) were made for a valve
    of slope ``slope_ref``. Where the plant's identified curve is steeper, the law's terms
    act on ``c(u)`` with ``dc/du = s(u) / slope_ref`` (the valve's flow in the units the
    gains were made for), so a steep valve (a quick-opening one near its seat, an
    equal-percentage one near full travel) does not multiply the loop gain; where it is as
    steep or flatter, ``dc/du = 1`` (the demand as today: the loop is as fast or slower,
    never amplified: a flat part of a curve identified from a narrow band is not trusted to
    raise the demand's moves). ``dc/du`` is at most ``max_gain``. ``c(0) = 0``: a shut valve
    is zero in both, so the shut hold and the cut-off are unchanged.
    """

    demand: tuple[float, ...]  # breakpoints u_k [kg/s of demand], from 0 to u_max, increasing
    level: tuple[float, ...]  # c(u_k) [kg/s], c(0) = 0, strictly increasing

    @classmethod
    def of_curve(cls, demand: Sequence[float], flow: Sequence[float], u_max_kg_s: float,
                 slope_ref: float = 1.0, max_gain: float = 10.0) -> Characterizer:
        """From an installed valve curve (demand breakpoints, flow at them; linear beyond
        them, as :class:`pipeline.plant.valve.ValveCurve`) over ``[0, u_max_kg_s]``."""
        d = [float(x) for x in demand]
        q = [float(x) for x in flow]
        if len(d) < 2 or len(d) != len(q) or any(b <= a for a, b in itertools.pairwise(d)):
            raise ValueError("valve curve needs two or more increasing demand breakpoints")
        if not (slope_ref > 0 and max_gain >= 1 and u_max_kg_s > 0):
            raise ValueError("slope_ref must be > 0, max_gain >= 1, u_max_kg_s > 0")

        def flow_at(u: float) -> float:
            j = min(max(bisect.bisect_right(d, u) - 1, 0), len(d) - 2)
            return q[j] + (q[j + 1] - q[j]) / (d[j + 1] - d[j]) * (u - d[j])

        pts = sorted({0.0, u_max_kg_s, *(x for x in d if 0.0 < x < u_max_kg_s)})
        level = [0.0]
        for a, b in itertools.pairwise(pts):
            s = (flow_at(b) - flow_at(a)) / (b - a) / slope_ref
            level.append(level[-1] + (b - a) * min(max(s, 1.0), max_gain))
        return cls(tuple(pts), tuple(level))

    def level_of(self, u: float) -> float:
        """c(u) [kg/s]; linear beyond the breakpoints."""
        d, c = self.demand, self.level
        j = min(max(bisect.bisect_right(d, u) - 1, 0), len(d) - 2)
        return c[j] + (c[j + 1] - c[j]) / (d[j + 1] - d[j]) * (u - d[j])

    def demand_of(self, level: float) -> float:
        """u with c(u) = ``level`` [kg/s] (the inverse of :meth:`level_of`)."""
        d, c = self.demand, self.level
        j = min(max(bisect.bisect_right(c, level) - 1, 0), len(c) - 2)
        return d[j] + (d[j + 1] - d[j]) / (c[j + 1] - c[j]) * (level - c[j])

    @property
    def is_identity(self) -> bool:
        """c(u) = u everywhere (no part of the curve steeper than ``slope_ref``)."""
        return all(abs(c - u) <= 1e-12 for u, c in zip(self.demand, self.level, strict=True))


@dataclass(frozen=True)
class PiffGains:
    """Gains of the PI + feedforward law."""

    kp: float  # proportional gain [(kg/s)/degC]
    ki: float  # integral gain [(kg/s)/(degC s)]
    kff: float  # feedforward gain on T_gt - T_gt0 [(kg/s)/degC]

    def is_finite(self) -> bool:
        return math.isfinite(self.kp) and math.isfinite(self.ki) and math.isfinite(self.kff)


@dataclass(frozen=True)
class LawState:
    """Memory of the law between ticks."""

    i_kg_s: float = 0.0  # integral term Ki int(e) [kg/s]
    u_kg_s: float = 0.0  # last output [kg/s] (rate-limit memory)


@dataclass(frozen=True)
class LawOut:
    """Terms and flags of one tick."""

    u_kg_s: float  # output after cut-off, saturation and rate limit [kg/s]
    p_kg_s: float  # proportional term [kg/s]
    i_kg_s: float  # integral term used on this tick (before its update) [kg/s]
    ff_kg_s: float  # feedforward term [kg/s]
    leak_comp_kg_s: float  # leak subtracted from the demand [kg/s]
    v_kg_s: float  # unsaturated demand p + i + ff - leak [kg/s]
    saturated: bool  # v was outside [0, u_max] and clipped (cut-off excluded)
    gated: bool  # the paper's cut-off forced u* = 0 (e <= -cutoff)
    rate_limited: bool  # the rate limit changed the output


def clip(x: float, lo: float, hi: float) -> float:
    """min(max(x, lo), hi)."""
    return lo if x < lo else hi if x > hi else x


def gap_error(e_c: float, lim: LawLimits | None = None) -> float:
    """The error the PI acts on, e_n = e - (1 - r) clip(e, -g, g) [degC]; e without a gap."""
    if lim is None or lim.gap_c <= 0.0 or lim.gap_gain >= 1.0:
        return e_c
    return e_c - (1.0 - lim.gap_gain) * clip(e_c, -lim.gap_c, lim.gap_c)


def p_term(kp: float, e_c: float, lim: LawLimits | None = None) -> float:
    """The proportional term Kp e_n [kg/s] (:func:`gap_error`); Kp e without a gap."""
    return kp * gap_error(e_c, lim)


def demand(gains: PiffGains, e_c: float, dgt_c: float, i_kg_s: float, leak_kg_s: float,
           lim: LawLimits | None = None) -> float:
    """Unsaturated demand v = p(e) + i + Kff dT_gt - f_hat [kg/s]."""
    return p_term(gains.kp, e_c, lim) + i_kg_s + gains.kff * dgt_c - leak_kg_s


def bumpless_integral(
    gains: PiffGains, e_c: float, dgt_c: float, leak_kg_s: float, u_kg_s: float,
    lim: LawLimits | None = None,
) -> float:
    """The integral term that makes the demand equal ``u_kg_s`` now:
    i = u + f_hat - p(e) - Kff dT_gt [kg/s]. Used to start or switch without a bump."""
    return u_kg_s + leak_kg_s - p_term(gains.kp, e_c, lim) - gains.kff * dgt_c


def law_step(
    lim: LawLimits,
    gains: PiffGains,
    state: LawState,
    e_c: float,
    dgt_c: float,
    leak_kg_s: float,
    dt_s: float,
    u_ref_kg_s: float | None = None,
    track_tau_s: float | None = None,
    ff_ref_kg_s: float | None = None,
    char: Characterizer | None = None,
) -> tuple[LawState, LawOut]:
    """One tick of the law (module docstring).

    e_c: control error T_sh_out - setpoint [degC]. dgt_c: T_gt - T_gt0 [degC].
    leak_kg_s: leak compensation f_hat subtracted from the demand [kg/s] (0 for none).
    dt_s: time since the previous tick [s], > 0.
    u_ref_kg_s: the output actually applied to the valve, toward which the integral is
    back-calculated; None = our own output ``u`` (we drive the valve).
    track_tau_s: tracking time constant used with ``u_ref_kg_s`` [s]; None = ``lim.tt_s``;
    0 = exact tracking (at the same error, the next demand is ``u_ref`` plus one integral
    increment Ki e dt).
    ff_ref_kg_s: the shut hold's feedforward reference [kg/s]; None = this tick's ff.
    char: the output characterizer (:class:`Characterizer`): the terms, the limit and the
    back-calculation act on its level c(u), the rate limit on the demand u; None = c(u) = u.
    """
    e_n = gap_error(e_c, lim)
    p = gains.kp * e_n
    ff = gains.kff * dgt_c
    i = state.i_kg_s
    v = p + i + ff - leak_kg_s
    gated = e_c <= -lim.cutoff_c
    top = lim.u_max_kg_s if char is None else char.level_of(lim.u_max_kg_s)
    saturated = not gated and (v < 0.0 or v > top)
    target = 0.0 if gated else clip(v, 0.0, top)
    if char is not None and target > 0.0:
        target = min(char.demand_of(target), lim.u_max_kg_s)
    step_max = lim.rate_kg_s2 * dt_s
    u = clip(target, state.u_kg_s - step_max, state.u_kg_s + step_max)
    rate_limited = u != target
    if u_ref_kg_s is None:
        ref, tau = u, lim.tt_s
    else:
        ref, tau = u_ref_kg_s, lim.tt_s if track_tau_s is None else track_tau_s
    if char is not None:
        ref = char.level_of(ref)
    a = 1.0 if tau <= dt_s else dt_s / tau
    i_next = i + gains.ki * e_n * dt_s + a * (ref - v)
    if lim.shut_hold and ref <= 0.0 and e_c < 0.0:
        i_next = min(i_next, leak_kg_s - (ff if ff_ref_kg_s is None else ff_ref_kg_s))
    out = LawOut(
        u_kg_s=u,
        p_kg_s=p,
        i_kg_s=i,
        ff_kg_s=ff,
        leak_comp_kg_s=leak_kg_s,
        v_kg_s=v,
        saturated=saturated,
        gated=gated,
        rate_limited=rate_limited,
    )
    return LawState(i_kg_s=i_next, u_kg_s=u), out
