"""FittedPlant, the twin's plant: DESIGN section 4 protocol, equilibrium and step response
against the model's own functions, valve and leak, and the no-argument construction."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.identify import FittedModel, FittedPlant, save_model
from pipeline.plant.model import Disturbances, PaperParams, simulate, steady_state
from pipeline.plant.valve import ValveCurve

P = PaperParams(h_evap_c=500.0, ua=40.0, K3=1 / 300)
FIRST = {"T_gt": 600.0, "m_steam": 65.0, "T_spray": 165.0, "T_dsh_in": 470.0, "u_cmd": 2.0}
D = Disturbances(T_gt=600.0, m_steam=65.0, T_spray=165.0, T_dsh_in=470.0)


def test_protocol_and_equilibrium() -> None:
    plant = FittedPlant(FittedModel(params=P))
    m0 = plant.reset({k: v for k, v in FIRST.items()})  # no temperatures: starts in balance
    x1, x2 = steady_state(P, 2.0, 0.0, D)
    assert m0["T_sh_out"] == pytest.approx(x1) and m0["T_dsh_out"] == pytest.approx(x2)
    for _ in range(50):
        m = plant.step(2.0, FIRST, 1.0)
    assert set(m) == {"T_sh_out", "T_dsh_out", "m_spray", "u_cmd"}
    assert m["T_sh_out"] == pytest.approx(x1, abs=1e-9)


def test_step_response_is_the_models_simulation() -> None:
    plant = FittedPlant(FittedModel(params=P))
    plant.reset(FIRST)
    x0 = steady_state(P, 2.0, 0.0, D)
    n = 600
    ref1, _ref2 = simulate(P, x0, np.full(n, 3.0), np.zeros(n), D, 1.0)
    got = [plant.step(3.0, FIRST, 1.0)["T_sh_out"] for _ in range(n - 1)]
    assert np.allclose(got, ref1[1:], atol=1e-9)


def test_valve_curve_and_leak() -> None:
    valve = ValveCurve((0.0, 2.0, 10.0), (0.0, 1.0, 9.0))
    plant = FittedPlant(FittedModel(params=P, valve=valve))
    plant.reset(FIRST)
    m = plant.step(4.0, {**FIRST, "leak_kg_s": 0.5}, 1.0)
    assert m["m_spray"] == pytest.approx(valve.flow_of(4.0) + 0.5)
    for _ in range(3000):
        m = plant.step(4.0, {**FIRST, "leak_kg_s": 0.5}, 1.0)
    # the leak cools like spray: the equilibrium of valve flow + leak
    assert m["T_sh_out"] == pytest.approx(steady_state(P, valve.flow_of(4.0), 0.5, D)[0],
                                          abs=1e-6)


def test_missing_disturbances_hold_the_last_value() -> None:
    plant = FittedPlant(FittedModel(params=P))
    plant.reset(FIRST)
    a = plant.step(2.0, FIRST, 1.0)
    b = plant.step(2.0, {"T_gt": float("nan")}, 1.0)  # everything missing or NaN
    assert b["T_sh_out"] == pytest.approx(a["T_sh_out"], abs=1e-9)


def test_long_ticks_are_substepped_stably() -> None:
    fast = PaperParams(K3=1 / 50)  # K3 d7 dt = 20 at 15 s: plain RK4 would explode
    plant = FittedPlant(FittedModel(params=fast))
    plant.reset(FIRST)
    for _ in range(200):
        m = plant.step(3.0, FIRST, 15.0)
    assert m["T_sh_out"] == pytest.approx(steady_state(fast, 3.0, 0.0, D)[0], abs=1e-6)


def test_built_with_no_arguments_from_the_environment(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "model.toml"
    save_model(FittedModel(params=P), path)
    monkeypatch.setenv("HRSG_PLANT_MODEL", str(path))
    plant = FittedPlant()
    assert plant.model.params == P
    assert FittedPlant.from_file(path).model.params == P
    monkeypatch.delenv("HRSG_PLANT_MODEL")
    with pytest.raises(InputError, match="HRSG_PLANT_MODEL"):
        FittedPlant()
