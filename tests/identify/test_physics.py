"""Physical parameters: recovery from a paper-model plant with known parameters, confidence
intervals, and the identifiability decisions when the data do not excite a parameter."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from pipeline.identify import FitOptions, FitResult, NarxOptions, fit_ticks
from pipeline.plant.model import Disturbances, steady_state
from tests.identify.plants import PAPER_TRUE, paper_run

NO_NARX = FitOptions(narx=NarxOptions(enabled=False))


def test_paper_parameters_recovered_within_5_percent(paper_fit: FitResult) -> None:
    p = paper_fit.model.params
    for name in ("K2", "K3", "g1", "h_evap_c", "ua"):
        true = getattr(PAPER_TRUE, name)
        assert getattr(p, name) == pytest.approx(true, rel=0.05), name
    # d1_0 is the heat input at the reference t_ref the fit chose (inside the data):
    # pickup = K1 d1 - ua ((x1 + x2)/2 - t_ref), so K1 d1_0 + ua t_ref is invariant.
    assert p.K1 * p.d1_0 + p.ua * p.t_ref == pytest.approx(
        PAPER_TRUE.K1 * PAPER_TRUE.d1_0 + PAPER_TRUE.ua * PAPER_TRUE.t_ref, rel=0.05
    )
    assert paper_fit.report["params"]["K2"]["status"] == "identified"


def test_confidence_intervals_cover_the_truth(paper_fit: FitResult) -> None:
    p = paper_fit.model.params
    ci = paper_fit.model.ci95
    for name in ("K2", "K3", "g1", "h_evap_c", "ua"):
        half = ci[name]
        assert 0 < half < 0.05 * abs(getattr(PAPER_TRUE, name)), name
        # 95 % interval; allow twice its width so one unlucky parameter does not flake
        assert abs(getattr(p, name) - getattr(PAPER_TRUE, name)) <= 2 * half, name


def test_held_out_free_run_reaches_the_noise_floor(paper_fit: FitResult) -> None:
    # With the exact model, the free-run error is the SH outlet's measurement noise (0.1).
    e = paper_fit.report["held_out"]["physics"]
    assert e["free_run_x1_rmse"] < 0.13
    assert e["ticks"] == pytest.approx(0.2 * 6 * 3600, rel=0.02)


def test_steady_gain_matches_the_true_model(paper_fit: FitResult) -> None:
    # The derived spray gain against the true model's steady state at the same point.
    nom = paper_fit.report["nominal"]
    d = Disturbances(T_gt=nom["T_gt"], m_steam=nom["m_steam"], T_spray=nom["T_spray"],
                     T_dsh_in=nom["T_dsh_in"])
    w = nom["w"]
    a = steady_state(PAPER_TRUE, w + 0.05, 0.0, d)[0]
    b = steady_state(PAPER_TRUE, w - 0.05, 0.0, d)[0]
    true_gain = (a - b) / 0.1
    assert paper_fit.report["derived"]["spray_gain_degc_per_kg_s"] == pytest.approx(
        true_gain, rel=0.03
    )


def test_dsh_inlet_relation_is_the_linear_regression(paper_fit: FitResult) -> None:
    # d4_0, g4 fitted by least squares of T_dsh_in on T_gt: against numpy's polyfit on
    # the training ticks.
    data = paper_fit.data
    idx = np.concatenate([np.arange(a, b) for a, b in data.train])
    T_gt = data.columns["T_gt"][idx]
    T_in = data.columns["T_dsh_in"][idx]
    slope, icpt = np.polyfit(T_gt - paper_fit.model.params.T_gt0, T_in, 1)
    assert paper_fit.model.params.g4 == pytest.approx(slope, rel=1e-9)
    assert paper_fit.model.params.d4_0 == pytest.approx(icpt, rel=1e-9)


def _flatten(data: tuple[Any, ...], signal: str, value: float) -> tuple[Any, ...]:
    sig, t_ns, v, q, truth = data
    v = v.copy()
    v[:, sig.index(signal)] = value + 0.05 * np.random.default_rng(3).standard_normal(len(v))
    return sig, t_ns, v, q, truth


def test_no_spray_movement_holds_h_evap_and_warns() -> None:
    sig, t_ns, v, q, _ = paper_run(hours=2.0, seed=4, spray_kg_s=2.0)
    res = fit_ticks(sig, t_ns, v, q, NO_NARX)
    assert res.report["params"]["h_evap_c"]["status"] == "held"
    assert res.model.params.h_evap_c == 0.0  # the prior
    assert any("no spray movement" in w for w in res.report["warnings"])
    assert "h_evap_c" in res.model.fixed


def test_constant_gt_exhaust_holds_g1_and_warns() -> None:
    sig, t_ns, v, q, _ = _flatten(paper_run(hours=2.0, seed=6), "T_gt", 600.0)
    res = fit_ticks(sig, t_ns, v, q, NO_NARX)
    assert res.report["params"]["g1"]["status"] == "held"
    assert any("g1" in w for w in res.report["warnings"])


def test_unmeasured_dsh_outlet_holds_dsh_parameters() -> None:
    sig, t_ns, v, q, _ = paper_run(hours=3.0, seed=7)
    keep = [i for i, s in enumerate(sig) if s != "T_dsh_out"]
    sig2 = tuple(sig[i] for i in keep)
    res = fit_ticks(sig2, t_ns, v[:, keep], q[:, keep], FitOptions())
    st = {n: d["status"] for n, d in res.report["params"].items()}
    assert st["K3"] == "held" and st["ua"] == "held"
    # The SH outlet alone still determines the SH inertia over 3 h of load moves (with ua
    # held at 0 it absorbs the missing fall-off: a pseudo-true value, not PAPER_TRUE's).
    assert st["K2"] == "identified"
    assert res.model.narx is None
    assert "cannot be trained" in res.report["narx"]["status"]
    # Free-run still reported (x2 comes from the model's own DSH equation).
    assert np.isfinite(res.report["held_out"]["physics"]["free_run_x1_rmse"])
