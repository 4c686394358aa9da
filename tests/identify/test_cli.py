"""``hrsg fit`` end to end: a simulated historian export through the reader to a model file
the twin loads, the JSON report, and one-line errors with exit status 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hrsg.cli import main
from pipeline.identify import FittedPlant, load_model
from pipeline.scenarios import simulate_scenario
from pipeline.scenarios.export import write_export


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fit") / "ramp.csv"
    write_export(simulate_scenario("ramp-6mw", hours=1.5, seed=3), path, "long")
    return path


def test_fit_writes_a_model_and_a_json_report(export: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "model.toml"
    rep = tmp_path / "report.json"
    rc = main(["-q", "fit", str(export), "--out", str(out), "--json", "--report", str(rep),
               "--no-narx"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads(rep.read_text())
    for key in ("window", "exclusions", "params", "held_out", "narx", "valve", "warnings",
                "derived", "reader"):
        assert key in doc
    # 1.5 h with a 6 MW/min GT ramp moves the SH outlet by degrees against 0.1 degC of noise:
    # the SH inertia is determined (an interval within half its value: "identified"), and
    # the SH time constant it gives is a superheater's (DESIGN section 5: 60-180 s).
    k2 = doc["params"]["K2"]
    assert k2["status"] == "identified"
    assert 0 < k2["ci95"] <= 0.5 * k2["value"]
    assert 60.0 <= doc["derived"]["tau_sh_s"] <= 180.0
    assert doc["physics_fit"]["confidence"]["clusters"] >= doc["physics_fit"]["confidence"][
        "needed"]
    assert doc["held_out"]["physics"]["free_run_x1_rmse"] is not None
    model = load_model(out)
    assert pytest.approx(doc["params"]["K2"]["value"]) == model.params.K2
    assert model.valve is not None  # demand and flow measured: the leak detector's fit
    plant = FittedPlant.from_file(out)
    m = plant.reset({"T_sh_out": 517.0, "T_dsh_out": 450.0, "u_cmd": 2.0})
    assert m["T_sh_out"] == 517.0


def test_text_report_and_progress(export: Path, tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["fit", str(export), "--out", str(tmp_path / "m.toml"), "--no-narx",
               "--hours", "1"])
    assert rc == 0
    cap = capsys.readouterr()
    assert "held-out errors" in cap.out and "parameter" in cap.out
    assert "physics: output error" in cap.err  # progress on stderr


@pytest.mark.parametrize(
    "argv, what",
    [
        # A missing FILE is "no such file", not a missing tag map, with or without --tags.
        (["fit", "{dir}/nope.csv", "--out", "{dir}/m.toml"], "{dir}/nope.csv: no such file"),
        (["fit", "{dir}/nope.csv", "--tags", "{export}.tags.toml", "--out", "{dir}/m.toml"],
         "{dir}/nope.csv: no such file"),
        (["fit", "{dir}/nope.csv", "--tags", "{dir}/nope.toml", "--out", "{dir}/m.toml"],
         "{dir}/nope.csv: no such file"),
        (["fit", "{dir}", "--out", "{dir}/m.toml"], "is a directory"),
        (["fit", "{export}", "--out", "{dir}/m.toml", "--hours", "0"], "--hours"),
        (["fit", "{export}", "--out", "{dir}"], "is a directory"),
        # An output folder that does not exist is an error, never created.
        (["fit", "{export}", "--out", "{dir}/no/such/m.toml"],
         "{dir}/no/such/m.toml: no such folder: {dir}/no/such"),
        (["fit", "{export}", "--out", "{dir}/m.toml", "--report", "{dir}/nodir/r.json"],
         "no such folder: {dir}/nodir"),
        (["fit", "{export}", "--out", "{export}/m.toml"], "not a folder"),
        (["fit", "{export}", "--out", "{dir}/m.toml", "--prior", "{export}"], "TOML"),
    ],
)
def test_bad_input_is_one_line_and_status_2(export: Path, tmp_path: Path, argv: list[str],
                                            what: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    args = [a.format(dir=tmp_path, export=export) for a in argv]
    before = sorted(tmp_path.rglob("*"))
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    what = what.format(dir=tmp_path, export=export)
    assert len(err) == 1 and what in err[0] and "Traceback" not in err[0], err
    assert err[0].startswith("hrsg fit: error: ")
    assert sorted(tmp_path.rglob("*")) == before  # nothing written, no folder created


def test_tag_map_without_the_sh_outlet_is_refused(export: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    tags = Path(str(export) + ".tags.toml").read_text()
    cut = tags.replace("[signals.T_sh_out]", "[signals.T_sp_unused]", 1)
    bad = tmp_path / "bad.tags.toml"
    bad.write_text(cut.replace("[signals.T_sp_unused]", "# removed\n[x]", 1))
    assert main(["fit", str(export), "--tags", str(bad), "--out", str(tmp_path / "m.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
