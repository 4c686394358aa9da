"""KPI definitions against hand-derived cases, scipy, and properties that must hold."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate as sp_integrate

from pipeline import kpi

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


def test_rmse_of_a_sinusoid_is_amplitude_over_root_two() -> None:
    t = np.arange(0.0, 3600.0, 1.0)  # six whole periods of 600 s
    e = 3.0 * np.sin(2 * np.pi * t / 600.0)
    assert kpi.rmse(e) == pytest.approx(3.0 / math.sqrt(2.0), rel=1e-12)


def test_rmse_ignores_missing_samples_and_is_none_without_any() -> None:
    assert kpi.rmse([3.0, np.nan, -4.0, np.nan]) == pytest.approx(math.sqrt(12.5))
    assert kpi.rmse([np.nan, np.nan]) is None


def test_iae_of_a_ramp() -> None:
    # e = a t on [0, T]: integral |e| dt = a T^2 / 2, exact for the trapezoid rule.
    t = np.linspace(0.0, 600.0, 601)
    assert kpi.integrate_abs(t, 0.01 * t) == pytest.approx(0.01 * 600.0**2 / 2, rel=1e-12)


def test_iae_across_a_zero_crossing_between_samples() -> None:
    # e = t - 5 sampled at 0, 3, 7, 10: the crossing at t = 5 falls between samples;
    # the exact integral of |t - 5| over [0, 10] is two triangles of 12.5.
    t = np.array([0.0, 3.0, 7.0, 10.0])
    assert kpi.integrate_abs(t, t - 5.0) == pytest.approx(25.0, rel=1e-12)


def test_iae_of_a_sinusoid_against_scipy_quad() -> None:
    t = np.arange(0.0, 1201.0, 5.0)
    e = 2.0 * np.sin(2 * np.pi * t / 600.0) + 0.3
    def lin(x: float) -> float:
        return abs(float(np.interp(x, t, e)))
    ref, _ = sp_integrate.quad(lin, 0.0, 1200.0, points=t[1:-1].tolist(), limit=500)
    assert kpi.integrate_abs(t, e) == pytest.approx(ref, rel=1e-9)


def test_gaps_are_not_bridged() -> None:
    t = np.array([0.0, 1.0, 2.0, 100.0, 101.0])
    y = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    assert kpi.integrate(t, y, max_gap_s=30.0) == pytest.approx(3.0)
    y2 = np.array([1.0, np.nan, 1.0, 1.0, 1.0])
    assert kpi.integrate(t, y2, max_gap_s=1000.0) == pytest.approx(99.0)


def test_integrate_matches_scipy_trapezoid() -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.5, 2.0, 500))
    y = rng.normal(3.0, 1.0, 500)
    assert kpi.integrate(t, y) == pytest.approx(sp_integrate.trapezoid(y, t), rel=1e-12)


def test_time_above_a_triangle_is_exact_from_three_samples() -> None:
    # 520 -> 526 -> 520 over 60 s: above 523 from t = 15 to t = 45.
    t = np.array([0.0, 30.0, 60.0])
    assert kpi.time_above(t, [520.0, 526.0, 520.0], 523.0, max_gap_s=60.0) == \
        pytest.approx(30.0)


def test_time_above_of_a_sinusoid() -> None:
    # 517 + 8 sin(w t) > 523 <=> sin > 3/4: a fraction (pi - 2 asin(3/4)) / (2 pi) of time.
    t = np.arange(0.0, 6000.0 + 0.5, 0.5)
    y = 517.0 + 8.0 * np.sin(2 * np.pi * t / 600.0)
    frac = (math.pi - 2 * math.asin(0.75)) / (2 * math.pi)
    assert kpi.time_above(t, y, 523.0) == pytest.approx(frac * 6000.0, abs=0.05)
    assert kpi.upcrossings(y, 523.0) == 10


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=2, max_size=60), finite, finite)
def test_time_above_properties(ys: list[float], lim1: float, lim2: float) -> None:
    t = np.arange(len(ys), dtype=float)
    lo, hi = sorted((lim1, lim2))
    a_lo, a_hi = kpi.time_above(t, ys, lo), kpi.time_above(t, ys, hi)
    assert 0.0 <= a_hi <= a_lo + 1e-9 <= t[-1] + 1e-9  # monotone in the limit, bounded
    # Time above plus time below (-y above -limit) covers the whole span.
    below = kpi.time_above(t, [-y for y in ys], -lo)
    assert a_lo + below == pytest.approx(t[-1], abs=1e-6) or any(y == lo for y in ys)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=2, max_size=60))
def test_integral_properties(ys: list[float]) -> None:
    t = np.arange(len(ys), dtype=float)
    a = kpi.integrate_abs(t, ys)
    assert a >= abs(kpi.integrate(t, ys)) - 1e-9
    assert a <= kpi.integrate(t, np.abs(ys)) + 1e-9  # |linear| <= linear of |.|
    if all(y >= 0 for y in ys):
        assert a == pytest.approx(kpi.integrate(t, ys), abs=1e-9)


def test_valve_travel_and_reversals_of_a_triangle_wave() -> None:
    # 0 -> 5 -> 0 -> 5 -> 0 in steps of 0.5: travel 20 kg/s, three direction changes.
    up = np.arange(0.0, 5.0, 0.5)
    down = np.arange(5.0, 0.0, -0.5)
    u = np.concatenate([up, down, up, down, [0.0]])
    assert kpi.travel(u) == pytest.approx(20.0)
    assert kpi.reversals(u, deadband=0.1) == 3


def test_reversals_ignore_chatter_inside_the_deadband() -> None:
    rng = np.random.default_rng(0)
    u = 3.0 + rng.uniform(-0.02, 0.02, 1000)  # noise of 0.04 peak to peak
    assert kpi.reversals(u, deadband=0.05) == 0
    step = np.concatenate([np.zeros(10), np.full(10, 1.0), np.zeros(10)])
    assert kpi.reversals(step + rng.uniform(-0.02, 0.02, 30), deadband=0.05) == 1


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 10.0), min_size=1, max_size=80))
def test_reversals_of_a_monotone_demand_are_zero(us: list[float]) -> None:
    assert kpi.reversals(sorted(us), 0.05) == 0
    assert kpi.travel(sorted(us)) == pytest.approx(max(us) - min(us))


def test_settling_time_of_a_first_order_decay() -> None:
    # e = 5 exp(-(t - 100)/tau) after a disturbance at t = 100: |e| <= 1 from tau ln 5 on.
    tau = 60.0
    t = np.arange(0.0, 1200.0, 1.0)
    e = np.where(t < 100.0, 0.0, 5.0 * np.exp(-(t - 100.0) / tau))
    got = kpi.settling_time(t, e, 100.0, band=1.0, hold_s=60.0)
    assert got == pytest.approx(tau * math.log(5.0), abs=1.0)  # one-sample resolution


def test_settling_time_is_none_when_it_never_settles() -> None:
    t = np.arange(0.0, 600.0, 1.0)
    e = 3.0 * np.sin(2 * np.pi * t / 100.0)
    assert kpi.settling_time(t, e, 0.0, band=1.0, hold_s=60.0) is None
    # Inside the band only for the last 30 s: not long enough to tell.
    e2 = np.where(t < 570.0, 3.0, 0.0)
    assert kpi.settling_time(t, e2, 0.0, band=1.0, hold_s=60.0) is None


def test_load_change_detection_on_ramps() -> None:
    t = np.arange(0.0, 7200.0, 1.0)
    # +25 MW at 6 MW/min from t = 1000, back down at 3 MW/min from t = 4000.
    p = 150.0 + np.clip((t - 1000.0) * 0.1, 0.0, 25.0) - np.clip((t - 4000.0) * 0.05, 0.0, 25.0)
    on = kpi.load_changes(t, p, step_mw=5.0, quiet_s=300.0)
    assert len(on) == 2
    # The onset is where the ramp left the reference by step/5 = 1 MW.
    assert on[0] == pytest.approx(1000.0 + 1.0 / 0.1, abs=1.0)
    assert on[1] == pytest.approx(4000.0 + 1.0 / 0.05, abs=1.0)
    rng = np.random.default_rng(1)
    assert kpi.load_changes(t, 150.0 + rng.uniform(-0.5, 0.5, len(t))) == []


def test_steady_mask_excludes_transients() -> None:
    t = np.arange(0.0, 3000.0, 1.0)
    mask = kpi.steady_mask(t, [1000.0], steady_after_s=900.0)
    assert not mask[:900].any() and mask[900:1000].all()
    assert not mask[1000:1900].any() and mask[1900:].all()


def test_control_kpis_on_a_known_signal() -> None:
    t = np.arange(0.0, 3600.0, 1.0)
    temp = 517.0 + 2.0 * np.sin(2 * np.pi * t / 600.0)
    u = 2.0 + np.sin(2 * np.pi * t / 600.0)
    k = kpi.control_kpis(t, temp, 517.0, u, hh_c=518.0)
    assert k["rmse_c"] == pytest.approx(math.sqrt(2.0), rel=1e-9)
    assert k["peak_overshoot_c"] == pytest.approx(2.0, abs=1e-4)
    # sin > 1/2 one third of the time.
    assert k["time_above_hh_s"] == pytest.approx(3599.0 / 3.0, abs=1.0)
    assert k["hh_excursions"] == 6
    assert k["iae"] == pytest.approx(2.0 * 2.0 / math.pi * 3600.0, rel=1e-4)
    assert k["spray_used_kg"] == pytest.approx(2.0 * 3599.0, abs=0.05)
    assert k["steady_state_error_c"] == pytest.approx(4.0 / math.pi, rel=2e-3)
    assert k["valve_reversals"] == 12  # 6 peaks and 6 troughs, each followed by a move back
    assert k["valve_travel_kg"] == pytest.approx(6 * 4.0, rel=1e-3)
    assert k["settling_time_s"] is None  # no disturbance given


def test_control_kpis_without_setpoint_or_spray_are_null_not_errors() -> None:
    t = np.arange(0.0, 100.0)
    k = kpi.control_kpis(t, np.full(100, 525.0), None, None)
    assert k["peak_temp_c"] == 525.0 and k["time_above_hh_s"] == pytest.approx(99.0)
    for key in ("rmse_c", "iae", "peak_overshoot_c", "steady_state_error_c",
                "spray_used_kg", "valve_travel_kg", "valve_reversals"):
        assert k[key] is None
    empty = kpi.control_kpis(np.zeros(0), np.zeros(0), None, None)
    assert empty["peak_temp_c"] is None and empty["samples"] == 0


def test_leak_kpis_on_a_known_alarm_timeline() -> None:
    t = np.arange(0.0, 3600.0, 1.0)
    truth = np.where(t >= 1000.0, 0.5, 0.0)
    alarm = ((t >= 300) & (t < 310)) | (t >= 1100)
    est = np.where(alarm, 0.6, 0.0)
    k = kpi.leak_kpis(t, alarm, leak_est_kg_s=est, truth_t_s=t, truth_leak_kg_s=truth)
    assert k["alarms"] == 2
    assert k["leak_detection_delay_s"] == pytest.approx(100.0)
    assert k["leak_detected"] is True
    assert k["false_alarms"] == 1
    assert k["leak_free_s"] == pytest.approx(1000.0)
    assert k["false_alarms_per_day"] == pytest.approx(86.4)
    assert k["leak_magnitude_error_kg_s"] == pytest.approx(0.1)
    assert k["leak_magnitude_bias_kg_s"] == pytest.approx(0.1)
    assert k["alarm_time_s"] == pytest.approx(10.0 + 2499.0)


def test_leak_kpis_missed_leak_and_no_truth() -> None:
    t = np.arange(0.0, 100.0)
    none = np.zeros(100, dtype=bool)
    k = kpi.leak_kpis(t, none, truth_t_s=t, truth_leak_kg_s=np.where(t > 50, 1.0, 0.0))
    assert k["leak_detected"] is False and k["leak_detection_delay_s"] is None
    assert k["false_alarms"] == 0
    k2 = kpi.leak_kpis(t, t > 10)
    assert k2["alarms"] == 1 and k2["false_alarms"] is None
    k3 = kpi.leak_kpis(t, t > 10, assume_no_leak=True)
    assert k3["false_alarms"] == 1 and k3["leak_detection_delay_s"] is None


def test_truth_on_a_coarser_grid_is_held() -> None:
    # Truth every 10 s, detector every 1 s: presence is the last truth value at or before t.
    t = np.arange(0.0, 100.0)
    tt = np.arange(0.0, 100.0, 10.0)
    k = kpi.leak_kpis(t, t >= 47, truth_t_s=tt, truth_leak_kg_s=np.where(tt >= 40, 1.0, 0.0))
    assert k["leak_detection_delay_s"] == pytest.approx(7.0)


def test_advisory_vs_dcs() -> None:
    t = np.arange(0.0, 101.0)
    adv = np.full(101, 3.0)
    dcs = np.where(t < 50, 2.0, 4.0)
    k = kpi.advisory_kpis(t, adv, dcs)
    assert k["advisory_dcs_mae_kg_s"] == pytest.approx(1.0)
    assert k["advisory_dcs_max_abs_kg_s"] == pytest.approx(1.0)
    assert k["advisory_dcs_bias_kg_s"] == pytest.approx((50 - 51) / 101)
    assert k["advisory_dcs_spray_diff_kg"] == pytest.approx(kpi.integrate(t, adv - dcs))
    assert kpi.advisory_kpis(t, adv, np.full(101, np.nan))["advisory_dcs_mae_kg_s"] is None


def test_alarm_episodes() -> None:
    t = np.arange(10.0)
    a = np.array([0, 1, 1, 0, 0, 1, 0, 0, 1, 1], dtype=bool)
    assert kpi.alarm_episodes(t, a) == [(1.0, 3.0), (5.0, 6.0), (8.0, 9.0)]
    assert kpi.alarm_episodes(np.zeros(0), np.zeros(0, dtype=bool)) == []


def test_every_kpi_has_a_unit_and_definition() -> None:
    for key, info in kpi.KPI_INFO.items():
        assert info.definition and info.label, key
        assert info.better in (None, "lower", "higher")
