"""Entry point of the ``hrsg`` console script.

Exit status (services.runtime.exits): 0 success; 2 bad input or usage (one line on stderr
naming the file, line or tag, never a traceback); 1 a failure that is not the input's
(one line too); 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

import hrsg.commands
from pipeline import __version__
from pipeline.errors import HrsgError

log = logging.getLogger(__name__)


class OneLineParser(argparse.ArgumentParser):
    """argparse with DESIGN's error contract: a usage error is one line on stderr, exit 2.

    Subparsers inherit the class (``add_subparsers`` uses ``type(self)``), so every command's
    errors read ``hrsg COMMAND: error: MESSAGE (see hrsg COMMAND --help)``.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _command_names() -> list[str]:
    """Command words: one module per command, named after it (no import needed)."""
    return sorted(
        info.name
        for info in pkgutil.iter_modules(hrsg.commands.__path__)
        if not info.name.startswith("_")
    )


def _load(name: str) -> ModuleType:
    mod = importlib.import_module(f"hrsg.commands.{name}")
    if getattr(mod, "NAME", None) != name or not hasattr(mod, "run"):
        raise RuntimeError(f"hrsg/commands/{name}.py must define NAME = {name!r} and run()")
    return mod


def _chosen(argv: Sequence[str], names: list[str]) -> str | None:
    """The command word on the line, if any (the first argument that is not an option)."""
    for a in argv:
        if not a.startswith("-"):
            return a if a in names else None
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser. Only the chosen command's module is imported (heavy libraries such as
    torch or scipy load only for the commands that use them); ``--help`` imports all."""
    parser = OneLineParser(
        prog="hrsg",
        description="HRSG steam-temperature pipeline: replay historian logs over Zenoh through "
        "estimator, leak detector, PINN gain service and controller; record to MCAP.",
    )
    parser.add_argument("--version", action="version", version=f"hrsg {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    names = _command_names()
    chosen = _chosen(list(sys.argv[1:] if argv is None else argv), names)
    for name in names:
        if chosen is not None and name != chosen:
            # Listed so argparse knows the word; never parsed in this invocation.
            sub.add_parser(name, add_help=False)
            continue
        mod = _load(name)
        p = sub.add_parser(name, help=mod.HELP,
                           description=getattr(mod, "DESCRIPTION", None) or mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING
    if verbose == 1:
        level = logging.INFO
    elif verbose >= 2:
        level = logging.DEBUG
    if quiet:
        level = logging.ERROR
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    try:
        rc: int = args._run(args)
        return rc
    except HrsgError as exc:
        from services.runtime.exits import exit_status

        print(f"hrsg {args.command}: error: {exc}", file=sys.stderr)
        return exit_status(exc)  # 2: bad input or usage; 1: a failure of ours
    except FileNotFoundError as exc:
        print(f"hrsg {args.command}: error: {exc.filename}: no such file", file=sys.stderr)
        return 2
    except IsADirectoryError as exc:
        print(f"hrsg {args.command}: error: {exc.filename}: is a directory", file=sys.stderr)
        return 2
    except PermissionError as exc:
        print(f"hrsg {args.command}: error: {exc.filename}: permission denied", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hrsg {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # Output piped into e.g. `head`: not an error of ours.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def run() -> NoReturn:
    """The ``hrsg`` program (console script, ``python -m hrsg.cli``): :func:`main`, then
    :func:`exit_now`. Tests and other callers use :func:`main`, which returns."""
    exit_now(main())


def exit_now(rc: int) -> NoReturn:
    """End the process with status ``rc`` without the interpreter's teardown of every
    module: with torch loaded it takes 0.4-0.6 s (about 5 % of a 2 h twin replay) and does
    nothing a finished command needs. What does matter runs first: the ``atexit`` handlers
    (logging's flush and close, ``weakref.finalize`` callbacks such as temporary
    directories) and the flush of stdout and stderr. While another non-daemon thread is
    still running, or where ``atexit`` cannot be run by hand, the normal exit instead."""
    import atexit
    import threading

    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)
    others = [t for t in threading.enumerate()
              if t is not threading.current_thread() and not t.daemon]
    if run_exitfuncs is None or others:
        sys.exit(rc)
    try:
        sys.stdout.flush()
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except ValueError:  # stdout closed
        pass
    run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    os._exit(rc)


if __name__ == "__main__":
    run()
