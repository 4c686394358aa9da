"""``hrsg train`` end to end: scenario and historian-file data, config overrides, errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from hrsg.cli import main
from pipeline.pinn import checkpoint


def test_train_on_a_scenario_writes_a_loadable_checkpoint(tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    rc = main(["-q", "train", "--scenario", "ramp-3mw", "--hours", "0.25", "--epochs", "2",
               "--seed", "3", "--set", "spray_delay_s=10", "--set", "kp_range=[0.2, 1.0]",
               "--out", str(out)])
    assert rc == 0
    ck = checkpoint.load(out)
    assert ck.config.spray_delay_s == 10.0 and ck.config.kp_range == (0.2, 1.0)
    (d,) = ck.data
    assert d["kind"] == "scenario" and d["name"] == "ramp-3mw" and len(d["sha256"]) == 64
    assert ck.train["epochs"] == 2 and ck.train["windows"] > 0
    assert out.stat().st_size < 300_000


def test_train_on_a_historian_export_uses_its_truth_leak(tmp_path: Path) -> None:
    csv = tmp_path / "ramp.csv"
    assert main(["-q", "simulate", "--scenario", "ramp-6mw", "--hours", "0.3", "--seed", "1",
                 "--out", str(csv)]) == 0
    cfg = tmp_path / "pinn.toml"
    cfg.write_text("[pinn]\nhorizon_steps = 6\n[pinn.params]\nh_evap_c = 500.0\n")
    out = tmp_path / "m.pt"
    assert main(["-q", "train", "--data", str(csv), "--epochs", "1", "--config", str(cfg),
                 "--out", str(out)]) == 0
    ck = checkpoint.load(out)
    assert ck.config.horizon_steps == 6 and ck.config.params.h_evap_c == 500.0
    (d,) = ck.data
    assert d["kind"] == "file" and d["leak_from_truth"] is True and d["rows"] > 1000


@pytest.mark.parametrize("argv", [
    ["train", "--set", "nope=1"],
    ["train", "--set", "kp_range=[1.0, 0.5]"],
    ["train", "--scenario", "no-such-scenario"],
    ["train", "--epochs", "-1"],
])
def test_bad_usage_exits_2_with_one_line(argv: list[str], tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["-q", *argv, "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hrsg train: error:")
