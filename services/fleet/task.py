"""One fleet task in-process: a unit-period through the pipeline's services, without Zenoh.

What :func:`run_task` does for a :class:`pipeline.fleet.tasks.TaskSpec`:

1. **Slice.** Each of the task's files through the replay's own tick source and reading
   pass (:func:`services.storage.sources.open_source`, :class:`services.storage.passes.Pass`),
   from ``warm_start`` (the period start less the warm-up) to the last tick before the
   period end; the files' ticks concatenated in time order (a tick at or before the last
   one taken is dropped: files that overlap). Each tick becomes the PlantSample the replay
   would publish (``seq`` from 0).
2. **Run configuration and model.** Per run entry the ``RunConfig`` that ``hrsg replay
   FIRST_FILE --start WARM_START --end END --afap [--mode twin] --controller C [--plant P]
   [--model M] [--fit-hours H] --record RUN.mcap`` builds
   (:func:`services.runtime.pipeline_run.prepare`: the run's services from the topology,
   its tick period, the audit fields). The model is resolved once per task as that replay
   resolves it (:func:`services.stages.model.model_of_window`): the fleet file's unit
   ``model``, else the tag map's ``[unit] model`` (a unit model carrying its own
   ``[valve_fit]`` and ``[noise]`` is used as it is: nothing is learnt from the slice, so
   a fault present from the slice's first tick stays visible), else identified from the
   first ``fit_hours`` of the slice (read through ``read_window``, across the files of the
   slice), the window cut before a change point; then through its JSON form
   (``RunConfig.model``), as the services receive it.
3. **Runs.** Each run steps the services themselves, built by the registry with their own
   options, in lock-step (:func:`services.fleet.lockstep.run_lockstep`): the twin's plant
   from the command of the previous tick, then the joined services in flow order. Messages
   before the period start are the warm-up's: computed, not written.
4. **Record and analyse.** Each run's streams go to ``RUN.mcap`` (the recorder's format:
   ``hrsg.run`` metadata, ``config.json`` and ``tags.toml`` attachments, JSON Schemas,
   manifest), then ``hrsg analyze``'s analysis on it gives the KPIs; the task's
   ``report.html`` (and ``compare.html`` for the two twins); ``model.toml`` the task's model.
5. **Result.** ``result.json`` (written last, atomically: its presence marks the task done)
   holds the dataset row (KPIs, leak findings, each service's held fraction over the
   period), what each service did, and the timings.

The streams of one run are never held in memory: each message is written as it is made;
only the leak stream's few columns are kept for the findings.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import HrsgError, InputError
from pipeline.fleet.rows import LeakFindings, RunResult, failed_row, leak_findings, task_row
from pipeline.fleet.spec import RunKind, parse_run
from pipeline.fleet.tasks import TaskSpec, iso
from pipeline.messages import LeakStatus, PlantSample

NS = 1_000_000_000
BATCH_TICKS = 4096  # ticks per TickBatch read (the replay's default batch_ticks)


# ---------------------------------------------------------------------------------------
# 1. The slice


@dataclass
class Slice:
    """The ticks a task replays, as the replay's reading pass gives them."""

    t_ns: list[int]  # ticks warm_start <= t < end, in order [UTC ns]
    signals: list[tuple[str, ...]]  # per tick: the signals of its values
    values: list[list[float | None]]  # per tick: canonical units, None = null
    qnames: list[list[str]]  # per tick: quality names
    first_t_ns: list[int | None]  # per file: its first tick [UTC ns] (None: no tick)
    opened: Any  # services.storage.sources.OpenedSource of the first file (closed)
    dropped_overlap: int = 0  # ticks of a later file at or before the last tick taken
    rows_read: int = 0  # historian rows read (the files' accounting)
    rows_used: int = 0

    @property
    def ticks(self) -> int:
        return len(self.t_ns)

    def samples(self) -> Any:
        """The replay's PlantSamples: ``seq`` from 0 at the slice's first tick."""
        for seq, (t, sig, v, q) in enumerate(zip(self.t_ns, self.signals, self.values,
                                                 self.qnames, strict=True)):
            yield PlantSample(t_ns=t, seq=seq, values=dict(zip(sig, v, strict=True)),
                              quality=dict(zip(sig, q, strict=True)))  # type: ignore[arg-type]


