"""Valve travel from measurement noise against the loop's response to a real disturbance.

The proportional gap (:mod:`pipeline.control.law`) must cut the valve travel that
measurement noise causes by about the gap's gain ratio r, derived below from the filter
and the noise, while a disturbance step outside the gap still meets the full Kp (its peak
no worse than a linear P's by more than the gap's worth, (1 - r) g) and is rejected
without offset (integral action on the whole error). The shut hold keeps the valve shut
while the outlet is below setpoint and warming back (spray could only cool it more).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pipeline.control import ControllerConfig, ControllerInputs, initial_state, step
from pipeline.control.law import LawLimits, LawState, PiffGains, law_step, p_term
from pipeline.plant.hifi import HifiParams, HifiPlant

S = 1_000_000_000
SP = 517.0
SIGMA = 0.2  # T_sh_out noise [degC]: the random plants' worst, 0.15 x 1.4
CFG = ControllerConfig(controller="ff", kp=0.45, ki=0.006, kff=0.12, rate_kg_s2=math.inf)


def test_p_term_gap_is_continuous_with_reduced_slope_inside() -> None:
    lim = LawLimits(gap_c=0.5, gap_gain=0.25)
    kp = 0.8
    for e in (-0.5, 0.5):  # continuous at the edges
        assert p_term(kp, e - 1e-9, lim) == pytest.approx(p_term(kp, e + 1e-9, lim), abs=1e-8)
    assert p_term(kp, 0.4, lim) - p_term(kp, 0.2, lim) == pytest.approx(0.25 * kp * 0.2)
    assert p_term(kp, 3.0, lim) - p_term(kp, 2.0, lim) == pytest.approx(kp * 1.0)  # full Kp
    assert p_term(kp, -2.0, lim) == -p_term(kp, 2.0, lim)  # odd
    assert p_term(kp, 1.3, LawLimits()) == kp * 1.3  # no gap: the paper's Kp e
    with pytest.raises(ValueError):
        LawLimits(gap_gain=1.5)


def _noise_travel(cfg: ControllerConfig, n: int = 7200) -> float:
    rng = np.random.default_rng(7)
    s = initial_state(cfg)
    u = []
    for k in range(n):
        T = SP + SIGMA * float(rng.standard_normal())
        s, out = step(cfg, s, ControllerInputs(t_ns=k * S, T_sh_out_c=T, T_sp_c=SP,
                                               T_gt_c=600.0, u_dcs_kg_s=3.0, mode="active"))
        u.append(out.u_kg_s)
    return float(np.abs(np.diff(u)).sum())


def test_noise_only_travel_is_bounded_by_the_gap_gain() -> None:
    # Noise on T_sh_out only, valve mid-range. Through the pv filter (a = 1 - exp(-dt/tau))
    # white noise has sigma_f = sigma sqrt(a / (2 - a)) and tick differences of standard
    # deviation a sqrt(2 / (2 - a)) sigma (mean |.|: that times sqrt(2/pi)). Inside the gap
    # (g = 0.5 degC is > 6 sigma_f here) the PI acts on r e_f: the P term moves r Kp times
    # that per tick, the integral r Ki |e_f| dt at most.
    n = 7200
    r = CFG.gap_gain
    a = -math.expm1(-1.0 / CFG.pv_tau_s)
    sig_f = SIGMA * math.sqrt(a / (2 - a))
    d_p = CFG.kp * math.sqrt(2 / math.pi) * a * math.sqrt(2 / (2 - a)) * SIGMA
    d_i = CFG.ki * math.sqrt(2 / math.pi) * sig_f
    assert CFG.gap_c > 5 * sig_f
    gap = _noise_travel(CFG, n)
    linear = _noise_travel(replace(CFG, gap_c=0.0), n)
    assert gap <= 1.1 * n * r * (d_p + d_i)
    # The linear P moves Kp d_e per tick: the gap keeps about r of it.
    assert linear >= 0.9 * n * (d_p - d_i)
    assert gap / linear <= 1.1 * r * (d_p + d_i) / (d_p - d_i)


def _leak_step(cfg: ControllerConfig) -> tuple[float, np.ndarray, np.ndarray]:
    """Noise-free high-fidelity plant at 2.5 kg/s; a 0.5 kg/s leak at 600 s (spray the
    valve does not meter: the outlet cools and the loop must close the valve by about it).
    Returns the peak |e| and the error and command series."""
    plant = HifiPlant(HifiParams(noise_scale=0.0))
    m = plant.reset({"u_cmd": 2.5})
    sp = m["T_sh_out"]  # in steady state at the start
    s = initial_state(cfg)
    es, us = [], []
    for k in range(3600):
        s, out = step(cfg, s, ControllerInputs(t_ns=k * S, T_sh_out_c=m["T_sh_out"],
                                               T_sp_c=sp, T_gt_c=600.0, u_dcs_kg_s=2.5,
                                               mode="twin"))
        es.append(m["T_sh_out"] - sp)
        us.append(out.u_kg_s)
        m = plant.step(out.u_kg_s, {"leak_kg_s": 0.5 if k >= 600 else 0.0}, 1.0)
    e, u = np.array(es), np.array(us)
    return float(np.max(np.abs(e))), e, u


def test_leak_step_is_rejected_through_the_gap() -> None:
    peak_gap, e, u = _leak_step(CFG)
    peak_lin, _, _ = _leak_step(replace(CFG, gap_c=0.0))
    # The leak's step is far outside the gap: the full Kp acts on it; the gap can cost at
    # most its own width in demand, (1 - r) g of error equivalent.
    assert peak_gap > CFG.gap_c
    assert peak_gap <= peak_lin + (1 - CFG.gap_gain) * CFG.gap_c
    # Integral action on the whole error: no offset in the last 10 min, and the valve
    # closed by about the leak (the valve passes the leak's 0.5 kg/s uncommanded).
    assert abs(float(np.mean(e[-600:]))) < 0.1 * CFG.gap_c
    assert float(np.mean(u[-600:])) == pytest.approx(2.5 - 0.5, abs=0.15)


def test_shut_hold_keeps_the_valve_shut_until_the_outlet_is_back() -> None:
    # The outlet 4 degC below setpoint with the valve shut (gated), then warming back to the
    # setpoint in 0.01 degC ticks, T_gt steady: spray can only cool, so none is due before
    # e reaches 0. Plain back-calculation remembers -Kp e and opens the valve early.
    g = PiffGains(kp=0.6, ki=0.006, kff=0.12)

    def first_open(lim: LawLimits) -> float | None:
        st = LawState(i_kg_s=0.0, u_kg_s=0.0)
        for k in range(1000):
            e = -4.0 + 0.01 * k
            st, out = law_step(lim, g, st, e, 0.0, 0.0, 1.0)
            if out.u_kg_s > 0.0:
                return e
        return None

    base = LawLimits(rate_kg_s2=math.inf, cutoff_c=3.0, gap_c=0.0)
    held = first_open(replace(base, shut_hold=True))
    plain = first_open(base)
    assert held is not None and held >= -1e-9  # opens only at or past the setpoint
    assert plain is not None and plain < -0.5  # opens while still cold: what the hold removes


def test_shut_hold_lets_a_feedforward_rise_open_the_valve_early() -> None:
    # Shut, 1 degC too cold, a load ramp raising the feedforward by 0.01 kg/s per tick above
    # its slow reference (0): the demand is p + (ff - ff_ref) once the integral is held, so
    # the valve opens when ff - ff_ref passes -p = Kp |e| (0.6 kg/s), still below setpoint.
    g = PiffGains(kp=0.6, ki=0.006, kff=0.12)
    lim = LawLimits(rate_kg_s2=math.inf, cutoff_c=3.0, gap_c=0.0, shut_hold=True)

    def first_open(with_ref: bool) -> float | None:
        st = LawState(i_kg_s=0.0, u_kg_s=0.0)
        for k in range(300):
            ff = 0.01 * k
            st, out = law_step(lim, g, st, -1.0, ff / g.kff, 0.0, 1.0,
                               ff_ref_kg_s=0.0 if with_ref else None)
            if out.u_kg_s > 0.0:
                return ff
        return None

    opened = first_open(True)
    # (plus what the integral of the cold error takes off meanwhile: at most Ki |e| Tt, the
    # back-calculation's balance)
    assert opened is not None and 0.6 <= opened <= 0.6 + g.ki * 1.0 * lim.tt_s
    assert first_open(False) is None  # the hold against this tick's ff cancels the ramp


def _multiplier(cfg: ControllerConfig, T: list[float]) -> float:
    s = initial_state(cfg)
    for k, x in enumerate(T):
        s, _ = step(cfg, s, ControllerInputs(t_ns=k * S, T_sh_out_c=x, T_sp_c=SP,
                                             T_gt_c=600.0, u_dcs_kg_s=3.0, mode="active"))
    return s.osc_m


def test_oscillation_guard_detunes_a_sustained_cycle_only() -> None:
    cfg = replace(CFG, osc_guard=True, osc_recover_s=1e9)  # no recovery: count detections
    n = 1800
    t = np.arange(n, dtype=float)
    # A 2 degC, 90 s cycle (the SH loop's ultimate period): half-cycles of 2/pi 2 45 =
    # 57 degC s > osc_iae_c_s; every osc_half_cycles of them detune by osc_factor.
    tc = t[:600]  # ten minutes: 13 half-cycles, 3 detections
    cyc = list(SP + 2.0 * np.sin(2 * np.pi * tc / 90.0))
    half = len(tc) / 45.0  # half-cycles in the run
    m = _multiplier(cfg, cyc)
    want = max(cfg.osc_min, cfg.osc_factor ** math.floor((half - 1) / cfg.osc_half_cycles))
    assert m == pytest.approx(want, rel=0.2) and m < 1.0
    # A load change: one excursion of 3 degC and back (a ramp's overshoot, a leak): none.
    bump = list(SP + 3.0 * np.exp(-(((t - 600.0) / 120.0) ** 2)))
    assert _multiplier(cfg, bump) == 1.0
    # Noise only (the worst random plant's sigma): none.
    rng = np.random.default_rng(3)
    assert _multiplier(cfg, list(SP + SIGMA * rng.standard_normal(n))) == 1.0
    # A cycle too small to matter (inside the band): none.
    assert _multiplier(cfg, list(SP + 0.4 * np.sin(2 * np.pi * t / 90.0))) == 1.0
