"""``hrsg replay FILE``: the whole pipeline on a historian file or an earlier run's MCAP."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from hrsg.options import (
    add_record_arguments,
    add_zenoh_arguments,
    positive_float,
    record_options,
    split_modes,
    zenoh_options,
)

if TYPE_CHECKING:
    from services.runtime.config import RunConfig

NAME = "replay"
HELP = "replay a historian export (or an MCAP of an earlier run) through the pipeline"
DESCRIPTION = (
    "Replay FILE (long/wide CSV, Parquet, or an MCAP recorded by hrsg) over Zenoh: raw rows on "
    "hrsg/<unit>/raw, resampled ticks on hrsg/<unit>/sample, through every registered service "
    "(estimator, leak detector, gains, controller, plant as they are installed), recorded to "
    "MCAP with --record. One process by default; --processes runs one OS process per "
    "service. Ctrl-C or SIGTERM finishes the recording cleanly."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="historian export or an hrsg MCAP recording")
    p.add_argument("--tags", metavar="MAP.toml",
                   help="tag map (default: FILE.tags.toml beside FILE)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", metavar="X", type=positive_float, default=1.0,
                      help="plant seconds per wall second (1 = real time, default)")
    pace.add_argument("--afap", action="store_true",
                      help="as fast as possible (as fast as the subscribers take it)")
    p.add_argument("--start", metavar="T",
                   help="first tick: ISO time (plant zone unless it has an offset) or an "
                   "offset from the file start, e.g. +10m")
    p.add_argument("--end", metavar="T", help="last tick: ISO time or offset, e.g. +2h")
    p.add_argument("--loop", action="store_true",
                   help="start over at the end (t_ns keeps increasing; stop with Ctrl-C)")
    p.add_argument("--no-raw", action="store_true", help="do not publish the raw stream")
    p.add_argument("--paused", action="store_true",
                   help="start paused; resume, step, seek or set the rate through the "
                   "queryable hrsg/<unit>/replay/control (see docs/replay.md)")
    add_record_arguments(p)
    p.add_argument("--services", metavar="NAME[,NAME]", action="append", default=None,
                   help="run only these services (repeatable or comma-separated), e.g. "
                   "replay,recorder: the export recorded as raw and sample, no models")
    p.add_argument("--controller", choices=("proposed", "baseline", "ff"), default="proposed",
                   help="control law of the controller service (default proposed)")
    p.add_argument("--plant", metavar="module:Class",
                   help="plant of --mode twin: a user's class built with no arguments "
                   "(DESIGN section 4), a high-fidelity plant file (format = "
                   "\"hrsg-plant\", e.g. FILE.plant.toml), or a model file from hrsg fit; "
                   "default: the high-fidelity plant")
    p.add_argument("--pinn-model", metavar="MODEL.pt",
                   help="PINN checkpoint of the gains service (hrsg train; default "
                   "recordings/models/pinn-small.pt)")
    p.add_argument("--processes", action="store_true",
                   help="one OS process per service (hrsg serve NAME), on loopback Zenoh")
    p.add_argument("--model", metavar="model.toml",
                   help="plant model for the estimator and leak detector (from hrsg fit); "
                   "default: identified from the first hours of FILE (--fit-hours)")
    p.add_argument("--fit-hours", metavar="H", type=positive_float, default=None,
                   help="identification window: the first H hours of FILE from --start "
                   "(default 6); with --model, where the valve's noise and lag are measured")
    p.add_argument("--foxglove", metavar="[HOST:]PORT", type=_listen,
                   help="serve every stream live on a Foxglove WebSocket (ws://HOST:PORT, "
                   "default host 127.0.0.1), with Foxglove's playback controls for the file; "
                   "layout: recordings/foxglove/hrsg-layout.json (docs/foxglove.md)")
    add_zenoh_arguments(p, pipeline_modes=("shadow", "twin"))


def _listen(text: str) -> str:
    from services.stages.foxglove_bridge import parse_listen

    try:
        host, port = parse_listen(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return f"{host}:{port}"


def _names(items: list[str] | None) -> tuple[str, ...]:
    names: list[str] = []
    for item in items or ():
        names += [n.strip() for n in item.split(",") if n.strip()]
    return tuple(dict.fromkeys(names))


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run that ``hrsg replay ARGS`` asks for, before start-up resolves its model (the
    benchmarks' tests build their commands' runs with it)."""
    from services.runtime.config import ReplayOptions, RunConfig

    split_modes(args)
    quiet = bool(getattr(args, "quiet", False))
    cfg = RunConfig(
        unit=args.unit,
        replay=ReplayOptions(
            file=args.file, tags=args.tags, speed=args.speed, afap=args.afap,
            start=args.start, end=args.end, loop=args.loop, raw=not args.no_raw,
            paused=args.paused,
            progress=not quiet and sys.stderr.isatty()),
        record=record_options(args),
        controller=args.controller,
        mode=args.pipeline_mode or "shadow",
        plant=args.plant,
        processes=args.processes,
        select=_names(args.services),
        zenoh=zenoh_options(args),
        command_line=tuple(sys.argv),
    )
    if args.pinn_model:  # [services.gains] checkpoint
        from dataclasses import replace
        from pathlib import Path

        gains = {**cfg.services_cfg.get("gains", {}),
                 "checkpoint": str(Path(args.pinn_model).resolve())}
        cfg = replace(cfg, services_cfg={**cfg.services_cfg, "gains": gains})
    if args.foxglove:  # [services.foxglove] listen (services/stages/foxglove_bridge.py)
        from dataclasses import replace

        fox = {**cfg.services_cfg.get("foxglove", {}), "listen": args.foxglove}
        cfg = replace(cfg, services_cfg={**cfg.services_cfg, "foxglove": fox},
                      select=(*cfg.select, "foxglove") if cfg.select else ())
    return cfg


def run(args: argparse.Namespace) -> int:
    from services.runtime.pipeline_run import run_replay

    quiet = bool(getattr(args, "quiet", False))
    cfg = config_from_args(args)
    from services.runtime.pipeline_run import start_up
    from services.runtime.startup import freeze_startup_objects
    from services.stages.model import with_model_options

    cfg = with_model_options(cfg, path=args.model, fit_hours=args.fit_hours)

    def say(text: str) -> None:
        if not quiet:
            print(text, file=sys.stderr, flush=True)

    cfg, prepared = start_up(cfg, progress=say)
    freeze_startup_objects()
    summary = run_replay(cfg, quiet=quiet, verbose=int(getattr(args, "verbose", 0)),
                         prepared=prepared,
                         warn=lambda w: print(f"warning: {w}", file=sys.stderr, flush=True))
    print(summary.format())
    return 130 if summary.interrupted else 0
