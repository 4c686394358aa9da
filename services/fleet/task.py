"""One fleet task in-process: a unit-period through the pipeline's cores, without Zenoh.

What :func:`run_task` does for a :class:`pipeline.fleet.tasks.TaskSpec`:

1. **Slice.** The task's files through the replay's own tick sources
   (:func:`services.sources.open_source`), each file read on its own and their ticks
   concatenated in time order (a tick at or before the last one taken is dropped: files
   that overlap), from ``warm_start`` (the period start less the warm-up) to the last tick
   before the period end. Each tick becomes the PlantSample the replay would publish.
2. **Model.** As ``hrsg replay --start WARM_START [--model UNIT_MODEL]`` resolves it
   (:mod:`services.model_setup`): identified from the first ``fit_hours`` of the slice
   (:func:`~services.model_setup.identify_window`), or the unit model with its valve's lag
   and noise measured there; then through its JSON form, as the services receive it.
3. **Runs.** Each run entry (``shadow``, ``twin:proposed``, ...) drives the cores in the
   services' lock-step, per tick: (twin: ``TwinCore`` plant, from the command of the
   previous tick) -> estimator (:func:`pipeline.estimator.step`) -> leak detector
   (:func:`pipeline.leakage.step`, with the estimate of the tick) -> gains
   (``GainsCore``, with its leak source) -> controller (``ControllerCore``). Every option
   comes from the services' own option classes on the same ``RunConfig`` as
   ``hrsg replay`` builds, so the streams equal the services' (tested against a real
   ``hrsg replay`` run on a slice). Messages before the period start are the warm-up's:
   computed, not written.
4. **Record and analyse.** Each run's streams go to ``RUN.mcap`` (the recorder's format:
   ``hrsg.run`` metadata, JSON Schemas, manifest), then ``hrsg analyze``'s analysis on it
   gives the KPIs; the task's ``report.html`` (and ``compare.html`` for the two twins).
5. **Result.** ``result.json`` (written last, atomically: its presence marks the task done)
   holds the dataset row and the timings.

The streams of one run are never held in memory: each message is encoded and written as it
is made; only the leak stream's few columns are kept for the findings.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import estimator as est
from pipeline import leakage
from pipeline.errors import HrsgError, InputError
from pipeline.fleet.rows import LeakFindings, RunResult, failed_row, leak_findings, task_row
from pipeline.fleet.spec import RunKind, parse_run
from pipeline.fleet.tasks import TaskSpec, iso
from pipeline.messages import Event, PlantSample, Severity, encode
from pipeline.signals import QUALITIES
from services import keys

NS = 1_000_000_000
BATCH_TICKS = 4096  # the replay's and the identification window's batch size [ticks]
_QNAMES = np.array(QUALITIES, dtype=object)


# ---------------------------------------------------------------------------------------
# 1. The slice


@dataclass
class Batch:
    """Ticks of one reader batch, as the replay turns them into Python lists."""

    signals: tuple[str, ...]
    t_ns: list[int]
    values: list[list[float | None]]
    qnames: list[list[str]]


@dataclass
class Slice:
    """The ticks a task replays, and the identification window's arrays."""

    batches: list[Batch]  # ticks warm_start <= t < end, in order
    window: Any  # services.model_setup.Window: first fit_hours from warm_start
    origin: str  # the first file (the model's origin, the recording's input)
    tagmap_text: str | None  # its tag map
    tagmap_path: str | None
    truth: Any  # services.plant.LeakTruth of the files, or None
    truth_table: Any  # pandas.DataFrame (t_ns, leak_kg_s), or None
    dropped_overlap: int = 0  # ticks of a later file at or before the last tick taken
    rows_read: int = 0  # historian rows read (the files' accounting)
    rows_used: int = 0

    @property
    def ticks(self) -> int:
        return sum(len(b.t_ns) for b in self.batches)

    def samples(self) -> Iterator[PlantSample]:
        """The replay's PlantSamples: ``seq`` from 0 at the slice's first tick."""
        seq = 0
        for b in self.batches:
            sig = b.signals
            for t, v, q in zip(b.t_ns, b.values, b.qnames, strict=True):
                yield PlantSample(t_ns=t, seq=seq, values=dict(zip(sig, v, strict=True)),
                                  quality=dict(zip(sig, q, strict=True)))  # type: ignore[arg-type]
                seq += 1


