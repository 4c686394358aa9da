"""The meter-offset scenario: a healthy plant whose spray flow meter reads a constant offset
from its onset on. The truth file says so, and the export's meter reads the true flow plus
that offset after the onset (and the true flow before), read back by the historian reader."""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.historian import Q_GOOD, load_tagmap, open_historian
from pipeline.scenarios import TRUTH_COLUMNS, build_spec, run
from pipeline.scenarios.export import write_export


@functools.cache
def _offset_seeds() -> tuple[int, int]:
    """The first seed of each sign of the offset."""
    pos = neg = None
    for seed in range(50):
        b = build_spec("meter-offset", hours=1.0, seed=seed).notes["meter_offset_kg_s"]
        if b > 0 and pos is None:
            pos = seed
        if b < 0 and neg is None:
            neg = seed
        if pos is not None and neg is not None:
            break
    assert pos is not None and neg is not None
    return pos, neg


def test_seed_varies_size_sign_and_onset_within_the_documented_ranges() -> None:
    sizes, onsets = [], []
    assert build_spec("meter-offset").hours == 4.0
    for seed in range(12):
        spec = build_spec("meter-offset", hours=1.0, seed=seed)
        b, t_on = spec.notes["meter_offset_kg_s"], spec.notes["meter_offset_onset_s"]
        assert 0.25 <= abs(b) <= 0.4
        assert 0.3 * 3600 <= t_on <= 0.6 * 3600
        assert np.all(spec.leak_kg_s == 0) and spec.faults == ()
        assert spec.meter_offset_kg_s is not None
        k = np.arange(spec.n) * spec.period_s
        np.testing.assert_array_equal(spec.meter_offset_kg_s, np.where(k >= t_on, b, 0.0))
        sizes.append(b)
        onsets.append(t_on)
    assert len(set(sizes)) == 12 and len(set(onsets)) == 12
    assert min(sizes) < 0 < max(sizes)


def test_the_offset_is_a_sensor_fault_the_plant_and_its_dcs_do_not_feel() -> None:
    # The cascade PI does not use the flow meter: with or without the offset the plant's
    # true states, demand and every other measurement are the same, bit for bit.
    spec = build_spec("meter-offset", hours=1.0, seed=_offset_seeds()[0])
    with_off = run(spec)
    without = run(replace(spec, meter_offset_kg_s=None))
    for k in ("T_sh_out", "T_dsh_out", "u_cmd_kg_s", "spray_kg_s", "valve_flow_kg_s"):
        np.testing.assert_array_equal(with_off.truth[k], without.truth[k])
    for k in ("T_sh_out", "T_dsh_out", "u_cmd", "T_gt"):
        np.testing.assert_array_equal(with_off.measured[k], without.measured[k])
    assert "meter_offset_kg_s" not in without.truth
    diff = with_off.measured["m_spray"] - without.measured["m_spray"]
    np.testing.assert_allclose(diff, spec.meter_offset_kg_s, atol=1e-12)


@pytest.mark.parametrize("sign", [0, 1])
def test_truth_and_export_agree(tmp_path: Path, sign: int) -> None:
    seed = _offset_seeds()[sign]
    res = run(build_spec("meter-offset", hours=1.0, seed=seed))
    b = res.spec.notes["meter_offset_kg_s"]
    out = tmp_path / "mo.csv"
    write_export(res, out)
    truth = pd.read_csv(f"{out}.truth.csv", keep_default_na=False)
    assert list(truth.columns) == ["t_ns", *TRUTH_COLUMNS, "meter_offset_kg_s", "sensor_fault"]
    t_on_ns = res.t_ns[0] + round(res.spec.notes["meter_offset_onset_s"] * 1e9)
    before = truth["t_ns"] < t_on_ns
    assert (truth["meter_offset_kg_s"][before] == 0).all()
    assert np.allclose(truth["meter_offset_kg_s"][~before], round(b, 4))
    # The export as the historian reader gives it (t/h -> kg/s, archive interpolation).
    tm = load_tagmap(f"{out}.tags.toml")
    with open_historian(out, tm) as reader:
        batches = list(reader.iter_batches(max_ticks=8192))
    t = np.concatenate([x.t_ns for x in batches])
    j = batches[0].signals.index("m_spray")
    m = np.concatenate([x.values[:, j] for x in batches])
    q = np.concatenate([x.quality[:, j] for x in batches])
    np.testing.assert_array_equal(t, truth["t_ns"].to_numpy())
    err = m - truth["spray_kg_s"].to_numpy()  # reading minus the water that passed
    good = q == Q_GOOD
    pre = good & (t < t_on_ns - 5 * 10**9)
    post = good & (t > t_on_ns + 10 * 10**9)  # past the meter's 1 s lag
    # Noise 0.03 kg/s and the archive's deadband leave the means well inside 0.02 kg/s.
    assert abs(np.mean(err[pre])) < 0.02
    assert np.mean(err[post]) == pytest.approx(b, abs=0.02)
    assert np.mean(err[post] - truth["meter_offset_kg_s"].to_numpy()[post]) == pytest.approx(
        0.0, abs=0.02)
