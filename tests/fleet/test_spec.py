"""The fleet file loader, task splitting and task keys (pure, fast)."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.fleet.rows import columns, leak_findings
from pipeline.fleet.spec import NS, load_fleet, parse_duration, parse_fleet
from pipeline.fleet.tasks import FileInfo, periods, task_key, unit_tasks

DAY = 86_400 * NS


def _files(tmp: Path, *names: str) -> None:
    for n in names:
        p = tmp / n
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("Tag,Timestamp,Value,Status\n")


def test_loads_the_design_example(tmp_path: Path) -> None:
    _files(tmp_path, "u1/a.csv", "u1/b.csv", "u1/unit1.tags.toml", "u1/unit1.model.toml")
    text = """
[fleet]
split = "1d"
warmup = "30m"
run = ["shadow", "twin:proposed", "twin:baseline"]

[[units]]
name = "u1"
files = ["u1/*.csv"]
tags = "u1/unit1.tags.toml"
model = "u1/unit1.model.toml"
"""
    (tmp_path / "fleet.toml").write_text(text)
    spec = load_fleet(tmp_path / "fleet.toml")
    assert spec.split_ns == DAY and spec.warmup_ns == 30 * 60 * NS
    assert [r.label for r in spec.runs] == ["shadow", "twin_proposed", "twin_baseline"]
    (u,) = spec.units
    assert [Path(f).name for f in u.files] == ["a.csv", "b.csv"]  # globbed, sorted
    assert u.tags is not None and u.tags.endswith("unit1.tags.toml") and Path(u.tags).is_absolute()


@pytest.mark.parametrize(("body", "line", "needle"), [
    ('[fleet]\nsplit = "1d"\nwarmpu = "30m"\n', 3, "unknown key 'warmpu'"),
    ('[fleet]\nsplit = "one day"\n', 2, "not a duration"),
    ('[fleet]\nrun = ["twin"]\n', 2, "controller must be one of"),
    ('[fleet]\n\n[[units]]\nname = "u1"\nfiles = ["nothing/*.csv"]\n', 5, "matches no file"),
    ('[fleet]\n\n[[units]]\nname = "u1"\nfiles = ["u1/*.csv"]\ncolour = 1\n', 6,
     "unknown key 'colour'"),
    ('[fleet]\n\n[[units]]\nname = "u/1"\nfiles = ["u1/*.csv"]\n', 4, "key chunk"),
])
def test_bad_fleet_files_name_file_line_and_key(tmp_path: Path, body: str, line: int,
                                                 needle: str) -> None:
    _files(tmp_path, "u1/a.csv")
    if "[[units]]" not in body:
        body += '\n[[units]]\nname = "u1"\nfiles = ["u1/*.csv"]\n'
    path = str(tmp_path / "fleet.toml")
    with pytest.raises(ConfigError) as err:
        parse_fleet(body, path)
    msg = str(err.value)
    assert msg.startswith(f"{path}:{line}: ") and needle in msg and "\n" not in msg


def test_durations() -> None:
    assert parse_duration("1h30m") == 5400 * NS
    assert parse_duration("90s") == 90 * NS
    assert parse_duration("2d") == 2 * DAY


def test_periods_are_aligned_and_cover_exactly() -> None:
    lo, hi = 3 * DAY + 5 * 3600 * NS, 6 * DAY + 1  # from 05:00 on day 3 to just into day 6
    ps = periods(lo, hi, DAY)
    assert ps[0] == (lo, 4 * DAY) and ps[-1] == (6 * DAY, hi)
    assert all(b == c for (_, b), (c, _) in itertools.pairwise(ps))  # contiguous
    assert all(a % DAY == 0 for a, _ in ps[1:])


def _spec(tmp_path: Path, extra: str = "") -> object:
    _files(tmp_path, "u1/d1.csv", "u1/d2.csv")
    return parse_fleet(f'[fleet]\nsplit = "1d"\nwarmup = "30m"\nfit_hours = 6.0\n{extra}\n'
                       '[[units]]\nname = "u1"\nfiles = ["u1/*.csv"]\n',
                       str(tmp_path / "f.toml"))


def test_tasks_take_the_files_their_slice_overlaps(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    u = spec.units[0]  # type: ignore[attr-defined]
    f1, f2 = u.files
    infos = [FileInfo(f1, "a" * 64, 1, 1, 10 * DAY, 11 * DAY - NS, 86400),
             FileInfo(f2, "b" * 64, 1, 1, 11 * DAY, 12 * DAY - NS, 86400)]
    ts = unit_tasks(spec, u, infos)  # type: ignore[arg-type]
    assert [(t.start_ns, t.end_ns) for t in ts] == [(10 * DAY, 11 * DAY), (11 * DAY, 12 * DAY)]
    assert ts[0].files == (f1,)  # day 1: no file before it for the warm-up
    assert ts[1].files == (f1, f2)  # day 2: its warm-up lies in day 1's file
    assert ts[1].warm_start_ns == 11 * DAY - 30 * 60 * NS


def test_task_key_changes_with_inputs_config_and_software(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    u = spec.units[0]  # type: ignore[attr-defined]
    infos = [FileInfo(f, c * 64, 1, 1, 10 * DAY, 12 * DAY - NS, 1)
             for f, c in zip(u.files, "ab", strict=True)]
    t = unit_tasks(spec, u, infos)[1]  # type: ignore[arg-type]
    d = {i.path: i.sha256 for i in infos}
    k = task_key(t, d, "hrsg 0.1.0 x")
    assert k == task_key(t, dict(d), "hrsg 0.1.0 x")  # deterministic
    assert k != task_key(t, {**d, u.files[1]: "c" * 64}, "hrsg 0.1.0 x")  # file content
    assert k != task_key(t, d, "hrsg 0.1.0 y")  # software
    assert k != task_key(replace(t, runs=("shadow",)), d, "hrsg 0.1.0 x")  # config
    um = replace(t, unit_model="/m/u1.model.toml")  # the tag map's [unit] model ...
    ku = task_key(um, {**d, "/m/u1.model.toml": "e" * 64}, "hrsg 0.1.0 x")
    assert ku != k and ku != task_key(um, {**d, "/m/u1.model.toml": "f" * 64},
                                      "hrsg 0.1.0 x")  # ... and its content


def test_leak_findings_integrate_the_confirmed_leak() -> None:
    t = np.arange(10, dtype=np.int64) * NS
    state = ["normal"] * 4 + ["confirmed"] * 6
    cause = ["none"] * 4 + ["leak"] * 6
    f = np.array([0.0] * 4 + [0.5] * 6)
    lf = leak_findings(t, state, cause, f, np.full(10, np.nan))
    assert lf.state == "confirmed" and lf.cause == "leak"
    assert lf.confirmed_s == 6.0 and lf.water_kg == pytest.approx(3.0)  # 0.5 kg/s x 6 s
    assert lf.first_confirmed_ns == 4 * NS
    cols = columns(["twin_proposed", "twin_baseline"])
    assert "twin_proposed_spray_used_kg" in cols
    assert {"twin_proposed_estimator_held_frac", "twin_baseline_controller_held_reason"} \
        <= set(cols)


def test_cli_bad_fleet_file_is_one_line_exit_2(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    from hrsg.cli import main

    (tmp_path / "f.toml").write_text('[fleet]\nsplit = "1d"\nrun = ["twin:best"]\n')
    assert main(["fleet", "run", str(tmp_path / "f.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"hrsg fleet: error: {tmp_path / 'f.toml'}:3: fleet.run")
    assert "\n" not in err and not (tmp_path / "o").exists()
