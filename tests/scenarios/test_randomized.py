"""Random plants (pipeline.scenarios.randomized): deterministic per seed, every kind
covered, every parameter inside its documented range, plants the DCS can run."""

from __future__ import annotations

import functools
from dataclasses import fields, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.plant.hifi import HifiParams
from pipeline.scenarios import randomized as rnd
from pipeline.scenarios.catalog import T_SP_C

BASE = HifiParams()
# One reporting seed of each kind (KIND_CYCLE: 0 large, 1 healthy, 2 small, 3 offset,
# 7 leak + offset).
SEEDS = {"leak-large": 10000, "healthy": 10001, "leak-small": 10002, "meter-offset": 10003,
         "leak-offset": 10007}


@functools.cache
def _case(seed: int) -> rnd.Case:
    return rnd.case(seed)


def _check_plant(p: HifiParams) -> None:
    """Every HifiParams field inside the range the module docstring documents."""
    for name, lo, hi in rnd.FACTORS:
        assert lo * getattr(BASE, name) <= getattr(p, name) <= hi * getattr(BASE, name), name
    for name, lo, hi in rnd.ABSOLUTE:
        assert lo <= getattr(p, name) <= hi, name
    assert rnd.SEGMENTS[0] <= p.n_segments <= rnd.SEGMENTS[1]
    assert p.p_steam_bar in rnd.STEAM_PRESSURES_BAR
    assert p.p_spray_bar - p.p_steam_bar in rnd.SPRAY_OVERPRESSURE_BAR
    fixed = {"steam_ref_kg_s", "P0_mw", "u_max_kg_s", "noise_scale", "T_gt0_c",
             "m_steam0_kg_s", "T_dsh_in0_c", "T_spray0_c"}
    for f in fields(HifiParams):
        if f.name in fixed:
            assert getattr(p, f.name) == getattr(BASE, f.name), f.name
    v = p.valve
    assert v.demand[0] == 0.0 and v.flow[0] == 0.0 and v.demand[-1] == p.u_max_kg_s
    assert rnd.VALVE_CAPACITY_KG_S[0] - 1e-6 <= v.flow[-1] <= rnd.VALVE_CAPACITY_KG_S[1] + 1e-6
    assert np.all(np.diff(v.flow) >= 0) and np.all(np.diff(v.demand) > 0)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_drawn_plants_and_profiles_stay_in_their_documented_ranges(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p, valve = rnd._draw_plant(rng)
    _check_plant(p)
    assert valve.family in rnd.VALVE_FAMILIES
    assert rnd.VALVE_AUTHORITY[0] <= valve.authority <= rnd.VALVE_AUTHORITY[1]
    assert rnd.VALVE_DEAD_ZONE[0] <= valve.dead_zone <= rnd.VALVE_DEAD_ZONE[1]
    gp = rnd._gt_for(p)  # the twin derives the exhaust flow from the load as the GT map did
    assert (gp.m_gas0_kg_s, gp.k_gas_kg_s_per_mw, gp.P0_mw) == (
        p.gas_ref_kg_s, p.gas_flow_per_mw, p.P0_mw)
    band = str(rng.choice(rnd.BANDS))
    P0 = float(rng.uniform(*rnd.BASE_LOAD_MW))
    T_s = float(rng.uniform(3.0, 10.0)) * 3600.0
    moves, agc = rnd._moves(rng, band, P0, T_s)
    assert moves and 0.2 <= agc <= 1.2
    assert all(r in (3.0, 4.0, 5.0, 6.0) and 100.0 <= target <= 200.0
               for _, target, r in moves)
    assert all(t0 < T_s for t0, _, _ in moves)
    ups = rnd.up_ramps(P0, moves)
    assert ups and 15.0 - 1e-9 <= ups[0][3] <= 30.0 + 1e-9  # the main up-ramp
    # ... as the profile has it: the load rises by that much over that time.
    from pipeline.scenarios.catalog import load_profile

    t0, t1, rate, size = ups[0]
    P = load_profile(round(T_s), P0, list(moves))
    assert P[min(int(t1), len(P) - 1)] - P[int(t0)] == pytest.approx(size, abs=rate / 60.0)
    h = rnd._onset_h(rng)
    assert rnd.EARLY_ONSET_H[0] <= h <= rnd.EARLY_ONSET_H[1] or (
        rnd.LATE_ONSET_H[0] <= h <= rnd.LATE_ONSET_H[1])


@pytest.mark.parametrize("kind", list(SEEDS))
def test_each_kind_has_its_faults_and_choices_in_range(kind: str) -> None:
    c = _case(SEEDS[kind])
    assert c.kind == kind == rnd.kind_of(c.seed)
    _check_plant(c.plant)
    assert rnd.DUCT_LOSS_C[0] <= c.plant.gas_duct_loss_c <= rnd.DUCT_LOSS_C[1]
    assert c.period_s in rnd.PERIODS_S and c.archive_mode in rnd.ARCHIVE_MODES
    assert c.heartbeat_s in rnd.HEARTBEATS_S and c.band in rnd.BANDS
    assert rnd.BASE_LOAD_MW[0] <= c.base_load_mw <= rnd.BASE_LOAD_MW[1]
    if c.band == "shut":
        assert c.demand_kg_s == 0
        assert rnd.SHUT_MARGIN_C[0] <= c.shut_margin_c <= rnd.SHUT_MARGIN_C[1]
    else:
        assert rnd.DEMAND_KG_S[0] <= c.demand_kg_s <= rnd.DEMAND_KG_S[1]
    spec = c.spec()
    assert spec.n == round(c.hours * 3600) and np.all(spec.T_sp == T_SP_C)
    assert spec.meter_offset_kg_s is not None  # always written: the truth says "no offset"
    if kind in rnd.LEAK_KG_S:
        lo, hi = rnd.LEAK_KG_S[kind]
        assert lo <= c.leak_kg_s <= hi and c.leak_onset_s is not None
        k = int(c.leak_onset_s)
        assert np.all(spec.leak_kg_s[:k + 1] == 0.0)
        assert spec.leak_kg_s[-1] == pytest.approx(c.leak_kg_s)
        assert c.hours >= max(3.0, c.leak_onset_s / 3600.0 + 1.0) - 1e-9
    else:
        assert c.leak_onset_s is None and np.all(spec.leak_kg_s == 0.0)
    if kind in ("meter-offset", "leak-offset"):
        assert rnd.OFFSET_KG_S[0] <= abs(c.offset_kg_s) <= rnd.OFFSET_KG_S[1]
        assert c.offset_onset_s is not None
        on = spec.meter_offset_kg_s[int(np.ceil(c.offset_onset_s)):]
        assert np.all(on == c.offset_kg_s)
        assert np.all(spec.meter_offset_kg_s[:int(c.offset_onset_s)] == 0.0)
    else:
        assert c.offset_onset_s is None and np.all(spec.meter_offset_kg_s == 0.0)
    if kind == "healthy":
        assert rnd.HEALTHY_H[0] <= c.hours <= rnd.HEALTHY_H[1] + 1e-9


def test_ten_consecutive_seeds_hold_every_kind_in_the_documented_mix() -> None:
    for first in (0, 10_000, 123_457):
        kinds = [rnd.kind_of(s) for s in range(first, first + 10)]
        assert {k: kinds.count(k) for k in rnd.KINDS} == {
            "leak-large": 2, "leak-small": 2, "healthy": 3, "meter-offset": 2,
            "leak-offset": 1}


def test_a_case_is_deterministic_and_seeds_differ() -> None:
    a = _case(SEEDS["leak-large"])
    b = rnd.case(SEEDS["leak-large"])  # drawn again from scratch
    assert a == b
    sa, sb = a.spec(), b.spec()
    np.testing.assert_array_equal(sa.P_gt, sb.P_gt)
    np.testing.assert_array_equal(sa.leak_kg_s, sb.leak_kg_s)
    others = [_case(s) for s in SEEDS.values() if s != a.seed]
    assert all(o.plant != a.plant for o in others)
    assert len({o.plant.ua_gas_kw_k for o in [a, *others]}) == len(SEEDS)


def test_the_probe_keeps_plants_the_cascade_pi_can_run() -> None:
    # The default plant runs; a slow actuator on a big valve into a big, slowly measured
    # mixing volume makes the cascade swing with growing amplitude: drawn again.
    ok = BASE
    gp = rnd._gt_for(ok)
    loss = rnd._solve_duct_loss(ok, gp, 140.0, 0.5, T_SP_C)
    assert loss is not None and rnd._probe_ok(ok.with_(gas_duct_loss_c=loss), gp, 140.0)
    bad = BASE.with_(valve=rnd.valve_curve("linear", 40.0, 1.0, 1.0, 0.0), valve_tau_s=20.0,
                     dsh_steam_kg=600.0, tc_dsh_tau_s=30.0, valve_rate_kg_s2=5.0)
    loss = rnd._solve_duct_loss(bad, gp, 140.0, 0.5, T_SP_C)
    assert loss is not None and not rnd._probe_ok(bad.with_(gas_duct_loss_c=loss), gp, 140.0)
    # The solved operating point holds: the steady plant needs the case's demand.
    from pipeline.plant.hifi import HifiPlant
    from pipeline.scenarios.sim import steady_spray

    c = _case(SEEDS["leak-small"])
    first = rnd._boundary(c.gt, c.base_load_mw)
    u = steady_spray(HifiPlant(c.plant.with_(noise_scale=0.0)), first, T_SP_C)
    assert u == pytest.approx(c.demand_kg_s, abs=0.01)


def test_valve_families_through_the_origin_to_their_capacity() -> None:
    x = np.linspace(0.0, 10.0, 101)
    for fam, shape in (("linear", 1.0), ("equal-percentage", 30.0), ("quick-opening", 2.5)):
        inherent = rnd.valve_curve(fam, 10.0, shape, 1.0, 0.0)  # authority 1: the inherent one
        q = inherent.flow_at(x)
        assert q[0] == 0.0 and q[-1] == pytest.approx(10.0)
        mid = float(inherent.flow_of(5.0))
        want = {"linear": 5.0, "equal-percentage": (30.0**0.5 - 1) / 29.0 * 10.0,
                "quick-opening": (1 - 0.5**2.5) * 10.0}[fam]
        assert mid == pytest.approx(want, rel=0.02)
        installed = rnd.valve_curve(fam, 10.0, shape, 0.3, 0.02)
        assert installed.flow_of(0.2) == 0.0  # the seat dead zone
        assert installed.flow_of(5.0) > mid  # a line's pressure drop opens the curve up
    with pytest.raises(ValueError, match="unknown valve family"):
        rnd.valve_curve("butterfly", 10.0, 1.0, 1.0, 0.0)


def test_simulated_truth_carries_the_leak_and_the_meter_offset() -> None:
    c = replace(_case(SEEDS["leak-offset"]), hours=0.2, leak_onset_s=200.0, leak_rise_s=10.0,
                offset_onset_s=400.0)
    r = rnd.simulate(c)
    spec = r.spec
    np.testing.assert_allclose(r.truth["leak_kg_s"], spec.leak_kg_s, atol=1e-12)
    assert spec.meter_offset_kg_s is not None
    np.testing.assert_array_equal(r.truth["meter_offset_kg_s"], spec.meter_offset_kg_s)
    assert r.truth["leak_kg_s"][-1] == pytest.approx(c.leak_kg_s)
    assert r.truth["meter_offset_kg_s"][-1] == c.offset_kg_s
