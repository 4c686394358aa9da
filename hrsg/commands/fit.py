"""``hrsg fit FILE [--tags MAP.toml] --out model.toml``: identify the plant model from data.

Reads the export through the historian reader, fits the DESIGN section 5 parameters by
nonlinear least squares, the valve's installed characteristic and the NARX correction of
dx2 (``pipeline.identify``), writes the model file and prints the fit report (text, or JSON
with ``--json``). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.historian import open_historian, tagmap_for
from pipeline.identify import (
    FitOptions,
    NarxOptions,
    fit_ticks,
    load_model,
    report_text,
    save_model,
)
from pipeline.plant.model import PaperParams

NAME = "fit"
HELP = "identify model and valve parameters (and the NARX correction) from normal operation"
DESCRIPTION = (
    "Identify the SH + DSH model of DESIGN section 5 from a historian export: physical "
    "parameters by nonlinear least squares (free-run output error), the spray valve's "
    "installed characteristic, and a NARX correction of the DSH equation (one hidden layer "
    "of 10 tanh units, Levenberg-Marquardt), lags chosen by validation error. The first "
    "80 % of the usable ticks (by time) are fitted, the last 20 % held out. Gaps, "
    "bad-quality stretches and stuck sensors are excluded and counted. Writes one TOML model "
    "file that the estimator, the PINN and the twin load. Without --tags, FILE.tags.toml "
    "beside FILE is used."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="historian export (.csv, .csv.gz, .parquet)")
    p.add_argument("--tags", metavar="MAP.toml", help="tag map (default: FILE.tags.toml)")
    p.add_argument("--out", required=True, type=Path, metavar="MODEL.toml",
                   help="model file to write")
    p.add_argument("--json", action="store_true", help="print the fit report as JSON")
    p.add_argument("--report", type=Path, metavar="REPORT.json",
                   help="also write the fit report as JSON to this file")
    p.add_argument("--hours", type=float, default=None, metavar="H",
                   help="fit only the first H hours of the file (default: all of it)")
    p.add_argument("--skip-hours", type=float, default=0.0, metavar="H",
                   help="ignore the first H hours (start-up) before the window")
    p.add_argument("--prior", type=Path, metavar="MODEL.toml",
                   help="start from (and hold unidentifiable parameters at) this model's "
                   "parameters instead of the paper's defaults")
    p.add_argument("--no-narx", action="store_true", help="physics only, no NARX term")
    p.add_argument("--narx-x2-weight", type=float, default=None, metavar="W",
                   help="weight of the DSH outlet's free-run error beside the SH outlet's "
                   "when training and choosing the NARX term (default 0.3; higher keeps "
                   "T_dsh_out closer at some cost in T_sh_out)")
    p.add_argument("--no-valve", action="store_true", help="do not fit the valve curve")
    p.add_argument("--seed", type=int, default=0, help="NARX weight initialisation seed")


def _progress(quiet: bool) -> tuple[Any, Any]:
    """(reader progress, fit progress, bar) on stderr: rich on a terminal, lines otherwise."""
    if quiet:
        return (None, None), None
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
        from rich.progress import Progress as RichProgress

        bar = RichProgress(TextColumn("{task.description:<28}"), BarColumn(),
                           TextColumn("{task.percentage:>5.1f}%"), TimeElapsedColumn(),
                           console=Console(stderr=True), transient=True)
        tasks: dict[str, Any] = {}

        def task(name: str) -> Any:
            if name not in tasks:
                if not bar.live.is_started:
                    bar.start()
                tasks[name] = bar.add_task(name, total=1000)
            return tasks[name]

        def read_cb(phase: str, done: int, total: int) -> None:
            name = "reading" if phase == "scan" else "resampling"
            bar.update(task(name), completed=1000 * done / max(total, 1))

        def fit_cb(stage: str, frac: float) -> None:
            bar.update(task(stage), completed=1000 * frac)

        return (read_cb, fit_cb), bar
    last: dict[str, float] = {}

    def plain_read(phase: str, done: int, total: int) -> None:
        pct = 100.0 * done / total if total else 100.0
        if pct - last.get(phase, -100.0) >= 25.0 or done >= total:
            last[phase] = pct
            what = "reading" if phase == "scan" else "resampling"
            print(f"hrsg fit: {what} {pct:5.1f}%", file=sys.stderr, flush=True)

    def plain_fit(stage: str, frac: float) -> None:
        pct = 100.0 * frac
        if stage not in last or pct - last[stage] >= 25.0 or (frac >= 1.0 > last[stage] / 100):
            last[stage] = pct
            print(f"hrsg fit: {stage} {pct:5.1f}%", file=sys.stderr, flush=True)

    return (plain_read, plain_fit), None


def read_ticks(path: str, tagmap: Any, read_cb: Any, skip_h: float, hours: float | None
               ) -> tuple[tuple[str, ...], Any, Any, Any, dict[str, Any]]:
    """All ticks of the file (or the chosen window) as arrays, and the reader's accounting."""
    ts, vs, qs = [], [], []
    t_first: int | None = None
    with open_historian(path, tagmap, required=("T_sh_out", "m_steam"),
                        progress=read_cb) as reader:
        signals = reader.signals
        for b in reader.iter_batches(max_ticks=16384):
            if len(b) == 0:
                continue
            if t_first is None:
                t_first = int(b.t_ns[0])
            rel_h = (b.t_ns - t_first) / 3.6e12
            keep = rel_h >= skip_h
            if hours is not None:
                keep &= rel_h < skip_h + hours
            if keep.any():
                ts.append(b.t_ns[keep])
                vs.append(b.values[keep])
                qs.append(b.quality[keep])
            if hours is not None and rel_h[-1] >= skip_h + hours:
                break
        acc = reader.accounting
    if not ts:
        raise InputError("no ticks in the chosen window", file=path)
    info = {"rows_read": acc.rows_read, "rows_used": acc.rows_used,
            "rows_rejected": dict(acc.rows_rejected), "warnings": list(acc.warnings)}
    return signals, np.concatenate(ts), np.concatenate(vs), np.concatenate(qs), info


