"""The fitting window: gaps, bad-quality stretches and stuck sensors are excluded and counted
(every grid tick used or excluded for one reason), and the 80/20 split is by time."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.historian.types import Q_BAD, Q_GOOD, Q_QUESTIONABLE, Q_STALE
from pipeline.identify import WindowOptions, prepare

SIG = ("T_sh_out", "T_dsh_out", "m_steam", "u_cmd", "m_spray", "T_gt")
T0 = 1_700_000_000_000_000_000


def window(n: int = 7200, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n ticks at 1 s of noisy, moving signals, all good."""
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * 1_000_000_000
    k = np.arange(n)
    u = 2.0 + np.sign(np.sin(k / 300.0))
    v = np.column_stack([
        517 + np.sin(k / 500.0) + 0.1 * rng.standard_normal(n),
        470 + np.sin(k / 400.0) + 0.2 * rng.standard_normal(n),
        65 + 0.1 * rng.standard_normal(n),
        u,
        u + 0.01 * rng.standard_normal(n),
        600 + 0.3 * rng.standard_normal(n),
    ])
    return t, v, np.full(v.shape, Q_GOOD, dtype=np.int8)


def test_clean_window_uses_every_tick_and_splits_80_20_by_time() -> None:
    t, v, q = window()
    d = prepare(SIG, t, v, q)
    ex = d.exclusions
    assert ex.total_ticks == 7200 and ex.used_ticks == 7200 and ex.balanced
    assert d.n_train == pytest.approx(0.8 * 7200, abs=2)
    assert max(b for _, b in d.train) <= min(a for a, _ in d.test)
    assert d.water_signal == "m_spray" and d.demand is not None


def test_time_gap_is_counted_and_splits_the_segment() -> None:
    t, v, q = window()
    keep = np.ones(len(t), dtype=bool)
    keep[1000:1250] = False  # 250 missing rows: a collector outage
    d = prepare(SIG, t[keep], v[keep], q[keep])
    ex = d.exclusions
    assert ex.total_ticks == 7200
    assert ex.ticks["gap"] == 250 and ex.used_ticks == 6950 and ex.balanced
    starts = [a for a, _ in d.train]
    assert 1250 in starts  # a new segment after the gap, never simulated across it
    assert not d.usable[1000:1250].any()


def test_bad_and_questionable_stretches_are_counted_by_signal() -> None:
    t, v, q = window()
    q[2000:2300, SIG.index("T_dsh_out")] = Q_BAD
    v[2000:2300, SIG.index("T_dsh_out")] = np.nan
    q[3000:3100, SIG.index("m_steam")] = Q_QUESTIONABLE
    q[4000:4050, SIG.index("T_gt")] = Q_STALE
    v[4000:4050, SIG.index("T_gt")] = np.nan
    d = prepare(SIG, t, v, q)
    ex = d.exclusions
    assert ex.ticks["bad_quality"] == 300
    assert ex.ticks["questionable"] == 100
    assert ex.ticks["gap"] == 50
    assert ex.by_signal["T_dsh_out"] == {"bad_quality": 300}
    assert ex.by_signal["m_steam"] == {"questionable": 100}
    assert ex.balanced
    for a, b in ((2000, 2300), (3000, 3100), (4000, 4050)):
        assert not d.usable[a:b].any()
        assert np.isnan(d.columns["T_sh_out"][a:b]).all()  # the whole tick is dropped


