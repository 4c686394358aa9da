"""CUSUM threshold derivation against Monte Carlo simulation of the CUSUM itself."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.leakage import cusum


def _mc_run_lengths(nu: float, h: float, draw, runs: int = 3000, max_n: int = 40000,
                    seed: int = 0) -> np.ndarray:
    """Run lengths of ``runs`` independent CUSUMs S = max(0, S + x - nu) until S >= h."""
    rng = np.random.default_rng(seed)
    S = np.zeros(runs)
    stop = np.full(runs, -1)
    state = None
    for k in range(max_n):
        x, state = draw(rng, runs, state)
        S = np.maximum(0.0, S + x - nu)
        hit = (h <= S) & (stop < 0)
        stop[hit] = k + 1
        if (stop >= 0).all():
            break
    assert (stop >= 0).all(), "some runs never alarmed"
    return stop


@pytest.mark.parametrize(("arl0", "nu"), [(300.0, 0.05), (300.0, 0.15), (1000.0, 0.1)])
def test_threshold_gives_the_target_in_control_arl(arl0: float, nu: float) -> None:
    sigma = 0.1
    h = cusum.threshold(arl0, nu, sigma)
    runs = _mc_run_lengths(nu, h, lambda rng, n, s: (sigma * rng.standard_normal(n), None))
    se = runs.std() / math.sqrt(len(runs))
    assert abs(runs.mean() - arl0) < 3.5 * se + 0.02 * arl0, (runs.mean(), arl0)
    assert cusum.arl(0.0, nu, h, sigma) == pytest.approx(arl0, rel=1e-4)


def test_out_of_control_arl_is_the_detection_delay() -> None:
    sigma, nu = 0.1, 0.15
    h = cusum.threshold(5000.0, nu, sigma)
    for leak in (0.2, 0.3):
        runs = _mc_run_lengths(nu, h, lambda rng, n, s, m=leak: (m + sigma * rng.standard_normal(n),
                                                                 None))
        assert runs.mean() == pytest.approx(cusum.detection_delay_ticks(leak, nu, h, sigma),
                                            rel=0.05)


def test_long_run_sigma_keeps_autocorrelated_false_alarms_at_or_below_target() -> None:
    # AR(1) residuals phi = 0.8: the per-tick std alone gives far too many false alarms; the
    # long-run std sigma sqrt((1 + phi)/(1 - phi)) gives at least the target ARL0.
    sigma, phi, nu, arl0 = 0.1, 0.8, 0.1, 200.0
    s_lr = sigma * math.sqrt((1 + phi) / (1 - phi))

    def ar1(rng, n, s):
        s = np.zeros(n) if s is None else s
        s = phi * s + sigma * math.sqrt(1 - phi**2) * rng.standard_normal(n)
        return s, s

    naive = _mc_run_lengths(nu, cusum.threshold(arl0, nu, sigma), ar1, runs=1500)
    safe = _mc_run_lengths(nu, cusum.threshold(arl0, nu, sigma, s_lr), ar1, runs=1500)
    assert naive.mean() < 0.6 * arl0  # why the long-run std is needed
    assert safe.mean() >= arl0


def test_siegmund_agrees_with_the_chain_for_small_drift() -> None:
    h = cusum.threshold(1000.0, 0.05, 0.1)
    assert cusum.arl_siegmund(0.0, 0.05, h, 0.1) == pytest.approx(1000.0, rel=0.03)


def test_arl0_ticks_from_rate() -> None:
    assert cusum.arl0_ticks(0.01, 1.0) == pytest.approx(8.64e6)
    assert cusum.arl0_ticks(1.0, 30.0) == pytest.approx(2880.0)


def test_threshold_floor_and_errors() -> None:
    # Drift of 4 sigma: the noise alone essentially never accumulates; h floors at sigma.
    assert cusum.threshold(1e6, 0.4, 0.1) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        cusum.threshold(10.0, 0.0, 0.1)


@pytest.mark.parametrize("sigma", [0.02, 0.012, 0.005])
def test_quiet_residuals_give_a_threshold_not_an_error(sigma: float) -> None:
    # The design drift (0.15 kg/s) is 7-30 sigma: the chain never leaves zero, I - Q is
    # singular in floating point. The ARL is unbounded, not an exception.
    assert cusum.arl(0.0, 0.15, sigma, sigma) == math.inf
    h = cusum.threshold(cusum.arl0_ticks(0.01, 1.0), 0.15, sigma, sigma)
    assert h == pytest.approx(sigma)
