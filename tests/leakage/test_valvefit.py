"""Valve-curve identification: known curves, leaks, dead bands, lags, spikes, real data."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline import leakage
from pipeline.errors import InputError
from pipeline.leakage import LeakConfig, fit_valve_curve, lagged_demand, long_run_std
from pipeline.plant.hifi import DEFAULT_VALVE, HifiParams
from pipeline.plant.valve import ValveCurve

RNG = np.random.default_rng(11)


def _quick_opening(u: np.ndarray) -> np.ndarray:
    """A concave installed characteristic, 0 at shut, 9 kg/s at 10 kg/s demand."""
    return 9.0 * np.sqrt(np.clip(u, 0.0, None) / 10.0) ** 1.3


def _demand(n: int, lo: float, hi: float) -> np.ndarray:
    t = np.arange(n)
    x = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.sin(t / 97.0) * np.cos(t / 31.0)
    return np.clip(x + 0.05 * (hi - lo) * RNG.standard_normal(n), lo, hi)


def test_recovers_a_nonlinear_curve_and_the_leak_at_zero_demand() -> None:
    u = _demand(6000, 0.0, 8.0)
    leak = 0.35
    m = _quick_opening(u) + leak + 0.05 * RNG.standard_normal(len(u))
    m[RNG.random(len(u)) < 0.01] += 3.0  # spikes
    fit = fit_valve_curve(u, m, np.ones(len(u), bool), segments=8)
    grid = np.linspace(1.0, 7.5, 30)
    np.testing.assert_allclose(fit.curve.flow_at(grid), _quick_opening(grid), atol=0.12)
    np.testing.assert_allclose(fit.observed_curve().flow_at(grid), _quick_opening(grid) + leak,
                               atol=0.12)
    assert fit.zero_flow_kg_s == pytest.approx(leak, abs=0.1)
    assert fit.residual_std_kg_s == pytest.approx(0.05, rel=0.35)
    assert np.all(np.diff(fit.curve.flow_at(np.linspace(0, 10, 101))) >= 0)
    assert fit.curve.flow_of(0.0) == 0.0
    assert not fit.extrapolated


def test_linear_valve_without_leak_has_no_standing_flow() -> None:
    u = _demand(4000, 1.0, 6.0)
    m = 1.1 * u + 0.04 * RNG.standard_normal(len(u))
    fit = fit_valve_curve(u, m, np.ones(len(u), bool))
    assert fit.zero_flow_kg_s == pytest.approx(0.0, abs=3 * fit.zero_flow_se_kg_s + 0.02)
    assert fit.curve.flow_of(5.0) == pytest.approx(5.5, abs=0.03)
    assert fit.extrapolated  # the data never reach zero demand


def test_a_flow_at_zero_extrapolated_far_beyond_the_data_is_not_judged() -> None:
    # A healthy concave valve seen only between 1.7 and 2.5 kg/s demand (a steady load):
    # its chord through the data does not pass through the origin, so the flow it
    # extrapolates to a shut valve is not a leak. The fit flags it; the detector then judges
    # change from the observed curve, not the extrapolated standing flow.
    u = _demand(6000, 1.7, 2.5)
    m = _quick_opening(u) + 0.03 * RNG.standard_normal(len(u))
    fit = fit_valve_curve(u, m, np.ones(len(u), bool))
    assert fit.demand_min / fit.demand_max > 0.5
    assert not fit.zero_flow_credible
    cfg = LeakConfig.from_fit(fit)
    np.testing.assert_allclose(cfg.valve.flow_at(u), fit.observed_curve().flow_at(u))
    # the observed curve reproduces the healthy valve where it was seen
    grid = np.linspace(1.8, 2.4, 13)
    np.testing.assert_allclose(cfg.valve.flow_at(grid), _quick_opening(grid), atol=0.03)
    # A linear valve seen down to 0.5 kg/s, with a real 0.35 kg/s leak: judged.
    u2 = _demand(6000, 0.5, 6.0)
    fit2 = fit_valve_curve(u2, 1.1 * u2 + 0.35 + 0.03 * RNG.standard_normal(len(u2)),
                           np.ones(len(u2), bool))
    assert fit2.zero_flow_credible and fit2.zero_flow_kg_s == pytest.approx(0.35, abs=0.1)
    cfg2 = LeakConfig.from_fit(fit2)
    np.testing.assert_allclose(cfg2.valve.flow_at(u2), fit2.curve.flow_at(u2))
    assert LeakConfig.from_fit(fit2, standing_flow_is_fault=False).valve.flow_of(0.0) > 0.2


@pytest.mark.parametrize(("family", "capacity", "shape", "authority", "lo", "hi"), [
    ("quick-opening", 7.14, 2.13, 0.85, 3.7, 7.1),  # more concave than any family fitted
    ("quick-opening", 10.2, 2.5, 0.6, 3.0, 5.7),
    ("linear", 8.1, 1.0, 0.4, 4.2, 6.4),
])
def test_an_installed_valve_in_its_operating_band_shows_no_standing_flow(
        family: str, capacity: float, shape: float, authority: float, lo: float,
        hi: float) -> None:
    # A healthy installed valve (the textbook characteristic at an authority, through the
    # origin) seen only in a band far from a shut valve: the slope and curvature of the band,
    # carried to zero demand, are not a measurement of the flow there. Whatever the free fits
    # put at a shut valve, nothing is judged, and the curve still fits where it was seen.
    from pipeline.leakage.valvefit import describe_extrapolation
    from pipeline.scenarios.randomized import valve_curve

    rng = np.random.default_rng(5)
    valve = valve_curve(family, capacity, shape, authority, 0.01)
    t = np.arange(5000)
    u = np.clip(0.5 * (lo + hi) + 0.5 * (hi - lo) * np.sin(t / 97.0) * np.cos(t / 31.0)
                + 0.05 * (hi - lo) * rng.standard_normal(len(t)), lo, hi)
    m = valve.flow_at(u) + 0.06 * rng.standard_normal(len(u))
    fit = fit_valve_curve(u, m, np.ones(len(u), bool), period_s=3.0, full_scale=10.0)
    assert fit.demand_min > 0.3 * fit.demand_max  # a band, far from a shut valve
    assert not fit.zero_flow_credible and fit.zero_flow_kg_s == 0.0
    assert fit.curve.flow_of(0.0) == 0.0
    grid = np.linspace(lo + 0.2, hi - 0.2, 9)
    np.testing.assert_allclose(fit.observed_curve().flow_at(grid), valve.flow_at(grid),
                               atol=0.05)
    text = describe_extrapolation(fit)
    if fit.unjudged_zero_flow is not None:  # the free fits saw one: named, not judged
        assert fit.unjudged_zero_flow[0] > 0.0 and "not judged" in text
        assert leakage.valvefit.valve_fit_from_dict(
            leakage.valvefit.valve_fit_to_dict(fit)).unjudged_zero_flow == pytest.approx(
                fit.unjudged_zero_flow)
    assert not LeakConfig.from_fit(fit).valve.flow_of(0.0) > 0.0


def test_dead_band_valve_passes_nothing_below_its_opening() -> None:
    u = _demand(4000, 0.0, 6.0)
    m = np.maximum(u - 1.0, 0.0) * 1.2 + 0.03 * RNG.standard_normal(len(u))
    fit = fit_valve_curve(u, m, np.ones(len(u), bool), segments=8)
    assert fit.zero_flow_kg_s == 0.0
    assert fit.curve.flow_of(0.5) == pytest.approx(0.0, abs=0.08)
    assert fit.curve.flow_of(4.0) == pytest.approx(3.6, abs=0.08)


def test_valve_lag_is_identified() -> None:
    u = np.repeat(RNG.uniform(1.0, 6.0, 300), 20)  # steps every 20 s
    v = lagged_demand(u, 1.0, 5.0)
    m = v + 0.3 + 0.02 * RNG.standard_normal(len(u))
    fit = fit_valve_curve(u, m, np.ones(len(u), bool), period_s=1.0)
    assert fit.lag_s == 5.0
    assert fit.zero_flow_kg_s == pytest.approx(0.3, abs=0.03)


def _shut_night_then_one_ramp(rng: np.random.Generator) -> np.ndarray:
    """Demand of a day's first hours (the normal-day scenario's shape): the valve shut for
    4.4 h, one opening ramp to 2.05 kg/s in 9 min, a creep to 2.7 kg/s over 25 min, then DCS
    trim about 2.7 kg/s (AR(1), 2 min memory) for 67 min."""
    n_day, a = 4000, math.exp(-1.0 / 120.0)
    w = rng.normal(0.0, 0.06 * math.sqrt(1.0 - a * a), n_day)
    trim = np.zeros(n_day)
    for k in range(1, n_day):
        trim[k] = a * trim[k - 1] + w[k]
    return np.concatenate([np.zeros(16000), np.linspace(0.0, 2.05, 554),
                           np.linspace(2.05, 2.7, 1500), 2.7 + trim])


def test_a_window_mostly_shut_identifies_the_valve_it_crossed_once() -> None:
    # The plant's own S-shaped characteristic (seat dead zone, low gain when nearly shut)
    # and actuator lag, white meter noise. Knots at demand quantiles all fell on the shut
    # valve (78 % of the window): one straight segment from 0 to 2.6 kg/s, 0.2 kg/s off the
    # valve mid-ramp, a wrong lag absorbing part of that (60 s on the simulated normal day,
    # whose evening ramp then confirmed a leak), and a long-run residual scale ten times the
    # meter noise.
    rng = np.random.default_rng(3)
    tau, noise = HifiParams().valve_tau_s, 0.03
    u = _shut_night_then_one_ramp(rng)
    m = DEFAULT_VALVE.flow_at(lagged_demand(u, 1.0, tau)) + noise * rng.normal(size=len(u))
    fit = fit_valve_curve(u, m, np.ones(len(u), bool), period_s=1.0)
    crossed = np.linspace(0.3, 2.6, 47)  # demand seen only on the ramp
    np.testing.assert_allclose(fit.observed_curve().flow_at(crossed),
                               DEFAULT_VALVE.flow_at(crossed), atol=2 * noise)
    assert fit.lag_s <= 8.0  # the actuator's 3 s, give or take a candidate
    # With the valve right, what remains is the meter's white noise: its long-run std is
    # its per-sample std (batch means of independent samples).
    assert fit.residual_lr_std_kg_s <= 1.5 * noise

    # Later the same day, leak-free: the load takes the demand beyond the window (to
    # 3.9 kg/s at 4 g/s^2) and back. No deviation may open; the design leak on the same
    # day must open one.
    u2 = np.concatenate([np.full(600, 2.7), np.linspace(2.7, 3.9, 300), np.full(1200, 3.9),
                         np.linspace(3.9, 2.7, 300), np.full(600, 2.7)])
    cfg = LeakConfig.from_fit(fit, standing_flow_is_fault=False)
    for leak in (0.0, 0.3):
        m2 = (DEFAULT_VALVE.flow_at(lagged_demand(u2, 1.0, tau)) + leak
              + noise * rng.normal(size=len(u2)))
        st = leakage.init(cfg)
        states = set()
        for k in range(len(u2)):
            st, out = leakage.step(cfg, st, (k + 1) * 10**9,
                                   {"u_cmd": float(u2[k]), "m_spray": float(m2[k])}, {})
            states.add(out.status.state)
        assert ("suspected" in states) == (leak > 0.0), (leak, states)
        assert "confirmed" not in states  # no temperatures: never confirmed (cause unknown)


def test_a_dwell_at_the_lowest_demand_does_not_set_the_flow_at_a_shut_valve() -> None:
    # leak_eval's training window: the simulated plant (no leak, no meter offset) on its
    # 3 and 6 MW/min ramps, the valve trimming about 0.88 kg/s at low load and never shut.
    # The flow extrapolated to zero demand continues the first segment; the low-end
    # quantiles all fell inside that dwell, a segment 0.04 kg/s wide, and its slope set a
    # "standing flow" of 0.03-0.48 kg/s depending on the lag tried. The valve passes
    # nothing when shut (a seat dead zone): whatever the lag, no standing flow.
    from pipeline.scenarios import simulate_scenario
    from pipeline.scenarios.export import historian_view

    us, ms = [], []
    for name, seed in (("ramp-3mw", 10000), ("ramp-6mw", 10001)):
        res = simulate_scenario(name, hours=1.0, seed=seed)
        assert float(np.max(res.truth["leak_kg_s"])) == 0.0
        view = historian_view(res)
        us.append(view.values["u_cmd"])
        ms.append(view.values["m_spray"])
    u, m = np.concatenate(us), np.concatenate(ms)
    ok = np.isfinite(u) & np.isfinite(m)
    assert np.min(u[ok]) > 0.8  # never near a shut valve
    assert DEFAULT_VALVE.flow_of(0.0) == 0.0
    for tau in (0.0, 1.0, 2.0, 3.0, 5.0):
        fit = fit_valve_curve(u, m, ok, period_s=1.0, lags_s=(tau,))
        assert not fit.zero_flow_credible
        assert fit.zero_flow_kg_s <= 0.05, (tau, fit.zero_flow_kg_s, fit.knots[:3])


def test_unusable_samples_are_ignored() -> None:
    u = _demand(3000, 1.0, 6.0)
    m = u + 0.02 * RNG.standard_normal(len(u))
    ok = np.ones(len(u), bool)
    ok[::3] = False
    m[::3] = 50.0  # garbage where not usable
    fit = fit_valve_curve(u, m, ok)
    assert fit.n_used == ok.sum()
    assert fit.curve.flow_of(3.0) == pytest.approx(3.0, abs=0.03)


def test_errors() -> None:
    with pytest.raises(InputError, match="usable"):
        fit_valve_curve(np.ones(10), np.ones(10), np.ones(10, bool))
    with pytest.raises(InputError, match="does not vary"):
        fit_valve_curve(np.full(100, 2.0), np.ones(100), np.ones(100, bool))


@settings(max_examples=25, deadline=None)
@given(
    gains=st.lists(st.floats(0.0, 2.0), min_size=3, max_size=3),
    leak=st.floats(0.0, 1.0),
    noise=st.floats(0.005, 0.2),
    seed=st.integers(0, 1000),
)
def test_fit_is_monotone_and_non_negative(gains: list[float], leak: float, noise: float,
                                          seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = ValveCurve((0.0, 2.0, 4.0, 8.0), tuple(np.cumsum([0.0, *gains]).tolist()))
    u = rng.uniform(0.0, 8.0, 600)
    m = truth.flow_at(u) + leak + noise * rng.standard_normal(len(u))
    fit = fit_valve_curve(u, m, np.ones(len(u), bool), lags_s=(0.0,))
    q = fit.curve.flow_at(np.linspace(0.0, 12.0, 61))
    assert np.all(q >= 0.0) and np.all(np.diff(q) >= -1e-12)
    assert fit.zero_flow_kg_s >= 0.0 and fit.residual_lr_std_kg_s >= fit.residual_std_kg_s


def test_long_run_std_of_ar1_residuals() -> None:
    phi, sigma_e = 0.7, 0.1
    e = sigma_e * np.random.default_rng(2).standard_normal(60000)
    x = np.empty_like(e)
    acc = 0.0
    for i, v in enumerate(e):
        acc = phi * acc + v
        x[i] = acc
    assert long_run_std(x, block=200) == pytest.approx(sigma_e / (1 - phi), rel=0.1)


def test_real_xinan_valve_shows_flow_at_a_nearly_shut_valve(xinan_csv: Path) -> None:
    # The Xin'an valve never goes below ~3 % open and the meter reads ~1.8 t/h there: the
    # flow extrapolated to zero opening is the standing leak or meter offset (~0.5 kg/s).
    df = pd.read_csv(xinan_csv, usecols=["TV_8329ZC.AV_0#", "YJJWSLL.AV_0#"])
    u = df["TV_8329ZC.AV_0#"].to_numpy(float)  # % open
    m = df["YJJWSLL.AV_0#"].to_numpy(float) / 3.6  # t/h -> kg/s
    fit = fit_valve_curve(u, m, np.isfinite(u) & np.isfinite(m), period_s=30.0,
                          full_scale=100.0)  # demand in % of travel
    assert fit.extrapolated and fit.demand_min > 2.0
    assert fit.zero_flow_credible  # from 3 % open, beyond the characteristic's spread
    assert 0.3 <= fit.zero_flow_kg_s <= 0.7
    assert fit.zero_flow_kg_s > 3 * fit.zero_flow_se_kg_s
    # The observed curve reproduces the meter at the lowest openings seen.
    low = u < np.quantile(u, 0.02)
    assert np.median(m[low]) == pytest.approx(
        float(np.median(fit.observed_curve().flow_at(u[low]))), abs=0.06)
    assert math.isfinite(fit.residual_lr_std_kg_s)
