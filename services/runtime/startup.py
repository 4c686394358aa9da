"""A run's start-up: what happens before the first tick, and the tricks that make it short.

``hrsg replay`` (threads) arranges its start-up around the model's identification
(:func:`services.stages.model.prepare_run_model`): while a forked worker reads the input and
identifies the model on the second core (:func:`resolve_beside`, :mod:`services.runtime.
forked`), this process imports what the services need (``StartUp.meanwhile``: torch);
after the fit, the worker also computes what the services can without torch
(``StartUp.beside``: the plant's steam tables, the detector's CUSUM threshold), which
crosses back pickled and is handed to the services' builders (``StartUp.settle``). The
model crosses in its JSON form, as to a ``--processes`` child: the same model, byte for
byte, and the same values as the services would compute themselves.

Speed tricks kept here, each one function with a test (what each buys: docs/benchmarks.md,
"Start-up"):

- :func:`resolve_beside`: the identification overlaps the torch import;
- :func:`freeze_startup_objects`: the start-up's objects out of the cyclic collector's
  sight for the rest of the run (each full collection would scan them all);
- :func:`services.runtime.forked.frozen_during`: no copy-on-write of the pages shared with
  the worker while it runs.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from services.runtime.forked import can_fork, run_beside

M = TypeVar("M")  # the model
J = TypeVar("J")  # its JSON form


@dataclass(frozen=True)
class StartUp:
    """A command's own start-up work, arranged around the model's identification:
    ``meanwhile()`` here, while the model is read and fitted in a forked worker (on another
    core) when the model comes from the replay input and ``[services.model] worker``
    allows; ``beside(model)`` (model None when there is none), after the fit and in the
    same worker, returns picklable results that ``settle(results)`` takes here. Without a
    worker, all three run here, in that order after the fit."""

    meanwhile: Callable[[], None] | None = None
    beside: Callable[[Any], Any] | None = None
    settle: Callable[[Any], None] | None = None

    def here(self, model: Any) -> None:
        """The three in this process."""
        if self.meanwhile is not None:
            self.meanwhile()
        if self.beside is not None:
            done = self.beside(model)
            if self.settle is not None:
                self.settle(done)

    @property
    def empty(self) -> bool:
        return self.meanwhile is None and self.beside is None


@dataclass(frozen=True)
class _Crossed(Generic[J]):
    form: J  # the model's JSON form
    seconds: float  # the fit's own time
    done: Any  # what beside() returned


def resolve_beside(resolve: Callable[[Callable[[str], None]], M], to_json: Callable[[M], J],
                   from_json: Callable[[J], M], startup: StartUp,
                   progress: Callable[[str], None] | None) -> tuple[M, float] | None:
    """``resolve(say)`` in a forked worker while ``startup.meanwhile()`` runs here, then
    ``startup.beside`` in the worker on the model as this process will have it (from its
    JSON form) and ``startup.settle`` here; the model and the fit's seconds. None when no
    worker can be used (another thread runs, not Linux) or there is nothing to overlap:
    the caller then resolves here."""
    if startup.empty or not can_fork():
        return None

    def work(say: Callable[[str], None]) -> _Crossed[J]:
        t0 = time.perf_counter()
        form = to_json(resolve(say))
        secs = time.perf_counter() - t0
        done = startup.beside(from_json(form)) if startup.beside is not None else None
        return _Crossed(form, secs, done)

    got = run_beside(work, startup.meanwhile, progress)
    if startup.beside is not None and startup.settle is not None:
        startup.settle(got.done)
    return from_json(got.form), got.seconds


def freeze_startup_objects() -> None:
    """What the start-up built (torch's and every other module, the model) lives as long
    as the run: out of the cyclic collector's way (``gc.freeze``), so that its full
    collections do not scan 190,000 objects (80-90 ms each) while the stream runs. No
    collection first (it would cost as much): what little start-up garbage is frozen with
    the rest stays until the process exits. For a command's process only: a process that
    runs many runs (the tests) keeps the collector as it is."""
    gc.freeze()
