"""The high-fidelity plant against physics (IAPWS-IF97 via ``iapws``) and plant experience.

Ranges asserted here are DESIGN section 5's realistic magnitudes; the mixing and energy
checks compare against ``iapws`` directly, not against our own tables.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from iapws import IAPWS97
from scipy.optimize import curve_fit

from pipeline.plant import gt
from pipeline.plant.hifi import HifiParams, HifiPlant

QUIET = HifiParams(noise_scale=0.0)
MEASURED = ("T_sh_out", "T_dsh_out", "m_spray", "u_cmd")


def h_steam(T_c: float, p_bar: float = 100.0) -> float:
    return float(IAPWS97(P=p_bar / 10, T=T_c + 273.15).h)


def T_from_h(h: float, p_bar: float = 100.0) -> float:
    return float(IAPWS97(P=p_bar / 10, h=h).T) - 273.15


def boundary(P_mw: float) -> dict[str, float]:
    p = gt.GTParams()
    o = gt.outputs(p, gt.initial_state(p, P_mw), P_mw)
    return {"T_gt": o.T_gt_c, "m_gas_kg_s": o.m_gas_kg_s, "m_steam": o.m_steam_kg_s,
            "T_dsh_in": o.T_dsh_in_c, "T_spray": o.T_spray_c, "P_gt": P_mw}


@pytest.mark.parametrize("case", [
    {"m_steam": 65.0, "T_dsh_in": 423.0, "T_spray": 165.0},
    {"m_steam": 45.0, "T_dsh_in": 470.0, "T_spray": 150.0},
    {"m_steam": 80.0, "T_dsh_in": 440.0, "T_spray": 180.0},
], ids=["nominal", "low-flow-hot", "high-flow"])
def test_mixing_balance_matches_iapws_over_the_spray_range(case: dict[str, float]) -> None:
    # Adiabatic mixing with IF97 enthalpies: the spray water is heated, evaporated and
    # superheated. Steady DSH outlet vs an independent iapws computation, 0-10 kg/s.
    plant = HifiPlant(QUIET)
    for u in np.linspace(0.0, 10.0, 11):
        plant.reset({**case, "u_cmd": float(u)})
        tr = plant.truth
        w = tr.spray_kg_s
        h_mix = (case["m_steam"] * h_steam(case["T_dsh_in"])
                 + w * float(IAPWS97(P=12.5, T=case["T_spray"] + 273.15).h)) / (case["m_steam"] + w)
        assert tr.T_dsh_out == pytest.approx(T_from_h(h_mix), abs=0.3), f"u={u}"


def test_steady_state_conserves_energy() -> None:
    # Heat released by the gas = heat taken by the steam between DSH inlet and SH outlet
    # (water included), each side computed independently with iapws.
    plant = HifiPlant(QUIET)
    b = boundary(150.0)
    plant.reset({**b, "u_cmd": 2.5, "leak_kg_s": 0.3})
    tr = plant.truth
    m, w = b["m_steam"], tr.spray_kg_s
    h_w = float(IAPWS97(P=12.5, T=b["T_spray"] + 273.15).h)
    steam_gain_kw = (m + w) * h_steam(tr.T_sh_out) - m * h_steam(b["T_dsh_in"]) - w * h_w
    gas_loss_kw = b["m_gas_kg_s"] * plant.params.cp_gas_kj_kg_k * (b["T_gt"] - plant.T_gas_out)
    assert tr.q_gas_kw == pytest.approx(tr.q_steam_kw, rel=1e-6)  # metal in steady state
    assert steam_gain_kw == pytest.approx(gas_loss_kw, rel=2e-3)
    assert steam_gain_kw == pytest.approx(tr.q_gas_kw, rel=2e-3)
    # A long run at constant inputs stays at that steady state.
    x1 = tr.T_sh_out
    for _ in range(600):
        plant.step(2.5, {}, 1.0)
    assert plant.truth.T_sh_out == pytest.approx(x1, abs=1e-6)


def _fopdt(t: np.ndarray, K: float, tau: float, theta: float) -> np.ndarray:
    return np.where(t > theta, K * (1.0 - np.exp(-(t - theta) / tau)), 0.0)


def test_spray_step_gain_time_constant_and_dead_time() -> None:
    # +1 kg/s spray demand at the nominal point, measured SH outlet (thermocouple included).
    plant = HifiPlant(QUIET)
    m0 = plant.reset({**boundary(150.0), "u_cmd": 2.5})
    w0 = plant.truth.spray_kg_s
    y = np.array([plant.step(3.5, {}, 1.0)["T_sh_out"] - m0["T_sh_out"] for _ in range(1800)])
    dw = plant.truth.spray_kg_s - w0
    t = np.arange(1, 1801, dtype=float)
    (K, tau, theta), _ = curve_fit(_fopdt, t, y, p0=(-6.0, 100.0, 15.0))
    assert -8.0 <= y[-1] <= -5.0  # per +1 kg/s of demand
    assert -8.0 <= y[-1] / dw <= -5.0  # per +1 kg/s of water
    assert 60.0 <= tau <= 180.0
    assert 10.0 <= theta <= 30.0
    assert pytest.approx(y[-1], rel=0.05) == K


def test_gt_load_step_raises_open_loop_outlet_8_to_12() -> None:
    gp = gt.GTParams()
    plant = HifiPlant(QUIET)
    s = gt.initial_state(gp, 150.0)
    m0 = plant.reset({**boundary(150.0), "u_cmd": 2.5})
    y = []
    for _ in range(2400):
        s, o = gt.step(gp, s, 175.0, 1.0)
        m = plant.step(2.5, {"T_gt": o.T_gt_c, "m_gas_kg_s": o.m_gas_kg_s,
                             "m_steam": o.m_steam_kg_s, "T_dsh_in": o.T_dsh_in_c,
                             "T_spray": o.T_spray_c}, 1.0)
        y.append(m["T_sh_out"] - m0["T_sh_out"])
    assert 8.0 <= y[-1] <= 12.0
    assert 8.0 <= max(y) <= 12.5  # the transient peak stays plausible too


@pytest.mark.parametrize("load_mw", [100.0, 150.0])
def test_half_kg_leak_with_valve_shut_cools_outlet_2_to_6(load_mw: float) -> None:
    plant = HifiPlant(QUIET)
    b = boundary(load_mw)
    x_healthy = plant.reset({**b, "u_cmd": 0.0})["T_sh_out"]
    assert plant.truth.valve_flow_kg_s == 0.0
    y = [plant.step(0.0, {"leak_kg_s": 0.5}, 1.0) for _ in range(1800)]
    drop = x_healthy - y[-1]["T_sh_out"]
    assert 2.0 <= drop <= 6.0
    # The leak passes the flow meter although the valve is shut.
    assert y[-1]["m_spray"] == pytest.approx(0.5, abs=1e-6)
    assert y[-1]["u_cmd"] == 0.0
    assert plant.truth.valve_flow_kg_s == 0.0


def test_external_plant_protocol() -> None:
    plant = HifiPlant()  # built with no arguments
    m = plant.reset({})
    assert set(MEASURED) <= set(m)
    assert all(isinstance(v, float) and math.isfinite(v) for v in m.values())
    m2 = plant.step(2.0, {"T_gt": 600.0, "m_steam": 65.0, "leak_kg_s": 0.2}, 1.0)
    assert set(MEASURED) <= set(m2)
    assert m2["u_cmd"] == 2.0
    assert plant.truth.leak_kg_s == 0.2


def test_missing_or_nan_disturbances_hold() -> None:
    a = HifiPlant(QUIET)
    b = HifiPlant(QUIET)
    start = {**boundary(140.0), "u_cmd": 2.0}
    a.reset(start)
    b.reset(start)
    for _ in range(50):
        ya = a.step(2.0, {}, 1.0)
        yb = b.step(2.0, {"T_gt": float("nan"), "m_steam": float("nan")}, 1.0)
    assert ya == yb


def test_noise_is_seeded_and_has_the_stated_sigma() -> None:
    p = HifiParams(seed=7)
    a, b, c = HifiPlant(p), HifiPlant(p), HifiPlant(p.with_(seed=8))
    q = HifiPlant(p.with_(noise_scale=0.0))
    for pl in (a, b, c, q):
        pl.reset({"u_cmd": 2.5})
    ra = np.array([[a.step(2.5, {}, 1.0)[k] for k in MEASURED] for _ in range(3000)])
    rb = np.array([[b.step(2.5, {}, 1.0)[k] for k in MEASURED] for _ in range(3000)])
    rc = np.array([[c.step(2.5, {}, 1.0)[k] for k in MEASURED] for _ in range(3000)])
    rq = np.array([[q.step(2.5, {}, 1.0)[k] for k in MEASURED] for _ in range(3000)])
    assert np.array_equal(ra, rb)
    assert not np.array_equal(ra, rc)
    err = ra - rq  # steady state: the difference is the noise alone
    assert np.std(err[:, 0]) == pytest.approx(p.noise_T_sh_c, rel=0.1)
    assert np.std(err[:, 1]) == pytest.approx(p.noise_T_dsh_c, rel=0.1)
    assert np.std(err[:, 2]) == pytest.approx(p.noise_spray_kg_s, rel=0.1)
    assert abs(np.mean(err[:, 0])) < 0.02


def test_transport_delay_and_valve_lag_order_the_response() -> None:
    # After a spray step the DSH outlet moves first, the SH inlet only after the plug-flow
    # delay (pipe mass / flow), the SH outlet later still.
    plant = HifiPlant(QUIET)
    plant.reset({"u_cmd": 2.5})
    t0 = plant.truth
    delay_s = plant.params.pipe_steam_kg / (65.0 + t0.spray_kg_s)
    dsh, shin = [], []
    for _ in range(60):
        plant.step(4.0, {}, 1.0)
        dsh.append(plant.truth.T_dsh_out - t0.T_dsh_out)
        shin.append(plant.truth.T_sh_in - t0.T_sh_in)
    first_dsh = next(i for i, v in enumerate(dsh) if v < -0.5)
    first_in = next(i for i, v in enumerate(shin) if v < -0.5)
    assert first_dsh < 6
    assert first_in - first_dsh == pytest.approx(delay_s, abs=3.0)
