"""The runs the benchmarks measure, each naming its services (issue 20).

A benchmark never measures "whatever ``hrsg replay`` runs by default": a default can change
under it (a new service added to every run made "replay alone" measure the whole pipeline
for weeks). Every benchmark builds its runs here, with the service set written out, and
declares them: ``DECLARED`` in its module (run name -> services) and ``declared_runs(file)``
(run name -> the RunConfig it runs, or the ``hrsg`` command line it starts), so that
``tests/test_benchmarks.py`` can build each benchmark's runs and check that the services
that would run are exactly the ones it names.

    PIPELINE     replay, estimator, leak detector, gains, controller (nothing recorded)
    FULL         the pipeline with the recorder
    TWIN         the same in closed loop with the twin's plant
    RECORD_ONLY  replay and recorder: a historian export turned into an MCAP, no models
    REPLAY_ONLY  the replay alone (publishing to nobody)
"""

from __future__ import annotations

import functools
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from services.runtime.config import RecordOptions, ReplayOptions, RunConfig

PIPELINE: tuple[str, ...] = ("replay", "estimator", "leakage", "gains", "controller")
FULL: tuple[str, ...] = (*PIPELINE, "recorder")
TWIN: tuple[str, ...] = (*FULL, "plant")
RECORD_ONLY: tuple[str, ...] = ("replay", "recorder")
REPLAY_ONLY: tuple[str, ...] = ("replay",)

Run = RunConfig | list[str]  # a run built in this process, or an ``hrsg`` command's argv


def run_config(file: str | Path, services: tuple[str, ...], *, out: str | Path | None = None,
               tags: str | None = None, mode: str = "shadow", controller: str = "proposed",
               processes: bool = False, plant: str | None = None,
               command_line: tuple[str, ...] = (), **replay: Any) -> RunConfig:
    """A run of exactly ``services`` on ``file`` (``out``: the recording; ``replay``:
    further ReplayOptions, ``afap=True`` and no progress bar unless given)."""
    kw: dict[str, Any] = {"afap": True, "progress": False, **replay}
    return RunConfig(replay=ReplayOptions(file=str(file), tags=tags, **kw),
                     record=None if out is None else RecordOptions(out=str(out)),
                     mode=mode, controller=controller, processes=processes, plant=plant,
                     select=tuple(services), command_line=command_line)


def with_services(cfg: RunConfig, services: tuple[str, ...]) -> RunConfig:
    """``cfg`` running exactly ``services``."""
    return replace(cfg, select=tuple(services), services=())


def cli_services(services: tuple[str, ...]) -> list[str]:
    """The ``hrsg replay`` arguments that run exactly ``services``."""
    return ["--services", ",".join(services)]


@functools.cache
def takes_services(python: str, repo: str) -> bool:
    """Whether the ``hrsg replay`` of checkout ``repo`` has ``--services`` (a checkout from
    before issue 20 runs every registered service: its runs are declared as such)."""
    p = subprocess.run([python, "-m", "hrsg.cli", "replay", "--help"], cwd=repo,
                       capture_output=True, text=True, check=False)
    return "--services" in p.stdout


def replay_argv(file: str | Path, services: tuple[str, ...], *args: str,
                python: str = sys.executable, repo: str | Path | None = None) -> list[str]:
    """``python -m hrsg.cli -q replay FILE ARGS --services ...``; the ``--services`` part left
    out for a checkout ``repo`` whose replay has none."""
    argv = [python, "-m", "hrsg.cli", "-q", "replay", str(file), *args]
    if repo is None or takes_services(python, str(repo)):
        argv += cli_services(services)
    return argv


def config_of_argv(argv: list[str]) -> RunConfig:
    """The run an ``hrsg replay`` command line (:func:`replay_argv`) asks for, built as the
    command builds it (before start-up resolves the model)."""
    from hrsg.cli import build_parser
    from hrsg.commands.replay import config_from_args

    args = argv[argv.index("hrsg.cli") + 1:]
    ns = build_parser(args).parse_args(args)
    return config_from_args(ns)
