"""The bundled recordings: within the size budget, read completely by the historian reader,
and consistent with their tag maps and truth files."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.historian import Q_GOOD, load_tagmap, open_historian
from pipeline.scenarios import TRUTH_COLUMNS
from tests.conftest import RECORDINGS

BUNDLE = {
    "demo/demo-leak-ramp6.csv": 2.0,
    "ramp-3mw/ramp-3mw.csv": 1.0,
    "normal-day/normal-day-6h.csv": 6.0,
    "sensor-faults/sensor-faults.csv": 2.0,
}


def _all_files() -> list[Path]:
    return [RECORDINGS / f"{name}{ext}" for name in BUNDLE
            for ext in ("", ".tags.toml", ".truth.csv")]


def test_bundle_is_complete_and_at_most_5_mb() -> None:
    files = _all_files()
    missing = [str(f) for f in files if not f.exists()]
    assert not missing
    assert sum(f.stat().st_size for f in files) <= 5 * 1024 * 1024


@pytest.mark.parametrize("name", list(BUNDLE))
def test_recording_reads_completely_and_matches_its_truth(name: str) -> None:
    path = RECORDINGS / name
    tm = load_tagmap(f"{path}.tags.toml")
    with open_historian(path, tm) as reader:
        batches = list(reader.iter_batches(max_ticks=8192))
        acc = reader.accounting
    assert acc.balanced and acc.rows_used == acc.rows_read > 0
    t = np.concatenate([b.t_ns for b in batches])
    v = np.concatenate([b.values for b in batches])
    q = np.concatenate([b.quality for b in batches])
    signals = batches[0].signals
    assert len(t) == pytest.approx(BUNDLE[name] * 3600, abs=1)
    truth = pd.read_csv(f"{path}.truth.csv", keep_default_na=False)
    assert list(truth.columns) == ["t_ns", *TRUTH_COLUMNS, "sensor_fault"]
    # The truth's ticks are ticks of the export, and the measured outlet follows the truth.
    idx = np.searchsorted(t, truth["t_ns"].to_numpy())
    assert np.all(t[idx] == truth["t_ns"].to_numpy())
    j = signals.index("T_sh_out")
    good = (q[idx, j] == Q_GOOD) & (truth["sensor_fault"] == "").to_numpy()  # spikes aside
    err = v[idx, j][good] - truth["T_sh_out"].to_numpy()[good]
    assert np.mean(np.abs(err)) < 0.5 and np.max(np.abs(err)) < 3.0
    doc = tomllib.loads(Path(f"{path}.tags.toml").read_text())
    assert doc["source"]["max_gap_s"] == 90.0


def test_demo_is_a_leak_with_a_6mw_min_ramp() -> None:
    truth = pd.read_csv(RECORDINGS / "demo/demo-leak-ramp6.csv.truth.csv")
    assert truth["leak_kg_s"].min() >= 0.3
    rate = np.diff(truth["P_gt"]) / np.diff(truth["t_ns"] / 1e9) * 60.0
    assert 5.0 < np.percentile(rate, 99.5) < 7.5  # MW/min, AGC wander aside
    assert truth["P_gt"].max() - truth["P_gt"].min() == pytest.approx(25.0, abs=2.5)
    shut = truth["u_cmd_kg_s"] == 0.0
    assert shut[:100].all() and not shut.all()
