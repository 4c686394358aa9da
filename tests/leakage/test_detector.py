"""Leak detector on paper-model runs with known leaks, meter offsets and meter faults."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline import estimator as est
from pipeline.errors import InputError
from pipeline.leakage import LeakConfig, acknowledge, fit_valve_curve, init, shelve, step
from pipeline.leakage.detector import thermal_water
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve
from tests.estimator.paper_sim import Sim, SimSpec, simulate

S = 1_000_000_000
PARAMS = PaperParams(h_evap_c=100.0)  # about -7 degC at the SH outlet per kg/s of spray
VALVE = ValveCurve((0.0, 3.0, 10.0), (0.0, 2.6, 10.4))  # the plant's (unknown) valve
BASE = SimSpec(n=1500, params=PARAMS, valve=VALVE, sigma_m=0.06, setpoint_c=513.0)


@pytest.fixture(scope="module")
def cfg() -> LeakConfig:
    # Identified from an hour of normal operation declared leak-free.
    sim = simulate(replace(BASE, n=3600, seed=101, gt_amp_c=20.0))  # covers the valve range
    u, m = sim.values["u_cmd"], sim.values["m_spray"]
    fit = fit_valve_curve(u, m, np.ones(len(u), bool))
    return LeakConfig.from_fit(fit, standing_flow_is_fault=False, params=PARAMS)


def _run(cfg: LeakConfig, sim: Sim, with_estimator: bool = False, drop: tuple[str, ...] = ()
         ) -> tuple[list, list]:
    ecfg = est.EstimatorConfig(params=PARAMS, valve=cfg.valve, r_T_sh_out_c=0.3,
                               r_T_dsh_out_c=0.3, r_m_spray_kg_s=0.06)
    es = est.init(ecfg)
    stt = init(cfg)
    statuses, events = [], []
    for k in range(len(sim.t_ns)):
        t, v, q = sim.sample(k)
        for name in drop:
            v.pop(name, None)
            q.pop(name, None)
        f = var = None
        if with_estimator:
            es, eo = est.step(ecfg, es, t, v, q)
            f, var = eo.leak_kg_s, eo.var_leak
        stt, out = step(cfg, stt, t, v, q, f, var)
        statuses.append(out.message(k))
        events += out.events
    return statuses, events


def _first(statuses: list, pred) -> int | None:
    return next((k for k, s in enumerate(statuses) if pred(s)), None)


@pytest.mark.parametrize("leak", [0.3, 1.0])
def test_leak_is_confirmed_within_two_minutes_with_its_size(cfg: LeakConfig, leak: float) -> None:
    sim = simulate(replace(BASE, seed=5, leak_kg_s=leak, leak_on_s=300.0))
    statuses, events = _run(cfg, sim, with_estimator=True)
    assert all(s.state == "normal" for s in statuses[:300])
    k_conf = _first(statuses, lambda s: s.state == "confirmed")
    assert k_conf is not None and k_conf - 300 <= 120
    s = statuses[k_conf]
    assert s.cause == "leak" and s.cause_resolved
    assert s.onset_t_ns is not None and abs(s.onset_t_ns - int(sim.t_ns[300])) <= 5 * S
    assert [e.kind for e in events][:2] == ["leak.suspected", "leak.confirmed"]
    assert events[1].severity == "alarm"
    # Magnitude within 10 % after 10 minutes; the temperatures agree it is real water.
    late = statuses[300 + 600]
    assert late.leak_kg_s == pytest.approx(leak, rel=0.10)
    assert late.thermal_leak_kg_s == pytest.approx(leak, rel=0.5)
    assert all(s.state == "confirmed" for s in statuses[k_conf:])


def test_slowly_growing_leak_is_confirmed_as_a_leak(cfg: LeakConfig) -> None:
    # 0 -> 0.8 kg/s over 4 hours: the CUSUM onset comes when the leak is already ~nu, so
    # the temperatures are compared with the clean-operation reference, not the onset.
    sim = simulate(replace(BASE, n=6000, seed=13, leak_kg_s=0.8, leak_on_s=300.0,
                           leak_ramp_s=14400.0))
    statuses, _ = _run(cfg, sim)
    k = _first(statuses, lambda s: s.state == "confirmed")
    assert k is not None and sim.leak[k] < 0.3
    assert statuses[k].cause == "leak" and statuses[k].cause_resolved
    assert statuses[-1].leak_kg_s == pytest.approx(sim.leak[-1], abs=0.05)


@pytest.mark.parametrize("offset", [0.4, -0.4])
def test_meter_offset_is_not_a_leak(cfg: LeakConfig, offset: float) -> None:
    sim = simulate(replace(BASE, seed=6, offset_kg_s=offset, offset_on_s=300.0))
    statuses, events = _run(cfg, sim)
    assert not any(s.state == "confirmed" for s in statuses)
    late = statuses[900]
    assert late.state == "suspected" and late.cause == "meter_offset"
    assert late.meter_offset_kg_s == pytest.approx(offset, rel=0.10)
    assert late.leak_kg_s == 0.0
    assert "leak.meter_offset" in [e.kind for e in events]
    assert "leak.confirmed" not in [e.kind for e in events]


def test_frozen_meter_is_a_meter_fault_never_a_leak(cfg: LeakConfig) -> None:
    sim = simulate(replace(BASE, seed=7, frozen_on_s=300.0, gt_amp_c=25.0, gt_period_s=300.0))
    statuses, _ = _run(cfg, sim)
    k = _first(statuses, lambda s: s.cause == "meter_fault")
    assert k is not None and 300 <= k <= 300 + cfg.frozen_window_s + 2
    assert statuses[k].fault == "frozen"
    assert not any(s.state == "confirmed" for s in statuses)
    assert all(s.cause == "meter_fault" for s in statuses[k:])
    # The stuck reading drifts away from the valve flow as the loop moves the valve.
    assert max(abs(s.residual_kg_s) for s in statuses[k:]) > 0.3


def test_bad_quality_meter_fault_then_recovery(cfg: LeakConfig) -> None:
    sim = simulate(replace(BASE, seed=8, bad_on_s=300.0, bad_off_s=500.0))
    statuses, events = _run(cfg, sim)
    assert all(s.cause == "meter_fault" and s.fault == "bad_quality" for s in statuses[300:500])
    assert all(s.residual_kg_s is None for s in statuses[300:500])
    ok = _first(statuses[500:], lambda s: s.cause != "meter_fault")
    assert ok is not None and ok == pytest.approx(cfg.fault_clear_s, abs=1)
    kinds = [e.kind for e in events]
    assert kinds == ["leak.meter_fault", "leak.meter_ok"]


def test_normal_operation_stays_normal(cfg: LeakConfig) -> None:
    sim = simulate(replace(BASE, n=7200, seed=9, gt_amp_c=15.0))
    statuses, events = _run(cfg, sim)
    assert all(s.state == "normal" and s.cause == "none" for s in statuses)
    assert events == []
    assert max(s.statistic for s in statuses) < statuses[0].threshold


def test_without_temperatures_a_leak_stays_suspected_unless_configured(cfg: LeakConfig) -> None:
    sim = simulate(replace(BASE, seed=10, leak_kg_s=0.5, leak_on_s=300.0))
    drop = ("T_dsh_out",)
    statuses, _ = _run(cfg, sim, drop=drop)
    late = statuses[-1]
    assert late.state == "suspected" and late.cause == "unresolved" and not late.cause_resolved
    # what it may be, and what would tell
    assert late.candidates == ["leak", "positioner_zero", "meter_offset"]
    assert late.resolve_by is not None and "T_dsh_out" in late.resolve_by
    assert late.leak_kg_s == pytest.approx(0.5, rel=0.1)
    assert late.thermal_leak_kg_s is None
    statuses, _ = _run(replace(cfg, confirm_unresolved=True), sim, drop=drop)
    k = _first(statuses, lambda s: s.state == "confirmed")
    assert k is not None and k - 300 <= cfg.alarm.on_delay_s + 5


def test_latched_until_acknowledged_and_shelving(cfg: LeakConfig) -> None:
    sim = simulate(replace(BASE, seed=11, n=1200, leak_kg_s=0.6, leak_on_s=200.0,
                           leak_off_s=600.0))
    stt = init(cfg)
    shelved_kinds = []
    states = []
    for k in range(len(sim.t_ns)):
        t, v, q = sim.sample(k)
        if k == 100:
            stt, ev = shelve(cfg, stt, t, t + 200 * S)
            assert [e.kind for e in ev] == ["leak.shelved"]
        stt, out = step(cfg, stt, t, v, q)
        states.append(out.status)
        shelved_kinds += [(e.kind, e.severity) for e in out.events if e.data.get("shelved")]
    # While shelved (t 100..300) the confirmation was recorded but not annunciated.
    assert ("leak.confirmed", "info") in shelved_kinds
    assert all(s.shelved for s in states[101:300]) and not states[301].shelved
    # After the leak stopped: returned, then latched (still confirmed) until acknowledged.
    assert states[-1].state == "confirmed" and states[-1].latched
    assert states[-1].leak_kg_s == 0.0
    stt, ev = acknowledge(cfg, stt, int(sim.t_ns[-1]))
    assert [e.kind for e in ev] == ["leak.acknowledged", "leak.cleared"]
    t, v, q = sim.sample(len(sim.t_ns) - 1)
    stt, out = step(cfg, stt, t + S, v, q)
    assert out.status.state == "normal" and out.status.cause == "none"


def test_single_spike_is_not_an_alarm(cfg: LeakConfig) -> None:
    sim = simulate(replace(BASE, seed=12, n=400))
    sim.values["m_spray"][200] += 5.0
    statuses, _ = _run(cfg, sim)
    assert not any(s.state == "confirmed" for s in statuses)


def _meter_run(cfg: LeakConfig, u: np.ndarray, m: np.ndarray) -> list:
    stt = init(cfg)
    out = []
    for k in range(len(u)):
        stt, o = step(cfg, stt, (k + 1) * S, {"u_cmd": float(u[k]), "m_spray": float(m[k])}, {})
        out.append(o.status)
    return out


def test_a_single_spike_opens_no_deviation_even_on_quiet_data() -> None:
    # White meter noise of 0.015 kg/s: the target false-alarm rate needs a threshold far below
    # the drift (h << delta / 2), so a spike clipped at delta alone would cross it.
    rng = np.random.default_rng(4)
    cfg = LeakConfig(valve=VALVE, sigma_kg_s=0.015, sigma_lr_kg_s=0.02)
    assert cfg.threshold() < 0.5 * cfg.nu
    u = np.full(600, 2.0)
    m = VALVE.flow_at(u) + 0.015 * rng.standard_normal(len(u))
    m[300] += 5.0
    statuses = _meter_run(cfg, u, m)
    assert not any(s.raw_active for s in statuses)
    assert all(s.state == "normal" for s in statuses)
    # ... while the design leak still opens one within seconds.
    m[400:] += cfg.min_leak_kg_s
    statuses = _meter_run(cfg, u, m)
    k = _first(statuses, lambda s: s.state == "suspected")
    assert k is not None and 400 <= k <= 405


def test_beyond_the_fitted_range_the_curve_error_is_allowed_for() -> None:
    # Fitted (and exact) on 0..2.8 kg/s of demand; beyond, the real valve gains 7 % more than
    # the straight extrapolation of its last segment. Taken to 4.8 kg/s without a leak, the
    # meter reads 0.14 kg/s above the curve: no deviation. The design leak there, and a
    # smaller excess inside the fitted range, still open one.
    rng = np.random.default_rng(6)
    curve = ValveCurve((0.0, 2.8), (0.0, 2.8))
    cfg = LeakConfig(valve=curve, sigma_kg_s=0.03, sigma_lr_kg_s=0.035, valve_range=(0.0, 2.8))
    u = np.concatenate([np.full(300, 2.5), np.linspace(2.5, 4.8, 460), np.full(1800, 4.8)])
    true = curve.flow_at(u) + 0.07 * np.maximum(u - 2.8, 0.0)
    noise = 0.03 * rng.standard_normal(len(u))
    assert not any(s.raw_active for s in _meter_run(cfg, u, true + noise))
    leaky = true + noise
    leaky[1500:] += cfg.min_leak_kg_s
    statuses = _meter_run(cfg, u, leaky)
    k = _first(statuses, lambda s: s.raw_active)
    assert k is not None and 1500 <= k <= 1510
    inside = np.full(600, 2.0)
    m = curve.flow_at(inside) + 0.03 * rng.standard_normal(600)
    m[300:] += 0.2
    k = _first(_meter_run(cfg, inside, m), lambda s: s.raw_active)
    assert k is not None and 300 <= k <= 310


def test_time_must_increase(cfg: LeakConfig) -> None:
    stt = init(cfg)
    stt, _ = step(cfg, stt, 10, {"m_spray": 1.0, "u_cmd": 1.0}, {})
    with pytest.raises(InputError, match="not after"):
        step(cfg, stt, 10, {"m_spray": 1.0, "u_cmd": 1.0}, {})


def test_thermal_water_is_the_mixing_balance() -> None:
    # d2 (d4 - x2) = w (x2 - d5 + h): 60 kg/s of steam at 480 degC and 2 kg/s of water at
    # 150 degC with h_evap_c 100 mix to x2 = (60 480 + 2 (150 - 100)) / 62.
    cfg = LeakConfig(params=PARAMS)
    x2 = (60 * 480.0 + 2 * (150.0 - 100.0)) / 62.0
    vals = {"T_dsh_out": x2, "m_steam": 60.0, "T_dsh_in": 480.0, "T_spray": 150.0}
    assert thermal_water(cfg, vals, {}) == pytest.approx(2.0, rel=1e-12)
    assert thermal_water(cfg, vals, {"T_dsh_out": "bad"}) is None


QUAL = st.sampled_from(["good", "bad", "stale", "substituted", "questionable"])
VAL = st.one_of(st.none(), st.floats(-1e3, 1e3), st.just(math.nan), st.just(math.inf))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.lists(st.tuples(VAL, VAL, VAL, QUAL, QUAL, st.integers(1, 40)), min_size=1,
                     max_size=60))
def test_arbitrary_inputs_never_crash(cfg: LeakConfig, rows: list) -> None:
    stt = init(cfg)
    t = 0
    for m, u, x2, qm, qu, dt in rows:
        t += dt * S
        vals = {"m_spray": m, "u_cmd": u, "T_dsh_out": x2, "m_steam": 65.0, "T_dsh_in": 470.0}
        stt, out = step(cfg, stt, t, vals, {"m_spray": qm, "u_cmd": qu})
        s = out.status
        assert s.state in ("normal", "suspected", "confirmed")
        assert s.cause in ("none", "leak", "meter_offset", "meter_fault")
        assert s.statistic >= 0.0 and math.isfinite(s.statistic)
        assert s.leak_kg_s >= 0.0 and math.isfinite(s.leak_kg_s)
        if s.state == "confirmed":
            assert s.cause in ("leak", "meter_fault")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.floats(-5.0, 5.0), st.just(math.nan)), min_size=1, max_size=400),
       st.lists(st.tuples(st.integers(0, 3), st.integers(0, 40)), min_size=1, max_size=60),
       st.integers(5, 90))
def test_magnitude_median_kept_sorted_equals_numpy_median(r: list, moves: list,
                                                           n_buf: int) -> None:
    """The sliding median of the magnitude (kept sorted, updated by the ticks that enter
    and leave) is np.median of the window's finite residuals, however the window moves:
    a tick at a time, jumps, a start held at the onset, windows beyond the ring buffer."""
    from pipeline.leakage import detector as det

    state = det.DetectorState(h=1.0, nu=0.1, clip=1.0, n_buf=n_buf,
                              r_buf=np.full(n_buf, np.nan), rT_buf=np.full(n_buf, np.nan))
    ep = det._Episode(1, 0, 0, None, 0.0, 0)
    onset = 0
    k = -1
    for step_k, (grow, width) in enumerate(moves):
        for _ in range(1 + grow):  # new ticks into the ring buffer
            k += 1
            state.k = k
            state.r_buf[k % n_buf] = r[k % len(r)]
        if step_k % 7 == 3:
            onset = k  # a new onset: the window restarts
        a = max(onset, k - width + 1)
        before = (ep.mag, ep.n_mag)
        det._magnitude(state, ep, a, k + 1)
        w = det._window(state.r_buf, state, a, k + 1)
        w = w[np.isfinite(w)]
        if len(w):
            assert ep.mag == float(np.median(w))
            assert ep.n_mag == len(w)
        else:
            assert (ep.mag, ep.n_mag) == before


def test_a_steady_flow_held_between_equal_export_records_is_not_a_frozen_meter(
        cfg: LeakConfig) -> None:
    """An exception-reporting export records a steady flow seldom; between two equal records
    the resampled reading is constant (here 30 s, the default longest interpolation). With
    the valve steady that is no evidence of a freeze; the same reading held longer than
    frozen_steady_s, or held while the valve moves, is a frozen meter."""
    rng = np.random.default_rng(3)
    n = 400
    u = np.full(n, 3.0)
    q = float(cfg.valve.flow_at(3.0))
    m = q + rng.normal(0.0, 0.03, n)
    m[100:130] = m[100]  # two equal records 30 s apart, interpolated
    m[200:300] = m[200]  # a frozen meter, valve steady
    faults = [o.fault for o in _meter_run(cfg, u, m)]
    assert all(f is None for f in faults[:200])
    k = next(i for i, f in enumerate(faults) if f == "frozen")
    assert k == 200 + cfg.frozen_steady_s  # the first tick with 45 s of the same reading
    # Frozen while the valve moves: caught once the valve flow has moved by frozen_move.
    u2 = np.concatenate([np.full(100, 3.0), 3.0 + 0.02 * np.arange(1, 101)])
    m2 = np.array([float(cfg.valve.flow_at(x)) for x in u2]) + rng.normal(0.0, 0.03, 200)
    m2[100:] = m2[100]
    faults2 = [o.fault for o in _meter_run(cfg, u2, m2)]
    k2 = next(i for i, f in enumerate(faults2) if f == "frozen")
    assert 100 + cfg.frozen_window_s <= k2 < 100 + cfg.frozen_steady_s
