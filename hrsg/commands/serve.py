"""``hrsg serve SERVICE``: run one service; ``hrsg serve router``: a Zenoh router."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from hrsg.options import add_zenoh_arguments, override_zenoh, split_modes, zenoh_options
from pipeline.errors import HrsgError, UsageError

if TYPE_CHECKING:
    from services.transport.zenoh_options import ZenohOptions

log = logging.getLogger(__name__)

NAME = "serve"
HELP = "run one service (replay, recorder, estimator, ...) or a Zenoh router"
DESCRIPTION = (
    "Run one service of the pipeline on its own Zenoh session, configured by a site TOML "
    "(tables unit, [zenoh], [replay], [record], [services.NAME]; see docs/replay.md). It "
    "waits until every service the site configuration implies is up (liveliness tokens "
    "hrsg/<unit>/health/*) before it starts, and stops cleanly on Ctrl-C or SIGTERM. "
    "'hrsg serve router' runs a Zenoh router (a Python session in router mode) for "
    "multi-host deployments where no zenohd runs. 'hrsg serve dcs-sim' runs a simulated "
    "DCS behind an OPC UA server (docs/deployment.md)."
)

ROUTER_DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("service", metavar="SERVICE",
                   help="service name (replay, recorder, and those registered later) or "
                   "'router' or 'dcs-sim'")
    p.add_argument("--config", metavar="site.toml", help="site configuration")
    p.add_argument("--spec", metavar="RUN.json", help=argparse.SUPPRESS)  # process runner
    p.add_argument("--result", metavar="OUT.json", help=argparse.SUPPRESS)  # process runner
    add_zenoh_arguments(p)
    from services.ops import dcs_sim  # light: its heavy imports wait for a simulator

    dcs_sim.add_arguments(p)  # hrsg serve dcs-sim: a simulated DCS (OPC UA server)


def _router(args: argparse.Namespace) -> int:
    from services.runtime.stop import StopControl, stop_on_signals
    from services.transport.zenoh_bus import ZenohBus

    opts = zenoh_options(args)
    # --listen wins; else a --zenoh-config file's endpoints stand as written; else the
    # default router port on loopback.
    if opts.listen is None and opts.config_file is None:
        opts = replace(opts, listen=ROUTER_DEFAULT_LISTEN)
    opts = replace(opts, mode="router")
    bus = ZenohBus.open(opts)
    stop = StopControl()
    where = ", ".join(opts.listen) if opts.listen is not None else _listen_of(opts)
    print(f"hrsg router {bus.session.zid()} listening on {where}; Ctrl-C to stop",
          file=sys.stderr, flush=True)
    with stop_on_signals(stop.signal):
        while not stop.soft.wait(0.2):
            pass
    bus.close()
    return 0


def _listen_of(opts: ZenohOptions) -> str:
    """The listen endpoints a Zenoh configuration file sets (for the start-up line)."""
    from services.transport.zenoh_bus import make_config

    try:
        value = json.loads(make_config(opts).get_json("listen/endpoints"))
    except Exception:  # an odd layout: say where it comes from instead
        return f"the endpoints of {opts.config_file}"
    if isinstance(value, dict):  # per-mode endpoints: {router: [...], peer: [...]}
        value = value.get("router", [])
    if not isinstance(value, list) or not value:
        return f"no endpoint ({opts.config_file} sets none)"
    return ", ".join(str(v) for v in value)


def _write_result(path: str | None, result: dict[str, object], error: BaseException | None
                  ) -> None:
    if path is None:
        return
    data = {"result": result, "error": None if error is None else str(error),
            "error_type": None if error is None else type(error).__name__}
    Path(path).write_text(json.dumps(data))


def run(args: argparse.Namespace) -> int:
    split_modes(args)
    if args.service == "router":
        return _router(args)
    if args.service == "dcs-sim":
        from services.ops import dcs_sim

        return dcs_sim.serve(args)
    from services.runtime import exits, registry
    from services.runtime.config import RunConfig, from_json, load_site_config
    from services.runtime.pipeline_run import prepare
    from services.runtime.stop import StopControl, stop_on_signals
    from services.runtime.threads import run_in_threads
    from services.transport.clock import WallClock
    from services.transport.zenoh_bus import ZenohBus

    name = args.service
    as_child = args.spec is not None
    try:
        if as_child:
            cfg = from_json(Path(args.spec).read_bytes())
        else:
            cfg = load_site_config(args.config) if args.config else RunConfig(unit=args.unit)
            cfg = replace(cfg, zenoh=override_zenoh(cfg.zenoh, zenoh_options(args)))
            # one service here: it resolves the run's model itself if it needs one
            cfg, _ = prepare(replace(cfg, command_line=tuple(sys.argv)), model=False)
            if name not in cfg.services:
                raise UsageError(f"service {name!r} is not part of this configuration "
                                 f"(it runs: {', '.join(cfg.services) or 'nothing'})")
        if name not in cfg.services:
            cfg = replace(cfg, services=(*cfg.services, name))
        bus = ZenohBus.open(cfg.zenoh)
        try:
            svc = registry.build(name, cfg, bus, WallClock())
            stop = StopControl()
            with stop_on_signals(stop.signal):
                outcome = run_in_threads(
                    bus, [svc], barrier=cfg.services, stop=stop,
                    startup_timeout_s=cfg.startup_timeout_s,
                    watch_parent=os.getppid() if as_child else None, pulse=True)
        finally:
            bus.close()
    except HrsgError as exc:
        if not as_child:
            raise
        _write_result(args.result, {"name": name, "status": "error"}, exc)
        return exits.exit_status(exc)  # bad input 2 (never restarted), else 1
    exc2 = next(iter(outcome.exceptions.values()), None)
    _write_result(args.result, outcome.results[0], exc2)
    if exc2 is not None:
        if as_child:
            return exits.exit_status(exc2)
        if isinstance(exc2, HrsgError):
            raise exc2
        raise RuntimeError(str(exc2))
    return 130 if stop.soft.is_set() and not as_child else 0



def main(argv: list[str] | None = None) -> int:
    """``python -m hrsg.commands.serve NAME ...``: the same as ``hrsg serve NAME ...``
    without importing every other command (the process runner starts children this way,
    which saves seconds per child)."""
    from hrsg.cli import _setup_logging

    parser = argparse.ArgumentParser(prog="hrsg serve", description=DESCRIPTION)
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.add_argument("-q", "--quiet", action="store_true")
    add_arguments(parser)
    args = parser.parse_args(argv)
    args.command = NAME
    _setup_logging(args.verbose, args.quiet)
    try:
        return run(args)
    except HrsgError as exc:
        print(f"hrsg serve: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"hrsg serve: error: {exc.filename}: no such file", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