def _truth_path(file: str) -> Path | None:
    p = Path(file)
    for cand in (p.with_name(p.name + ".truth.csv"), p.with_suffix(".truth.csv")):
        if cand.is_file():
            return cand
    return None


def read_slice(task: TaskSpec) -> Slice:
    """Step 1 of the module docstring. InputError (file, line, tag) for an unreadable file."""
    from services.model_setup import Window
    from services.plant import LeakTruth
    from services.sources import open_source

    lo, hi_play = task.warm_start_ns, task.end_ns - 1
    fit_hi = lo + round(task.fit_hours * 3600 * NS)
    hi_read = max(hi_play, fit_hi)
    batches: list[Batch] = []
    w_sig: tuple[str, ...] = ()
    w_t: list[np.ndarray] = []
    w_v: list[np.ndarray] = []
    w_q: list[np.ndarray] = []
    deadbands: dict[str, float] = {}
    last_t: int | None = None
    dropped = read = used = 0
    tm_text = tm_path = None
    for i, f in enumerate(task.files):
        opened = open_source(f, task.tags, task.unit)
        if i == 0 and opened.tagmap is not None:
            tm_text, tm_path = opened.tagmap.text, opened.tagmap.path
            deadbands = {s: float(m.deadband) for s, m in opened.tagmap.signals.items()
                         if m.deadband is not None}
        src = opened.open()
        try:
            for b in src.iter_batches(max_ticks=BATCH_TICKS):
                t = b.t_ns
                if not len(t):
                    continue
                keep = (t >= lo) & (t <= hi_read)
                if last_t is not None:
                    over = keep & (t <= last_t)
                    dropped += int(over.sum())
                    keep &= t > last_t
                if keep.any():
                    idx = np.flatnonzero(keep)
                    tt, vv, qq = t[idx], b.values[idx], b.quality[idx]
                    last_t = int(tt[-1])
                    win = tt <= fit_hi
                    if win.any():
                        if not w_sig:
                            w_sig = tuple(b.signals)
                        vw, qw = _aligned(tuple(b.signals), vv[win], qq[win], w_sig)
                        w_t.append(tt[win])
                        w_v.append(vw)
                        w_q.append(qw)
                    play = tt <= hi_play
                    if play.any():
                        v = vv[play]
                        nan = np.isnan(v)
                        vals = (np.where(nan, None, v).tolist()  # type: ignore[call-overload]
                                if nan.any() else v.tolist())
                        batches.append(Batch(tuple(b.signals), tt[play].tolist(), vals,
                                             _QNAMES[qq[play]].tolist()))
                if int(t[-1]) > hi_read:
                    break
            acc = getattr(src, "accounting", None)
            if acc is not None:
                read += int(getattr(acc, "rows_read", 0))
                used += int(getattr(acc, "rows_used", 0))
        finally:
            close = getattr(src, "close", None)
            if close is not None:
                close()
            opened.close()
    if w_t:
        window = Window(w_sig, np.concatenate(w_t), np.concatenate(w_v), np.concatenate(w_q),
                        deadbands)
    else:
        window = Window((), np.zeros(0, np.int64), np.zeros((0, 0)), np.zeros((0, 0), np.int8),
                        deadbands)
    truths = [p for p in (_truth_path(f) for f in task.files) if p is not None]
    truth = table = None
    if truths:
        import pandas as pd

        parts = [LeakTruth.read(p) for p in truths]
        t_all = np.concatenate([p.t_ns for p in parts])
        f_all = np.concatenate([p.leak_kg_s for p in parts])
        t_u, first = np.unique(t_all, return_index=True)
        truth = LeakTruth(t_u, f_all[first])
        table = pd.DataFrame({"t_ns": t_u, "leak_kg_s": f_all[first]})
    return Slice(batches, window, task.files[0], tm_text, tm_path, truth, table, dropped,
                 read, used)


