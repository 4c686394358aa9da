"""The torch twin of the paper's model against the numpy model (pipeline.plant.model), the
exact integrator against scipy's ODE solver, the valve curve against ValveCurve."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from pipeline.pinn.config import PinnConfig
from pipeline.pinn.model import (
    Dist,
    HeldStepper,
    coeffs,
    compose_ahead,
    derivatives,
    exact_step,
    rk4_affine,
    rk4_held,
    rk4_step,
    step_consts,
    valve_flow,
)
from pipeline.pinn.series import valve_flow_scalar
from pipeline.plant import model as npm
from pipeline.plant.valve import ValveCurve

PAPER = npm.PaperParams()
EXTENDED = npm.PaperParams(h_evap_c=560.0, ua=48.0, m_in=30.0, d3=15.0, K2=1.0e-4,
                           K3=1 / 300.0)
CFG = PinnConfig()


def sample(n: int = 64, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "x1": rng.uniform(490, 540, n), "x2": rng.uniform(420, 480, n),
        "w": rng.uniform(0, 8, n), "T_gt": rng.uniform(560, 640, n),
        "m": rng.uniform(40, 90, n), "d4": rng.uniform(440, 500, n),
        "d5": rng.uniform(140, 180, n), "d6": rng.uniform(-0.1, 0.1, n),
    }


def t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a)


@pytest.mark.parametrize("p", [PAPER, EXTENDED], ids=["paper", "extended"])
def test_derivatives_and_rk4_equal_numpy(p: npm.PaperParams) -> None:
    s = sample()
    dn = npm.Disturbances(T_gt=s["T_gt"], m_steam=s["m"], T_spray=s["d5"], T_dsh_in=s["d4"],
                          dT_dsh_in_dt=s["d6"])
    dt = Dist(T_gt=t(s["T_gt"]), m_steam=t(s["m"]), T_dsh_in=t(s["d4"]), T_spray=t(s["d5"]),
              dT_dsh_in_dt=t(s["d6"]))
    k = coeffs(p, CFG, None)
    a = npm.derivatives(p, s["x1"], s["x2"], s["w"], 0.0, dn)
    b = derivatives(p, k, t(s["x1"]), t(s["x2"]), t(s["w"]), dt)
    np.testing.assert_allclose(b[0].numpy(), a[0], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(b[1].numpy(), a[1], rtol=1e-13, atol=1e-15)
    a = npm.rk4_step(p, s["x1"], s["x2"], s["w"], 0.0, dn, 1.0)
    b = rk4_step(p, k, t(s["x1"]), t(s["x2"]), t(s["w"]), dt, 1.0)
    np.testing.assert_allclose(b[0].numpy(), a[0], rtol=1e-14)
    np.testing.assert_allclose(b[1].numpy(), a[1], rtol=1e-14)
    # A zero correction is the paper's model exactly.
    kz = coeffs(p, CFG, torch.zeros(5, dtype=torch.float64))
    c = derivatives(p, kz, t(s["x1"]), t(s["x2"]), t(s["w"]), dt)
    torch.testing.assert_close(c[0], derivatives(p, k, t(s["x1"]), t(s["x2"]), t(s["w"]), dt)[0])


@pytest.mark.parametrize("p", [PAPER, EXTENDED], ids=["paper", "extended"])
@pytest.mark.parametrize("h", [1.0, 10.0, 60.0])
def test_exact_step_matches_scipy_ode_solution(p: npm.PaperParams, h: float) -> None:
    s = sample(8, seed=1)
    corr = torch.tensor([0.3, -0.2, 0.4, 0.1, -0.3], dtype=torch.float64)
    k = coeffs(p, CFG, corr)
    kf = {n: float(getattr(k, n)) for n in ("K2", "K3", "spray", "heat", "dsh")}
    dt = Dist(T_gt=t(s["T_gt"]), m_steam=t(s["m"]), T_dsh_in=t(s["d4"]), T_spray=t(s["d5"]),
              dT_dsh_in_dt=t(s["d6"]))
    x1, x2 = exact_step(p, k, t(s["x1"]), t(s["x2"]), t(s["w"]), step_consts(p, dt), h)
    for i in range(8):
        d1 = p.d1_0 + p.g1 * (s["T_gt"][i] - p.T_gt0)
        d7 = s["m"][i] + s["w"][i]

        def f(_t: float, x: np.ndarray, i: int = i, d1: float = d1, d7: float = d7) -> list:  # type: ignore[type-arg]
            pick = p.K1 * d1 + kf["heat"] - p.ua * (0.5 * (x[0] + x[1]) - p.t_ref)
            dx1 = kf["K2"] * (pick + d7 * (x[1] - x[0]) - p.d3)
            mix = d7 * (s["d4"][i] - x[1]) - kf["spray"] * s["w"][i] * (
                s["d4"][i] - s["d5"][i] + p.h_evap_c)
            dx2 = kf["K3"] * (mix + p.m_in * s["d6"][i] + d7 * kf["dsh"])
            return [dx1, dx2]

        sol = solve_ivp(f, (0.0, h), [s["x1"][i], s["x2"][i]], method="DOP853",
                        rtol=1e-12, atol=1e-10)
        assert x1[i].item() == pytest.approx(sol.y[0, -1], abs=1e-7)
        assert x2[i].item() == pytest.approx(sol.y[1, -1], abs=1e-7)


@pytest.mark.parametrize("p", [PAPER, EXTENDED], ids=["paper", "extended"])
def test_held_stepper_equals_exact_step(p: npm.PaperParams) -> None:
    s = sample(16, seed=2)
    H = 4
    corr = torch.tensor([-0.5, 0.2, 0.1, -0.4, 0.6], dtype=torch.float64)
    cols = {k: torch.from_numpy(np.tile(v[:, None], (1, H))) for k, v in s.items()}
    d = Dist(T_gt=cols["T_gt"], m_steam=cols["m"], T_dsh_in=cols["d4"], T_spray=cols["d5"],
             dT_dsh_in_dt=cols["d6"])
    hs = HeldStepper(p, CFG, corr, d, 10.0)
    d0 = Dist(T_gt=t(s["T_gt"]), m_steam=t(s["m"]), T_dsh_in=t(s["d4"]), T_spray=t(s["d5"]),
              dT_dsh_in_dt=t(s["d6"]))
    ref = exact_step(p, coeffs(p, CFG, corr), t(s["x1"]), t(s["x2"]), t(s["w"]),
                     step_consts(p, d0), 10.0)
    got = hs.step(2, t(s["x1"]), t(s["x2"]), t(s["w"]))
    torch.testing.assert_close(got[0], ref[0], rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(got[1], ref[1], rtol=1e-12, atol=1e-9)


def test_valve_curves_equal_valvecurve() -> None:
    v = ValveCurve(demand=(0.0, 0.2, 1.0, 2.0, 5.0, 10.0), flow=(0.0, 0.0, 0.55, 1.4, 4.55, 10.0))
    u = np.linspace(-1.0, 12.0, 131)
    ref = v.flow_at(u)
    got = valve_flow(torch.tensor(v.demand, dtype=torch.float64),
                     torch.tensor(v.flow, dtype=torch.float64), t(u)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)
    scal = [valve_flow_scalar(v.demand, v.flow, float(x)) for x in u]
    np.testing.assert_allclose(scal, ref, rtol=1e-13, atol=1e-13)
    lin = ValveCurve.linear(0.9)
    np.testing.assert_allclose([valve_flow_scalar(lin.demand, lin.flow, float(x)) for x in u],
                               lin.flow_at(u), rtol=1e-13, atol=1e-13)


def test_valve_flow_is_differentiable_in_the_demand() -> None:
    v = ValveCurve(demand=(0.0, 1.0, 3.0), flow=(0.0, 0.5, 2.5))
    u = torch.tensor([0.5, 2.0], dtype=torch.float64, requires_grad=True)
    valve_flow(torch.tensor(v.demand, dtype=torch.float64),
               torch.tensor(v.flow, dtype=torch.float64), u).sum().backward()
    assert u.grad is not None
    np.testing.assert_allclose(u.grad.numpy(), [0.5, 1.0])


@pytest.mark.parametrize("p", [PAPER, EXTENDED], ids=["paper", "extended"])
def test_rk4_held_equals_rk4_step(p: npm.PaperParams) -> None:
    s = sample(32, seed=3)
    corr = torch.tensor([0.2, -0.4, 0.3, 0.5, -0.1], dtype=torch.float64)
    k = coeffs(p, CFG, corr)
    d = Dist(T_gt=t(s["T_gt"]), m_steam=t(s["m"]), T_dsh_in=t(s["d4"]), T_spray=t(s["d5"]),
             dT_dsh_in_dt=t(s["d6"]))
    a = rk4_step(p, k, t(s["x1"]), t(s["x2"]), t(s["w"]), d, 1.0)
    b = rk4_held(p, k, t(s["x1"]), t(s["x2"]), t(s["w"]), d, 1.0)
    torch.testing.assert_close(b[0], a[0], rtol=1e-13, atol=1e-10)
    torch.testing.assert_close(b[1], a[1], rtol=1e-13, atol=1e-10)


@pytest.mark.parametrize("m", [1, 5, 16])
def test_composed_affine_maps_equal_stepping_tick_by_tick(m: int) -> None:
    s = sample(40, seed=4)
    corr = torch.tensor([0.1, -0.2, 0.3, 0.1, 0.05], dtype=torch.float64)
    k = coeffs(EXTENDED, CFG, corr)
    d = Dist(T_gt=t(s["T_gt"]), m_steam=t(s["m"]), T_dsh_in=t(s["d4"]), T_spray=t(s["d5"]),
             dT_dsh_in_dt=t(s["d6"]))
    one = rk4_affine(EXTENDED, k, t(s["w"]), d, 1.0)
    y = one.apply(t(s["x1"]), t(s["x2"]))
    z = rk4_held(EXTENDED, k, t(s["x1"]), t(s["x2"]), t(s["w"]), d, 1.0)
    torch.testing.assert_close(y[0], z[0], rtol=1e-13, atol=1e-10)
    f = compose_ahead(one, m)
    assert f.a11.shape[-1] == 40 - m + 1
    for start in (0, 7, 40 - m):
        a, b = t(s["x1"][start:start + 1]), t(s["x2"][start:start + 1])
        for j in range(start, start + m):
            dj = Dist(T_gt=d.T_gt[j], m_steam=d.m_steam[j], T_dsh_in=d.T_dsh_in[j],
                      T_spray=d.T_spray[j], dT_dsh_in_dt=d.dT_dsh_in_dt[j])  # type: ignore[index]
            a, b = rk4_held(EXTENDED, k, a, b, t(s["w"])[j], dj, 1.0)
        got = f.shift(start, start + 1).apply(t(s["x1"][start:start + 1]),
                                              t(s["x2"][start:start + 1]))
        torch.testing.assert_close(got[0], a, rtol=1e-13, atol=1e-9)
        torch.testing.assert_close(got[1], b, rtol=1e-13, atol=1e-9)
