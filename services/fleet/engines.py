"""Where fleet work runs: ``local`` (a process pool) or ``ray`` (Ray Core tasks).

Both run :class:`Call` s (a function named ``module:function`` and its picklable
arguments) with at most ``jobs`` running and ``2 x jobs`` submitted at once, retry a call
that raised (or whose worker died) up to ``retries`` more times, and hand each outcome to
``on_done`` in the driver's thread as it arrives. A call's own bad input is not an
exception: the fleet task returns a failed result with its one-line error (no retry).

- ``local``: :class:`concurrent.futures.ProcessPoolExecutor` with ``spawn`` workers (a
  clean interpreter: no threads or torch state inherited from the driver), each pinned to
  one thread for torch and BLAS (``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)`` in
  the gains core). A worker that dies (killed, out of memory) breaks the pool: the pool
  is rebuilt and the calls that were in it are tried again.
- ``ray``: ``ray.init()`` starts a local cluster when no ``address`` is given (``num_cpus
  = jobs``), or joins a running one (``--address HOST:PORT``, ``auto``); each call is a
  ``@ray.remote(num_cpus=1)`` task with Ray's own retries (``max_retries`` for a lost
  worker, ``retry_exceptions`` for a raised error).
"""

from __future__ import annotations

import importlib
import logging
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol

from pipeline.errors import UsageError

log = logging.getLogger(__name__)

ENGINES = ("local", "ray")
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@dataclass(frozen=True)
class Call:
    """One unit of work: ``fn`` (``module:function``) applied to ``args``."""

    id: str  # unique within a run (the task folder, the file path)
    fn: str  # module:function, importable on every worker
    args: tuple[Any, ...]  # picklable


@dataclass(frozen=True)
class Outcome:
    """What came back for a call."""

    ok: bool  # the function returned (False: raised on every attempt)
    value: Any  # its return value (None when not ok)
    error: str | None  # the last exception, one line (None when ok)
    attempts: int  # attempts made (Ray: 1, its own retries are not counted here)
    wall_s: float  # submitted to done, as the driver saw it [s]


class Engine(Protocol):
    name: str
    workers: int

    def run(self, calls: Sequence[Call], on_done: Callable[[Call, Outcome], None]) -> None:
        """Run every call; ``on_done`` once per call, in the driver's thread."""

    def close(self) -> None: ...


def apply(fn: str, args: tuple[Any, ...]) -> Any:
    """Run ``module:function(*args)`` (on a worker)."""
    mod, _, name = fn.partition(":")
    return getattr(importlib.import_module(mod), name)(*args)


def _init_worker() -> None:
    os.environ.update(THREAD_ENV)


