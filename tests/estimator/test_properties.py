"""Properties of the estimator step: P stays SPD, skips, gate, leak >= 0, restarts, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.estimator import MEASUREMENTS, EstimatorConfig, init, step
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve

CFG = EstimatorConfig(params=PaperParams(h_evap_c=600.0), valve=ValveCurve.linear())
SIGNALS = ("T_sh_out", "T_dsh_out", "m_spray", "u_cmd", "T_gt", "m_steam", "T_dsh_in",
           "T_spray")
QUALS = ("good", "bad", "questionable", "substituted", "stale", None)

tick = st.fixed_dictionaries({
    "dt_s": st.sampled_from([0.5, 1.0, 1.0, 1.0, 30.0, 900.0]),
    "quality": st.tuples(*[st.sampled_from(QUALS) for _ in SIGNALS]),
    "noise": st.tuples(*[st.floats(-3.0, 3.0) for _ in SIGNALS]),
    "outlier": st.sampled_from([0.0, 0.0, 0.0, 0.0, 40.0, -1e6, math.nan, math.inf]),
})
NOMINAL = {"T_sh_out": 517.0, "T_dsh_out": 450.0, "m_spray": 2.8, "u_cmd": 2.5, "T_gt": 600.0,
           "m_steam": 65.0, "T_dsh_in": 470.0, "T_spray": 150.0}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ticks=st.lists(tick, min_size=2, max_size=40))
def test_covariance_stays_spd_under_random_bad_and_missing_measurements(ticks: list[dict]
                                                                        ) -> None:
    state = init(CFG)
    t_ns = 0
    for tk in ticks:
        t_ns += int(tk["dt_s"] * 1e9)
        vals: dict[str, float | None] = {}
        qual: dict[str, str] = {}
        for i, name in enumerate(SIGNALS):
            q = tk["quality"][i]
            if q is None:
                continue  # signal absent from the sample
            vals[name] = NOMINAL[name] + tk["noise"][i]
            qual[name] = q
        if "T_dsh_out" in vals:
            vals["T_dsh_out"] = float(vals["T_dsh_out"] or 0.0) + tk["outlier"]
        state, out = step(CFG, state, t_ns, vals, qual)
        P = state.P
        assert np.all(np.isfinite(P)) and np.all(np.isfinite(state.x))
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0.0
        np.testing.assert_allclose(state.L @ state.L.T, P, rtol=1e-9, atol=1e-12)
        assert out.leak_kg_s >= 0.0
        assert out.nis is None or (out.nis >= 0.0 and out.nis_dof >= 1)
        assert set(out.skipped) | set(out.rejected) <= set(MEASUREMENTS)
        if not out.reinitialised:  # (a start uses the measurements as the initial state)
            assert out.nis_dof + len(out.skipped) + len(out.rejected) == 3


def _sample(**over: float | None) -> tuple[dict[str, float | None], dict[str, str]]:
    vals: dict[str, float | None] = dict(NOMINAL)
    vals.update(over)
    return vals, {n: "good" for n in vals}


def test_bad_or_stale_measurement_is_skipped_and_predict_only() -> None:
    state = init(CFG)
    vals, qual = _sample()
    state, out = step(CFG, state, 0, vals, qual)
    assert out.reinitialised and out.nis is None
    qual = {n: "bad" if n in MEASUREMENTS else "good" for n in vals}
    qual["T_dsh_out"] = "stale"
    x_before = state.x
    state, out = step(CFG, state, 10**9, vals, qual)
    assert out.skipped == MEASUREMENTS and out.nis is None and out.nis_dof == 0
    assert out.innovation == {}
    # Predict only: the variances grow by at least Q dt.
    assert out.var_x1 > CFG.r_T_sh_out_c**2 and out.var_leak > 0
    assert out.x1 != x_before[0]  # the model moved the state (predict ran)


def test_single_outlier_is_rejected_and_reported() -> None:
    state = init(CFG)
    vals, qual = _sample()
    state, _ = step(CFG, state, 0, vals, qual)
    for k in range(1, 30):  # settle
        state, out = step(CFG, state, k * 10**9, *_sample(T_sh_out=state.x[0]))
    state, out = step(CFG, state, 30 * 10**9, *_sample(T_sh_out=state.x[0] + 30.0))
    assert out.rejected == ("T_sh_out",)
    assert out.nis_dof == 2
    assert out.innovation["T_sh_out"] == pytest.approx(30.0, abs=2.0)
    assert abs(out.x1 - (state.x[0])) < 1e-12 and abs(out.x1 - 517.0) < 10.0


def test_persistent_step_is_accepted_by_inflation_within_the_persistence() -> None:
    # A leak of 0.6 kg/s appears in the spray-flow reading: after reject_persist_ticks
    # rejections the leak variance is inflated and f follows.
    cfg = CFG
    state = init(cfg)
    vals, qual = _sample()
    state, _ = step(cfg, state, 0, vals, qual)
    f0 = state.x[2]
    for k in range(1, 60):
        state, out = step(cfg, state, k * 10**9, *_sample(T_sh_out=state.x[0],
                                                           T_dsh_out=state.x[1]))
    inflated_at = None
    for k in range(60, 80):
        state, out = step(cfg, state, k * 10**9, *_sample(m_spray=2.5 + f0 + 0.6,
                                                           T_sh_out=state.x[0],
                                                           T_dsh_out=state.x[1]))
        if out.inflated:
            inflated_at = k
            break
    assert inflated_at is not None and inflated_at - 60 <= cfg.reject_persist_ticks
    for k in range(inflated_at + 1, inflated_at + 5):
        state, out = step(cfg, state, k * 10**9, *_sample(m_spray=2.5 + f0 + 0.6,
                                                           T_sh_out=state.x[0],
                                                           T_dsh_out=state.x[1]))
    assert out.leak_kg_s == pytest.approx(f0 + 0.6, abs=0.1)


def test_long_gap_reinitialises_and_time_must_increase() -> None:
    state = init(CFG)
    vals, qual = _sample()
    state, _ = step(CFG, state, 0, vals, qual)
    state, out = step(CFG, state, 10**9, vals, qual)
    assert not out.reinitialised
    state, out = step(CFG, state, int((CFG.max_dt_s + 2) * 1e9), *_sample(T_sh_out=530.0))
    assert out.reinitialised and out.x1 == 530.0
    with pytest.raises(InputError, match="not after"):
        step(CFG, state, state.t_ns, vals, qual)


def test_missing_inputs_are_held_then_defaulted() -> None:
    # Only the SH outlet temperature exists (like the real Xin'an export without spray
    # temperature, DSH temperatures or GT): the filter runs on the defaults and stays finite.
    state = init(CFG)
    for k in range(200):
        state, out = step(CFG, state, k * 10**9, {"T_sh_out": 520.0 + math.sin(k / 10)},
                          {"T_sh_out": "good"})
        assert math.isfinite(out.x1) and math.isfinite(out.x2) and out.leak_kg_s >= 0
    assert out.skipped == ("T_dsh_out", "m_spray")
    assert abs(out.x1 - 520.0) < 5.0


def test_message_carries_the_design_fields() -> None:
    state = init(CFG)
    vals, qual = _sample()
    state, out = step(CFG, state, 5, vals, qual)
    msg = out.message(seq=7)
    assert msg.seq == 7 and msg.t_ns == 5
    assert set(msg.var) == {"x1", "x2", "leak_kg_s"}
    assert msg.x1 == out.x1 and msg.leak_kg_s == out.leak_kg_s and msg.reinitialised
