"""The baseline cascade PI: control-law properties, and its closed-loop behaviour on the
high-fidelity plant against the field experience (DESIGN section 1: about 6 degC overshoot on
a +25 MW ramp with the old fixed-gain PI)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.plant import dcs
from pipeline.plant.hifi import HifiParams
from pipeline.scenarios import build_spec, run

CFG = dcs.CascadePIConfig()


def _peak_overshoot(name: str, seed: int) -> float:
    spec = build_spec(name, hours=0.75, seed=seed)
    r = run(spec, plant_params=HifiParams(noise_scale=0.0))
    t0 = int(spec.notes["ramp_start_s"])
    return float(np.max(r.truth["T_sh_out"][t0:] - r.truth["T_sp"][t0:]))


@pytest.mark.parametrize("seed", [0, 1])
def test_overshoot_4_to_8_at_6mw_min_and_less_at_3mw_min(seed: int) -> None:
    fast = _peak_overshoot("ramp-6mw", seed)
    slow = _peak_overshoot("ramp-3mw", seed)
    assert 4.0 <= fast <= 8.0
    assert 0.0 < slow < fast


def test_bumpless_start_holds_a_steady_loop() -> None:
    s = dcs.initial_state(CFG, 517.0, 420.0, 2.5, 517.0)
    for _ in range(100):
        s, out = dcs.step(CFG, s, dcs.CascadePIInputs(517.0, 420.0, 517.0))
    assert out.u_kg_s == pytest.approx(2.5, abs=1e-12)
    assert out.T_dsh_sp == pytest.approx(420.0, abs=1e-12)
    assert out.ff == 0.0 and out.p + out.i == pytest.approx(out.u_kg_s)


def test_shut_valve_at_low_load_stays_exactly_shut_and_opens_without_windup() -> None:
    # SH outlet 6 degC below setpoint for an hour with noise on both measurements: the
    # demand must stay exactly 0 (the master tracks), and once the outlet is hot the valve
    # opens within seconds, not after unwinding an hour of integral.
    rng = np.random.default_rng(3)
    s = dcs.initial_state(CFG, 511.0, 410.0, 0.0, 517.0)
    for _ in range(3600):
        x = dcs.CascadePIInputs(511.0 + 0.15 * rng.standard_normal(),
                                410.0 + 0.3 * rng.standard_normal(), 517.0)
        s, out = dcs.step(CFG, s, x)
        assert out.u_kg_s == 0.0
    assert out.tracking and out.saturated
    opened_after = None
    for k in range(120):
        s, out = dcs.step(CFG, s, dcs.CascadePIInputs(519.0, 410.0, 517.0))
        if out.u_kg_s > 0.0:
            opened_after = k
            break
    assert opened_after is not None and opened_after <= 2


def test_full_valve_does_not_wind_up() -> None:
    s = dcs.initial_state(CFG, 517.0, 420.0, 5.0, 517.0)
    for _ in range(3600):  # far too hot for an hour: demand pinned at the top
        s, out = dcs.step(CFG, s, dcs.CascadePIInputs(560.0, 470.0, 517.0))
    assert out.u_kg_s == CFG.u_max_kg_s and out.saturated
    assert s.i_slave_kg_s <= CFG.u_max_kg_s
    came_off = None
    for k in range(60):  # once cold, the demand comes off the limit at once
        s, out = dcs.step(CFG, s, dcs.CascadePIInputs(510.0, 400.0, 517.0))
        if out.u_kg_s < CFG.u_max_kg_s:
            came_off = k
            break
    assert came_off is not None and came_off <= 2


def test_bad_measurement_holds_last_demand() -> None:
    s = dcs.initial_state(CFG, 520.0, 420.0, 3.0, 517.0)
    s, out = dcs.step(CFG, s, dcs.CascadePIInputs(520.0, 420.0, 517.0))
    s2, held = dcs.step(CFG, s, dcs.CascadePIInputs(float("nan"), 420.0, 517.0))
    assert held.held and held.u_kg_s == out.u_kg_s and s2 == s


@settings(max_examples=60, deadline=None)
@given(
    sh=st.lists(st.floats(480.0, 560.0), min_size=5, max_size=60),
    dsh=st.floats(350.0, 480.0),
    sp=st.floats(505.0, 525.0),
    u0=st.floats(0.0, 10.0),
)
def test_demand_always_within_limits_and_is_sum_of_terms(
    sh: list[float], dsh: float, sp: float, u0: float
) -> None:
    s = dcs.initial_state(CFG, sh[0], dsh, u0, sp)
    for x1 in sh:
        s, out = dcs.step(CFG, s, dcs.CascadePIInputs(x1, dsh, sp))
        assert CFG.u_min_kg_s <= out.u_kg_s <= CFG.u_max_kg_s
        assert CFG.u_min_kg_s <= s.i_slave_kg_s <= CFG.u_max_kg_s
        if not out.saturated:
            assert out.u_kg_s == pytest.approx(out.p + out.i, abs=1e-9)


def test_direction_hotter_means_more_spray() -> None:
    base = dcs.initial_state(CFG, 517.0, 420.0, 2.5, 517.0)
    _, hot = dcs.step(CFG, base, dcs.CascadePIInputs(520.0, 420.0, 517.0))
    _, cold = dcs.step(CFG, base, dcs.CascadePIInputs(514.0, 420.0, 517.0))
    assert hot.u_kg_s > 2.5 > cold.u_kg_s
    assert hot.T_dsh_sp < 420.0 < cold.T_dsh_sp
