"""End to end on a real recording: hrsg simulate -> hrsg replay --record -> hrsg analyze,
with the KPIs checked against the exported samples and the simulation's truth file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hrsg.cli import main


@pytest.mark.zenoh
def test_simulate_replay_record_analyze(tmp_path: Path) -> None:
    csv = tmp_path / "leak.csv"
    assert main(["-q", "simulate", "--scenario", "leak-onset", "--hours", "0.5",
                 "--out", str(csv)]) == 0
    rec = tmp_path / "run.mcap"
    assert main(["-q", "replay", str(csv), "--afap", "--record", str(rec)]) == 0
    assert Path(str(rec) + ".manifest.json").exists()
    out = tmp_path / "kpis.json"
    assert main(["-q", "analyze", str(rec), "--json", str(out), "--report",
                 str(tmp_path / "r.html")]) == 0
    k = json.loads(out.read_text())
    # The recorder's audit metadata reached the analysis, and the truth beside the input.
    assert k["context"]["run"]["input_file"].endswith("leak.csv")
    assert k["context"]["truth_file"].endswith("leak.csv.truth.csv")
    # Independently of pipeline.kpi: the exported samples, scored with plain numpy.
    samples = tmp_path / "sample.csv"
    assert main(["-q", "export", str(rec), "--topic", "sample", "--out", str(samples)]) == 0
    df = pd.read_csv(samples)
    assert k["samples"] == len(df) == 1800
    good = df["quality.T_sh_out"].isin(["good", "substituted", "questionable"])
    temp = df["values.T_sh_out"].where(good)
    e = (temp - df["values.T_sp"]).dropna().to_numpy()
    assert k["rmse_c"] == pytest.approx(float(np.sqrt(np.mean(e**2))), rel=1e-9)
    assert k["peak_temp_c"] == pytest.approx(float(temp.max()))
    assert k["peak_overshoot_c"] == pytest.approx(max(0.0, float(e.max())))
    truth = pd.read_csv(str(csv) + ".truth.csv")
    assert truth["leak_kg_s"].max() > 0  # the scenario does leak
    # Streams the run did not have are null, never an error.
    streams = k["context"]["streams"]
    if "leak" not in streams:
        assert k["leak_detection_delay_s"] is None
    else:
        assert k["leak_detection_delay_s"] is None or k["leak_detection_delay_s"] >= 0
    if "command" not in streams:
        assert k["command_source"] == "dcs"
