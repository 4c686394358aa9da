"""``hrsg analyze``, ``compare`` and ``export`` through the command line."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from hrsg.cli import main
from tests.analysis.runs import KEY, analytic_run

REQUIRED_KEYS = ("rmse_c", "peak_overshoot_c", "steady_state_error_c", "time_above_hh_s", "iae",
                 "spray_used_kg", "valve_travel_kg", "leak_detection_delay_s", "false_alarms")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("cli")
    a = analytic_run(n=1800, leak_on_s=600, alarm_on_s=650, false_alarm=(100, 120))
    b = analytic_run(n=1800, amp_c=3.0, leak_on_s=600, alarm_on_s=700, false_alarm=(0, 0))
    assert a.truth is not None
    a.truth.to_csv(d / "analytic.csv.truth.csv", index=False)  # beside the recorded input
    return {"a": a.write(d / "a.mcap"), "b": b.write(d / "b.mcap"), "dir": d}


def test_analyze_json_has_the_contract_keys(runs: dict[str, Path],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = runs["dir"] / "k.json"
    assert main(["analyze", str(runs["a"]), "--json", str(out), "--hh", "518"]) == 0
    k = json.loads(out.read_text())
    for key in REQUIRED_KEYS:
        assert key in k
    assert k["rmse_c"] == pytest.approx(math.sqrt(2.0), rel=1e-9)
    # The truth beside the input named in the run metadata was found and used.
    assert k["context"]["leak_truth"] == "truth file"
    assert k["leak_detection_delay_s"] == pytest.approx(50.0)
    assert k["false_alarms"] == 1
    assert k["command_source"] == "advisory" and k["context"]["command_source"] == "advisory"
    table = capsys.readouterr().out
    assert "RMSE of e" in table and "1.41" in table


def test_analyze_json_to_stdout_and_config(runs: dict[str, Path],
                                           capsys: pytest.CaptureFixture[str]) -> None:
    cfg = runs["dir"] / "analysis.toml"
    cfg.write_text("[analysis]\nhh_c = 519.0\ncommand_source = \"dcs\"\n")
    assert main(["analyze", str(runs["a"]), "--json", "-", "--config", str(cfg)]) == 0
    k = json.loads(capsys.readouterr().out)
    assert k["hh_c"] == 519.0 and k["command_source"] == "dcs"
    assert k["spray_used_kg"] == pytest.approx(2.0 * 1799)  # the DCS held 2 kg/s
    cfg.write_text("[analysis]\nhh = 519.0\n")
    assert main(["analyze", str(runs["a"]), "--config", str(cfg)]) == 2
    assert "unknown key analysis.hh" in capsys.readouterr().err


def test_analyze_explicit_truth_and_report(runs: dict[str, Path]) -> None:
    truth = runs["dir"] / "other.truth.csv"
    pd.DataFrame({"t_ns": [0], "leak_kg_s": [0.0]}).to_csv(truth, index=False)
    out, rep = runs["dir"] / "k2.json", runs["dir"] / "r.html"
    assert main(["analyze", str(runs["a"]), "--truth", str(truth), "--json", str(out),
                 "--report", str(rep)]) == 0
    k = json.loads(out.read_text())
    assert k["leak_detection_delay_s"] is None  # this truth has no leak
    assert k["false_alarms"] == 2  # so both alarms are false
    assert rep.stat().st_size > 1_000_000 and "<html" in rep.read_text()[:200]


def test_compare(runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out, rep = runs["dir"] / "c.json", runs["dir"] / "c.html"
    assert main(["compare", str(runs["a"]), str(runs["b"]), "--json", str(out),
                 "--report", str(rep), "--labels", "baseline", "proposed"]) == 0
    c = json.loads(out.read_text())
    assert c["labels"] == {"a": "baseline", "b": "proposed"}
    assert c["diff"]["rmse_c"] == pytest.approx(3.0 / math.sqrt(2) - math.sqrt(2.0), rel=1e-9)
    assert c["better"]["rmse_c"] == "a"
    assert c["diff"]["leak_detection_delay_s"] == pytest.approx(50.0)
    for key in REQUIRED_KEYS:
        assert key in c["a"] and key in c["b"]
    text = capsys.readouterr().out
    assert "baseline" in text and "proposed" in text and "B - A" in text


def test_export_csv_and_parquet(runs: dict[str, Path]) -> None:
    csv = runs["dir"] / "sample.csv"
    assert main(["-q", "export", str(runs["a"]), "--topic", KEY + "sample", "--out", str(csv)]) == 0
    df = pd.read_csv(csv)
    assert len(df) == 1800
    assert list(df.columns[:2]) == ["log_time_ns", "time_utc"]
    for col in ("values.T_sh_out", "quality.T_sh_out", "values.u_cmd", "t_ns", "seq"):
        assert col in df.columns
    assert df["values.T_sh_out"].iloc[150] == pytest.approx(517.0 + 2.0, abs=1e-9)
    assert set(df["quality.T_sh_out"]) == {"good"}
    pq = runs["dir"] / "leak.parquet"
    assert main(["-q", "export", str(runs["a"]), "--topic", "leak", "--out", str(pq)]) == 0
    lk = pd.read_parquet(pq)
    assert len(lk) == 1800 and set(lk["state"]) == {"normal", "confirmed"}
    assert str(lk["time_utc"].dtype).startswith("datetime64")
    ev = runs["dir"] / "event.csv"
    assert main(["-q", "export", str(runs["a"]), "--topic", "event", "--out", str(ev)]) == 0
    assert pd.read_csv(ev)["kind"].tolist() == ["leak.confirmed"]


def test_export_bad_usage(runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(runs["a"]), "--topic", "nope", "--out", "x.csv"]) == 2
    err = capsys.readouterr().err
    assert "no topic 'nope'" in err and "hrsg/u1/sample" in err and err.count("\n") == 1
    assert main(["export", str(runs["a"]), "--topic", "sample", "--out", "x.xlsx"]) == 2
    assert ".csv or .parquet" in capsys.readouterr().err


def test_bad_recordings_exit_2_with_one_line(runs: dict[str, Path],
                                             capsys: pytest.CaptureFixture[str]) -> None:
    d = runs["dir"]
    data = runs["a"].read_bytes()
    (d / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    (d / "junk.mcap").write_bytes(b"\x00" * 4096)
    # A real process once: exit status 2, one line, no traceback.
    proc = subprocess.run([sys.executable, "-m", "hrsg.cli", "analyze", str(d / "cut.mcap")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.count("\n") == 1 and "--salvage" in proc.stderr, proc.stderr
    for name, want in (("missing.mcap", "no such file"), ("junk.mcap", "not an MCAP"),
                       ("cut.mcap", "truncated")):
        for cmd in (["analyze", str(d / name)], ["compare", str(runs["a"]), str(d / name)],
                    ["export", str(d / name), "--topic", "sample", "--out", str(d / "x.csv")]):
            assert main(cmd) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and want in err and name in err, err
    # With --salvage the readable part is analysed, and the damage is said.
    out = d / "salvaged.json"
    assert main(["analyze", str(d / "cut.mcap"), "--salvage", "--json", str(out)]) == 0
    k = json.loads(out.read_text())
    assert k["context"]["complete"] is False
    assert any("truncated" in n for n in k["notes"])
    assert 0 < k["samples"] < 1800
