"""Exports written by `hrsg simulate` (bundled under recordings/) read back against their
truth files: every row accounted for, resampled values within the export's compression
deadband of the true signals, daylight saving and sensor faults where the truth says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.historian import (
    Q_BAD,
    Q_GOOD,
    Q_QUESTIONABLE,
    Q_STALE,
    default_tagmap_for,
    open_historian,
)

from ..conftest import RECORDINGS
from .helpers import collect

TRUTH_COLUMN = {"u_cmd": "u_cmd_kg_s", "m_spray": "spray_kg_s"}  # the rest: same name
FILES = {
    "demo": RECORDINGS / "demo" / "demo-leak-ramp6.csv",
    "normal-day": RECORDINGS / "normal-day" / "normal-day-6h.csv",  # crosses the DST fall-back
    "sensor-faults": RECORDINGS / "sensor-faults" / "sensor-faults.csv",
}


def load(name: str) -> tuple[dict, pd.DataFrame, object, tuple[str, ...], object]:
    path = FILES[name]
    if not path.exists():
        pytest.fail(f"bundled recording missing: {path} (hrsg simulate, recordings/README.md)")
    tm = default_tagmap_for(path)
    with open_historian(path, tm, block_bytes=64 << 10) as r:
        got = collect(r.iter_batches(max_ticks=1000))
        acc, signals = r.accounting, r.signals
    truth = pd.read_csv(Path(str(path) + ".truth.csv"))
    return got, truth, acc, signals, tm


def at_truth(got: dict, truth: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Tick index of each truth row (truth rows are on whole seconds, like the ticks)."""
    idx = np.searchsorted(got["t_ns"], truth["t_ns"].to_numpy())
    assert (idx < len(got["t_ns"])).all()
    assert (got["t_ns"][idx] == truth["t_ns"].to_numpy()).all()
    return idx, truth["t_ns"].to_numpy()


@pytest.mark.parametrize("name", ["demo", "normal-day"])
def test_values_within_deadband_of_truth(name: str) -> None:
    got, truth, acc, signals, tm = load(name)
    assert acc.balanced and not acc.rows_rejected and acc.rows_used == acc.rows_read
    span_s = (truth["t_ns"].iloc[-1] - truth["t_ns"].iloc[0]) / 1e9
    assert acc.ticks >= span_s  # one tick a second over the whole run
    idx, _ = at_truth(got, truth)
    for j, s in enumerate(signals):
        col = TRUTH_COLUMN.get(s, s)
        dead = tm.signals[s].deadband
        assert dead is not None and col in truth
        good = got["quality"][idx, j] == Q_GOOD
        assert good.all(), s  # a healthy export: every tick good
        err = np.abs(got["values"][idx, j] - truth[col].to_numpy())
        # the deadband is the archive's worst-case reconstruction error of the *measured*
        # signal; against the true signal measurement noise adds a little
        assert np.percentile(err, 95) <= dead, (s, np.percentile(err, 95), dead)
        assert err.max() <= 1.5 * dead, (s, err.max(), dead)


def test_dst_fall_back_hour_is_continuous() -> None:
    """normal-day crosses 26 Oct 2025 03:00 CEST -> 02:00 CET: the repeated local hour must map
    onto one continuous UTC hour (no gap, no fold), else the values could not match truth."""
    got, _truth, acc, _, _ = load("normal-day")
    assert acc.notes["dst_ambiguous"] > 0 and acc.notes["dst_second_pass"] > 0
    assert (np.diff(got["t_ns"]) == 1_000_000_000).all()
    assert "duplicate" not in acc.rows_rejected


def test_sensor_faults_seen_where_the_truth_says() -> None:
    got, truth, acc, signals, _ = load("sensor-faults")
    assert acc.balanced and acc.rows_used == acc.rows_read
    idx, _ = at_truth(got, truth)
    fault = truth["sensor_fault"].fillna("")
    q = got["quality"][idx]
    # the 5-minute collector gap: every signal stale (step signals do not hold across an
    # outage: nothing was recorded)
    gap = (fault == "gap").to_numpy()
    assert gap.sum() > 0 and (q[gap] == Q_STALE).all()
    # bad-quality bursts: the named signals are bad (digital states), at most a tick late
    for label in {f for f in fault if f.startswith("bad:")}:
        rows = np.flatnonzero((fault == label).to_numpy())
        for s in label[4:].split("+"):
            qs = q[rows, signals.index(s)]
            assert (qs == Q_BAD).mean() > 0.8, (label, s)
    # the frozen spray meter: flagged questionable once frozen longer than stuck_after_s
    rows = np.flatnonzero((fault == "frozen:m_spray").to_numpy())
    qs = q[rows, signals.index("m_spray")]
    frozen_s = (truth["t_ns"].to_numpy()[rows[-1]] - truth["t_ns"].to_numpy()[rows[0]]) / 1e9
    assert frozen_s > 600.0
    assert (qs[-len(qs) // 4:] == Q_QUESTIONABLE).all()  # the last quarter: long frozen
    assert (qs[: len(qs) // 4] == Q_GOOD).all()  # the first quarter: not yet
    assert acc.signals["m_spray"].stuck > 0
    # healthy stretches stay good
    healthy = (fault == "").to_numpy()
    assert (q[healthy] == Q_GOOD).mean() > 0.99


def with_spike_limits(tm: object, times_deadband: float) -> object:
    import dataclasses

    sigs = {k: dataclasses.replace(m, spike_limit=times_deadband * m.deadband)
            for k, m in tm.signals.items() if m.deadband}  # type: ignore[attr-defined]
    return dataclasses.replace(tm, signals={**tm.signals, **sigs})  # type: ignore[attr-defined]


def test_spikes_found_where_injected_and_nowhere_else() -> None:
    """spike_limit = 5 deadbands: the sensor-faults spikes are caught, a healthy run has none."""
    for name, expect_spikes in (("sensor-faults", True), ("demo", False)):
        path = FILES[name]
        tm = with_spike_limits(default_tagmap_for(path), 5.0)
        with open_historian(path, tm) as r:
            got = collect(r.iter_batches())
            acc, signals = r.accounting, r.signals
        n = sum(sc.spikes for sc in acc.signals.values())
        if not expect_spikes:
            assert n == 0
            continue
        truth = pd.read_csv(Path(str(path) + ".truth.csv"))
        labelled = truth[truth["sensor_fault"].fillna("").str.startswith("spike:")]
        assert len(labelled) >= 1
        assert len(labelled) <= n <= 8  # the scenario injects at most 8 spikes
        for _, row in labelled.iterrows():
            i = int(np.searchsorted(got["t_ns"], row["t_ns"]))
            j = signals.index(row["sensor_fault"].split(":")[1])
            assert got["quality"][i, j] == Q_QUESTIONABLE
