"""The services ``hrsg replay`` and ``hrsg serve`` know, and when each takes part in a run.

To plug a new service into both layouts (threads and ``--processes``) add ONE entry to
:data:`REGISTRY`::

    ServiceEntry("estimator", "services.estimator:build", always, order=20),

``factory`` names a function ``build(cfg: RunConfig, bus: Bus, clock: Clock) -> Service``
imported only when the service runs; ``wanted(cfg)`` says whether it takes part in a run
(e.g. ``lambda cfg: cfg.mode == "twin"`` for the plant); ``order`` is the start order
(lower first: consumers before producers; the replay starts last). The recorder waits for
``service.end`` from every other service of the run, so a service must call
``Service.finish()`` once it has processed the last tick (docs/internals.md).

A run may add services of its own without editing this file:
``RunConfig.services_cfg["extra"] = {"NAME": "module:function"}`` (site TOML
``[services.extra]``), used by tests and site-specific tools.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pipeline.errors import ConfigError

if TYPE_CHECKING:
    from services.bus import Bus
    from services.clock import Clock
    from services.config import RunConfig
    from services.runtime import Service


def always(cfg: RunConfig) -> bool:
    return True


def has_replay(cfg: RunConfig) -> bool:
    return cfg.replay is not None


def has_record(cfg: RunConfig) -> bool:
    return cfg.record is not None


def has_tail(cfg: RunConfig) -> bool:
    """A live tail source: ``[services.tail]`` with a file (services/tail.py)."""
    t = cfg.services_cfg.get("tail") or {}
    return "file" in t and t.get("enabled", True) is not False


def _enabled(cfg: RunConfig, name: str) -> bool:
    """``[services.NAME] enabled = false`` leaves a registered service out of a run."""
    return bool(cfg.services_cfg.get(name, {}).get("enabled", True))


def wants_controller(cfg: RunConfig) -> bool:  # services.controller (issue 5)
    return _enabled(cfg, "controller")


def wants_gains(cfg: RunConfig) -> bool:  # services.gains: the PINN, for proposed only
    return cfg.controller == "proposed" and _enabled(cfg, "gains")


def wants_plant(cfg: RunConfig) -> bool:  # services.plant: the closed-loop twin
    return cfg.mode == "twin" and _enabled(cfg, "plant")


def wants_estimator(cfg: RunConfig) -> bool:  # services.estimator (issue 4)
    return _enabled(cfg, "estimator")


def wants_leakage(cfg: RunConfig) -> bool:  # services.leakage (issue 4)
    return _enabled(cfg, "leakage")


def wants_foxglove(cfg: RunConfig) -> bool:  # services.foxglove_bridge (issue 19)
    """``[services.foxglove]`` with a listen address or port (``hrsg replay --foxglove``)."""
    t = cfg.services_cfg.get("foxglove") or {}
    return ("listen" in t or "port" in t) and t.get("enabled", True) is not False


@dataclass(frozen=True)
class ServiceEntry:
    name: str  # service name: key chunk of hrsg/<unit>/health/<name>, `hrsg serve NAME`
    factory: str  # "module:function"; function(cfg, bus, clock) -> Service
    wanted: Callable[[RunConfig], bool]  # takes part in this run?
    order: int  # start order, lower first


REGISTRY: list[ServiceEntry] = [
    ServiceEntry("recorder", "services.recorder:build", has_record, order=0),
    ServiceEntry("foxglove", "services.foxglove_bridge:build", wants_foxglove, order=5),
    ServiceEntry("leakage", "services.leakage:build", wants_leakage, order=20),
    ServiceEntry("estimator", "services.estimator:build", wants_estimator, order=25),
    ServiceEntry("controller", "services.controller:build", wants_controller, order=30),
    ServiceEntry("gains", "services.gains:build", wants_gains, order=35),
    ServiceEntry("plant", "services.plant:build", wants_plant, order=90),
    ServiceEntry("replay", "services.replay:build", has_replay, order=100),
    ServiceEntry("tail", "services.tail:build", has_tail, order=100),  # live feed (ops)
]


def _extra(cfg: RunConfig) -> dict[str, str]:
    extra = cfg.services_cfg.get("extra", {})
    return {str(k): str(v) for k, v in extra.items()}


def names() -> list[str]:
    """Every registered service name."""
    return [e.name for e in REGISTRY]


def selected(cfg: RunConfig) -> tuple[str, ...]:
    """Names of the services that take part in ``cfg``'s run, in start order."""
    chosen = [(e.order, e.name) for e in REGISTRY if e.wanted(cfg)]
    chosen += [(50, name) for name in _extra(cfg)]
    return tuple(name for _, name in sorted(chosen))


def factory_of(name: str, cfg: RunConfig) -> Callable[[RunConfig, Bus, Clock], Service]:
    spec = _extra(cfg).get(name)
    if spec is None:
        for e in REGISTRY:
            if e.name == name:
                spec = e.factory
                break
    if spec is None:
        raise ConfigError(f"unknown service {name!r}; known: {', '.join(names())}")
    module, _, func = spec.partition(":")
    try:
        fn: Callable[[RunConfig, Bus, Clock], Service] = getattr(
            importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"service {name!r}: cannot load {spec}: {exc}") from None
    return fn


def prewarm(cfg: RunConfig) -> None:
    """Import what the services of ``cfg``'s run will need (each service's module, and
    whatever its optional ``prewarm(cfg)`` imports: torch for the gains service), ahead of
    building them: ``hrsg replay`` does it while its model is identified beside it
    (services.model_setup.StartUp)."""
    for _, warm in _hooks(cfg, "prewarm"):
        warm(cfg)


def _hooks(cfg: RunConfig, hook: str) -> list[tuple[str, Callable[..., Any]]]:
    import sys

    out = []
    for name in cfg.services or selected(cfg):
        fn = getattr(sys.modules.get(factory_of(name, cfg).__module__), hook, None)
        if callable(fn):
            out.append((name, fn))
    return out


def precompute(cfg: RunConfig, model: Any) -> dict[str, Any]:
    """What the services of ``cfg``'s run can compute before they start, without torch,
    by service: each module's optional ``precompute(cfg, model) -> picklable | None``
    (the high-fidelity plant's steam tables, the leak detector's CUSUM threshold).
    ``model``: the run's :class:`services.model_setup.RunModel`, or None. ``hrsg replay``
    runs it in the worker that identifies the model, then :func:`install` here."""
    out: dict[str, Any] = {}
    for name, fn in _hooks(cfg, "precompute"):
        value = fn(cfg, model)
        if value is not None:
            out[name] = value
    return out


def install(cfg: RunConfig, computed: dict[str, Any]) -> None:
    """Hand :func:`precompute`'s results to the services' modules (``install(cfg, value)``),
    before they are built."""
    for name, fn in _hooks(cfg, "install"):
        if name in computed:
            fn(cfg, computed[name])


def build(name: str, cfg: RunConfig, bus: Bus, clock: Clock) -> Service:
    """Build the named service for ``cfg``'s run."""
    svc = factory_of(name, cfg)(cfg, bus, clock)
    svc.name = name
    return svc