def _one_line(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".strip().splitlines()
    return text[0] if text else type(exc).__name__


class LocalEngine:
    """A process pool of ``jobs`` spawn workers (module docstring)."""

    name = "local"

    def __init__(self, jobs: int, retries: int = 2) -> None:
        self.workers = max(1, jobs)
        self.retries = max(0, retries)
        self._pool: ProcessPoolExecutor | None = None

    def _new_pool(self) -> ProcessPoolExecutor:
        import multiprocessing

        os.environ.update(THREAD_ENV)  # inherited by the spawned workers
        return ProcessPoolExecutor(max_workers=self.workers,
                                   mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker)

    def run(self, calls: Sequence[Call], on_done: Callable[[Call, Outcome], None]) -> None:
        queue = list(reversed(calls))
        attempts: dict[str, int] = {}
        submitted: dict[str, float] = {}
        running: dict[Future[Any], Call] = {}
        limit = 2 * self.workers
        if self._pool is None:
            self._pool = self._new_pool()
        try:
            self._loop(queue, attempts, submitted, running, limit, on_done)
        except BaseException:
            # Ctrl-C or a failing on_done: stop at once. Tasks in flight finish in their
            # workers (a result written counts on the next run); nothing new starts.
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            raise

    def _loop(self, queue: list[Call], attempts: dict[str, int], submitted: dict[str, float],
              running: dict[Future[Any], Call], limit: int,
              on_done: Callable[[Call, Outcome], None]) -> None:
        assert self._pool is not None
        while queue or running:
            while queue and len(running) < limit:
                c = queue.pop()
                attempts[c.id] = attempts.get(c.id, 0) + 1
                submitted.setdefault(c.id, time.perf_counter())
                running[self._pool.submit(apply, c.fn, c.args)] = c
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                c = running.pop(fut)
                try:
                    value = fut.result()
                except BrokenProcessPool as exc:
                    broken = True
                    self._retry_or_fail(c, exc, attempts, submitted, queue, on_done)
                except Exception as exc:
                    self._retry_or_fail(c, exc, attempts, submitted, queue, on_done)
                else:
                    on_done(c, Outcome(True, value, None, attempts[c.id],
                                       time.perf_counter() - submitted[c.id]))
            if broken:
                # Every call still in the broken pool is lost with it: try each again.
                for fut, c in list(running.items()):
                    running.pop(fut)
                    self._retry_or_fail(c, BrokenProcessPool("worker died"), attempts,
                                        submitted, queue, on_done)
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()

    def _retry_or_fail(self, c: Call, exc: BaseException, attempts: dict[str, int],
                       submitted: dict[str, float], queue: list[Call],
                       on_done: Callable[[Call, Outcome], None]) -> None:
        if attempts[c.id] <= self.retries:
            log.warning("%s failed (%s); trying again", c.id, _one_line(exc))
            queue.append(c)
            return
        on_done(c, Outcome(False, None, _one_line(exc), attempts[c.id],
                           time.perf_counter() - submitted[c.id]))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class RayEngine:
    """Ray Core tasks on a local cluster or a running one (module docstring)."""

    name = "ray"

    def __init__(self, jobs: int, retries: int = 2, address: str | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise UsageError("--engine ray needs the ray package (pip install ray==2.60.0)"
                             ) from None
        self._ray = ray
        self.retries = max(0, retries)
        self._started = False
        if not ray.is_initialized():
            # Ray sets OMP_NUM_THREADS=1 in a task with num_cpus=1; the gains core sets
            # torch's threads to 1 itself.
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address is None:
                kw["num_cpus"] = max(1, jobs)
            try:
                ray.init(address=address, **kw)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise UsageError(f"--engine ray: cannot start or join the cluster"
                                 f"{' at ' + address if address else ''}: "
                                 f"{_one_line(exc)}") from None
            self._started = True
        cpus = int(ray.cluster_resources().get("CPU", jobs))  # type: ignore[no-untyped-call]
        self.workers = max(1, min(jobs, cpus) if address is None else cpus)
        self._remote = ray.remote(num_cpus=1, max_retries=self.retries,
                                  retry_exceptions=True)(apply)

    def run(self, calls: Sequence[Call], on_done: Callable[[Call, Outcome], None]) -> None:
        ray = self._ray
        queue = list(reversed(calls))
        running: dict[Any, tuple[Call, float]] = {}
        limit = 2 * self.workers
        while queue or running:
            while queue and len(running) < limit:
                c = queue.pop()
                running[self._remote.remote(c.fn, c.args)] = (c, time.perf_counter())
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                c, t0 = running.pop(ref)
                try:
                    value = ray.get(ref)
                except Exception as exc:
                    cause = getattr(exc, "cause", None) or exc
                    on_done(c, Outcome(False, None, _one_line(cause), self.retries + 1,
                                       time.perf_counter() - t0))
                else:
                    on_done(c, Outcome(True, value, None, 1, time.perf_counter() - t0))

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False


def make_engine(name: str, jobs: int | None, retries: int, address: str | None) -> Engine:
    """The engine ``--engine NAME`` names (``jobs`` None: one per core)."""
    n = jobs if jobs is not None else (os.cpu_count() or 1)
    if n < 1:
        raise UsageError("--jobs must be at least 1")
    if name == "local":
        if address is not None:
            raise UsageError("--address needs --engine ray")
        return LocalEngine(n, retries)
    if name == "ray":
        return RayEngine(n, retries, address)
    raise UsageError(f"--engine must be one of {', '.join(ENGINES)}, not {name!r}")