def read_slice(task: TaskSpec) -> Slice:
    """Step 1 of the module docstring. InputError (file, line, tag) for an unreadable file."""
    from services.storage.passes import Pass
    from services.storage.sources import open_source

    lo, hi = task.warm_start_ns, task.end_ns - 1
    t_l: list[int] = []
    sig_l: list[tuple[str, ...]] = []
    v_l: list[list[float | None]] = []
    q_l: list[list[str]] = []
    firsts: list[int | None] = []
    last_t: int | None = None
    dropped = read = used = 0
    first_opened = None
    for f in task.files:
        opened = open_source(f, task.tags, task.unit)
        if first_opened is None:
            first_opened = opened
        p = Pass(opened.open(), 0, BATCH_TICKS, lo, hi)
        try:
            firsts.append(p.peek_first())
            while (tk := p.next()) is not None:
                if last_t is not None and tk.t_ns <= last_t:
                    dropped += 1
                    continue
                last_t = tk.t_ns
                t_l.append(tk.t_ns)
                sig_l.append(tk.signals)
                v_l.append(tk.values)
                q_l.append(tk.qnames)
            acc = getattr(p.source, "accounting", None)
            if acc is not None:
                read += int(getattr(acc, "rows_read", 0))
                used += int(getattr(acc, "rows_used", 0))
        finally:
            p.close()
            opened.close()
    return Slice(t_l, sig_l, v_l, q_l, firsts, first_opened, dropped, read, used)


def read_model_window(task: TaskSpec, cfg: Any, sl: Slice) -> Any:
    """The first ``fit_hours`` of the slice from ``warm_start``, as ``hrsg replay --start``
    reads its identification window (``read_window``), file after file (a file whose first
    tick lies beyond the window is not read); the tag map's deadbands, valve full scale and
    ``[unit] model`` are the first file's."""
    from services.storage.sources import Window, align_columns, read_window

    hi = task.warm_start_ns + round(task.fit_hours * 3600 * NS)
    parts: list[Window] = []
    for f, first in zip(task.files, sl.first_t_ns, strict=True):
        if first is None or (parts and first > hi):
            continue
        parts.append(read_window(replace(cfg.replay, file=f), cfg.unit, task.fit_hours))
    if len(parts) == 1:
        return parts[0]
    head = parts[0]
    sig = next((w.signals for w in parts if len(w.t_ns)), head.signals)
    t_l, v_l, q_l = [], [], []
    last: int | None = None
    for w in parts:
        keep = np.ones(len(w.t_ns), dtype=bool) if last is None else w.t_ns > last
        if not keep.any():
            continue
        v, q = align_columns(w.signals, w.values[keep], w.quality[keep], sig)
        t_l.append(w.t_ns[keep])
        v_l.append(v)
        q_l.append(q)
        last = int(w.t_ns[keep][-1])
    if not t_l:
        return head
    return Window(sig, np.concatenate(t_l), np.concatenate(v_l), np.concatenate(q_l),
                  head.deadbands, head.valve_full_scale, head.unit_model)


def _truth_paths(task: TaskSpec) -> list[Path]:
    out = []
    for f in task.files:
        p = Path(f)
        for cand in (p.with_name(p.name + ".truth.csv"), p.with_suffix(".truth.csv")):
            if cand.is_file():
                out.append(cand)
                break
    return out


