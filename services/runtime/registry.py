"""Building the services of a run from the declared topology (:mod:`services.runtime.topology`).

``hrsg replay`` (threads and ``--processes``), ``hrsg serve NAME``, ``hrsg up`` and the
tests all build services here: :func:`selected` says which take part in a run, in start
order; :func:`build` imports a stage's factory only when the stage runs, and hands it what
the start-up prepared for it (:mod:`services.runtime.startup`). A service must call
``Service.finish()`` once it has processed the last tick: the recorder waits for every
other service of the run (docs/internals.md, "Write a new service").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from pipeline.errors import ConfigError
from services.runtime.topology import PIPELINE, load_object, topology_of

if TYPE_CHECKING:
    from services.runtime.config import RunConfig
    from services.runtime.service import Service
    from services.transport.bus import Bus
    from services.transport.clock import Clock

Factory = Callable[..., "Service"]


def names() -> list[str]:
    """Every declared service name."""
    return PIPELINE.names()


def selected(cfg: RunConfig) -> tuple[str, ...]:
    """Names of the services that take part in ``cfg``'s run, in start order."""
    return topology_of(cfg).run_stages(cfg)


def factory_of(name: str, cfg: RunConfig) -> Factory:
    """The ``build`` function of service ``name`` (imported now)."""
    st = topology_of(cfg).stage(name)
    fn = load_object(st.factory, f"service {name!r}")
    if not callable(fn):
        raise ConfigError(f"service {name!r}: {st.factory} is not a function")
    factory: Factory = fn
    return factory


def build(name: str, cfg: RunConfig, bus: Bus, clock: Clock,
          prepared: Mapping[str, Any] | None = None) -> Service:
    """Build the named service for ``cfg``'s run. ``prepared``: what the start-up computed
    for the run's stages by name (:func:`precompute`); a stage that declares ``prepare``
    gets its value as ``build(cfg, bus, clock, prepared=value)`` (None: build it itself)."""
    st = topology_of(cfg).stage(name)
    fn = factory_of(name, cfg)
    if st.prepare is not None:
        svc = fn(cfg, bus, clock, prepared=(prepared or {}).get(name))
    else:
        svc = fn(cfg, bus, clock)
    svc.name = name
    return svc


def prewarm(cfg: RunConfig) -> None:
    """Import what the services of ``cfg``'s run will need, ahead of building them: each
    one's module and its declared ``prewarm(cfg)`` (torch, for the gains)."""
    topo = topology_of(cfg)
    for name in cfg.services or selected(cfg):
        st = topo.stage(name)
        factory_of(name, cfg)
        if st.prewarm is not None:
            load_object(st.prewarm, f"service {name!r} prewarm")(cfg)


def precompute(cfg: RunConfig, model: Any) -> dict[str, Any]:
    """What the services of ``cfg``'s run can compute before they start, without torch:
    each declared ``prepare(cfg, model) -> picklable | None``, by service (the plant's
    steam tables, the leak detector's CUSUM threshold). ``model``: the run's
    :class:`services.stages.model.RunModel`, or None. Handed to :func:`build`."""
    topo = topology_of(cfg)
    out: dict[str, Any] = {}
    for name in cfg.services or selected(cfg):
        st = topo.stage(name)
        if st.prepare is not None:
            value = load_object(st.prepare, f"service {name!r} prepare")(cfg, model)
            if value is not None:
                out[name] = value
    return out


def preflight(cfg: RunConfig, only: tuple[str, ...] = ()) -> None:
    """Each declared ``preflight(cfg)`` of ``cfg``'s run (of ``only`` when given), before
    ``hrsg up`` starts any child: a live source that talks to the outside checks its
    configuration there (bad configuration: InputError, one line and exit status 2)."""
    topo = topology_of(cfg)
    for name in cfg.services or selected(cfg):
        st = topo.stage(name)
        if st.preflight is not None and (not only or name in only):
            load_object(st.preflight, f"service {name!r} preflight")(cfg)
