"""``hrsg replay`` as a function: :func:`run_replay(cfg) -> RunSummary`.

Resolves which services take part (:mod:`services.runtime.registry`), opens the input once to
fail early and to fingerprint it (SHA-256, tag map) for the audit record, resolves the
run's model once (estimator and leak detector, :mod:`services.stages.model`), then runs the
services in threads on one Zenoh session (default) or one process each (``--processes``).
SIGINT/SIGTERM end the run cleanly (the MCAP is finished, with its manifest); a second one
stops at once. The demo and the benchmarks call this directly.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from pipeline.errors import HrsgError, InputError
from services.runtime import exits, registry
from services.runtime.config import RunConfig, new_run_id
from services.runtime.loader import check_run
from services.runtime.processes import run_in_processes
from services.runtime.service import Service
from services.runtime.stop import StopControl, stop_on_signals
from services.runtime.threads import run_in_threads
from services.runtime.topology import live_tagmap, topology_of
from services.stages.replay import ReplayService
from services.storage.mcap_store import manifest_path
from services.storage.sources import OpenedSource, open_source
from services.transport.bus import Bus
from services.transport.clock import Clock, WallClock


class ServiceFailedError(HrsgError):
    """A service of the run failed (its message says which and why)."""


@dataclass(frozen=True)
class RunSummary:
    """What a run did, for the summary line, the demo and the benchmarks."""

    ticks: int  # samples published
    raw_rows: int  # raw rows published
    topics: dict[str, int]  # messages per topic: recorded (or published, without --record)
    wall_s: float  # the whole run, services started to all finished [s]
    stream_wall_s: float  # first tick published to the recording finished [s]
    sim_s: float  # plant time covered [s]
    realtime_factor: float  # sim_s / stream_wall_s
    files: tuple[str, ...]  # MCAP files written
    interrupted: bool  # ended by a stop request
    processes: bool  # one process per service
    jitter_p50_ms: float | None = None  # paced ticks: published - due, median [ms]
    jitter_p99_ms: float | None = None
    jitter_max_ms: float | None = None
    paced_ticks: int = 0
    rows_read: int | None = None  # input rows read (historian accounting; None: no reader)
    rows_used: int | None = None  # of which used
    rows_rejected: dict[str, int] = field(default_factory=dict)  # reason -> rows
    results: list[dict[str, Any]] = field(default_factory=list)  # per service

    def format(self) -> str:
        lines = [
            f"replay: {self.ticks:,} ticks, {self.raw_rows:,} raw rows, "
            f"{self.sim_s / 3600:.2f} h of plant time in {self.stream_wall_s:.2f} s "
            f"({self.realtime_factor:,.0f}x real time; run {self.wall_s:.2f} s, "
            f"{'one process per service' if self.processes else 'threads'})"
            + (" - interrupted" if self.interrupted else "")
        ]
        if len(self.files) > 3:
            n_man = sum(manifest_path(f).exists() for f in self.files)
            lines.append(f"recorded {len(self.files)} files {self.files[0]} .. "
                         f"{self.files[-1]} ({n_man} manifests)")
        elif self.files:
            lines.append("recorded " + ", ".join(
                f"{f}" + (" (+ manifest)" if manifest_path(f).exists() else "")
                for f in self.files))
        width = max((len(t) for t in self.topics), default=0)
        for topic, n in sorted(self.topics.items()):
            lines.append(f"  {topic:<{width}}  {n:>10,}")
        lines.extend(held_lines(self.results))
        if self.rows_read is not None:
            rej = sum(self.rows_rejected.values())
            lines.append(f"input: {self.rows_read:,} rows read, {self.rows_used:,} used, "
                         f"{rej:,} rejected" + (" (" + ", ".join(
                             f"{k} {v:,}" for k, v in self.rows_rejected.items()) + ")"
                             if rej else ""))
        if self.paced_ticks and self.jitter_p99_ms is not None:
            lines.append(f"tick jitter over {self.paced_ticks:,} paced ticks: "
                         f"p50 {self.jitter_p50_ms:.2f} ms, p99 {self.jitter_p99_ms:.2f} ms, "
                         f"max {self.jitter_max_ms:.2f} ms")
        return "\n".join(lines)


def held_lines(results: list[dict[str, Any]]) -> list[str]:
    """Per stream service, the share of ticks it could not do its job on, and why: a run
    that looks fine and did nothing says so."""
    out: list[str] = []
    rows = [r for r in results if isinstance(r.get("ticks"), int) and r.get("held_ticks")
            is not None]
    if not rows:
        return out
    out.append("services (ticks where a service could not do its job):")
    width = max(len(str(r.get("name"))) for r in rows)
    for r in rows:
        n, held = int(r["ticks"]), dict(r["held_ticks"])
        total = sum(held.values())
        name = f"{r.get('name')!s:<{width}}"
        if n == 0:
            out.append(f"  {name}  no ticks")
        elif total == 0:
            out.append(f"  {name}  did its job on all {n:,} ticks")
        else:
            why = ", ".join(f"{k} {v:,}" for k, v in list(held.items())[:4])
            more = f", +{len(held) - 4} more reasons" if len(held) > 4 else ""
            out.append(f"  {name}  {r.get('role', 'held')} on {100 * total / n:.1f} % of "
                       f"{n:,} ticks: {why}{more}")
    return out


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def prepare(cfg: RunConfig, source: OpenedSource | None = None, *, model: bool = True,
            progress: Callable[[str], None] | None = None,
            warn: Callable[[str], None] | None = None
            ) -> tuple[RunConfig, OpenedSource | None]:
    """Resolve services, open the input (fail early), fill the audit fields, and (with
    ``model``) resolve the run's model once (:func:`services.stages.model.prepare_run_model`:
    ``--model`` or identified from the input) unless ``cfg`` carries a prepared one, so
    the services of the run, threads or ``--processes`` children, share it as with
    ``hrsg replay``; ``progress`` gets its lines. ``model=False`` leaves it to the
    services (``hrsg serve NAME``: one service per process, which resolves it itself
    only when it needs it)."""
    check_run(cfg)  # every options table, before anything starts
    names = registry.selected(cfg)
    if not names:
        raise InputError("nothing to run: no replay file and no recording")
    cfg = replace(cfg, services=names, run_id=cfg.run_id or new_run_id(),
                  command_line=cfg.command_line or tuple(sys.argv))
    if cfg.replay is not None:
        if source is None:
            source = open_source(cfg.replay.file, cfg.replay.tags, cfg.unit)
        if warn is not None:  # before any service starts: what the input cannot give them
            for w in source.warnings():
                warn(w)
        tm = source.tagmap
        cfg = replace(cfg, input_sha256=_sha256(cfg.replay.file) if source.kind != "test"
                      else cfg.input_sha256,
                      period_s=cfg.period_s if cfg.period_s is not None else source.period_s,
                      tagmap_text=None if tm is None else tm.text,
                      tagmap_path=None if tm is None else tm.path)
    elif (live := live_tagmap(cfg)) is not None:  # a live source: its tag map, for the audit
        cfg = replace(cfg, period_s=cfg.period_s if cfg.period_s is not None
                      else live.source.period_s, tagmap_text=live.text, tagmap_path=live.path)
    if model and cfg.model is None:
        from services.stages.model import prepare_run_model  # numpy, scipy: only when run

        cfg, rm, secs = prepare_run_model(cfg, progress)
        if rm is not None and progress is not None:
            progress(f"{rm.describe()}, in {secs:.1f} s")
    return cfg, source


def start_up(cfg: RunConfig, progress: Callable[[str], None] | None = None
             ) -> tuple[RunConfig, dict[str, Any]]:
    """``hrsg replay``'s start-up: the run's model once (:func:`services.stages.model.
    prepare_run_model`) and, in threads, what the services can prepare beside it
    (:mod:`services.runtime.startup`): their imports here (torch) while a forked worker
    identifies the model, then in that worker what they can compute without torch (steam
    tables, the CUSUM threshold). Returns ``(cfg with the model, prepared)``, ``prepared``
    for :func:`run_replay`; ``--processes``: each child starts its own service."""
    from services.runtime.startup import StartUp
    from services.stages.model import prepare_run_model

    check_run(cfg)
    prepared: dict[str, Any] = {}
    names = cfg.services or registry.selected(cfg)
    run = replace(cfg, services=names)
    startup = None if cfg.processes else StartUp(
        meanwhile=lambda: registry.prewarm(run),
        beside=lambda model: registry.precompute(run, model),
        settle=prepared.update)
    cfg, rm, secs = prepare_run_model(run, progress=progress, startup=startup)
    if rm is not None and progress is not None:
        progress(f"{rm.describe()}, in {secs:.1f} s")
        for w in rm.warnings:
            progress(f"  model warning: {w}")
    return cfg, prepared


def run_replay(cfg: RunConfig, *, source: OpenedSource | None = None, bus: Bus | None = None,
               clock: Clock | None = None, stop: StopControl | None = None,
               quiet: bool = False, verbose: int = 0,
               prepared: dict[str, Any] | None = None,
               warn: Callable[[str], None] | None = None) -> RunSummary:
    """Run the pipeline on ``cfg``; returns when the replay has ended and all is recorded.

    ``source``, ``bus`` and ``clock`` are injected by tests (threads layout only);
    ``prepared``: what :func:`start_up` prepared for the services, by name; ``warn`` gets
    the input's timing warnings before the services start.
    """
    cfg, source = prepare(cfg, source, warn=warn)
    stop = stop or StopControl()
    if cfg.processes:
        if source is not None and source.kind == "test":
            raise InputError("an injected test source cannot cross processes")
        if source is not None:
            source.close()  # each child opens its own
        with stop_on_signals(stop.signal):
            out = run_in_processes(cfg, stop=stop, quiet=quiet, verbose=verbose)
        results, errors, wall_s = out.results, out.errors, out.wall_s
        exc: BaseException | None = None
        for name, kind in out.error_types.items():
            if kind in exits.BAD_INPUT_NAMES:
                exc = InputError(errors[name])
                break
    else:
        clock = clock or WallClock()
        own_bus = bus is None
        if bus is None:
            from services.transport.zenoh_bus import ZenohBus

            bus = ZenohBus.open(cfg.zenoh)
        the_bus: Bus = bus
        try:
            services: list[Service] = []
            for name in cfg.services:
                svc: Service
                if name == "replay" and source is not None:
                    svc = ReplayService(cfg, the_bus, clock, source=source)
                else:
                    svc = registry.build(name, cfg, the_bus, clock, prepared)
                services.append(svc)
            with stop_on_signals(stop.signal):
                outcome = run_in_threads(the_bus, services, stop=stop,
                                         startup_timeout_s=cfg.startup_timeout_s)
        finally:
            if own_bus:
                the_bus.close()
        results, errors, wall_s = outcome.results, outcome.errors, outcome.wall_s
        exc = next(iter(outcome.exceptions.values()), None)
    if errors:
        name, text = next(iter(errors.items()))
        if isinstance(exc, HrsgError):
            raise exc
        raise ServiceFailedError(f"service {name} failed: {text}")
    sources = topology_of(cfg).sources()
    main = next((n for n in cfg.services if n in sources), "replay")
    return summarize(results, wall_s, cfg.processes, stop.soft.is_set(), main)


def summarize(results: list[dict[str, Any]], wall_s: float, processes: bool,
              stopped: bool, source: str = "replay") -> RunSummary:
    """The summary of a run from its services' results; ``source``: the sample source
    whose counts (ticks, raw rows, plant time, pacing) it reports."""
    by = {r.get("name"): r for r in results}
    rp = by.get(source, {})
    rec = by.get("recorder")
    topics: dict[str, int] = dict(rec.get("topics", {})) if rec else {}
    if rec is None:
        topics = {k: v for k, v in rp.get("published", {}).items()}
    sim_s = float(rp.get("sim_s") or 0.0)
    start = rp.get("publish_start_mono_ns")
    end = (rec or {}).get("finished_mono_ns") or rp.get("publish_end_mono_ns")
    stream = (end - start) / 1e9 if start is not None and end is not None else wall_s
    stream = max(stream, 1e-9)
    return RunSummary(
        ticks=int(rp.get("ticks", 0)), raw_rows=int(rp.get("raw_rows", 0)), topics=topics,
        wall_s=wall_s, stream_wall_s=stream, sim_s=sim_s,
        realtime_factor=sim_s / stream if sim_s else 0.0,
        files=tuple((rec or {}).get("files", [])), interrupted=stopped,
        processes=processes, jitter_p50_ms=rp.get("jitter_p50_ms"),
        jitter_p99_ms=rp.get("jitter_p99_ms"), jitter_max_ms=rp.get("jitter_max_ms"),
        paced_ticks=int(rp.get("paced_ticks", 0)), results=results,
        rows_read=rp.get("rows_read"), rows_used=rp.get("rows_used"),
        rows_rejected=dict(rp.get("rows_rejected") or {}),
    )