def twin_truth(task: TaskSpec, cfg: Any) -> Any:
    """The twin's truth when the slice spans several files with truth files (their rows
    merged: leak and meter offset); None: the plant service's own (the first file's
    truth, as ``hrsg replay`` of that file takes it)."""
    from services.stages.plant import LeakTruth, PlantOptions

    opts = PlantOptions.from_run(cfg)
    paths = _truth_paths(task)
    if len(paths) < 2 or not opts.truth or opts.truth_file is not None:
        return None
    parts = [LeakTruth.read(p) for p in paths]
    t, first = np.unique(np.concatenate([p.t_ns for p in parts]), return_index=True)
    f = np.concatenate([p.leak_kg_s for p in parts])[first]
    with_off = [p for p in parts if p.offset_t_ns is not None and p.offset_kg_s is not None]
    ot = ob = None
    if with_off:
        ot, k = np.unique(np.concatenate([p.offset_t_ns for p in with_off]),
                          return_index=True)
        ob = np.concatenate([p.offset_kg_s for p in with_off])[k]
    return LeakTruth(t, f, ot, ob)


def truth_table(task: TaskSpec) -> Any:
    """The files' truth tables (``hrsg analyze``'s truth), merged; None without any."""
    paths = _truth_paths(task)
    if not paths:
        return None
    import pandas as pd

    from services.storage.runlog import read_truth

    df = pd.concat([read_truth(p) for p in paths], ignore_index=True)
    return df.drop_duplicates("t_ns").sort_values("t_ns", kind="stable").reset_index(drop=True)


# ---------------------------------------------------------------------------------------
# 2. The run configuration and the model


def run_config(task: TaskSpec, kind: RunKind, sl: Slice, out: Path) -> Any:
    """The RunConfig ``hrsg replay FILE --start --end --afap [--mode twin] --controller C
    [--plant P] [--pinn-model M] [--model M] --fit-hours H --record OUT`` builds, with
    the run's services, period and audit fields (``pipeline_run.prepare``)."""
    from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
    from services.runtime.pipeline_run import prepare
    from services.stages.model import with_model_options

    sc: dict[str, dict[str, Any]] = {}
    if task.pinn_model is not None:
        sc["gains"] = {"checkpoint": str(Path(task.pinn_model).resolve())}
    cfg = RunConfig(
        unit=task.unit,
        replay=ReplayOptions(file=task.files[0], tags=task.tags, afap=True,
                             start=iso(task.warm_start_ns), end=iso(task.end_ns - NS),
                             raw=False, progress=False),
        record=RecordOptions(out=str(out)), controller=kind.controller, mode=kind.mode,
        plant=task.plant, services_cfg=sc, run_id=task.key,
        command_line=("hrsg", "fleet", "task", task.folder, kind.text))
    cfg = with_model_options(cfg, path=task.model, fit_hours=task.fit_hours)
    cfg, _ = prepare(cfg, sl.opened, model=False)
    return cfg


def resolve_model(task: TaskSpec, cfg: Any, sl: Slice) -> Any:
    """Step 2: the task's RunModel (module docstring), through its JSON form."""
    from services.stages.model import ModelOptions, RunModel, model_of_window

    w = read_model_window(task, cfg, sl)
    rm = model_of_window(cfg, ModelOptions.from_run(cfg), w)
    return RunModel.from_prepared(rm.to_prepared())


# ---------------------------------------------------------------------------------------
# 3. The runs; 4. record, analyse, report


@dataclass
class LeakLog:
    """The leak stream's columns over the period (for the findings)."""

    t_ns: list[int] = field(default_factory=list)
    state: list[str] = field(default_factory=list)
    cause: list[str] = field(default_factory=list)
    leak_kg_s: list[float] = field(default_factory=list)
    meter_offset_kg_s: list[float] = field(default_factory=list)

    def add(self, m: LeakStatus) -> None:
        self.t_ns.append(m.t_ns)
        self.state.append(m.state)
        self.cause.append(m.cause)
        self.leak_kg_s.append(m.leak_kg_s)
        mo = m.meter_offset_kg_s
        self.meter_offset_kg_s.append(math.nan if mo is None else mo)

    def findings(self) -> LeakFindings:
        return leak_findings(np.array(self.t_ns, dtype=np.int64), self.state, self.cause,
                             np.array(self.leak_kg_s, dtype=np.float64),
                             np.array(self.meter_offset_kg_s, dtype=np.float64))


