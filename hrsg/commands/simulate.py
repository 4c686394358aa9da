"""``hrsg simulate``: run a named plant scenario and write it as a historian export."""

from __future__ import annotations

import argparse
import logging
import shlex
from pathlib import Path

from pipeline.errors import InputError
from pipeline.scenarios import SCENARIOS, build_spec
from pipeline.scenarios import run as simulate_spec
from pipeline.scenarios.export import ARCHIVES, FORMATS, Archive, write_export

NAME = "simulate"
HELP = "simulate a named plant scenario and write it as a PI-style historian export"
DESCRIPTION = (
    "Simulate the HRSG final superheater and desuperheater (IAPWS-IF97 mixing, metal heat "
    "storage, transport delay, valve, sensors; the plant's cascade-PI DCS in the loop) for a "
    "named scenario, and write FILE as a PI/AVEVA-style export (exception reporting, "
    "swinging-door compression, digital states, KKS tags, plant-local time) plus "
    "FILE.tags.toml (its tag map) and FILE.truth.csv (true states and leak). "
    "Scenarios: "
    + "; ".join(f"{s.name} ({s.default_hours:g} h): {s.description}" for s in SCENARIOS.values())
)

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, metavar="NAME",
                   help=f"scenario: {', '.join(SCENARIOS)}")
    p.add_argument("--hours", type=float, default=None,
                   help="length in hours (default: the scenario's own)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed: leak size and onset, load details, noise (default 0)")
    p.add_argument("--format", choices=FORMATS, default="long",
                   help="long CSV (default), wide CSV or Parquet (long layout)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="export to write")
    p.add_argument("--no-status-columns", action="store_true",
                   help="wide format: no '<tag> Status' columns (bad values by their text)")
    p.add_argument("--truth-every", type=int, default=1, metavar="N",
                   help="write every N-th tick to FILE.truth.csv (default 1: every second)")
    p.add_argument("--period", type=float, default=None, metavar="S",
                   help="export sampling interval in seconds (snapshots at whole multiples "
                        "of S, UTC; default: the simulation's 1 s tick)")
    p.add_argument("--archive", choices=ARCHIVES, default=None,
                   help="how the historian stored the tags: compressed (exception + "
                        "swinging door; the default without --period), exception (exception "
                        "reporting only: a steady tag appears once per --heartbeat), sampled "
                        "(every tag every --period; the default with --period)")
    p.add_argument("--heartbeat", type=float, default=60.0, metavar="S",
                   help="longest time between archived points of a tag, compressed and "
                        "exception archives (PI ExcMax/CompMax; default 60 s)")


def run(args: argparse.Namespace) -> int:
    spec = build_spec(args.scenario, args.hours, args.seed)  # InputError: unknown name etc.
    if args.truth_every < 1:
        raise InputError(f"--truth-every must be >= 1, got {args.truth_every}")
    mode = args.archive or ("sampled" if args.period else "compressed")
    archive = Archive(mode=mode, period_s=args.period or 0.0, heartbeat_s=args.heartbeat)
    if args.period is not None and not 0 < args.period <= 3600:
        raise InputError(f"--period must be in (0, 3600] s, got {args.period:g}")
    if args.period and round(args.period / spec.period_s) * spec.period_s != args.period:
        raise InputError(f"--period must be a whole multiple of the simulation's "
                         f"{spec.period_s:g} s tick, got {args.period:g}")
    out: Path = args.out
    if out.exists() and out.is_dir():
        raise InputError("is a directory", file=str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    command = "hrsg simulate " + " ".join(
        shlex.quote(a)
        for a in [
            "--scenario", spec.name, "--hours", f"{spec.hours:g}", "--seed", str(spec.seed),
            "--format", args.format,
            *(["--truth-every", str(args.truth_every)] if args.truth_every != 1 else []),
            *(["--no-status-columns"] if args.no_status_columns else []),
            *(["--period", f"{args.period:g}"] if args.period else []),
            *(["--archive", mode] if args.archive or args.period else []),
            *(["--heartbeat", f"{args.heartbeat:g}"] if args.heartbeat != 60.0 else []),
            "--out", out.name,
        ]
    )
    quiet = bool(getattr(args, "quiet", False))
    if quiet:
        result = simulate_spec(spec)
        summary = write_export(result, out, args.format, command=command,
                               truth_every=args.truth_every,
                               status_columns=not args.no_status_columns, archive=archive)
    else:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        console = Console(stderr=True)
        with Progress(
            TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
            TimeElapsedColumn(), console=console, transient=True,
        ) as bar:
            task = bar.add_task(f"simulating {spec.name} ({spec.hours:g} h)", total=spec.n)
            result = simulate_spec(
                spec, progress=lambda done, total: bar.update(task, completed=done)
            )
            bar.update(task, description=f"writing {out.name}", completed=spec.n)
            summary = write_export(result, out, args.format, command=command,
                                   truth_every=args.truth_every,
                               status_columns=not args.no_status_columns, archive=archive)
        console.print(
            f"wrote {summary.path} ({summary.rows} rows, {summary.bad_rows} bad, "
            f"{summary.ticks} s simulated), {summary.tags_path.name}, {summary.truth_path.name}",
            highlight=False, soft_wrap=True,
        )
    log.info("rows by tag: %s", summary.rows_by_tag)
    return 0
