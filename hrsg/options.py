"""Command-line options shared by several commands."""

from __future__ import annotations

import argparse
import re
from dataclasses import replace
from typing import TYPE_CHECKING

from pipeline.errors import UsageError

if TYPE_CHECKING:  # imported lazily: zenoh is not needed to parse arguments
    from services.runtime.config import RecordOptions
    from services.transport.zenoh_options import ZenohOptions

ZENOH_MODES = ("peer", "client", "router")


def add_zenoh_arguments(
    parser: argparse.ArgumentParser, pipeline_modes: tuple[str, ...] = ()
) -> None:
    """Zenoh options of every command that opens a session (DESIGN section 4).

    Defaults: a peer, multicast scouting off, listening on loopback (an ephemeral port), so
    two ``hrsg`` processes and an outside client can meet on explicit endpoints.

    DESIGN gives ``--mode`` two meanings: the Zenoh session mode (peer, client, router) on
    every command, and the pipeline mode (shadow, twin) on ``replay``. Both contracts hold:
    ``--mode`` may be given twice, once of each kind (``--mode twin --mode client``), and
    :func:`split_modes` sorts them into ``args.zenoh_mode`` and ``args.pipeline_mode``.
    """
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="Zenoh configuration file")
    g.add_argument(
        "--connect", metavar="ENDPOINT", action="append", default=None,
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen", metavar="ENDPOINT", action="append", default=None,
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    modes = ZENOH_MODES + tuple(pipeline_modes)
    what = "Zenoh session mode (default peer)"
    if pipeline_modes:
        what += f"; pipeline mode {', '.join(pipeline_modes)} (default {pipeline_modes[0]})"
    g.add_argument(
        "--mode", choices=modes, action="append", default=None, metavar="MODE",
        help=f"{what}; choices: {', '.join(modes)}",
    )
    g.add_argument("--unit", default="u1", help="unit name in key expressions (default u1)")
    parser.set_defaults(_pipeline_modes=tuple(pipeline_modes))


def split_modes(args: argparse.Namespace) -> None:
    """Set ``args.zenoh_mode`` (None = peer) and ``args.pipeline_mode`` from ``--mode``."""
    given = list(getattr(args, "mode", None) or [])
    pipeline_modes: tuple[str, ...] = getattr(args, "_pipeline_modes", ())
    z = [m for m in given if m in ZENOH_MODES]
    p = [m for m in given if m in pipeline_modes]
    if len(z) > 1 or len(p) > 1:
        raise UsageError("--mode given twice for the same kind (one Zenoh mode, one pipeline mode)")
    args.zenoh_mode = z[0] if z else None
    args.pipeline_mode = p[0] if p else (pipeline_modes[0] if pipeline_modes else None)


def zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    """The session options given on the command line (call :func:`split_modes` first)."""
    from services.transport.zenoh_options import ZenohOptions

    if not hasattr(args, "zenoh_mode"):
        split_modes(args)
    return ZenohOptions(
        config_file=getattr(args, "zenoh_config", None),
        connect=tuple(getattr(args, "connect", None) or ()),
        listen=None if not getattr(args, "listen", None) else tuple(args.listen),
        mode=args.zenoh_mode,
    )


def override_zenoh(site: ZenohOptions, given: ZenohOptions) -> ZenohOptions:
    """The site's session options with the command line's on top: endpoints, mode or a
    config file given on the command line replace the site's (as a set); the site's
    transport policy (``block_close_s``) stays."""
    if not (given.connect or given.listen or given.mode or given.config_file):
        return site
    return replace(given, block_close_s=site.block_close_s)


def duration_s(text: str) -> float:
    """``90``, ``90s``, ``10m``, ``2h``, ``1d``, ``1h30m`` -> seconds (argparse type)."""
    s = text.strip().lstrip("+")
    m = re.fullmatch(r"((?:\d+(?:\.\d*)?[dhms]?)+)", s)
    if not m:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 90, 10m, 2h, 1d)")
    units = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0, "": 1.0}
    total = sum(float(v) * units[u] for v, u in re.findall(r"(\d+(?:\.\d*)?)([dhms]?)", s))
    if total <= 0:
        raise argparse.ArgumentTypeError(f"duration must be > 0: {text!r}")
    return total


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number: {text!r}")
    return v


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    """``--record OUT.mcap`` and its splitting / flushing options."""
    g = parser.add_argument_group("recording (MCAP)")
    g.add_argument("--record", metavar="OUT.mcap",
                   help="record every stream (hrsg/**) to this MCAP file, with an audit "
                   "manifest OUT.mcap.manifest.json beside it")
    g.add_argument("--split-size", metavar="MB", type=positive_float, default=None,
                   help="start a new file (OUT-0000.mcap, OUT-0001.mcap, ...) past this size")
    g.add_argument("--split-duration", metavar="DURATION", type=duration_s, default=None,
                   help="start a new file past this much recorded plant time (e.g. 1h)")
    g.add_argument("--flush-period", metavar="S", type=positive_float, default=1.0,
                   help="close the open MCAP chunk at least this often, wall clock "
                   "(what a crash can lose; default 1 s)")


def record_options(args: argparse.Namespace) -> RecordOptions | None:
    """RecordOptions from :func:`add_record_arguments`' flags; None without ``--record``."""
    from services.runtime.config import RecordOptions

    if not getattr(args, "record", None):
        if getattr(args, "split_size", None) or getattr(args, "split_duration", None):
            raise UsageError("--split-size/--split-duration need --record OUT.mcap")
        return None
    return RecordOptions(out=args.record, split_size_mb=args.split_size,
                         split_duration_s=args.split_duration,
                         flush_period_s=args.flush_period)