def record_run(task: TaskSpec, cfg: Any, sl: Slice, path: Path, truth: Any) -> Any:
    """One run's streams of the period into ``path`` (MCAP, the recorder's format);
    returns ``(RunOutcome, LeakLog | None)``."""
    from services.fleet.lockstep import run_lockstep
    from services.runtime import registry
    from services.runtime.config import to_dict
    from services.stages.model import RunModel
    from services.stages.recorder import run_metadata
    from services.storage.mcap_store import Recording, RecordingHeader

    attachments = [("config.json", "application/json",
                    json.dumps(to_dict(cfg), indent=2, sort_keys=True).encode())]
    if cfg.tagmap_text:
        attachments.append(("tags.toml", "application/toml", cfg.tagmap_text.encode()))
    meta = run_metadata(cfg)
    meta["fleet_task"] = task.key
    meta["period"] = f"{iso(task.start_ns)}/{iso(task.end_ns)}"
    o = cfg.record
    rec = Recording(str(path), RecordingHeader(meta, tuple(attachments), 0),
                    chunk_size_bytes=o.chunk_size_bytes, compression=o.compression,
                    manifest=o.manifest, run_id=cfg.run_id)
    log = LeakLog() if "leakage" in cfg.services else None
    prepared = registry.precompute(cfg, RunModel.from_prepared(cfg.model))
    try:
        outcome = run_lockstep(cfg, sl.samples(), start_ns=task.start_ns, write=rec.write,
                               on_leak=None if log is None else log.add, truth=truth,
                               prepared=prepared)
    finally:
        rec.close()
    return outcome, log


def analyse_run(path: Path, label: str, truth_table: Any) -> Any:
    """``hrsg analyze RUN.mcap``'s analysis (with the truth when the files have one)."""
    from pipeline.report.analysis import analyze
    from services.storage import runlog

    return analyze(runlog.read_run(str(path)), truth=truth_table, label=label)


PLOTLY_ASSET = "plotly.min.js"  # DIR/assets/: one bundle for every task report


def _plotly_src(task_dir: Path, root: Path) -> str:
    asset = root / "assets" / PLOTLY_ASSET
    if not asset.exists():
        from pipeline.report.html import plotly_bundle

        asset.parent.mkdir(parents=True, exist_ok=True)
        tmp = asset.with_name(f"{asset.name}.{os.getpid()}.tmp")
        tmp.write_text(plotly_bundle(), encoding="utf-8")
        tmp.replace(asset)
    return os.path.relpath(asset, task_dir)


def write_reports(task_dir: Path, root: Path, analyses: dict[str, Any]) -> list[str]:
    """``report.html`` (the shadow run, else the first) and ``compare.html`` (twin baseline
    vs proposed) in the task folder; the plotly bundle shared under ``DIR/assets``."""
    from pipeline.report.html import render_report

    src = _plotly_src(task_dir, root)
    out = []
    first = analyses.get("shadow") or next(iter(analyses.values()))
    (task_dir / "report.html").write_text(render_report([first], plotly_js=src),
                                          encoding="utf-8")
    out.append("report.html")
    b, p = analyses.get("twin_baseline"), analyses.get("twin_proposed")
    if b is not None and p is not None:
        (task_dir / "compare.html").write_text(render_report([b, p], plotly_js=src),
                                               encoding="utf-8")
        out.append("compare.html")
    return out


# ---------------------------------------------------------------------------------------
# 5. The task


RESULT = "result.json"


def result_path(root: Path, task: TaskSpec) -> Path:
    return root / "tasks" / task.folder / RESULT


