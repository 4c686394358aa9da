"""``hrsg inspect FILE [--tags MAP.toml] [--json]``: read and account for a historian export.

Reads the whole file through the historian reader (formats, units, time zones, resampling)
without replaying it, and prints what was read: rows read, used and rejected by reason,
per-signal counts by quality, the time span and the tick count. ``--json`` prints the same
as one JSON object (``pipeline.historian.accounting_to_json``). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from pipeline.errors import UsageError
from pipeline.historian import (
    Progress,
    accounting_to_json,
    inspect_file,
    tagmap_for,
)
from pipeline.signals import REQUIRED_SIGNALS, SIGNALS

NAME = "inspect"
HELP = "read and account for a historian export (rows used/rejected, signals, time span)"
DESCRIPTION = (
    "Read a historian export (long or wide CSV, Parquet) with its tag map, convert units and "
    "time zones, resample onto the tick grid and account for every row, without replaying "
    "it. Without --tags, FILE.tags.toml beside FILE is used."
)
PLAIN_PROGRESS_BYTES = 32 << 20  # without a terminal, print progress lines above this size


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="historian export (.csv, .csv.gz, .parquet)")
    p.add_argument("--tags", metavar="MAP.toml", help="tag map (default: FILE.tags.toml)")
    p.add_argument("--json", action="store_true", help="print the accounting as JSON")
    p.add_argument("--require", metavar="SIGNALS", default="",
                   help="comma-separated canonical signals that must be mapped and present "
                        "(or 'all' for every signal the pipeline needs); exit 2 otherwise")


def _progress(quiet: bool) -> tuple[Progress | None, Any]:
    """A progress callback on stderr (rich on a terminal, plain lines otherwise)."""
    if quiet:
        return None, None
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import BarColumn, TextColumn, TimeRemainingColumn
        from rich.progress import Progress as RichProgress

        bar = RichProgress(TextColumn("{task.description}"), BarColumn(),
                           TextColumn("{task.percentage:>5.1f}%"), TimeRemainingColumn(),
                           console=Console(stderr=True), transient=True)
        tasks: dict[str, Any] = {}

        def rich_cb(phase: str, done: int, total: int) -> None:
            if phase not in tasks:
                if not bar.live.is_started:
                    bar.start()
                tasks[phase] = bar.add_task("reading" if phase == "scan" else "resampling",
                                            total=max(total, 1))
            bar.update(tasks[phase], completed=done)

        return rich_cb, bar
    last: dict[str, float] = {}

    def plain_cb(phase: str, done: int, total: int) -> None:
        if phase == "scan" and total < PLAIN_PROGRESS_BYTES:
            return
        if phase == "resample" and total < 1_000_000:
            return
        pct = 100.0 * done / total if total else 100.0
        if pct - last.get(phase, -100.0) >= 10.0 or done >= total:
            last[phase] = pct
            what = "reading" if phase == "scan" else "resampling"
            print(f"hrsg inspect: {what} {pct:5.1f}%", file=sys.stderr, flush=True)

    return plain_cb, None


def _required(text: str) -> tuple[str, ...]:
    if text.strip().lower() == "all":
        return REQUIRED_SIGNALS
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    unknown = [s for s in names if s not in SIGNALS]
    if unknown:
        raise UsageError(f"--require: unknown signal {unknown[0]!r} (known: {', '.join(SIGNALS)})")
    return names


def run(args: argparse.Namespace) -> int:
    tagmap = tagmap_for(args.file, args.tags)  # "FILE: no such file" before any tag map
    required = _required(args.require)
    cb, bar = _progress(bool(getattr(args, "quiet", False)))
    t0 = time.perf_counter()
    try:
        acc = inspect_file(args.file, tagmap, required=required, progress=cb)
    finally:
        if bar is not None and bar.live.is_started:
            bar.stop()
    elapsed = time.perf_counter() - t0
    doc = accounting_to_json(acc)
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    _print_table(doc, tagmap.path, elapsed)
    return 0


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def _print_table(doc: dict[str, Any], tags_path: str | None, elapsed: float) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console() if sys.stdout.isatty() else Console(width=160)
    con.print(f"[bold]{doc['file']}[/bold]  ({doc['format']}, delimiter "
              f"{doc['delimiter']!r}, decimal {doc['decimal']!r}, {doc['encoding']}; "
              f"tag map {tags_path})")
    con.print(f"time {doc['start']} .. {doc['end']}   ticks {doc['ticks']:,} every "
              f"{doc['period_s']} s   read in {elapsed:.2f} s")
    rows = Table(title="rows", show_header=True, header_style="bold")
    rows.add_column("")
    rows.add_column("rows", justify="right")
    rows.add_column("values", justify="right")
    rows.add_column("first lines")
    rows.add_row("read", f"{doc['rows_read']:,}", f"{doc['values_read']:,}", "")
    rows.add_row("used", f"{doc['rows_used']:,}", f"{doc['values_used']:,}", "")
    reasons = sorted(set(doc["rows_rejected"]) | set(doc["values_rejected"]))
    for r in reasons:
        ex = ", ".join(str(x) for x in doc["examples"].get(r, []))
        rows.add_row(f"rejected: {r}", f"{doc['rows_rejected'].get(r, 0):,}",
                     f"{doc['values_rejected'].get(r, 0):,}", ex)
    rows.add_row("balanced", "yes" if doc["balanced"] else "[red]NO[/red]", "", "")
    con.print(rows)
    sig = Table(title="signals (ticks by quality; min/mean/max in canonical units)",
                header_style="bold")
    for col in ("signal", "tag", "unit", "rows", "used", "good", "bad", "quest.", "subst.",
                "stale", "interval med/p99/max [s]", "limit [s]", "min", "mean", "max"):
        sig.add_column(col, justify="left" if col in ("signal", "tag", "unit") else "right")
    for name, s in doc["signals"].items():
        q = s["by_quality"]
        unit = s["unit"] if s["unit"] == s["canonical_unit"] else \
            f"{s['unit']}>{s['canonical_unit']}"
        iv = s.get("intervals") or {}
        ivs = "/".join(_fmt(iv.get(k)) for k in ("median_s", "p99_s", "max_s")) if iv else "-"
        sig.add_row(name, s["tag"], unit, f"{s['rows']:,}",
                    f"{s['used']:,}", f"{q.get('good', 0):,}", f"{q.get('bad', 0):,}",
                    f"{q.get('questionable', 0):,}", f"{q.get('substituted', 0):,}",
                    f"{q.get('stale', 0):,}", ivs, _fmt(iv.get("gap_s")), _fmt(s["min"]),
                    _fmt(s["mean"]), _fmt(s["max"]))
    con.print(sig)
    if doc["notes"]:
        con.print("notes: " + ", ".join(f"{k} {v:,}" for k, v in doc["notes"].items()))
    if doc["columns_ignored"]:
        shown = ", ".join(doc["columns_ignored"][:10])
        more = f" (+{len(doc['columns_ignored']) - 10})" if len(doc["columns_ignored"]) > 10 \
            else ""
        con.print(f"columns not mapped: {shown}{more}")
    if doc["unmapped_tags"]:
        shown = ", ".join(f"{k} ({v:,})" for k, v in list(doc["unmapped_tags"].items())[:10])
        con.print(f"tags not mapped: {shown}")
    for w in doc["warnings"]:
        con.print(f"[yellow]warning:[/yellow] {w}")
