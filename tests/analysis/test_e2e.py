"""End to end on a real recording: hrsg simulate -> hrsg replay --record -> hrsg analyze,
with the KPIs checked against the exported samples, the recorded leak stream (read with the
mcap library itself) and the simulation's truth file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader

from hrsg.cli import main


def _recorded(path: Path, topic: str) -> list[dict]:
    """Every message of a topic, decoded JSON, in t_ns order (mcap's own reader)."""
    with path.open("rb") as f:
        msgs = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]
    return sorted(msgs, key=lambda d: d["t_ns"])


@pytest.mark.zenoh
def test_simulate_replay_record_analyze(tmp_path: Path) -> None:
    csv = tmp_path / "leak.csv"
    assert main(["-q", "simulate", "--scenario", "leak-onset", "--hours", "0.5",
                 "--out", str(csv)]) == 0
    rec = tmp_path / "run.mcap"
    # Identified on the healthy first 12 min (the leak starts at about 14 min): a model
    # fitted across the fault would have learnt the leak into the valve curve.
    assert main(["-q", "replay", str(csv), "--afap", "--fit-hours", "0.2",
                 "--record", str(rec)]) == 0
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

    # hrsg replay always runs the estimator, the leak detector and the controller: one
    # message per tick on each stream, and the advisory command is what is scored.
    streams = k["context"]["streams"]
    for s in ("estimate", "leak", "command"):
        assert streams.get(s) == 1800, (s, streams)
    assert k["command_source"] == "advisory"

    # Leak detection delay: the first tick in the alarm state ("confirmed") at or after the
    # true onset, minus the onset; the onset is the first tick with a true leak (truth file).
    truth = pd.read_csv(str(csv) + ".truth.csv")
    leaking = truth["leak_kg_s"].to_numpy() > 0
    assert leaking.any() and leaking[np.argmax(leaking):].all()  # the scenario does leak
    leak = _recorded(rec, "hrsg/u1/leak")
    t = np.array([m["t_ns"] for m in leak], dtype=np.int64)
    alarm = np.array([m["state"] == "confirmed" for m in leak])
    np.testing.assert_array_equal(t, df["t_ns"].to_numpy(dtype=np.int64))  # one per sample
    onset_ns = int(truth["t_ns"].to_numpy(dtype=np.int64)[np.argmax(leaking)])
    assert onset_ns in set(t.tolist())  # truth and detector share the tick grid
    hits = t[alarm & (t >= onset_ns)]
    assert len(hits) > 0 and k["leak_detected"] is True
    assert k["leak_detection_delay_s"] == pytest.approx((int(hits[0]) - onset_ns) / 1e9,
                                                        abs=1e-9)
    # False alarms: alarm rising edges while no leak is present (before the onset here).
    rising = alarm & ~np.concatenate(([False], alarm[:-1]))
    assert k["false_alarms"] == int(np.count_nonzero(rising & (t < onset_ns)))
