"""The benchmarks measure what they name (issue 20).

Every benchmark that runs the pipeline declares its runs (``DECLARED``: run name ->
services) and builds them in ``declared_runs(file)``; here each run is built as the benchmark
builds it (an ``hrsg`` command line parsed as ``hrsg replay`` parses it) and the services the
registry would start for it must be exactly the declared ones. A default that changes under
a benchmark (a new service in every run) fails here, not silently in its figures.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

from benchmarks import runs, table
from services.runtime import registry

REPO = Path(__file__).resolve().parent.parent
BENCH = REPO / "benchmarks"
# what makes a script run the pipeline (or a command that does)
RUNS_PIPELINE = re.compile(r"run_replay\(|hrsg\.cli\"|timed_twin|replay_argv|RunConfig\(")
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if p.name not in ("runs.py", "table.py"))
DECLARING = [p.stem for p in SCRIPTS if "\nDECLARED" in p.read_text()]


def test_every_benchmark_that_runs_the_pipeline_declares_its_services() -> None:
    undeclared = [p.name for p in SCRIPTS
                  if RUNS_PIPELINE.search(p.read_text()) and p.stem not in DECLARING]
    assert not undeclared, f"benchmarks run the pipeline without DECLARED: {undeclared}"
    assert {"run_all", "replay", "twin_wall", "unseen"} <= set(DECLARING)


@pytest.mark.parametrize("name", DECLARING)
def test_each_declared_run_starts_exactly_its_services(name: str, tmp_path: Path) -> None:
    mod = importlib.import_module(f"benchmarks.{name}")
    file = tmp_path / "export.csv"  # the runs are built, never started: no file is read
    built = mod.declared_runs(file)
    assert set(built) == set(mod.DECLARED), f"{name}: declared_runs() builds other runs"
    for run, cfg in built.items():
        if isinstance(cfg, list):  # an hrsg command line: parsed as hrsg parses it
            assert "--services" in cfg, f"{name} {run}: the command names no services"
            cfg = runs.config_of_argv(cfg)
        ran = registry.selected(cfg)
        assert sorted(ran) == sorted(mod.DECLARED[run]), (name, run, ran)


def test_the_sets_mean_what_they_say() -> None:
    """FULL and TWIN are what a recorded shadow and twin replay run by default today: when
    a new service joins every run, this fails and the benchmarks' sets are decided anew."""
    def default(*args: str) -> set[str]:
        return set(registry.selected(runs.config_of_argv(
            ["python", "-m", "hrsg.cli", "replay", "x.csv", "--afap", *args])))

    assert set(runs.FULL) == default("--record", "x.mcap")
    assert set(runs.TWIN) == default("--record", "x.mcap", "--mode", "twin")
    assert set(runs.PIPELINE) == default()
    assert set(runs.RECORD_ONLY) == {"replay", "recorder"}


def test_a_command_line_without_services_runs_the_days_default() -> None:
    """The property the declarations guard against: without ``--services`` a run's services
    follow the run's options (here: recording adds the recorder), so a benchmark that left
    them out would measure whatever the default of the day is."""
    bare = runs.config_of_argv(["python", "-m", "hrsg.cli", "-q", "replay", "x.csv", "--afap"])
    rec = runs.config_of_argv(["python", "-m", "hrsg.cli", "-q", "replay", "x.csv", "--afap",
                               "--record", "x.mcap"])
    assert set(registry.selected(rec)) - set(registry.selected(bare)) == {"recorder"}
    named = runs.config_of_argv(runs.replay_argv("x.csv", runs.RECORD_ONLY, "--afap",
                                                 "--record", "x.mcap"))
    assert set(registry.selected(named)) == {"replay", "recorder"}


def test_readme_figures_are_the_tables_headline_rows() -> None:
    """The README's figures section is docs/benchmarks.md's table, headline rows only:
    every README row appears in the table with the same figure and command."""
    readme = (REPO / "README.md").read_text()
    doc = (REPO / "docs" / "benchmarks.md").read_text()
    assert table.README_BEGIN in readme and table.README_END in readme
    block = readme[readme.index(table.README_BEGIN):readme.index(table.README_END)]
    ours = table.parse_table(block, table.README_BEGIN)
    theirs = {r["what"]: r for r in table.parse_table(doc, "## Today's table")}
    assert ours, "the README's figures block has no rows"
    for r in ours:
        assert r["what"] in theirs, f"README row {r['what']!r} is not in docs/benchmarks.md"
        assert (r["figure"], r["command"]) == (theirs[r["what"]]["figure"],
                                               theirs[r["what"]]["command"]), r["what"]
    head = re.search(r"on (\d{4}-\d\d-\d\d), commit (\S+),", block)
    assert head and head.group(0) in doc, "README and docs/benchmarks.md of different runs"
    for r in theirs.values():
        assert r["command"].startswith("`"), f"row {r['what']!r} has no command"


def test_table_round_trips(tmp_path: Path) -> None:
    rows = [table.Row("a | b", "1x", "ref", "goal: met", "hrsg replay x", headline=True),
            table.Row("c", "2 s", "", "", "benchmarks/x.py")]
    doc = tmp_path / "b.md"
    doc.write_text(f"old\n{table.HISTORY}\n## 2026-01-01\nkept\n")
    readme = tmp_path / "R.md"
    readme.write_text(f"top\n{table.README_BEGIN}\nstale\n{table.README_END}\nbottom\n")
    head = table.header("2026-12-19", "abc1234", "1.0, 1.0, 1.0", 60.0, "run_all.py")
    table.write_docs(doc, rows, head, [("benchmarks/y.py", "y")])
    table.write_readme(readme, rows, head)
    d = doc.read_text()
    assert "old\n" not in d and d.endswith("## 2026-01-01\nkept\n")  # history kept
    got = table.parse_table(d, "## Today's table")
    assert [r["what"] for r in got] == ["a \\| b", "c"]
    r = readme.read_text()
    assert "stale" not in r and r.startswith("top\n") and r.endswith("bottom\n")
    assert [x["what"] for x in table.parse_table(r, table.README_BEGIN)] == ["a \\| b"]
