"""``hrsg simulate`` end to end: files, determinism, one-line errors, quiet mode."""

from __future__ import annotations

from pathlib import Path

import pytest

from hrsg.cli import main


def _files(out: Path) -> list[Path]:
    return [out, Path(f"{out}.tags.toml"), Path(f"{out}.truth.csv")]


@pytest.mark.parametrize("fmt", ["long", "wide", "parquet"])
def test_same_arguments_give_byte_identical_files(tmp_path: Path, fmt: str) -> None:
    args = ["-q", "simulate", "--scenario", "sensor-faults", "--hours", "0.3", "--seed", "4",
            "--format", fmt]
    a = tmp_path / "a" / "x.dat"
    b = tmp_path / "b" / "x.dat"
    assert main([*args, "--out", str(a)]) == 0
    assert main([*args, "--out", str(b)]) == 0
    for fa, fb in zip(_files(a), _files(b), strict=True):
        assert fa.read_bytes() == fb.read_bytes(), fa.name
    c = tmp_path / "c" / "x.dat"
    assert main([*args[:-3], "5", "--format", fmt, "--out", str(c)]) == 0
    assert c.read_bytes() != a.read_bytes()


def test_quiet_is_silent_and_progress_goes_to_stderr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["-q", "simulate", "--scenario", "ramp-3mw", "--hours", "0.1",
                 "--out", str(tmp_path / "q.csv")]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    assert main(["simulate", "--scenario", "ramp-3mw", "--hours", "0.1",
                 "--out", str(tmp_path / "v.csv")]) == 0
    cap = capsys.readouterr()
    assert cap.out == ""
    assert "v.csv" in cap.err


def test_unknown_scenario_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["simulate", "--scenario", "leak-huge", "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1
    assert "leak-huge" in err and "leak-persistent" in err and "normal-day" in err
    assert "Traceback" not in err
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("extra", [["--hours", "0"], ["--hours", "-2"], ["--seed", "-1"],
                                   ["--truth-every", "0"]])
def test_bad_values_are_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str]
) -> None:
    rc = main(["simulate", "--scenario", "ramp-3mw", *extra, "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1


def test_out_is_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["simulate", "--scenario", "ramp-3mw", "--hours", "0.05", "--out", str(tmp_path)])
    assert rc == 2 and "directory" in capsys.readouterr().err
