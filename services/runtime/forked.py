"""Run one function in a forked worker process while this process does something else.

    value = run_beside(work, meanwhile, progress)

``work(say)`` runs in a child forked from this process (it sees everything this process
has built, with no import or pickling of its inputs) and returns a picklable value;
``say(text)`` inside it hands a progress line back, and the lines reach ``progress`` here
in order. Meanwhile this process runs ``meanwhile()``. On a machine with a second core the
two overlap: ``hrsg replay`` identifies the run's model from the input file this way while
it imports torch and builds the services (:func:`services.stages.model.prepare_run_model`).

What ``work`` raises is raised here (the exception pickled across, attributes and all, or a
``RuntimeError`` holding the worker's traceback when it cannot be). A worker that dies
without answering (killed, out of memory) is reported in the log and ``work`` is run again
here, so the command still gets its result. :func:`can_fork` says when forking is safe:
Linux, and no other Python thread, which could hold a lock (logging's, an import's) the
child would then wait on for ever. Native threads (OpenBLAS's pool, Zenoh's runtime) are
not copied and the child does not touch what they guard.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import pickle
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")
Say = Callable[[str], None]


def can_fork() -> bool:
    """Forking this process now is safe (module docstring)."""
    return sys.platform.startswith("linux") and hasattr(os, "fork") \
        and threading.active_count() == 1


def _child(work: Callable[[Say], Any], w: int) -> None:
    """The worker: run ``work``, send ("say", text)... then ("value", v) or ("error", e)."""
    code = 0
    try:
        with os.fdopen(w, "wb") as out:

            def say(text: str) -> None:
                pickle.dump(("say", str(text)), out)
                out.flush()

            try:
                msg: tuple[str, Any] = ("value", work(say))
            except BaseException as exc:  # everything goes back to the parent
                msg = ("error", exc)
            try:
                blob = pickle.dumps(msg)
            except Exception:  # an unpicklable value or exception: its text then
                text = "".join(traceback.format_exception(msg[1])) \
                    if msg[0] == "error" else f"unpicklable result {type(msg[1]).__name__}"
                blob = pickle.dumps(("error", RuntimeError(
                    f"the worker process failed:\n{text}")))
            out.write(blob)
    except BaseException:
        code = 1
    finally:
        os._exit(code)  # no atexit handlers, no flushing of the parent's buffers


@contextlib.contextmanager
def frozen_during() -> Iterator[None]:
    """The objects that exist now out of the cyclic collector's sight while inside
    (``gc.freeze``): a collection in either process of a fork would write to every
    object's header, and so copy every page the two share (copy-on-write). On the way out
    the freeze is undone, unless something was frozen already when it began (a command's
    :func:`services.runtime.startup.freeze_startup_objects`): then it stays, since
    ``gc.unfreeze`` cannot tell the two apart."""
    before = gc.get_freeze_count()
    gc.freeze()
    try:
        yield
    finally:
        if before == 0:
            gc.unfreeze()


def run_beside(work: Callable[[Say], T], meanwhile: Callable[[], None] | None = None,
               progress: Say | None = None) -> T:
    """``work`` in a forked worker, ``meanwhile()`` here; ``work``'s value (module
    docstring). Call only when :func:`can_fork` is true. The cyclic collector ignores the
    objects that exist at the fork until the worker has ended (:func:`frozen_during`)."""
    with frozen_during():
        return _run_beside(work, meanwhile, progress)


def _run_beside(work: Callable[[Say], T], meanwhile: Callable[[], None] | None,
                progress: Say | None) -> T:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child ends in os._exit
        os.close(r)
        _child(work, w)
    os.close(w)
    answered = False
    got: tuple[str, Any] | None = None
    try:
        if meanwhile is not None:
            meanwhile()
        with os.fdopen(r, "rb") as inp:
            while True:
                try:
                    kind, data = pickle.load(inp)
                except (EOFError, pickle.UnpicklingError):
                    break  # the worker died without answering
                if kind == "say":
                    if progress is not None:
                        progress(data)
                    continue
                got = (kind, data)
                answered = True
                break
    finally:
        if not answered:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
    if got is None:
        how = f"signal {-os.waitstatus_to_exitcode(status)}" \
            if os.WIFSIGNALED(status) else f"status {os.waitstatus_to_exitcode(status)}"
        log.warning("the worker process ended (%s) without answering; running its work "
                    "in this process", how)
        return work(progress if progress is not None else (lambda text: None))
    kind, data = got
    if kind == "error":
        raise data
    value: T = data
    return value
