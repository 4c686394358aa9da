"""The named scenarios: what each must contain, what the seed varies, closed-loop facts."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.plant.hifi import HifiParams
from pipeline.scenarios import SCENARIOS, build_spec, run, scenario_names, simulate_scenario
from pipeline.scenarios.tags import DIGITAL_STATES

NAMES = (
    "ramp-3mw", "ramp-6mw", "leak-persistent", "leak-onset", "leak-growing", "normal-day",
    "sensor-faults", "meter-offset", "training",
)


def test_every_named_scenario_exists() -> None:
    assert set(NAMES) == set(scenario_names())


@pytest.mark.parametrize("name", NAMES)
def test_every_scenario_simulates_a_short_run(name: str) -> None:
    r = simulate_scenario(name, hours=0.05, seed=3)
    assert r.n == 180
    assert np.all(np.diff(r.t_ns) == 1_000_000_000)
    for col, x in r.truth.items():
        assert np.all(np.isfinite(x)), col
    assert np.all((r.truth["u_cmd_kg_s"] >= 0) & (r.truth["u_cmd_kg_s"] <= 10))


def test_unknown_scenario_names_the_valid_ones() -> None:
    with pytest.raises(InputError) as e:
        build_spec("ramp-9mw")
    for name in NAMES:
        assert name in str(e.value)


@pytest.mark.parametrize("hours", [0.0, -1.0, float("nan"), 1e6])
def test_bad_hours_rejected(hours: float) -> None:
    with pytest.raises(InputError):
        build_spec("ramp-3mw", hours=hours)


@pytest.mark.parametrize("name", ["leak-persistent", "leak-onset", "leak-growing"])
def test_leak_scenarios_vary_size_and_onset_with_the_seed(name: str) -> None:
    sizes, onsets = [], []
    for seed in range(20):
        spec = build_spec(name, seed=seed)
        leak = spec.leak_kg_s
        assert leak.max() >= 0.3
        assert np.all(leak >= 0)
        sizes.append(round(float(leak.max()), 6))
        onsets.append(int(np.argmax(leak > 0)))
    assert len(set(sizes)) == 20
    if name != "leak-persistent":  # persistent: present from the start by definition
        assert len(set(onsets)) == 20
        assert min(onsets) > 0
    else:
        assert set(onsets) == {0}


def test_leak_persistent_is_the_papers_case() -> None:
    # Valve demand exactly zero before the load change, the leak visible as spray flow,
    # then the ramp near t = 2000 s makes the DCS open the valve.
    r = simulate_scenario("leak-persistent", seed=5)
    t_ramp = int(r.spec.notes["ramp_start_s"])
    assert 1800 <= t_ramp <= 2200
    u = r.truth["u_cmd_kg_s"]
    f = r.spec.notes["leak_kg_s"]
    assert np.all(u[:t_ramp] == 0.0)
    assert np.all(r.truth["valve_flow_kg_s"][:t_ramp] == 0.0)
    assert np.mean(r.measured["m_spray"][60:t_ramp]) == pytest.approx(f, abs=0.01)
    assert np.all(r.truth["T_sh_out"][:t_ramp] < r.truth["T_sp"][:t_ramp])
    assert u[t_ramp:].max() > 0.3
    assert r.truth["valve_flow_kg_s"][t_ramp:].max() > 0.1


def test_leak_onset_starts_healthy_and_the_dcs_takes_back_valve_flow() -> None:
    # Against the same run without the leak: once the loop has settled after the onset the
    # total water is the same and the valve passes the leak's worth less.
    spec = build_spec("leak-onset", hours=3.0, seed=2)
    quiet = HifiParams(noise_scale=0.0)
    leaky = run(spec, plant_params=quiet).truth
    healthy = run(replace(spec, leak_kg_s=np.zeros(spec.n)), plant_params=quiet).truth
    on = int(spec.notes["leak_onset_s"])
    f = spec.notes["leak_kg_s"]
    assert np.all(leaky["leak_kg_s"][:on] == 0.0)
    np.testing.assert_array_equal(leaky["T_sh_out"][:on], healthy["T_sh_out"][:on])
    late = slice(on + 1200, spec.n)
    taken = np.mean(healthy["valve_flow_kg_s"][late] - leaky["valve_flow_kg_s"][late])
    assert taken == pytest.approx(f, abs=0.05)
    total = np.mean(leaky["spray_kg_s"][late] - healthy["spray_kg_s"][late])
    assert abs(total) < 0.05
    # Meanwhile the uncommanded cooling disturbed the outlet, and the loop recovered.
    dip = np.min(leaky["T_sh_out"][on:on + 900] - healthy["T_sh_out"][on:on + 900])
    assert dip < -0.5
    assert np.max(np.abs(leaky["T_sh_out"][late] - healthy["T_sh_out"][late])) < 1.0


def test_leak_growing_grows_monotonically() -> None:
    spec = build_spec("leak-growing", seed=4)
    leak = spec.leak_kg_s
    assert np.all(np.diff(leak) >= 0)
    assert leak[-1] == pytest.approx(spec.notes["leak_kg_s"], rel=1e-3)


def test_normal_day_has_no_fault_and_follows_load() -> None:
    spec = build_spec("normal-day", seed=1)
    assert spec.hours == 24.0
    assert np.all(spec.leak_kg_s == 0) and spec.faults == ()
    assert spec.P_gt.max() - spec.P_gt.min() > 50.0


def test_sensor_faults_content() -> None:
    for seed, hours in itertools.product(range(5), (1.0, None)):
        spec = build_spec("sensor-faults", hours=hours, seed=seed)
        kinds = [f.kind for f in spec.faults]
        assert np.all(spec.leak_kg_s == 0)
        assert kinds.count("gap") == 1 and kinds.count("frozen") == 1
        gap = next(f for f in spec.faults if f.kind == "gap")
        frozen = next(f for f in spec.faults if f.kind == "frozen")
        assert gap.duration_s == 300.0
        assert frozen.signals == ("m_spray",) and 18 * 60 <= frozen.duration_s <= 22 * 60
        bad = [f for f in spec.faults if f.kind == "bad"]
        assert len(bad) >= 3 and all(f.text in DIGITAL_STATES for f in bad)
        assert kinds.count("spike") >= 5
        spans = sorted((f.start_s, f.start_s + max(f.duration_s, 1.0)) for f in spec.faults)
        assert all(a[1] <= b[0] for a, b in itertools.pairwise(spans))
    short = build_spec("sensor-faults", hours=0.5, seed=0)  # faults shrink, never overlap
    spans = sorted((f.start_s, f.start_s + max(f.duration_s, 1.0)) for f in short.faults)
    assert all(a[1] <= b[0] for a, b in itertools.pairwise(spans))


def test_training_mix() -> None:
    spec = build_spec("training", hours=24.0, seed=0)
    rate = np.diff(spec.P_gt) * 60.0  # MW/min, AGC wander included
    assert rate.max() > 5.0 and rate.min() < -5.0  # fast ramps both ways
    assert len(np.unique(spec.T_sp)) >= 2  # setpoint changes
    assert spec.leak_kg_s.max() >= 0.3 and (spec.leak_kg_s == 0).mean() > 0.3
    assert SCENARIOS["training"].default_hours == 120.0


def test_simulation_is_deterministic_and_seeded() -> None:
    a = simulate_scenario("leak-onset", hours=0.2, seed=11)
    b = simulate_scenario("leak-onset", hours=0.2, seed=11)
    c = simulate_scenario("leak-onset", hours=0.2, seed=12)
    for k in a.measured:
        assert np.array_equal(a.measured[k], b.measured[k]), k
    assert not np.array_equal(a.measured["T_sh_out"], c.measured["T_sh_out"])
