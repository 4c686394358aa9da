"""``hrsg up --config site.toml``: every service of a site as supervised processes."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from hrsg.options import add_zenoh_arguments, override_zenoh, split_modes, zenoh_options
from pipeline.errors import UsageError

NAME = "up"
HELP = "run every service of a site configuration as supervised processes (shadow mode)"
DESCRIPTION = (
    "Start every service the site configuration implies (a source: [replay], the live tail "
    "[services.tail] or the OPC UA source [services.opcua]; the pipeline services; the "
    "recorder with [record]) each in its own process, under a supervisor that restarts a "
    "crashed or hung service with exponential backoff and reports every restart as an "
    "Event (hrsg/<unit>/event, source supervisor). "
    "--only runs a subset on this host (multi-host deployments: docs/deployment.md). "
    "Ctrl-C or SIGTERM stops everything cleanly (the recording is finished). Nothing is "
    "written to a DCS: the controller's output is advisory unless [services.controller] "
    "mode = \"active\" and HRSG_ALLOW_ACTIVE=1 (and even then only labelled)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="site.toml", required=True, help="site configuration")
    p.add_argument("--only", metavar="NAME[,NAME]", action="append", default=None,
                   help="run only these services here (repeatable or comma-separated); the "
                   "others run on other hosts")
    p.add_argument("--timeout", metavar="S", type=float, default=None,
                   help=argparse.SUPPRESS)  # tests: stop everything after S seconds
    add_zenoh_arguments(p)


def _only(args: argparse.Namespace) -> tuple[str, ...]:
    names: list[str] = []
    for item in args.only or ():
        names += [n.strip() for n in item.split(",") if n.strip()]
    return tuple(dict.fromkeys(names))


def _say(text: str) -> None:
    print(f"hrsg up: {text}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from services.ops.supervisor import run_supervised, supervisor_options
    from services.runtime import registry
    from services.runtime.config import load_site_config, new_run_id
    from services.runtime.loader import check_run
    from services.runtime.pipeline_run import prepare
    from services.runtime.stop import StopControl, stop_on_signals
    from services.runtime.topology import topology_of
    from services.stages.model import wants_model
    from services.stages.tail import resolve_site_paths
    from services.transport.clock import WallClock

    split_modes(args)
    cfg = resolve_site_paths(load_site_config(args.config), args.config)
    cfg = replace(cfg, zenoh=override_zenoh(cfg.zenoh, zenoh_options(args)))
    if args.unit != "u1" or not cfg.unit:
        cfg = replace(cfg, unit=args.unit)
    only = _only(args)
    quiet = bool(getattr(args, "quiet", False))
    check_run(cfg)  # the whole site configuration, before anything starts
    names = registry.selected(cfg)
    sources = topology_of(cfg).sources()
    if any(n in sources and (not only or n in only) for n in names):
        # The run's model once, for every child (and every restart) of this supervisor,
        # when one of its services needs it (services.stages.model): from the replay's
        # input, --model, or the unit model a live source's tag map names.
        model = wants_model(replace(cfg, services=only or names))
        cfg, source = prepare(replace(cfg, command_line=tuple(sys.argv)), model=model,
                              progress=None if quiet else _say)
        if source is not None:
            source.close()  # fail early; the replay child opens its own
    else:
        cfg = replace(cfg, services=names, run_id=cfg.run_id or new_run_id(),
                      command_line=tuple(sys.argv))
    if not cfg.services:
        raise UsageError("nothing to run: the site configuration names no source ([replay], "
                         "[services.tail] or [services.opcua]) and no recording ([record])")
    registry.preflight(cfg, only)  # a live source's own check (OPC UA: connect once)
    opts = supervisor_options(cfg, only)
    stop = StopControl()
    verbose = int(getattr(args, "verbose", 0))
    ran = opts.only or cfg.services
    print(f"hrsg up: {', '.join(ran)} (run {cfg.run_id[:8]}, unit {cfg.unit}); "
          "Ctrl-C to stop", file=sys.stderr, flush=True)
    with stop_on_signals(stop.signal):
        out = run_supervised(cfg, opts, WallClock(), stop=stop, quiet=quiet, verbose=verbose,
                             timeout_s=args.timeout)
    print(out.format(), file=sys.stderr)
    if out.fatal:
        print(f"hrsg up: error: {out.fatal}", file=sys.stderr)
        return 2
    if out.gave_up:
        return 1
    return 0
