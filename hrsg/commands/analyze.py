"""``hrsg analyze RUN.mcap``: KPIs of a recorded run as a table, JSON and an HTML report."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.errors import ConfigError, InputError

if TYPE_CHECKING:  # the heavy modules (pandas, plotly, mcap) load only when the command runs
    from rich.console import Console
    from rich.table import Table

    from pipeline.report.analysis import Analysis, AnalysisConfig

NAME = "analyze"
HELP = "post-event analysis of a recorded run: KPI table, JSON, HTML report"
DESCRIPTION = (
    "Read a run recorded by `hrsg replay --record` and compute the KPIs of DESIGN section 7 "
    "from its sample, command, leak, estimate and gains streams: temperature control (RMSE, "
    "overshoot, time above high-high, steady-state error, IAE, settling), spray and valve "
    "use, leak detection (delay, false alarms, magnitude error, against a truth file when "
    "there is one) and advisory-vs-DCS difference. What the run lacks is reported as null."
)

log = logging.getLogger(__name__)


def add_analysis_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``analyze`` and ``compare``."""
    p.add_argument("--report", metavar="report.html", help="write a self-contained HTML report")
    p.add_argument("--json", metavar="kpis.json", help="write the KPIs as JSON ('-' = stdout)")
    p.add_argument("--config", metavar="FILE.toml",
                   help="analysis options from the [analysis] table of a TOML file")
    p.add_argument("--hh", type=float, metavar="DEGC",
                   help="high-high alarm limit on T_sh_out (default 523 degC)")
    p.add_argument("--setpoint", type=float, metavar="DEGC",
                   help="setpoint to score against when the run has no T_sp")
    p.add_argument("--controller", choices=("proposed", "baseline", "ff"),
                   help="score the commands of this controller (default: the one recorded)")
    p.add_argument("--command-source", choices=("auto", "advisory", "dcs"), default=None,
                   help="spray demand scored: the advisory command (auto when recorded) or "
                        "the DCS u_cmd")
    p.add_argument("--assume-no-leak", action="store_true",
                   help="no truth file: treat the run as leak-free (every alarm is false)")
    p.add_argument("--salvage", action="store_true",
                   help="analyse what is readable of a truncated or damaged recording")
    p.add_argument("--unit", default=None, help="unit to analyse when several are recorded")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN.mcap", help="recorded run")
    p.add_argument("--truth", metavar="FILE.truth.csv",
                   help="true leak (hrsg simulate); default: the input's .truth.csv if found")
    p.add_argument("--label", default=None, help="name of the run in the report")
    add_analysis_arguments(p)


def config_from_args(args: argparse.Namespace) -> AnalysisConfig:
    """Defaults, then ``--config FILE.toml`` ``[analysis]``, then the flags."""
    from pipeline.report.analysis import AnalysisConfig, config_from_mapping

    cfg = AnalysisConfig()
    if args.config:
        path = Path(args.config)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"not valid TOML: {exc}", file=str(path)) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError("not UTF-8 text", file=str(path)) from exc
        table = data.get("analysis", {})
        if not isinstance(table, dict):
            raise ConfigError("[analysis] must be a table", file=str(path))
        cfg = config_from_mapping(table, cfg, file=str(path))
    flags: dict[str, Any] = {}
    if args.hh is not None:
        flags["hh_c"] = args.hh
    if args.setpoint is not None:
        flags["setpoint_c"] = args.setpoint
    if args.controller is not None:
        flags["controller"] = args.controller
    if args.command_source is not None:
        flags["command_source"] = args.command_source
    if args.assume_no_leak:
        flags["assume_no_leak"] = True
    return config_from_mapping(flags, cfg)


@contextmanager
def progress(args: argparse.Namespace, what: str) -> Iterator[None]:
    """A spinner on stderr while reading (only on a terminal, and not with -q)."""
    from rich.console import Console

    err = Console(stderr=True)
    if getattr(args, "quiet", False) or not err.is_terminal:
        yield
        return
    with err.status(what):
        yield


def load_analysis(
    path: str, cfg: AnalysisConfig, args: argparse.Namespace, truth_path: str | None,
    label: str | None,
) -> Analysis:
    """Read ``path`` and analyse it; the truth from ``truth_path`` or found beside the input."""
    from pipeline.report.analysis import analyze
    from services.storage import runlog

    with progress(args, f"reading {path}"):
        run = runlog.read_run(path, unit=args.unit, salvage=args.salvage)
    truth = None
    if truth_path is not None:
        truth = runlog.read_truth(truth_path)
    else:
        found = runlog.find_truth(run)
        if found is not None:
            log.info("truth file found beside the input: %s", found)
            try:
                truth = runlog.read_truth(found)
            except InputError as exc:
                run.warnings.append(f"truth file {found} ignored: {exc}")
    an = analyze(run, cfg, truth=truth, label=label or Path(path).stem)
    if truth is not None:
        an.context["truth_file"] = truth_path or str(runlog.find_truth(run))
    return an


def write_json(dest: str, data: dict[str, Any]) -> None:
    text = json.dumps(data, indent=2, sort_keys=False, allow_nan=False) + "\n"
    if dest == "-":
        sys.stdout.write(text)
    else:
        Path(dest).write_text(text, encoding="utf-8")


def kpi_table(a: Analysis) -> Table:
    from rich.table import Table

    from pipeline import kpi
    from pipeline.report.html import GROUPS, fmt

    t = Table(title=f"KPIs of {a.label}", title_justify="left", show_lines=False)
    t.add_column("KPI")
    t.add_column("value", justify="right")
    t.add_column("unit")
    for group, keys in GROUPS:
        t.add_row(f"[bold]{group}[/bold]", "", "")
        for key in keys:
            info = kpi.KPI_INFO[key]
            t.add_row(f"  {info.label}", fmt(a.kpis.get(key)), info.unit)
    return t


def print_context(console: Console, a: Analysis) -> None:
    c = a.context
    console.print(
        f"[bold]{a.label}[/bold]: {c.get('start_utc')} to {c.get('end_utc')} UTC, "
        f"controller {c.get('controller') or '-'}, mode {c.get('mode') or '-'}, "
        f"spray scored: {c.get('command_source') or 'none'}"
    )
    for n in a.notes:
        console.print(f"[yellow]note:[/yellow] {n}")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from pipeline.report.html import render_report

    cfg = config_from_args(args)
    a = load_analysis(args.run, cfg, args, args.truth, args.label)
    if args.json:
        write_json(args.json, a.to_json())
    if args.report:
        Path(args.report).write_text(render_report([a]), encoding="utf-8")
    if args.json != "-":
        console = Console()
        print_context(console, a)
        console.print(kpi_table(a))
        for dest, what in ((args.json, "KPIs"), (args.report, "report")):
            if dest:
                console.print(f"{what} written to {dest}")
    return 0
