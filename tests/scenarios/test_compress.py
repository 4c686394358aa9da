"""Exception reporting + swinging-door compression: the archive's guarantees as properties."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.scenarios.compress import Deadband, compress


def _series(seed: int, n: int, noise: float, drift: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.normal(0.0, drift, n))
    steps = np.where(rng.uniform(size=n) < 0.01, rng.normal(0, 5 * drift + 1, n), 0.0).cumsum()
    return 500.0 + walk + steps + rng.normal(0.0, noise, n)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1), n=st.integers(2, 1500),
    noise=st.floats(0.0, 1.0), drift=st.floats(0.0, 0.5),
    exc=st.floats(0.0, 1.0), comp=st.floats(0.0, 2.0), comp_max=st.sampled_from([10.0, 60.0]),
)
def test_linear_reconstruction_within_deadbands_and_max_time(
    seed: int, n: int, noise: float, drift: float, exc: float, comp: float, comp_max: float
) -> None:
    t = np.arange(n, dtype=float)
    v = _series(seed, n, noise, drift)
    db = Deadband(exc_dev=exc, comp_dev=comp, exc_max_s=comp_max, comp_max_s=comp_max)
    keep = compress(t, v, db)
    assert keep[0] == 0 and keep[-1] == n - 1
    assert np.all(np.diff(keep) > 0)
    assert np.all(np.diff(t[keep]) <= comp_max)
    recon = np.interp(t, t[keep], v[keep])
    assert np.max(np.abs(recon - v)) <= comp + 2 * exc + 1e-9


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 1500), exc=st.floats(0.0, 1.0))
def test_step_tag_hold_within_exception_deviation(seed: int, n: int, exc: float) -> None:
    t = np.arange(n, dtype=float)
    v = _series(seed, n, 0.2, 0.1)
    keep = compress(t, v, Deadband(exc_dev=exc, comp_dev=0.0, step=True))
    held = v[keep][np.searchsorted(keep, np.arange(n), side="right") - 1]
    assert np.max(np.abs(held - v)) <= exc + 1e-9
    assert np.all(np.diff(t[keep]) <= 60.0)


def test_compression_actually_compresses_a_noisy_constant() -> None:
    t = np.arange(3600, dtype=float)
    v = 517.0 + np.random.default_rng(1).normal(0.0, 0.1, 3600)
    keep = compress(t, v, Deadband(exc_dev=0.2, comp_dev=0.4))
    assert len(keep) <= 3600 / 20  # no more than one point in 20 s...
    assert len(keep) >= 3600 / 60  # ...and at least one a minute (compression max time)


def test_bad_runs_are_archived_at_start_and_every_max_time() -> None:
    t = np.arange(400, dtype=float)
    v = np.full(400, 10.0)
    v[100:250] = np.nan
    keep = compress(t, v, Deadband(exc_dev=0.1, comp_dev=0.2))
    bad = [int(k) for k in keep if np.isnan(v[k])]
    assert bad == [100, 160, 220]
    assert 99 in keep and 250 in keep  # last good before, first good after


def test_gap_ends_the_door() -> None:
    t = np.concatenate([np.arange(0, 100), np.arange(400, 500)]).astype(float)
    v = np.concatenate([np.linspace(0, 1, 100), np.linspace(50, 51, 100)])
    keep = compress(t, v, Deadband(exc_dev=0.5, comp_dev=1.0))
    kept_t = set(t[keep].tolist())
    assert {99.0, 400.0} <= kept_t  # both sides of the gap archived
