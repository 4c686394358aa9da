"""The historian-export writer, checked with pandas/pyarrow/tomllib (not our reader): the
archive reconstructs the measurements within its deadbands, faults look as PI shows them,
the tag map is complete and valid, the truth file has its columns."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline.historian.types import SignalMap, SourceOptions
from pipeline.scenarios import TRUTH_COLUMNS, SimResult, simulate_scenario
from pipeline.scenarios.export import (
    MAX_GAP_S,
    TIMESTAMP_FORMAT,
    historian_view,
    local_timestamps,
    write_export,
)
from pipeline.scenarios.tags import DIGITAL_STATES, TAGS
from pipeline.signals import REQUIRED_SIGNALS, SIGNALS

ZONE = "Europe/Berlin"
TO_CANONICAL = {"degC": 1.0, "t/h": 1 / 3.6, "MW": 1.0, "MPa": 10.0}


@pytest.fixture(scope="module")
def faults() -> SimResult:
    return simulate_scenario("sensor-faults", hours=1.0, seed=2)


@pytest.fixture(scope="module")
def ramp() -> SimResult:
    return simulate_scenario("ramp-6mw", hours=0.5, seed=1)


def _read_long(path: Path) -> pd.DataFrame:
    df = pd.read_csv(path, dtype={"Value": str})
    df["t_ns"] = _utc_ns(df["Timestamp"])
    return df


def _utc_ns(stamps: pd.Series) -> np.ndarray:
    """Plant-local text -> UTC ns. Rows are in time order, so an ambiguous wall-clock time
    is summer time before the clock goes back and winter time after it."""
    local = pd.to_datetime(stamps, format=TIMESTAMP_FORMAT).dt.as_unit("ns")
    naive = local.astype("int64").to_numpy()
    back = np.flatnonzero(np.diff(naive) < 0)
    assert len(back) <= 1  # at most one autumn change in these runs
    dst = np.ones(len(naive), dtype=bool)
    if len(back):
        dst[back[0] + 1:] = False
    utc = local.dt.tz_localize(ZONE, ambiguous=dst).dt.tz_convert("UTC").dt.as_unit("ns")
    return utc.astype("int64").to_numpy()


def _to_canonical(tag_unit: str, x: np.ndarray, full_scale: float | None) -> np.ndarray:
    if tag_unit == "%":
        assert full_scale is not None
        return x * full_scale / 100.0
    return x * TO_CANONICAL[tag_unit]


def _check_reconstruction(result: SimResult, df: pd.DataFrame) -> None:
    view = historian_view(result)
    t = result.t_ns
    for spec in TAGS:
        rows = df[df["Tag"] == spec.tag]
        good = rows[rows["Status"] == "Good"]
        x = _to_canonical(spec.unit, good["Value"].astype(float).to_numpy(),
                          spec.full_scale_kg_s)
        tt = good["t_ns"].to_numpy()
        assert np.all(np.diff(rows["t_ns"].to_numpy()) > 0), spec.tag
        truth = view.values[spec.signal]
        ok = view.present & np.isfinite(truth)
        # Only ticks bracketed by good archived points with no bad/gap between them.
        idx = np.searchsorted(tt, t, side="right") - 1
        inside = ok & (idx >= 0) & (idx < len(tt) - 1)
        nxt = np.clip(idx + 1, 0, len(tt) - 1)
        bracket_ok = np.zeros(len(t), dtype=bool)
        cum_bad = np.concatenate([[0], np.cumsum(~ok)])
        i0 = np.searchsorted(t, tt[np.clip(idx, 0, None)])
        i1 = np.searchsorted(t, tt[nxt])
        bracket_ok[inside] = (cum_bad[i1[inside] + 1] - cum_bad[i0[inside]]) == 0
        sel = inside & bracket_ok
        assert sel.mean() > 0.7, spec.tag
        recon = x[idx[sel]] if spec.deadband.step else np.interp(t[sel], tt, x)
        err = np.abs(recon - truth[sel])
        assert err.max() <= spec.deadband_canonical() + 1e-9, spec.tag
        # Compression max time: a good point at least every 60 s while the tag is good.
        gaps = np.diff(tt)[(cum_bad[np.searchsorted(t, tt[1:])] - cum_bad[np.searchsorted(
            t, tt[:-1]) + 1]) == 0]
        assert gaps.max() <= 60e9, spec.tag


def test_long_export_reconstructs_the_measurements_within_deadbands(
    tmp_path: Path, ramp: SimResult
) -> None:
    out = tmp_path / "ramp.csv"
    summary = write_export(ramp, out)
    df = _read_long(out)
    assert list(df.columns[:4]) == ["Tag", "Timestamp", "Value", "Status"]
    assert len(df) == summary.rows
    assert set(df["Status"]) == {"Good"}
    np.testing.assert_array_equal(np.sort(df["t_ns"].unique()), np.unique(df["t_ns"]))
    assert df["t_ns"].min() == ramp.t_ns[0]
    _check_reconstruction(ramp, df)
    # It compresses: far fewer rows than samples, yet every tag has rows.
    assert summary.rows < 0.35 * ramp.n * len(TAGS)
    assert all(summary.rows_by_tag[t.tag] > 10 for t in TAGS)


def test_sensor_faults_look_as_pi_shows_them(tmp_path: Path, faults: SimResult) -> None:
    out = tmp_path / "f.csv"
    write_export(faults, out)
    df = _read_long(out)
    _check_reconstruction(faults, df)
    by_tag = {t.signal: t.tag for t in TAGS}
    t0 = faults.t_ns[0]
    bad_rows = df[df["Status"] == "Bad"]
    assert len(bad_rows) > 0
    assert set(bad_rows["Value"]) <= set(DIGITAL_STATES)
    assert not df[df["Status"] == "Good"]["Value"].isin(DIGITAL_STATES).any()
    for f in faults.spec.faults:
        a = t0 + round(f.start_s) * 1_000_000_000
        b = a + round(f.duration_s) * 1_000_000_000
        if f.kind == "gap":
            assert not ((df["t_ns"] >= a) & (df["t_ns"] < b)).any()
        elif f.kind == "bad":
            for s in f.signals:
                rows = df[(df["Tag"] == by_tag[s]) & (df["t_ns"] == a)]
                assert list(rows["Value"]) == [f.text] and list(rows["Status"]) == ["Bad"]
        elif f.kind == "frozen":
            rows = df[(df["Tag"] == by_tag["m_spray"]) & (df["t_ns"] >= a) & (df["t_ns"] < b)]
            assert rows["Value"].nunique() == 1 and len(rows) >= f.duration_s / 60 - 1
        else:
            rows = df[(df["Tag"] == by_tag[f.signals[0]]) & (df["t_ns"] == a)]
            assert len(rows) == 1  # a spike always passes the exception test


def test_tag_map_is_complete_and_valid(tmp_path: Path, ramp: SimResult) -> None:
    for fmt in ("long", "wide", "parquet"):
        out = tmp_path / f"x.{fmt}"
        s = write_export(ramp, out, fmt)
        doc = tomllib.loads(s.tags_path.read_text())
        src = SourceOptions(**doc["source"])  # the reader's own types accept every key
        assert src.format == fmt and src.timezone == ZONE
        assert src.max_gap_s == MAX_GAP_S > max(t.deadband.comp_max_s for t in TAGS)
        assert (src.timestamp_format == TIMESTAMP_FORMAT) == (fmt != "parquet")
        maps = {k: SignalMap(signal=k, **v) for k, v in doc["signals"].items()}
        assert set(REQUIRED_SIGNALS) <= set(maps)
        assert set(maps) <= set(SIGNALS)
        assert maps["T_sh_out"].tag == "10HAH50CT001"
        assert maps["u_cmd"].unit == "%" and maps["u_cmd"].full_scale_kg_s == 10.0
        assert {m.unit for m in maps.values()} >= {"t/h", "%", "MPa", "degC", "MW"}
        if fmt == "wide":
            assert all(m.status_column == f"{m.tag} Status" for m in maps.values())


def test_truth_file_columns(tmp_path: Path, faults: SimResult) -> None:
    out = tmp_path / "f.csv"
    s = write_export(faults, out)
    truth = pd.read_csv(s.truth_path, keep_default_na=False)
    assert list(truth.columns) == ["t_ns", *TRUTH_COLUMNS, "sensor_fault"]
    np.testing.assert_array_equal(truth["t_ns"].to_numpy(), faults.t_ns)
    np.testing.assert_allclose(truth["T_sh_out"], faults.truth["T_sh_out"], atol=1e-4)
    labels = set(truth["sensor_fault"])
    assert "" in labels and "gap" in labels
    assert any(x.startswith("frozen:m_spray") for x in labels)
    s10 = write_export(faults, tmp_path / "g.csv", truth_every=10)
    assert len(pd.read_csv(s10.truth_path)) == (faults.n + 9) // 10


def test_wide_and_parquet_hold_the_same_events_as_long(
    tmp_path: Path, faults: SimResult
) -> None:
    write_export(faults, tmp_path / "l.csv", "long")
    write_export(faults, tmp_path / "w.csv", "wide")
    write_export(faults, tmp_path / "p.parquet", "parquet")
    long = _read_long(tmp_path / "l.csv")
    key_long = sorted(zip(long["Tag"], long["t_ns"], long["Value"], long["Status"],
                          strict=True))
    wide = pd.read_csv(tmp_path / "w.csv", dtype=str, keep_default_na=False)
    t_w = _utc_ns(wide["Timestamp"])
    key_wide = sorted(
        (t.tag, int(tn), v, st)
        for t in TAGS
        for tn, v, st in zip(t_w, wide[t.tag], wide[f"{t.tag} Status"], strict=True)
        if v != ""
    )
    assert key_wide == key_long
    table = pq.read_table(tmp_path / "p.parquet")
    assert table.column_names == ["Tag", "Timestamp", "Value", "Status"]
    assert str(table.schema.field("Timestamp").type) == f"timestamp[ns, tz={ZONE}]"
    pdf = table.to_pandas()
    t_pq = pdf["Timestamp"].dt.as_unit("ns").astype("int64")
    key_pq = sorted(zip(pdf["Tag"], t_pq, pdf["Value"], pdf["Status"], strict=True))
    assert key_pq == key_long


def test_local_time_has_the_autumn_hour_twice() -> None:
    # 26 Oct 2025, Europe/Berlin: 03:00 CEST -> 02:00 CET.
    t0 = 1761436800 * 1_000_000_000  # 2025-10-26 00:00 UTC = 02:00 CEST
    t = t0 + np.arange(0, 2 * 3600, 600, dtype=np.int64) * 1_000_000_000
    s = local_timestamps(t)
    assert s[:3] == ["26-Oct-2025 02:00:00", "26-Oct-2025 02:10:00", "26-Oct-2025 02:20:00"]
    assert s[6] == "26-Oct-2025 02:00:00"  # the same wall clock one hour later
    assert s[-1] == "26-Oct-2025 02:50:00"


def test_normal_day_export_crosses_the_dst_change(tmp_path: Path) -> None:
    r = simulate_scenario("normal-day", hours=3.5, seed=0)
    out = tmp_path / "day.csv"
    write_export(r, out)
    df = _read_long(out)  # 'infer' raises if the repeated hour were not in time order
    assert (df["Timestamp"].str.contains(" 02:30:")).sum() >= 2 * len(TAGS)
    assert df["t_ns"].is_monotonic_increasing
    assert df["t_ns"].max() <= r.t_ns[-1]
