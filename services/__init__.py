"""The shell: the services of the pipeline around the pure core (``pipeline/``).

Layers (docs/internals.md, "The shell"):

- ``services.transport``: the bus port and its Zenoh adapter, key expressions, clocks;
- ``services.runtime``: the service base, the stream join, liveness, the declared topology,
  typed configuration, the thread and process runners, start-up;
- ``services.stages``: one module per service (replay, tail, estimator, leakage, gains,
  controller, plant, recorder);
- ``services.storage``: MCAP writing and reading, the run log, the replay's tick sources;
- ``services.ops``: the supervisor behind ``hrsg up``.

Services receive their bus and clock (``build(cfg, bus, clock)``), so every one runs in tests
on the in-memory bus and a manual clock, and for real on Zenoh.

The flat module names of earlier releases (``services.bus``, ``services.tail``, ...) still
import, as aliases of the modules that replaced them (:data:`MOVED`), so code written
against them keeps working while it is ported; new code imports the new names.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType

# Flat module names of earlier releases -> the modules that hold their contents now.
MOVED: dict[str, str] = {
    "services.bus": "services.transport.bus",
    "services.zenoh_bus": "services.transport.zenoh_bus",
    "services.keys": "services.transport.keys",
    "services.clock": "services.transport.clock",
    "services.config": "services.runtime.config",
    "services.stream": "services.runtime.stream",
    "services.registry": "services.runtime.registry",
    "services.forked": "services.runtime.forked",
    "services.pipeline_run": "services.runtime.pipeline_run",
    "services.model_setup": "services.stages.model",
    "services.replay": "services.stages.replay",
    "services.tail": "services.stages.tail",
    "services.estimator": "services.stages.estimator",
    "services.leakage": "services.stages.leakage",
    "services.gains": "services.stages.gains",
    "services.controller": "services.stages.controller",
    "services.plant": "services.stages.plant",
    "services.recorder": "services.stages.recorder",
    "services.progress": "services.stages.progress",
    "services.mcap_store": "services.storage.mcap_store",
    "services.runlog": "services.storage.runlog",
    "services.sources": "services.storage.sources",
    "services.supervisor": "services.ops.supervisor",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``import services.tail`` gives the module ``services.stages.tail`` itself (one module
    object under both names, so state and isinstance checks agree)."""

    def find_spec(self, fullname: str, path: object = None, target: object = None
                  ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return None  # a placeholder; exec_module puts the real module in its place

    def exec_module(self, module: ModuleType) -> None:
        # The import system returns whatever sys.modules holds under the name afterwards.
        sys.modules[module.__name__] = importlib.import_module(MOVED[module.__name__])


if not any(isinstance(f, _Alias) for f in sys.meta_path):
    sys.meta_path.append(_Alias())
