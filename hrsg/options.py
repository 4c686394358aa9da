"""Command-line options shared by several commands."""

from __future__ import annotations

import argparse

from pipeline.errors import UsageError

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
