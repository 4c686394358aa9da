"""Confidence intervals and statuses against what the data really determine: the spread of
the estimates over independent measurement-noise seeds on the same plant trajectory (a
95 % interval must hold it), the small-sample covariance against explicit delete-one-
cluster refits (numpy's least squares), and the physical bounds of ``ua`` and ``h_evap_c``."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from pipeline.identify import FitOptions, NarxOptions, fit_ticks
from pipeline.identify.physics import FLOOR, PhysicsOptions, cluster_covariance
from pipeline.plant.model import PaperParams
from tests.identify.plants import PAPER_TRUE, paper_run

SEEDS = 16  # independent noise realisations per window
LIMIT = PhysicsOptions().rel_ci_limit


def _spread_fits(hours: float) -> dict[str, dict[str, list[Any]]]:
    """Fit the same paper-model trajectory under SEEDS noise seeds; per free parameter the
    values, 95 % half-widths and statuses. The references (t_ref, T_gt0) are fixed inside
    the data, so that d1_0 (the heat input at t_ref) means the same thing in every fit."""
    out: dict[str, dict[str, list[Any]]] = {}
    opt: FitOptions | None = None
    for k in range(SEEDS):
        sig, t_ns, v, q, (x1, x2) = paper_run(hours=hours, seed=1, noise_seed=100 + k)
        if opt is None:
            prior = PaperParams(t_ref=round(float(np.median(0.5 * (x1 + x2)))),
                                T_gt0=round(float(np.median(v[:, sig.index("T_gt")]))))
            opt = FitOptions(narx=NarxOptions(enabled=False), fit_valve=False, prior=prior)
        res = fit_ticks(sig, t_ns, v, q, opt)
        assert res.model.params.t_ref == opt.prior.t_ref  # the references were kept
        for name, d in res.report["params"].items():
            if d["status"] in ("held", "regressed"):
                continue
            row = out.setdefault(name, {"value": [], "ci95": [], "status": []})
            row["value"].append(d["value"])
            row["ci95"].append(d["ci95"])
            row["status"].append(d["status"])
    return out


def _check_intervals_hold_the_spread(fits: dict[str, dict[str, list[Any]]]) -> None:
    """Properties that must hold for every free parameter:

    * an interval is reported in all fits or in none ("not assessed");
    * reported 95 % intervals describe the spread: with ``z = 1.96 (value - mean) / half``,
      z is about standard normal if they do (Student's t with G - 1 >= 10 dof at worst), and
      the RMS of 16 such z exceeds 1.75 with a probability below 0.5 %; intervals too
      narrow by a factor f give an RMS near f. They also hold the centre of the estimates in
      at least 75 % of the fits, and are not uselessly wide (median <= 4 x 1.96 sd);
    * "identified" only where the estimates really agree: 1.96 sd within the limit the
      status is defined by (rel_ci_limit of max(|value|, floor)).
    """
    for name, row in fits.items():
        vals = np.array(row["value"])
        half = np.array([np.nan if c is None else c for c in row["ci95"]], dtype=float)
        sd = float(np.std(vals, ddof=1))
        centre = float(np.median(vals))
        assessed = [s != "not assessed" for s in row["status"]]
        assert all(assessed) or not any(assessed), (name, row["status"])
        if any(assessed):
            assert np.all(np.isfinite(half)), name
            z = 1.96 * (vals - vals.mean()) / half
            assert float(np.sqrt(np.mean(z**2))) <= 1.75, (name, z, sd, half)
            cover = float(np.mean(np.abs(vals - centre) <= half))
            assert cover >= 0.75, (name, cover, sd, half)
            assert float(np.median(half)) <= 4 * 1.96 * sd, (name, sd, half)
        else:
            assert np.all(np.isnan(half)), name
        if "identified" in row["status"]:
            size = max(abs(centre), FLOOR[name])
            assert 1.96 * sd <= LIMIT * size, (name, sd, centre)


@pytest.fixture(scope="module")
def one_hour() -> dict[str, dict[str, list[Any]]]:
    return _spread_fits(1.0)


@pytest.fixture(scope="module")
def six_minutes() -> dict[str, dict[str, list[Any]]]:
    return _spread_fits(0.1)


def test_one_hour_intervals_hold_the_spread_over_noise_seeds(one_hour: dict) -> None:
    # 1 h of 1 s data: 4 chunks of 900 s, too few clusters for six free parameters; the
    # intervals must still describe what independent noise does to the estimates.
    assert set(one_hour) == {"K2", "d1_0", "g1", "ua", "K3", "h_evap_c"}
    for name, row in one_hour.items():
        assert "not assessed" not in row["status"], name  # an hour is enough to assess
    _check_intervals_hold_the_spread(one_hour)


def test_six_minutes_are_not_called_identified(six_minutes: dict) -> None:
    # 0.1 h: the estimates scatter over orders of magnitude between noise seeds; whatever
    # the fit reports must be consistent with that.
    _check_intervals_hold_the_spread(six_minutes)
    k2 = np.array(six_minutes["K2"]["value"])
    assert 1.96 * np.std(k2, ddof=1) > LIMIT * abs(float(np.median(k2)))  # not determined
    assert "identified" not in six_minutes["K2"]["status"]


def test_six_minutes_keep_physical_bounds(six_minutes: dict) -> None:
    assert min(six_minutes["ua"]["value"]) >= 0.0


def test_too_few_clusters_report_no_intervals() -> None:
    sig, t_ns, v, q, _ = paper_run(hours=0.1, seed=1)
    res = fit_ticks(sig, t_ns, v, q, FitOptions(narx=NarxOptions(enabled=False)))
    conf = res.report["physics_fit"]["confidence"]
    assert conf["method"] == "none" and conf["clusters"] < conf["needed"]
    for name in ("K2", "d1_0", "K3", "ua"):
        d = res.report["params"][name]
        assert d["status"] == "not assessed" and math.isnan(d["ci95"]), name
        assert res.model.identified[name] is False
    assert res.report["correlated"] == []
    assert any("not assessed" in w for w in res.report["warnings"])


def _linear_clusters(n_chunks: int, length: int, k: int, seed: int):  # type: ignore[no-untyped-def]
    """A linear least-squares problem with AR(1) errors inside chunks: J (n, k), y, and
    each row's chunk and tick."""
    rng = np.random.default_rng(seed)
    chunk = np.repeat(np.arange(n_chunks), length)
    tick = np.tile(np.arange(length), n_chunks)
    J = rng.standard_normal((n_chunks * length, k)) + np.linspace(0, 2, k)
    e = np.zeros(len(chunk))
    for c in range(n_chunks):
        z = rng.standard_normal(length)
        for i in range(1, length):
            z[i] += 0.8 * z[i - 1]
        e[chunk == c] = z
    y = J @ rng.standard_normal(k) + e
    return J, y, chunk, tick


def _jackknife(J, y, labels):  # type: ignore[no-untyped-def]
    """(G - 1) / G sum_g (theta_(-g) - theta)(...)^T by explicit refits (numpy lstsq)."""
    theta = np.linalg.lstsq(J, y, rcond=None)[0]
    groups = np.unique(labels)
    d = np.array([np.linalg.lstsq(J[labels != g], y[labels != g], rcond=None)[0] - theta
                  for g in groups])
    return d.T @ d * (len(groups) - 1) / len(groups), theta


@pytest.mark.parametrize("n_chunks, length, memory_s, per_chunk", [
    (12, 50, 1.0, 1),   # enough chunks: one cluster per chunk
    (3, 400, 50.0, 4),  # too few: blocks of 2 x 50 s, four per chunk
])
def test_covariance_equals_delete_one_cluster_refits(n_chunks: int, length: int,
                                                     memory_s: float, per_chunk: int) -> None:
    J, y, chunk, tick = _linear_clusters(n_chunks, length, 4, seed=n_chunks)
    theta = np.linalg.lstsq(J, y, rcond=None)[0]
    r = J @ theta - y  # model minus data, the fit's residual convention
    lengths = np.full(n_chunks, length)
    cov, info = cluster_covariance(J, r, chunk, tick, lengths, 1.0, memory_s,
                                   PhysicsOptions(min_block_s=10.0))
    assert cov is not None and info.clusters == n_chunks * per_chunk
    labels = chunk * per_chunk + tick // (length // per_chunk)
    want, _ = _jackknife(J, y, labels)
    np.testing.assert_allclose(cov, want, rtol=1e-8)
    assert np.all(np.linalg.eigvalsh(cov) > 0)  # full rank: every combination has a variance


def test_too_few_clusters_give_no_covariance() -> None:
    J, y, chunk, tick = _linear_clusters(2, 100, 4, seed=5)
    r = J @ np.linalg.lstsq(J, y, rcond=None)[0] - y
    cov, info = cluster_covariance(J, r, chunk, tick, np.full(2, 100), 1.0, 60.0,
                                   PhysicsOptions())
    assert cov is None and info.method == "none" and info.needed == 8 and info.clusters == 2


def test_ua_and_h_evap_stay_physical_when_the_truth_is_zero() -> None:
    # The paper's own model (ua = h_evap_c = 0): unconstrained, noise puts about half of the
    # estimates below zero; the bounds keep them at >= 0 and say so.
    truth = PAPER_TRUE.with_(ua=0.0, h_evap_c=0.0)
    at_bound = 0
    for seed in (1, 2, 3):
        sig, t_ns, v, q, _ = paper_run(hours=1.0, seed=seed, params=truth)
        res = fit_ticks(sig, t_ns, v, q, FitOptions(narx=NarxOptions(enabled=False)))
        p = res.model.params
        assert p.ua >= 0.0 and p.h_evap_c >= 0.0, seed
        at_bound += sum("ended at its bound 0" in w for w in res.report["warnings"])
    assert at_bound > 0
