"""runtime: the service base, liveness, the declared topology, typed configuration, the
stream join, the runners, start-up, the exit policy (docs/internals.md, "The shell").

``services.runtime`` was a module before it was this package; the names it held still
import from here (lazily, so importing the package loads nothing else), for code written
against it. New code imports them from the submodules named in :data:`FORMER`.
"""

from __future__ import annotations

import importlib
from typing import Any

# Names of the former services/runtime.py -> the submodule that holds each now.
FORMER: dict[str, str] = {
    **dict.fromkeys(("Service", "StartupError", "worth_reporting", "REJECTED_KIND",
                     "REJECT_EVENTS_IN_FULL", "MIN_SLEEP_S", "MAX_SLEEP_S"), "service"),
    **dict.fromkeys(("END_KIND", "REPLAY_END_KIND", "decode_event_head"), "liveness"),
    **dict.fromkeys(("StopControl", "stop_on_signals"), "stop"),
    **dict.fromkeys(("run_in_threads", "startup_barrier", "Pulse", "ThreadsOutcome",
                     "SHARED_MAX_PENDING"), "threads"),
    **dict.fromkeys(("run_in_processes", "child_command", "ProcessesOutcome",
                     "PROCESSES_BLOCK_CLOSE_S"), "processes"),
    "flow_order": "topology",
}


def __getattr__(name: str) -> Any:
    sub = FORMER.get(name)
    if sub is None:
        raise AttributeError(f"module 'services.runtime' has no attribute {name!r}")
    return getattr(importlib.import_module(f"services.runtime.{sub}"), name)