def _aligned(signals: tuple[str, ...], values: np.ndarray, quality: np.ndarray,
             want: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    if signals == want:
        return values, quality
    col = {s: i for i, s in enumerate(signals)}
    v = np.full((len(values), len(want)), np.nan)
    q = np.full((len(values), len(want)), QUALITIES.index("bad"), dtype=np.int8)
    for j, s in enumerate(want):
        if s in col:
            v[:, j] = values[:, col[s]]
            q[:, j] = quality[:, col[s]]
    return v, q


# ---------------------------------------------------------------------------------------
# 2. The model


def prepare_model(task: TaskSpec, sl: Slice) -> Any:
    """Step 2: the RunModel, as ``hrsg replay --start`` resolves it, through its JSON form
    (as the services get it)."""
    from services.model_setup import (
        ModelOptions,
        RunModel,
        from_model_file,
        identify_window,
        prior_model,
    )

    opts = ModelOptions(path=task.model, fit_hours=task.fit_hours)
    model = None
    if task.model is not None:
        from pipeline.identify.modelfile import load_model

        try:
            model = load_model(task.model)
        except FileNotFoundError:
            raise InputError("model file not found", file=task.model) from None
    w = sl.window
    if not len(w.t_ns):
        if model is not None:
            rm = from_model_file(str(task.model), opts)
        else:
            rm = replace(prior_model(opts), warnings=(
                "no ticks in the identification window: paper default parameters",),
                origin=sl.origin)
    else:
        rm = identify_window(w.signals, w.t_ns, w.values, w.quality, opts, origin=sl.origin,
                             deadbands=w.deadbands, model=model, model_origin=task.model)
    return RunModel.from_table(rm.to_table())


# ---------------------------------------------------------------------------------------
# 3. The runs


class EventLog:
    """A service's events as its ``publish_event`` and ``reject`` make them (own seq)."""

    def __init__(self, source: str, emit: Callable[[str, Any], None], seq: int = 0) -> None:
        self.source = source
        self.emit = emit
        self.seq = seq
        self.dropped = 0

    def publish(self, kind: str, text: str, t_ns: int, severity: Severity = "info",
                data: dict[str, Any] | None = None) -> None:
        self.emit("event", Event(t_ns=t_ns, source=self.source, kind=kind, severity=severity,
                                 text=text, seq=self.seq, data=data or {}))
        self.seq += 1

    def reject(self, key: str, reason: str, t_ns: int) -> None:
        from services.runtime import REJECT_EVENTS_IN_FULL, REJECTED_KIND, worth_reporting

        self.dropped += 1
        n = self.dropped
        if worth_reporting(n, REJECT_EVENTS_IN_FULL, 1000):
            self.publish(REJECTED_KIND, f"{self.source}: rejected message on {key}: {reason}"
                         + ("" if n <= REJECT_EVENTS_IN_FULL else f" ({n} rejected so far)"),
                         t_ns, "warning", {"key": key, "reason": reason, "rejected": n})


@dataclass
class RunTally:
    """What a run counted over the period (the warm-up excluded)."""

    ticks: int = 0
    gains_frozen: int = 0
    control_frozen: int = 0
    leak_t: list[int] = field(default_factory=list)
    leak_state: list[str] = field(default_factory=list)
    leak_cause: list[str] = field(default_factory=list)
    leak_f: list[float] = field(default_factory=list)
    leak_mo: list[float] = field(default_factory=list)
    has_leak: bool = False
    cpu_s: float = 0.0  # thread CPU time of the lock-step [s]

    def findings(self) -> LeakFindings | None:
        if not self.has_leak:
            return None
        return leak_findings(np.array(self.leak_t, dtype=np.int64), self.leak_state,
                             self.leak_cause, np.array(self.leak_f, dtype=np.float64),
                             np.array(self.leak_mo, dtype=np.float64))


def run_config(task: TaskSpec, kind: RunKind, sl: Slice, out: str | None = None) -> Any:
    """The RunConfig ``hrsg replay FILE --start --end --afap [--mode twin] --controller C
    [--plant P] [--pinn-model M] --record OUT`` builds, with the run's services."""
    from services import registry
    from services.config import RecordOptions, ReplayOptions, RunConfig

    sc: dict[str, dict[str, Any]] = {}
    if task.pinn_model is not None:
        sc["gains"] = {"checkpoint": str(Path(task.pinn_model).resolve())}
    cfg = RunConfig(
        unit=task.unit,
        replay=ReplayOptions(file=sl.origin, tags=task.tags, afap=True,
                             start=iso(task.warm_start_ns), end=iso(task.end_ns - NS),
                             raw=False, progress=False),
        record=RecordOptions(out=out or "run.mcap"), controller=kind.controller,
        mode=kind.mode, plant=task.plant, services_cfg=sc, run_id=task.key,
        command_line=("hrsg", "fleet", "task", task.folder, kind.text),
        tagmap_text=sl.tagmap_text, tagmap_path=sl.tagmap_path)
    return replace(cfg, services=registry.selected(cfg))


def run_streams(task: TaskSpec, kind: RunKind, sl: Slice, rm: Any,
                emit: Callable[[str, Any], None]) -> RunTally:
    """Step 3 for one run: ``emit(stream, message)`` for every message of the slice, in the
    order the services make them per tick (warm-up included: the caller drops it)."""
    from services.controller import ControllerCore, ControllerServiceOptions, run_mode, wait_streams
    from services.estimator import EstimatorOptions, EventLimiter
    from services.gains import GainsCore, GainsOptions
    from services.leakage import LeakageOptions
    from services.plant import TwinCore, load_plant
    from services.stream import leak_of, resolve_leak_source

    cfg = run_config(task, kind, sl)
    names = cfg.services
    unit = task.unit
    twin = None
    if "plant" in names:
        twin = TwinCore(load_plant(cfg.plant), sl.truth)
    # estimator (services/estimator.py): model.ready is its event 0 on the first tick
    has_est = "estimator" in names
    eopts = EstimatorOptions.from_run(cfg)
    ecfg = rm.estimator_config(eopts.filter)
    es = est.init(ecfg)
    limiter = EventLimiter(eopts.reject_summary_s, eopts.inflate_event_min_s)
    ev_est = EventLog("estimator", emit, seq=1)
    # leak detector (services/leakage.py): leak.setup is its event 0 on the first tick
    has_leak = "leakage" in names
    lopts = LeakageOptions.from_run(cfg)
    leak_joins_estimate = lopts.use_estimate and has_est
    lcfg = rm.leak_config(lopts.detector)
    ls = leakage.init(lcfg)
    ev_leak = EventLog("leakage", emit, seq=1)
    # gains (services/gains.py)
    gains = g_src = None
    ev_gains = EventLog("gains", emit)
    if "gains" in names:
        gopts = GainsOptions.from_run(cfg)
        g_src = resolve_leak_source(cfg, gopts.leak_source)
        gains = GainsCore(gopts.checkpoint, gopts.pinn)
    # controller (services/controller.py)
    copts = ControllerServiceOptions.from_run(cfg)
    c_src = resolve_leak_source(cfg, copts.leak_source)
    c_streams = wait_streams(cfg, cfg.controller, copts.leak_source, copts.wait_for)
    ctrl = ControllerCore(copts.law, run_mode(cfg, copts))
    ev_ctrl = EventLog("controller", emit)
    proposed = cfg.controller == "proposed"

    tally = RunTally(has_leak=has_leak)
    start = task.start_ns
    sample_key = keys.sample(unit)
    u_prev: float | None = None
    seq_e = seq_l = seq_g = 0
    clock = time.thread_time
    c0 = clock()
    last_t: int | None = None
    for k, d in enumerate(sl.samples()):
        t = d.t_ns
        if k == 0:  # the services' start-up events, on the first tick (their event 0)
            _announce(rm, lcfg, ls, has_est, has_leak, leak_joins_estimate, t, emit)
        if twin is not None:
            emit("disturbance", d)
            if k == 0:
                s = twin.first(d)
            else:
                assert u_prev is not None
                s = twin.step(d, u_prev)
        else:
            s = d
        emit("sample", s)
        in_period = t >= start
        if in_period:
            tally.ticks += 1
        last_t = t
        got: dict[str, Any] = {"estimate": None, "leak": None, "gains": None}
        if has_est:
            was_started = es.started
            try:
                es, eo = est.step(ecfg, es, t, s.values, s.quality)
            except (InputError, ValueError, ArithmeticError) as exc:
                ev_est.reject(sample_key, f"estimator: {exc}", t)
            else:
                em = eo.message(seq_e)
                seq_e += 1
                emit("estimate", em)
                got["estimate"] = em
                if eo.reinitialised and was_started:
                    ev_est.publish("estimate.reinitialised", "estimator: restarted from the "
                                   "measurements (a long gap or a non-finite result)", t,
                                   "warning", {"x1": eo.x1, "x2": eo.x2})
                for kind_, sev, text, data in limiter.tick(eo):
                    ev_est.publish(kind_, text, t, sev, data)
        if has_leak:
            e = got["estimate"] if leak_joins_estimate else None
            f = None if e is None else e.leak_kg_s
            var = None if e is None else e.var.get("leak_kg_s")
            try:
                ls, lo = leakage.step(lcfg, ls, t, s.values, s.quality, f, var)
            except (InputError, ValueError, ArithmeticError) as exc:
                ev_leak.reject(sample_key, f"leakage: {exc}", t)
            else:
                lm = lo.message(seq_l)
                seq_l += 1
                emit("leak", lm)
                got["leak"] = lm
                for ev in lo.events:
                    ev_leak.publish(ev.kind, ev.text, ev.t_ns, ev.severity, dict(ev.data))
                if in_period:
                    tally.leak_t.append(t)
                    tally.leak_state.append(lm.state)
                    tally.leak_cause.append(lm.cause)
                    tally.leak_f.append(lm.leak_kg_s)
                    mo = lm.meter_offset_kg_s
                    tally.leak_mo.append(math.nan if mo is None else mo)
        if gains is not None:
            go = gains.step(s, leak_of(str(g_src), got))
            gm = go.message(seq_g)
            seq_g += 1
            emit("gains", gm)
            got["gains"] = gm
            if in_period and gm.frozen:
                tally.gains_frozen += 1
            for gev in go.events:
                ev_gains.publish(gev.kind, gev.text, go.t_ns, gev.severity, dict(gev.data))
        joined = {st: got[st] for st in c_streams}
        leak = leak_of(c_src, joined) if proposed else None
        co = ctrl.step(s, joined.get("gains"), leak)
        cm = co.message(k)  # one command per tick: its seq is the tick's
        emit("command", cm)
        if in_period and co.frozen:
            tally.control_frozen += 1
        for cev in co.events:
            ev_ctrl.publish(cev.kind, cev.text, co.t_ns, cev.severity, dict(cev.data))
        if not math.isfinite(cm.u_kg_s) and twin is not None:
            raise InputError(f"controller command u_kg_s {cm.u_kg_s} at t_ns {t} is not "
                             "finite: the twin cannot go on")
        u_prev = cm.u_kg_s
    if last_t is not None and has_est:
        for kind_, sev, text, data in limiter.flush(last_t):
            ev_est.publish(kind_, text, last_t, sev, data)
    tally.cpu_s = clock() - c0
    return tally


def _announce(rm: Any, lcfg: Any, ls: Any, has_est: bool, has_leak: bool,
              uses_estimate: bool, t_ns: int, emit: Callable[[str, Any], None]) -> None:
    """``model.ready`` (estimator) and ``leak.setup`` (leak detector) as the services
    publish them on their first tick (services/estimator.py, services/leakage.py)."""
    if has_est:
        sev: Severity = "warning" if rm.source == "prior" else "info"
        EventLog("estimator", emit).publish("model.ready", rm.describe(), t_ns, sev,
                                            rm.summary())
    if not has_leak:
        return
    c, vf = lcfg, rm.valve_fit
    text = (f"leak detector: CUSUM threshold {ls.h:.3f} kg/s, drift {ls.nu:.3f} kg/s, "
            f"residual sigma {c.sigma_kg_s:.3f} (long-run {c.sigma_lr:.3f}) kg/s")
    if vf is not None and rm.judges_standing_flow:
        text += f"; flow at a shut valve {vf.zero_flow_kg_s:.3f} kg/s is judged as a leak"
    elif vf is not None and rm.standing_flow_is_fault:
        text += (f"; flow at a shut valve {vf.zero_flow_kg_s:.3f} kg/s is an extrapolation "
                 f"(demand {vf.demand_min:.3g}-{vf.demand_max:.3g}), not judged")
    EventLog("leakage", emit).publish("leak.setup", text, t_ns, "info", {
        "threshold_kg_s": ls.h, "drift_kg_s": ls.nu, "sigma_kg_s": c.sigma_kg_s,
        "sigma_lr_kg_s": c.sigma_lr, "period_s": c.period_s,
        "min_leak_kg_s": c.min_leak_kg_s, "false_alarms_per_day": c.false_alarms_per_day,
        "valve_lag_s": c.valve_lag_s, "valve_demand": list(c.valve.demand),
        "valve_flow": list(c.valve.flow),
        "standing_flow_kg_s": None if vf is None else vf.zero_flow_kg_s,
        "standing_flow_is_fault": rm.standing_flow_is_fault,
        "judges_standing_flow": rm.judges_standing_flow,
        "uses_estimate": uses_estimate, "model_sha256": rm.sha256})


# ---------------------------------------------------------------------------------------
# 4. Record, analyse, report; 5. the result


def record_run(task: TaskSpec, kind: RunKind, sl: Slice, rm: Any, path: Path) -> RunTally:
    """One run's streams of the period into ``path`` (MCAP, the recorder's format)."""
    from services.config import to_dict
    from services.mcap_store import Recording, RecordingHeader
    from services.recorder import run_metadata

    cfg = run_config(task, kind, sl, str(path))
    attachments = [("config.json", "application/json",
                    json.dumps(to_dict(cfg), indent=2, sort_keys=True).encode()),
                   ("model.toml", "application/toml", rm.toml.encode())]
    if sl.tagmap_text:
        attachments.append(("tags.toml", "application/toml", sl.tagmap_text.encode()))
    meta = run_metadata(cfg)
    meta["fleet_task"] = task.key
    meta["period"] = f"{iso(task.start_ns)}/{iso(task.end_ns)}"
    rec = Recording(str(path), RecordingHeader(meta, tuple(attachments), 0), manifest=True,
                    run_id=task.key)
    topics = {s: f"hrsg/{task.unit}/{s}" for s in
              ("sample", "disturbance", "estimate", "leak", "gains", "command", "event")}
    start = task.start_ns
    write = rec.write

    def emit(stream: str, msg: Any) -> None:
        t = msg.t_ns
        if t >= start:
            write(topics[stream], encode(msg), t)

    try:
        return run_streams(task, kind, sl, rm, emit)
    finally:
        rec.close()


def analyse_run(path: Path, label: str, truth_table: Any) -> Any:
    """``hrsg analyze RUN.mcap``'s analysis (with the truth when the files have one)."""
    from pipeline.report.analysis import analyze
    from services import runlog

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
        if not sl.batches or not any(t >= task.start_ns for b in sl.batches for t in b.t_ns):
            raise InputError(f"no tick between {iso(task.start_ns)} and {iso(task.end_ns)}",
                             file=task.files[0])
        t1 = time.perf_counter()
        rm = prepare_model(task, sl)
        timings["model_s"] = time.perf_counter() - t1
        results: list[RunResult] = []
        analyses: dict[str, Any] = {}
        lock_cpu = 0.0
        for kind in kinds:
            t2 = time.perf_counter()
            path = task_dir / f"{kind.label}.mcap"
            tally = record_run(task, kind, sl, rm, path)
            timings[f"{kind.label}_run_s"] = time.perf_counter() - t2
            lock_cpu += tally.cpu_s
            t3 = time.perf_counter()
            a = analyse_run(path, kind.label, sl.truth_table)
            timings[f"{kind.label}_analyse_s"] = time.perf_counter() - t3
            analyses[kind.label] = a
            results.append(RunResult(kind.label, tally.ticks, a.kpis, tally.gains_frozen,
                                     tally.control_frozen, tally.findings()))
        reports: list[str] = []
        if task.reports:
            t4 = time.perf_counter()
            reports = write_reports(task_dir, base, analyses)
            timings["report_s"] = time.perf_counter() - t4
        row = task_row(labels, task.unit, task.start_ns, task.end_ns, task.key, results)
        out: dict[str, Any] = {"row": row, "reports": reports, "model": rm.describe(),
                               "ticks_replayed": sl.ticks, "overlap_dropped": sl.dropped_overlap,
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
