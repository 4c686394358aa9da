"""simulate -> export -> the project's historian reader -> resampled ticks, against the
simulation: values within the archive's deadband of the measurements (and within deadband +
noise + sensor lag of the truth), faults seen with the right quality, every row used."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.historian import Q_BAD, Q_GOOD, Q_STALE, load_tagmap, open_historian
from pipeline.plant.hifi import HifiParams
from pipeline.scenarios import SimResult, simulate_scenario
from pipeline.scenarios.export import historian_view, write_export
from pipeline.scenarios.tags import TAGS


def _read(path: Path) -> tuple[np.ndarray, tuple[str, ...], np.ndarray, np.ndarray, object]:
    tm = load_tagmap(f"{path}.tags.toml")
    with open_historian(path, tm) as reader:
        batches = list(reader.iter_batches(max_ticks=1024))
        acc = reader.accounting
    t = np.concatenate([b.t_ns for b in batches])
    v = np.concatenate([b.values for b in batches])
    q = np.concatenate([b.quality for b in batches])
    return t, batches[0].signals, v, q, acc


@pytest.fixture(scope="module")
def faults() -> SimResult:
    return simulate_scenario("sensor-faults", hours=1.0, seed=2)


@pytest.mark.parametrize("fmt", ["long", "wide", "parquet"])
def test_reader_gets_back_what_was_measured(
    tmp_path: Path, faults: SimResult, fmt: str
) -> None:
    out = tmp_path / f"sf.{fmt}"
    summary = write_export(faults, out, fmt)
    t, signals, v, q, acc = _read(out)
    assert acc.balanced and acc.rows_used == acc.rows_read  # nothing rejected
    if fmt != "wide":
        assert acc.rows_read == summary.rows
    # Same tick grid as the simulation.
    np.testing.assert_array_equal(t, faults.t_ns)
    view = historian_view(faults)
    for spec in TAGS:
        j = signals.index(spec.signal)
        meas = view.values[spec.signal]
        good = q[:, j] == Q_GOOD
        assert good.mean() > 0.6, spec.signal
        err = np.abs(v[good, j] - meas[good])
        assert err.max() <= spec.deadband_canonical() + 1e-6, spec.signal
        # Bad bursts read as bad, the collector gap as not good.
        bad_sim = np.isnan(meas) & view.present
        assert np.all(q[bad_sim, j] == Q_BAD), spec.signal
        assert np.all(q[~view.present, j] != Q_GOOD), spec.signal
    # The frozen flow meter is flagged once it has been stuck long enough.
    f = next(x for x in faults.spec.faults if x.kind == "frozen")
    j = signals.index("m_spray")
    a, b = int(f.start_s), int(f.start_s + f.duration_s)
    assert np.any(q[a:b, j] != Q_GOOD)
    assert np.all(q[a:b, j] != Q_STALE)


def test_reader_values_agree_with_truth_within_deadband_noise_and_lag(tmp_path: Path) -> None:
    r = simulate_scenario("ramp-6mw", hours=0.6, seed=3)
    out = tmp_path / "ramp.csv"
    write_export(r, out)
    _, signals, v, q, _ = _read(out)
    p = HifiParams()
    dt = r.spec.period_s
    for sig, sigma, tau_s in (("T_sh_out", p.noise_T_sh_c, p.tc_sh_tau_s),
                              ("T_dsh_out", p.noise_T_dsh_c, p.tc_dsh_tau_s)):
        j = signals.index(sig)
        truth = r.truth[sig]
        lag_bound = np.max(np.abs(np.diff(truth))) / dt * tau_s  # a lag behind a ramp
        db = next(s for s in TAGS if s.signal == sig).deadband_canonical()
        err = np.abs(v[:, j] - truth)
        assert np.all(q[:, j] == Q_GOOD)
        assert err.max() <= db + 5 * sigma + lag_bound, sig
        assert np.mean(err) <= db + sigma, sig


def test_reader_handles_the_autumn_dst_hour(tmp_path: Path) -> None:
    r = simulate_scenario("normal-day", hours=3.5, seed=0)  # 00:00-03:30 local, 26 Oct
    out = tmp_path / "day.csv"
    write_export(r, out)
    t, signals, v, q, acc = _read(out)
    assert acc.rows_used == acc.rows_read
    np.testing.assert_array_equal(t, r.t_ns)
    j = signals.index("T_sh_out")
    assert np.all(q[:, j] == Q_GOOD)
    db = next(s for s in TAGS if s.signal == "T_sh_out").deadband_canonical()
    assert np.max(np.abs(v[:, j] - r.measured["T_sh_out"])) <= db + 1e-6


def test_wide_without_status_columns_still_reads_bad_values(
    tmp_path: Path, faults: SimResult
) -> None:
    out = tmp_path / "sf-nostatus.csv"
    write_export(faults, out, "wide", status_columns=False)
    header = out.read_text().splitlines()[0].split(",")
    assert header == ["Timestamp", *[t.tag for t in TAGS]]
    _, signals, _, q, acc = _read(out)
    assert acc.rows_used == acc.rows_read
    view = historian_view(faults)
    for spec in TAGS:
        j = signals.index(spec.signal)
        bad_sim = np.isnan(view.values[spec.signal]) & view.present
        assert np.all(q[bad_sim, j] == Q_BAD), spec.signal