def test_stuck_sensor_detected_only_beyond_the_limit() -> None:
    t, v, q = window()
    j = SIG.index("T_sh_out")
    v[1000:1900, j] = v[1000, j]  # 900 s frozen (limit 600 s): stuck
    v[5000:5300, j] = v[5000, j]  # 300 s frozen: a quiet spell, not stuck
    d = prepare(SIG, t, v, q, WindowOptions(stuck_after_s=600.0))
    ex = d.exclusions
    assert ex.ticks["stuck"] == 900
    assert [(s, (b - a) // 1_000_000_000) for s, a, b in ex.stuck_runs] == [("T_sh_out", 899)]
    assert not d.usable[1000:1900].any() and d.usable[5000:5300].all()


def test_flat_spray_flow_is_stuck_only_while_the_demand_moves() -> None:
    t, v, q = window()
    js, ju = SIG.index("m_spray"), SIG.index("u_cmd")
    # valve shut for 20 min, meter reads 0.0 flat: consistent, not a fault
    v[1000:2200, ju] = 0.0
    v[1000:2200, js] = 0.0
    # meter frozen for 15 min while the demand keeps moving: a stuck meter
    v[4000:4900, js] = v[4000, js]
    d = prepare(SIG, t, v, q)
    runs = [(s, a) for s, a, _ in d.exclusions.stuck_runs]
    assert runs == [("m_spray", int(t[4000]))]
    assert d.usable[1000:2200].all()
    assert d.exclusions.ticks["stuck"] == 900


def test_short_usable_runs_between_faults_are_not_fitted() -> None:
    t, v, q = window()
    j = SIG.index("T_sh_out")
    q[3000:3100, j] = Q_BAD
    q[3160:3300, j] = Q_BAD  # 60 s of good data in between: shorter than 120 s
    d = prepare(SIG, t, v, q, WindowOptions(min_segment_s=120.0))
    assert d.exclusions.ticks["short_segment"] == 60
    assert d.exclusions.balanced


def test_sparse_optional_signal_is_dropped_not_the_ticks() -> None:
    t, v, q = window()
    j = SIG.index("T_gt")
    q[: int(0.7 * len(t)), j] = Q_BAD
    d = prepare(SIG, t, v, q)
    assert "T_gt" not in d.columns
    assert d.exclusions.used_ticks == len(t)
    assert any("T_gt" in w and "not used" in w for w in d.warnings)


def test_missing_required_signal_is_an_input_error() -> None:
    t, v, q = window()
    keep = [i for i, s in enumerate(SIG) if s != "m_steam"]
    with pytest.raises(InputError, match="m_steam"):
        prepare(tuple(SIG[i] for i in keep), t, v[:, keep], q[:, keep])
    q[:, SIG.index("T_sh_out")] = Q_BAD
    with pytest.raises(InputError, match="T_sh_out"):
        prepare(SIG, t, v, q)


@settings(max_examples=60, deadline=None)
@given(
    faults=st.lists(
        st.tuples(
            st.integers(0, len(SIG) - 1),  # signal
            st.integers(0, 3599),  # start
            st.integers(1, 900),  # length
            st.sampled_from(["bad", "questionable", "stale", "nan", "drop", "freeze"]),
        ),
        max_size=8,
    )
)
def test_accounting_balances_and_only_good_ticks_are_used(faults: list) -> None:
    t, v, q = window(3600, seed=1)
    keep = np.ones(len(t), dtype=bool)
    for j, a, n, kind in faults:
        b = min(len(t), a + n)
        if kind == "bad":
            q[a:b, j] = Q_BAD
        elif kind == "questionable":
            q[a:b, j] = Q_QUESTIONABLE
        elif kind == "stale":
            q[a:b, j] = Q_STALE
            v[a:b, j] = np.nan
        elif kind == "nan":
            v[a:b, j] = np.nan
        elif kind == "drop":
            keep[a:b] = False
        else:
            v[a:b, j] = v[a, j]
    keep[0] = keep[-1] = True
    try:
        d = prepare(SIG, t[keep], v[keep], q[keep])
    except InputError:
        return  # nothing usable left: refused, never fitted
    ex = d.exclusions
    assert ex.balanced and ex.total_ticks == len(t)
    for s, col in d.columns.items():
        assert np.isfinite(col[d.usable]).all(), s
        assert np.isnan(col[~d.usable]).all(), s
    # used ticks are inside segments, segments are inside usable runs, train before test
    seg = np.zeros(len(d.usable), dtype=bool)
    for a, b in d.train + d.test:
        seg[a:b] = True
    assert (seg == d.usable).all()
    if d.train and d.test:
        assert max(b for _, b in d.train) <= min(a for a, _ in d.test)
