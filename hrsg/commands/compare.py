"""``hrsg compare A.mcap B.mcap``: two recorded runs side by side, with differences."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from hrsg.commands.analyze import (
    add_analysis_arguments,
    config_from_args,
    load_analysis,
    print_context,
    write_json,
)

if TYPE_CHECKING:  # heavy modules load only when the command runs
    from rich.table import Table

    from pipeline.report.analysis import Analysis

NAME = "compare"
HELP = "two recorded runs side by side (e.g. baseline vs proposed), with differences"
DESCRIPTION = (
    "Analyse two recorded runs with the same options and show their KPIs side by side with "
    "B - A and the relative change; the better value of each KPI is marked. Typically the "
    "same historian file replayed with --controller baseline (A) and proposed (B)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", metavar="A.mcap", help="first run (the reference, e.g. baseline)")
    p.add_argument("b", metavar="B.mcap", help="second run (e.g. proposed)")
    p.add_argument("--truth-a", metavar="FILE", help="truth file of A (default: found)")
    p.add_argument("--truth-b", metavar="FILE", help="truth file of B (default: found)")
    p.add_argument("--truth", metavar="FILE", help="truth file of both runs")
    p.add_argument("--labels", nargs=2, metavar=("A", "B"), default=None,
                   help="names of the runs in tables and the report")
    add_analysis_arguments(p)


def compare_table(a: Analysis, b: Analysis) -> Table:
    from rich.table import Table

    from pipeline import kpi
    from pipeline.report.analysis import compare
    from pipeline.report.html import GROUPS, fmt

    t = Table(title=f"{a.label} vs {b.label}", title_justify="left")
    for col, just in (("KPI", "left"), ("unit", "left"), (a.label, "right"),
                      (b.label, "right"), ("B - A", "right"), ("change", "right")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    rows = {r.key: r for r in compare(a, b)}
    for group, keys in GROUPS:
        t.add_row(f"[bold]{group}[/bold]", "", "", "", "", "")
        for key in keys:
            r, info = rows[key], kpi.KPI_INFO[key]
            va, vb = fmt(r.a), fmt(r.b)
            if r.better == "a":
                va = f"[green]{va}[/green]"
            elif r.better == "b":
                vb = f"[green]{vb}[/green]"
            diff = "—" if r.diff is None else ("+" if r.diff > 0 else "") + fmt(r.diff)
            pct = "—" if r.pct is None else f"{r.pct:+.1f} %"
            t.add_row(f"  {info.label}", info.unit, va, vb, diff, pct)
    return t


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from pipeline.report.analysis import compare_json
    from pipeline.report.html import render_report

    cfg = config_from_args(args)
    la, lb = args.labels or (Path(args.a).stem, Path(args.b).stem)
    if la == lb:
        la, lb = f"A: {la}", f"B: {lb}"
    a = load_analysis(args.a, cfg, args, args.truth_a or args.truth, la)
    b = load_analysis(args.b, cfg, args, args.truth_b or args.truth, lb)
    if args.json:
        write_json(args.json, compare_json(a, b))
    if args.report:
        Path(args.report).write_text(render_report([a, b]), encoding="utf-8")
    if args.json != "-":
        console = Console()
        print_context(console, a)
        print_context(console, b)
        console.print(compare_table(a, b))
        for dest, what in ((args.json, "comparison"), (args.report, "report")):
            if dest:
                console.print(f"{what} written to {dest}")
    return 0