def _timing_cause(exc: InputError, read_info: dict[str, Any], path: str) -> InputError:
    """``exc`` in the words of the reader's timing warning about its signal, when there is
    one (a signal present but stale: the period or max_gap_s is the cause, with its fix)."""
    tag = getattr(exc, "tag", None)
    for w in read_info.get("warnings", []):
        if tag and w.startswith(f"{tag} is stale"):
            return InputError(f"cannot fit: {w}", file=path, tag=tag)
    return exc


def _jsonable(v: Any) -> Any:
    """NaN/inf -> None (JSON has neither), recursively."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _output_path(path: Path) -> Path:
    """An output file whose folder exists (checked before the work, never created): a
    missing or non-folder parent, or a path that is a folder, is an InputError (exit 2)."""
    if path.is_dir():
        raise InputError("is a directory", file=str(path))
    parent = path.parent
    if not parent.exists():
        raise InputError(f"no such folder: {parent}", file=str(path))
    if not parent.is_dir():
        raise InputError(f"not a folder: {parent}", file=str(path))
    return path


def run(args: argparse.Namespace) -> int:
    if args.hours is not None and not args.hours > 0:
        raise InputError(f"--hours must be > 0, got {args.hours}")
    if args.skip_hours < 0:
        raise InputError(f"--skip-hours must be >= 0, got {args.skip_hours}")
    out: Path = _output_path(args.out)
    if args.report is not None:
        _output_path(args.report)
    tagmap = tagmap_for(args.file, args.tags)  # "FILE: no such file" before any tag map
    prior = PaperParams()
    if args.prior is not None:
        prior = load_model(args.prior).params
    narx = NarxOptions(enabled=not args.no_narx, seed=args.seed)
    if args.narx_x2_weight is not None:
        if not args.narx_x2_weight >= 0:
            raise InputError(f"--narx-x2-weight must be >= 0, got {args.narx_x2_weight}")
        narx = replace(narx, oe_x2_weight=args.narx_x2_weight)
    u_map = tagmap.signals.get("u_cmd")
    opts = FitOptions(
        prior=prior,
        narx=narx,
        fit_valve=not args.no_valve,
        valve_full_scale=None if u_map is None else u_map.full_scale_kg_s,
    )
    (read_cb, fit_cb), bar = _progress(bool(getattr(args, "quiet", False)))
    t0 = time.perf_counter()
    try:
        signals, t_ns, values, quality, read_info = read_ticks(
            args.file, tagmap, read_cb, args.skip_hours, args.hours
        )
        t_read = time.perf_counter() - t0
        try:
            result = fit_ticks(signals, t_ns, values, quality, opts, fit_cb,
                               source=str(args.file))
        except InputError as exc:  # the real cause, where the file's timing is it
            raise _timing_cause(exc, read_info, str(args.file)) from None
    finally:
        if bar is not None and bar.live.is_started:
            bar.stop()
    elapsed = time.perf_counter() - t0
    save_model(result.model, out)
    report = dict(result.report)
    report["reader"] = read_info
    report["model_file"] = str(out)
    report["elapsed_s"] = {"read": round(t_read, 3), "total": round(elapsed, 3)}
    doc = _jsonable(report)
    if args.report is not None:
        args.report.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(report_text(report))
    return 0
