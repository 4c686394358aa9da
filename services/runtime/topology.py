"""The pipeline's topology, declared once: which service reads and writes which stream.

Like a bytewax ``Dataflow``: every stream and every service (a :class:`Stage`) is declared
here, with the streams it reads and writes and whether it is a sample source, and
everything that depends on the wiring is derived from the declaration:

- which services take part in a run (:meth:`Topology.run_stages`: declaration order is
  start order, consumers before producers; sources last);
- who produces a stream (:meth:`Topology.producers`), so a service knows whose end to
  wait for, and the order in which the shared thread pumps the stream services
  (:func:`flow_order`, from each service's :meth:`upstream`);
- the sample sources (:meth:`Topology.sources`): their end (``replay.end``) ends the run,
  a supervisor restarts them from its last seen sample;
- what the recorder waits for (every other service of the run) and what the supervisor
  counts loss on (the ``watched`` streams the run's services produce).

A new sample source is one module (a ``build(cfg, bus, clock)`` factory, usually a
:class:`services.runtime.source.SampleSource`) plus one :class:`Stage` below, or, without
editing this file, one ``[services.extra] NAME = "module:STAGE"`` entry of a site file
(``RunConfig.extra``), which also reaches ``--processes`` children.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Protocol

from pipeline.errors import ConfigError
from pipeline.messages import (
    ControlCommand,
    Event,
    Gains,
    LeakStatus,
    PlantSample,
    RawPoint,
    StateEstimate,
)

if TYPE_CHECKING:
    from services.runtime.config import RunConfig

ALL_STREAMS = "*"  # Stage.inputs entry: every stream (the recorder)


@dataclass(frozen=True)
class Stream:
    """One stream: ``hrsg/<unit>/<name>``, its message type, whether loss is counted on it."""

    name: str  # key chunk
    message: type[Any]  # msgspec struct of pipeline.messages
    watched: bool = False  # one message per tick with a contiguous seq: the supervisor
    #                        counts gaps on it (services.ops.losses)


def always(cfg: RunConfig) -> bool:
    return True


@dataclass(frozen=True)
class Stage:
    """One service of the pipeline and its place in the flow.

    ``factory`` names ``build(cfg, bus, clock) -> Service``, imported only when the
    service runs. ``wanted(cfg)``: whether it takes part in a run (besides
    ``[services.NAME] enabled = false``, which leaves any stage out). ``options``
    names its typed options struct (``[services.NAME]``, checked before anything
    starts: :mod:`services.runtime.loader`). ``prewarm`` names ``prewarm(cfg)``: imports
    to do ahead of ``build`` (torch); ``prepare`` names ``prepare(cfg, model) -> value``:
    start-up work without torch (steam tables, the CUSUM threshold), done beside the
    model's identification and handed to ``build(..., prepared=value)``
    (:mod:`services.runtime.startup`). ``tagmap`` names ``tagmap(cfg) -> TagMap | None``
    of a live source: the tag map it reads, which gives a run without a replay file its
    tick (``period_s``), its audit record and the unit's reference model (``[unit]
    model``). ``preflight`` names ``preflight(cfg)``: a check ``hrsg up`` runs before it
    starts any child (a source that talks to the outside connects once; bad configuration
    is one line and exit status 2 there, not a restart loop).
    """

    name: str  # key chunk of hrsg/<unit>/health/<name>, `hrsg serve NAME`
    factory: str  # "module:function"
    inputs: tuple[str, ...] = ()  # streams it may read (ALL_STREAMS: every one)
    outputs: tuple[str, ...] = ()  # streams it publishes (besides events and health)
    source: bool = False  # a sample source: publishes raw and sample, ends with replay.end
    wanted: Callable[[RunConfig], bool] = always
    options: str | None = None  # "module:Struct" of [services.NAME]
    prewarm: str | None = None  # "module:function(cfg)"
    prepare: str | None = None  # "module:function(cfg, model) -> picklable | None"
    tagmap: str | None = None  # "module:function(cfg) -> TagMap | None" (a live source)
    preflight: str | None = None  # "module:function(cfg)": hrsg up's check before the start


class _Named(Protocol):
    name: str

    def upstream(self) -> set[str]: ...


@dataclass(frozen=True)
class Topology:
    """Streams and stages, in start order; the queries everything else derives from."""

    streams: tuple[Stream, ...]
    stages: tuple[Stage, ...]
    _by_name: dict[str, Stage] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        names = [s.name for s in self.stages]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"services declared twice: {', '.join(dup)}")
        known = {s.name for s in self.streams}
        for st in self.stages:
            bad = [x for x in (*st.inputs, *st.outputs) if x not in known and x != ALL_STREAMS]
            if bad:
                raise ConfigError(f"service {st.name!r}: unknown stream(s) {', '.join(bad)}; "
                                  f"known: {', '.join(sorted(known))}")
        self._by_name.update({s.name: s for s in self.stages})

    # --- declarations -----------------------------------------------------------------
    def stage(self, name: str) -> Stage:
        st = self._by_name.get(name)
        if st is None:
            raise ConfigError(f"unknown service {name!r}; known: {', '.join(self.names())}")
        return st

    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def stream(self, name: str) -> Stream:
        for s in self.streams:
            if s.name == name:
                return s
        raise ConfigError(f"unknown stream {name!r}")

    def with_stage(self, stage: Stage) -> Topology:
        """This topology and one more stage: before the sources, or after them (a source);
        a stage of the same name is replaced in its place."""
        if stage.name in self._by_name:
            return Topology(self.streams, tuple(stage if s.name == stage.name else s
                                                for s in self.stages))
        if stage.source:
            stages = (*self.stages, stage)
        else:
            i = next((k for k, s in enumerate(self.stages) if s.source), len(self.stages))
            stages = (*self.stages[:i], stage, *self.stages[i:])
        return Topology(self.streams, stages)

    # --- derived ----------------------------------------------------------------------
    def producers(self, stream: str) -> set[str]:
        """The stages that publish ``stream``."""
        return {s.name for s in self.stages if stream in s.outputs}

    def sources(self) -> set[str]:
        """The sample sources."""
        return {s.name for s in self.stages if s.source}

    def run_stages(self, cfg: RunConfig) -> tuple[str, ...]:
        """The services of ``cfg``'s run, in start order: ``cfg.select`` when given (only
        those), else every stage it wants and does not turn off (``enabled = false``)."""
        if cfg.select:
            unknown = [n for n in cfg.select if n not in self._by_name]
            if unknown:
                raise ConfigError(f"--services: unknown service(s) {', '.join(unknown)}; "
                                  f"known: {', '.join(self.names())}")
            return tuple(s.name for s in self.stages if s.name in cfg.select)
        return tuple(s.name for s in self.stages if _enabled(cfg, s.name) and s.wanted(cfg))

    def watched(self, run: Iterable[str]) -> tuple[str, ...]:
        """The watched streams that the services ``run`` produce (the supervisor's list)."""
        names = set(run)
        made = {o for s in self.stages if s.name in names for o in s.outputs}
        return tuple(s.name for s in self.streams if s.watched and s.name in made)

    def upstream(self, name: str, inputs: Iterable[str] | None = None) -> set[str]:
        """The services whose output ``name`` waits for: the producers of its inputs (the
        stage's declared ones, or those it resolved for this run)."""
        ins = self.stage(name).inputs if inputs is None else tuple(inputs)
        return {p for i in ins if i != ALL_STREAMS for p in self.producers(i)} - {name}


def _enabled(cfg: RunConfig, name: str) -> bool:
    """``[services.NAME] enabled = false`` leaves a stage out of a run."""
    return bool(cfg.services_cfg.get(name, {}).get("enabled", True))


def flow_order(group: Sequence[_Named]) -> list[Any]:
    """``group`` ordered so that each service comes after those it waits for
    (``upstream()``). A cycle (the twin: plant -> estimator -> gains -> controller ->
    plant) is cut before the service with the fewest waits left, among those the most
    others wait for."""
    left = list(group)
    out: list[Any] = []
    while left:
        names = {s.name for s in left}
        waits = {s.name: s.upstream() & names - {s.name} for s in left}
        ready = [s for s in left if not waits[s.name]]
        if ready:
            nxt = ready[0]
        else:
            nxt = min(left, key=lambda s: (len(waits[s.name]),
                                           -sum(s.name in w for w in waits.values())))
        out.append(nxt)
        left.remove(nxt)
    return out


# ---------------------------------------------------------------------------------------
# When the project's stages take part


def has_record(cfg: RunConfig) -> bool:
    return cfg.record is not None


def has_replay(cfg: RunConfig) -> bool:
    return cfg.replay is not None


def has_tail(cfg: RunConfig) -> bool:
    """A live tail: ``[services.tail]`` with a file."""
    return "file" in (cfg.services_cfg.get("tail") or {})


def has_opcua(cfg: RunConfig) -> bool:
    """A live OPC UA source: ``[services.opcua]`` with a tag map (services.stages.opcua)."""
    return "tags" in (cfg.services_cfg.get("opcua") or {})


def has_opcua_out(cfg: RunConfig) -> bool:
    """The advisory on our own OPC UA server: a ``[services.opcua_out]`` table."""
    return cfg.services_cfg.get("opcua_out") is not None


def has_foxglove(cfg: RunConfig) -> bool:
    """A Foxglove bridge: ``[services.foxglove]`` with ``listen`` or ``port`` (``hrsg
    replay --foxglove`` sets ``listen``)."""
    table = cfg.services_cfg.get("foxglove") or {}
    return "listen" in table or "port" in table


def proposed(cfg: RunConfig) -> bool:
    """The PINN gains serve the proposed controller only."""
    return cfg.controller == "proposed"


def twin(cfg: RunConfig) -> bool:
    """The plant closes the loop in twin mode."""
    return cfg.mode == "twin"


# ---------------------------------------------------------------------------------------
# The declaration

STREAMS = (
    Stream("raw", RawPoint),  # every used input row, before its tick's sample
    Stream("sample", PlantSample, watched=True),  # one resampled tick
    Stream("disturbance", PlantSample),  # twin mode: the historian's ticks, to the plant
    Stream("estimate", StateEstimate, watched=True),
    Stream("leak", LeakStatus, watched=True),
    Stream("gains", Gains, watched=True),
    Stream("command", ControlCommand, watched=True),
    Stream("event", Event),
)

PIPELINE = Topology(STREAMS, (
    Stage("recorder", "services.stages.recorder:build", inputs=(ALL_STREAMS,),
          wanted=has_record, options="services.stages.recorder:RecorderOptions"),
    Stage("foxglove", "services.stages.foxglove_bridge:build", inputs=(ALL_STREAMS,),
          wanted=has_foxglove, options="services.stages.foxglove_bridge:FoxgloveOptions"),
    Stage("leakage", "services.stages.leakage:build", inputs=("sample", "estimate"),
          outputs=("leak",), options="services.stages.leakage:LeakageOptions",
          prepare="services.stages.leakage:prepare"),
    Stage("estimator", "services.stages.estimator:build", inputs=("sample",),
          outputs=("estimate",), options="services.stages.estimator:EstimatorOptions"),
    Stage("controller", "services.stages.controller:build",
          inputs=("sample", "gains", "estimate", "leak"), outputs=("command",),
          options="services.stages.controller:ControllerServiceOptions"),
    Stage("gains", "services.stages.gains:build", inputs=("sample", "estimate", "leak"),
          outputs=("gains",), wanted=proposed, options="services.stages.gains:GainsOptions",
          prewarm="services.stages.gains:prewarm"),
    Stage("opcua_out", "services.stages.opcua_out:build",
          inputs=("sample", "command", "gains", "leak"), wanted=has_opcua_out,
          options="services.stages.opcua_out:OpcuaOutOptions"),
    Stage("plant", "services.stages.plant:build", inputs=("disturbance", "command"),
          outputs=("sample",), wanted=twin, options="services.stages.plant:PlantOptions",
          prepare="services.stages.plant:prepare"),
    Stage("replay", "services.stages.replay:build", outputs=("raw", "sample", "disturbance"),
          source=True, wanted=has_replay),
    Stage("tail", "services.stages.tail:build", outputs=("raw", "sample"), source=True,
          wanted=has_tail, options="services.stages.tail:TailOptions",
          tagmap="services.stages.tail:tagmap"),
    Stage("opcua", "services.stages.opcua:build", outputs=("raw", "sample"), source=True,
          wanted=has_opcua, options="services.stages.opcua:OpcuaOptions",
          tagmap="services.stages.opcua:tagmap", preflight="services.stages.opcua:preflight"),
))


def live_tagmap(cfg: RunConfig) -> Any:
    """The tag map of the run's live source (the first source of ``cfg``'s run that
    declares ``tagmap``), or None: no such source, or it gives none."""
    topo = topology_of(cfg)
    known = set(topo.names())
    names = cfg.services or topo.run_stages(cfg)
    for name in names:
        if name not in known:  # a name the topology does not declare has no tag map
            continue
        st = topo.stage(name)
        if st.source and st.tagmap is not None:
            tm = load_object(st.tagmap, f"service {name!r} tagmap")(cfg)
            if tm is not None:
                return tm
    return None


def topology_of(cfg: RunConfig) -> Topology:
    """The topology of ``cfg``'s run: :data:`PIPELINE` and the run's extra stages
    (``cfg.extra``: ``NAME = "module:attr"``, a :class:`Stage`, or a plain factory
    function for a service outside the flow)."""
    return _with_extra(tuple(sorted(cfg.extra.items())))


@lru_cache(maxsize=64)
def _with_extra(extra: tuple[tuple[str, str], ...]) -> Topology:
    topo = PIPELINE
    for name, spec in extra:
        topo = topo.with_stage(_extra_stage(name, spec))
    return topo


def _extra_stage(name: str, spec: str) -> Stage:
    obj = load_object(spec, f"[services.extra] {name}")
    if isinstance(obj, Stage):
        return obj if obj.name == name else replace(obj, name=name)
    if callable(obj):  # a factory alone: a service outside the flow, or one replaced
        known = PIPELINE._by_name.get(name)
        return Stage(name, spec) if known is None else replace(known, factory=spec)
    raise ConfigError(f"[services.extra] {name} = {spec!r}: neither a Stage nor a factory")


def load_object(spec: str, what: str) -> Any:
    """The object ``module:attr`` names; ConfigError (``what`` first) when it cannot load."""
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ConfigError(f"{what}: expected module:name, not {spec!r}")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{what}: cannot load {spec}: {exc}") from None
