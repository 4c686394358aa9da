"""The high-fidelity plant (IAPWS mixing, metal, transport delay, sensor lags), which the
paper model cannot represent exactly: physical gains against the plant's own steady states,
and the NARX goals of issue 7 on a day of the ``training`` scenario."""

from __future__ import annotations

from typing import Any

import pytest

from pipeline.identify import FitOptions, FitResult, NarxOptions, fit_ticks
from pipeline.identify.physics import derived
from pipeline.plant import gt
from pipeline.plant.hifi import HifiParams, HifiPlant
from tests.identify.plants import scenario_ticks


@pytest.fixture(scope="module")
def hifi_physics() -> FitResult:
    sig, t, v, q, _ = scenario_ticks("training", hours=6.0, seed=4)
    return fit_ticks(sig, t, v, q, FitOptions(narx=NarxOptions(enabled=False)))


def _plant_steady(load_mw: float, u_kg_s: float) -> tuple[float, float, dict[str, float]]:
    gp = gt.GTParams()
    o = gt.outputs(gp, gt.initial_state(gp, load_mw), load_mw)
    first = {"T_gt": o.T_gt_c, "m_steam": o.m_steam_kg_s, "T_dsh_in": o.T_dsh_in_c,
             "T_spray": o.T_spray_c, "m_gas_kg_s": o.m_gas_kg_s, "P_gt": load_mw,
             "u_cmd": u_kg_s}
    plant = HifiPlant(HifiParams(noise_scale=0.0))
    plant.reset(first)
    return plant.x1, plant.w, first


def test_spray_and_gt_gains_match_the_plant(hifi_physics: FitResult) -> None:
    # Steady states of the plant itself (its reset solves for them) at the mid load,
    # against the identified model's steady-state gains at the same boundary values.
    x_a, w_a, first = _plant_steady(150.0, 2.0)
    x_b, w_b, _ = _plant_steady(150.0, 3.0)
    plant_spray_gain = (x_b - x_a) / (w_b - w_a)
    w = 0.5 * (w_a + w_b)
    nominal = {"w": w, "m_steam": first["m_steam"], "T_gt": first["T_gt"],
               "T_spray": first["T_spray"], "T_dsh_in": first["T_dsh_in"]}
    model = derived(hifi_physics.model.params, nominal)
    assert -9.0 < plant_spray_gain < -4.0  # DESIGN section 5: -5 to -8 degC per kg/s
    assert model["spray_gain_degc_per_kg_s"] == pytest.approx(plant_spray_gain, rel=0.15)
    # dominant time constant of DESIGN section 5 (60-180 s)
    assert 60.0 < model["tau_sh_s"] < 180.0


def test_physics_alone_follows_the_plant_within_a_degree(hifi_physics: FitResult) -> None:
    e = hifi_physics.report["held_out"]["physics"]
    assert e["free_run_x1_rmse"] < 1.0
    assert e["one_step_x1_rmse"] < 0.3  # the thermocouple noise is 0.15


@pytest.mark.slow
def test_narx_goals_on_a_day_of_the_training_scenario() -> None:
    # Issue 7: held-out free-run RMSE of T_sh_out <= 0.5 degC with the NARX term, at least
    # 30 % lower than physics alone (24 h, 80/20 by time; ~20 s, hence slow).
    sig, t, v, q, _ = scenario_ticks("training", hours=24.0, seed=1)
    res = fit_ticks(sig, t, v, q, FitOptions())
    ho: dict[str, Any] = res.report["held_out"]
    assert res.model.narx is not None
    assert ho["narx"]["free_run_x1_rmse"] <= 0.5
    assert ho["narx"]["free_run_x1_rmse"] <= 0.7 * ho["physics"]["free_run_x1_rmse"]


def test_fitted_twin_reproduces_the_plant_in_closed_loop(hifi_physics: FitResult) -> None:
    # What-if credibility: the plant's DCS cascade on the fitted twin, driven by the
    # disturbances of another run, regulates like it did on the plant itself (DESIGN 7 KPIs).
    import numpy as np

    from pipeline import kpi
    from pipeline.identify import FittedPlant
    from pipeline.plant import dcs
    from pipeline.scenarios import simulate_scenario

    run = simulate_scenario("training", hours=3.0, seed=9)
    tr, meas = run.truth, run.measured
    plant = FittedPlant(hifi_physics.model)
    first = {k: float(meas[k][0]) for k in ("T_sh_out", "T_dsh_out", "T_gt", "m_steam",
                                             "T_dsh_in", "T_spray", "u_cmd")}
    m = plant.reset(first)
    cfg = dcs.CascadePIConfig()
    st = dcs.initial_state(cfg, m["T_sh_out"], m["T_dsh_out"], first["u_cmd"],
                           float(tr["T_sp"][0]))
    x1 = np.empty(run.n)
    for k in range(run.n):
        st, out = dcs.step(cfg, st, dcs.CascadePIInputs(m["T_sh_out"], m["T_dsh_out"],
                                                        float(tr["T_sp"][k]), 1.0))
        dist = {s: float(meas[s][k]) for s in ("T_gt", "m_steam", "T_dsh_in", "T_spray")}
        dist["leak_kg_s"] = float(tr["leak_kg_s"][k])
        m = plant.step(out.u_kg_s, dist, 1.0)
        x1[k] = m["T_sh_out"]
    twin = kpi.rmse(x1 - tr["T_sp"])
    real = kpi.rmse(tr["T_sh_out"] - tr["T_sp"])
    assert twin == pytest.approx(real, rel=0.2)
    assert np.max(x1) == pytest.approx(np.max(tr["T_sh_out"]), abs=1.5)
