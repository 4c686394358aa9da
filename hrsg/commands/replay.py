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
    from services.config import RunConfig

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
    p.add_argument("--controller", choices=("proposed", "baseline", "ff"), default="proposed",
                   help="control law of the controller service (default proposed)")
    p.add_argument("--plant", metavar="module:Class",
                   help="plant of --mode twin: a user's class built with no arguments "
                   "(DESIGN section 4), or a model file from hrsg fit; default: the "
                   "high-fidelity plant")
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
    from services.foxglove_bridge import parse_listen

    try:
        host, port = parse_listen(text)
    except Exception as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return f"{host}:{port}"


def run(args: argparse.Namespace) -> int:
    from services.config import ReplayOptions, RunConfig
    from services.pipeline_run import run_replay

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
        zenoh=zenoh_options(args),
        command_line=tuple(sys.argv),
    )
    if args.pinn_model:  # [services.gains] checkpoint
        from dataclasses import replace
        from pathlib import Path

        gains = {**cfg.services_cfg.get("gains", {}),
                 "checkpoint": str(Path(args.pinn_model).resolve())}
        cfg = replace(cfg, services_cfg={**cfg.services_cfg, "gains": gains})
    if args.foxglove:  # [services.foxglove] listen (services/foxglove_bridge.py)
        from dataclasses import replace

        fox = {**cfg.services_cfg.get("foxglove", {}), "listen": args.foxglove}
        cfg = replace(cfg, services_cfg={**cfg.services_cfg, "foxglove": fox})
    cfg = _with_run_model(cfg, args, quiet)
    _freeze_startup_objects()
    summary = run_replay(cfg, quiet=quiet, verbose=int(getattr(args, "verbose", 0)))
    print(summary.format())
    return 130 if summary.interrupted else 0


def _freeze_startup_objects() -> None:
    """What the start-up built (torch's and every other module, the model) lives as long
    as the run: out of the cyclic collector's way, so that its full collections do not
    scan 190,000 objects (80-90 ms each) while the stream runs. No collection first (it
    would cost as much): what little start-up garbage is frozen with the rest stays until
    the process exits. In the command only: a process that calls run_replay repeatedly
    (the tests) keeps the collector as it is."""
    import gc

    gc.freeze()


def _with_run_model(cfg: RunConfig, args: argparse.Namespace, quiet: bool) -> RunConfig:
    """The estimator's and leak detector's model, resolved once before the services start
    (services.model_setup): --model, or identified from the first --fit-hours of FILE."""
    from services.model_setup import prepare_run_model, with_model_options

    cfg = with_model_options(cfg, path=args.model, fit_hours=args.fit_hours)

    def say(text: str) -> None:
        if not quiet:
            print(text, file=sys.stderr, flush=True)

    from services import registry
    from services.model_setup import StartUp

    # Threads: the services' imports (torch) run here while a forked worker identifies the
    # model, then derives what the services can without torch (steam tables, the CUSUM
    # threshold); --processes: each child starts its own service.
    startup = None if cfg.processes else StartUp(
        meanwhile=lambda: registry.prewarm(cfg),
        beside=lambda model: registry.precompute(cfg, model),
        settle=lambda computed: registry.install(cfg, computed))
    cfg, rm, secs = prepare_run_model(cfg, progress=say, startup=startup)
    if rm is not None:
        say(f"{rm.describe()}, in {secs:.1f} s")
        for w in rm.warnings:
            say(f"  model warning: {w}")
    return cfg