def run_task(task: TaskSpec, root: str) -> dict[str, Any]:
    """Run one task into ``ROOT/tasks/<unit>/<start>/`` (module docstring); returns the
    result (also written to ``result.json``). Bad input (a corrupt file, a bad tag map, a
    bad model) gives a failed result with its one-line error; anything else raises (the
    engine retries it)."""
    t0 = time.perf_counter()
    c0 = time.process_time()
    wall0 = time.time()  # for the engine's dispatch gaps (benchmarks/fleet.py), not the row
    base = Path(root)
    task_dir = base / "tasks" / task.folder
    task_dir.mkdir(parents=True, exist_ok=True)
    kinds = [parse_run(r) for r in task.runs]
    labels = [k.label for k in kinds]
    timings: dict[str, float] = {}
    try:
        sl = read_slice(task)
        timings["read_s"] = time.perf_counter() - t0
        if not any(t >= task.start_ns for t in sl.t_ns):
            raise InputError(f"no tick between {iso(task.start_ns)} and {iso(task.end_ns)}",
                             file=task.files[0])
        t1 = time.perf_counter()
        cfgs = [run_config(task, k, sl, task_dir / f"{k.label}.mcap") for k in kinds]
        rm = resolve_model(task, cfgs[0], sl)
        (task_dir / "model.toml").write_text(rm.toml, encoding="utf-8")
        cfgs = [replace(c, model=rm.to_prepared()) for c in cfgs]
        truth, table = twin_truth(task, cfgs[0]), truth_table(task)
        timings["model_s"] = time.perf_counter() - t1
        results: list[RunResult] = []
        analyses: dict[str, Any] = {}
        services: dict[str, Any] = {}
        lock_cpu = 0.0
        for kind, cfg in zip(kinds, cfgs, strict=True):
            t2 = time.perf_counter()
            path = Path(cfg.record.out)
            outcome, log = record_run(task, cfg, sl, path, truth)
            timings[f"{kind.label}_run_s"] = time.perf_counter() - t2
            lock_cpu += outcome.cpu_s
            t3 = time.perf_counter()
            a = analyse_run(path, kind.label, table)
            timings[f"{kind.label}_analyse_s"] = time.perf_counter() - t3
            analyses[kind.label] = a
            held = {n: dict(s.held) for n, s in outcome.services.items()}
            ticks = {n: s.ticks for n, s in outcome.services.items()}
            services[kind.label] = {n: {"ticks": s.ticks, "held": dict(s.held),
                                        "role": s.role}
                                    for n, s in outcome.services.items()}
            results.append(RunResult(kind.label, outcome.ticks, a.kpis,
                                     sum(held.get("gains", {}).values()),
                                     sum(held.get("controller", {}).values()),
                                     None if log is None else log.findings(),
                                     held=held, service_ticks=ticks))
        reports: list[str] = []
        if task.reports:
            t4 = time.perf_counter()
            reports = write_reports(task_dir, base, analyses)
            timings["report_s"] = time.perf_counter() - t4
        row = task_row(labels, task.unit, task.start_ns, task.end_ns, task.key, results)
        out: dict[str, Any] = {"row": row, "reports": reports, "model": rm.describe(),
                               "model_warnings": list(rm.warnings), "services": services,
                               "period_s": cfgs[0].period_s, "ticks_replayed": sl.ticks,
                               "overlap_dropped": sl.dropped_overlap,
                               "lockstep_cpu_s": lock_cpu}
    except HrsgError as exc:
        out = {"row": failed_row(labels, task.unit, task.start_ns, task.end_ns, task.key,
                                 str(exc)), "reports": []}
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        out = {"row": failed_row(labels, task.unit, task.start_ns, task.end_ns, task.key,
                                 f"{exc.filename}: {exc.strerror or exc}"), "reports": []}
    timings["task_s"] = time.perf_counter() - t0
    timings["cpu_s"] = time.process_time() - c0
    out["timings"] = timings
    out["key"] = task.key
    out["folder"] = task.folder
    out["pid"] = os.getpid()
    out["wall_start"] = wall0
    out["wall_end"] = time.time()
    p = task_dir / RESULT
    tmp = p.with_name(p.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(out, sort_keys=True, allow_nan=False, default=_json_default)
                   + "\n", encoding="utf-8")
    tmp.replace(p)
    return out


def _json_default(x: Any) -> Any:
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x) if math.isfinite(float(x)) else None
    raise TypeError(f"not JSON-able: {type(x).__name__}")
