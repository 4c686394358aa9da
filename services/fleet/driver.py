"""``hrsg fleet run``: index the files, plan the tasks, run what is not done, write the dataset.

1. **Index** every unit's files (:mod:`services.fleet.index`, on the engine, cached in
   ``DIR/index.json``); an unreadable file becomes a failed row (unit, no period) with its
   one-line error, and the unit's other files go on.
2. **Plan** the unit-periods (:func:`pipeline.fleet.tasks.unit_tasks`) and key each by the
   hash of its inputs, configuration and software (:func:`pipeline.fleet.tasks.task_key`).
3. **Skip** a task whose ``result.json`` carries its key and status ``ok``; run the others
   on the engine (a failed one is tried again on every run), with a progress bar and ETA.
4. **Dataset**: every planned task's row (and the failed index rows), sorted, to
   ``DIR/fleet.parquet`` (written to a temporary file, then renamed); ``DIR/fleet-run.json``
   holds the run's counts and timings. Then one summary line per unit.

Killing the driver loses only the tasks in flight: a rerun skips what was done.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pipeline.errors import HrsgError
from pipeline.fleet.rows import failed_row, sort_rows
from pipeline.fleet.spec import FleetSpec, run_labels
from pipeline.fleet.tasks import FileInfo, TaskSpec, iso, task_key, unit_tasks
from services.fleet.dataset import write_dataset
from services.fleet.engines import Call, Engine, Outcome
from services.fleet.index import load_index, save_index, sha256_of, still_valid
from services.fleet.task import RESULT

DATASET = "fleet.parquet"
RUN_LOG = "fleet-run.json"
TASK_FN = "services.fleet.task:run_task"
INDEX_FN = "services.fleet.index:index_file"


def software_id() -> str:
    """``hrsg VERSION`` and a digest of the project's source (pipeline, services, the
    shipped PINN): a change of code is a change of every task."""
    import pipeline

    root = Path(pipeline.__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in ("pipeline", "services"):
        for p in sorted((root / pkg).rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    ck = root / "recordings" / "models" / "pinn-small.pt"
    if ck.is_file():
        h.update(ck.read_bytes())
    return f"hrsg {pipeline.__version__} {h.hexdigest()[:16]}"


@dataclass
class FleetOutcome:
    """What a fleet run did."""

    rows: list[dict[str, Any]]  # the dataset's rows
    planned: int = 0  # tasks planned
    skipped: int = 0  # done before (same key, ok)
    ran: int = 0  # run now
    failed: int = 0  # failed (tasks and unreadable files)
    index_s: float = 0.0  # file index phase [s]
    run_s: float = 0.0  # task phase, first submitted to last done [s]
    run_wall0: float = 0.0  # wall clock when the task phase began [s since 1970]
    workers: int = 1
    task_s: list[float] = field(default_factory=list)  # each task's own time [s]
    task_wall_s: list[float] = field(default_factory=list)  # submitted to done [s]
    summary: list[str] = field(default_factory=list)  # one line per unit


class Progress:
    """A bar with ETA on a terminal (rich), else one line every ``every_s``."""

    def __init__(self, total: int, quiet: bool, every_s: float = 10.0) -> None:
        self.total = total
        self.done = 0
        self.skipped = 0
        self.failed = 0
        self.quiet = quiet
        self.every_s = every_s
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._bar: Any = None
        self._id: Any = None
        if not quiet and sys.stderr.isatty() and total:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(TextColumn("fleet"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("{task.fields[note]}"), TimeElapsedColumn(),
                                     TextColumn("ETA"), TimeRemainingColumn(),
                                     transient=False)
            self._bar.start()
            self._id = self._bar.add_task("fleet", total=total, note="")

    def eta_s(self) -> float | None:
        ran = self.done - self.skipped
        left = self.total - self.done
        if ran <= 0:
            return None
        return (time.perf_counter() - self.t0) / ran * left

    def step(self, what: str, skipped: bool = False, failed: bool = False) -> None:
        self.done += 1
        self.skipped += skipped
        self.failed += failed
        note = f"{self.skipped} skipped, {self.failed} failed"
        if self._bar is not None:
            self._bar.update(self._id, advance=1, note=note)
            return
        now = time.perf_counter()
        if self.quiet or (now - self._last < self.every_s and self.done < self.total):
            return
        self._last = now
        eta = self.eta_s()
        print(f"fleet: {self.done}/{self.total} tasks ({note})"
              + ("" if eta is None else f", ETA {_dur(eta)}") + f"; last {what}",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _dur(s: float) -> str:
    s = max(0.0, s)
    if s >= 3600:
        return f"{int(s // 3600)}h{int(s % 3600 // 60):02d}m"
    if s >= 60:
        return f"{int(s // 60)}m{int(s % 60):02d}s"
    return f"{s:.0f}s"


def index_files(spec: FleetSpec, root: Path, engine: Engine,
                say: Callable[[str], None]) -> dict[str, FileInfo]:
    """Step 1: the index, cached files kept, new or changed ones read on the engine."""
    cached = load_index(root)
    want: dict[str, tuple[str | None, str]] = {}
    for u in spec.units:
        for f in u.files:
            want.setdefault(f, (u.tags, u.name))
    out = {f: cached[f] for f in want if f in cached and still_valid(cached[f])}
    todo = [Call(f, INDEX_FN, (f, tags, unit)) for f, (tags, unit) in want.items()
            if f not in out]
    if todo:
        say(f"fleet: indexing {len(todo)} file(s) on {engine.name} ({engine.workers} "
            f"worker(s)); {len(out)} cached")

        def done(c: Call, o: Outcome) -> None:
            if o.ok:
                out[c.id] = o.value
            else:
                st = Path(c.id).stat()
                out[c.id] = FileInfo(c.id, "", st.st_size, st.st_mtime_ns, None, None, 0,
                                     f"{c.id}: {o.error}")

        engine.run(todo, done)
        save_index(root, {**cached, **out})
    return out


def plan(spec: FleetSpec, index: dict[str, FileInfo], software: str
         ) -> tuple[list[TaskSpec], list[dict[str, Any]]]:
    """Step 2: the keyed tasks, and failed rows for unreadable files."""
    labels = run_labels(spec.runs)
    digests: dict[str, str] = {f: i.sha256 for f, i in index.items() if i.sha256}
    small: dict[str, str] = {}

    def digest(p: str | None) -> None:
        if p is not None and p not in digests and Path(p).is_file():
            small[p] = digests[p] = sha256_of(p)

    for u in spec.units:
        digest(u.tags)
        digest(u.model)
        if u.plant is not None:
            digest(u.plant)
        for f in u.files:
            digest(f + ".truth.csv")
            p = Path(f)
            digest(str(p.with_name(p.name + ".tags.toml")) if u.tags is None else None)
    digest(spec.pinn_model)
    tasks: list[TaskSpec] = []
    bad: list[dict[str, Any]] = []
    for u in spec.units:
        infos = [index[f] for f in u.files if f in index]
        for i in infos:
            if i.error is not None:
                bad.append(failed_row(labels, u.name, None, None, "file:" + i.sha256[:16],
                                      i.error))
        for t in unit_tasks(spec, u, infos):
            if t.model is None:  # the tag map's [unit] model, as the replay would take it
                um = tagmap_unit_model(t.files[0], t.tags)
                if um is not None:
                    digest(um)
                    t = replace(t, unit_model=um)
            d = dict(digests)
            if t.tags is None:  # the map beside each file is part of the input
                for f in t.files:
                    p = Path(f)
                    m = str(p.with_name(p.name + ".tags.toml"))
                    if m in digests:
                        d[f] = digests[f] + ":" + digests[m]
            tasks.append(replace(t, key=task_key(t, d, software)))
    return tasks, bad


def tagmap_unit_model(file: str, tags: str | None) -> str | None:
    """The ``[unit] model`` of the tag map the replay of ``file`` reads (``tags``, or the
    map beside it); None without one, for an MCAP input, or when the map cannot be read
    (the task reports that)."""
    from pipeline.historian.tagmap import default_tagmap_for, load_tagmap
    from services.storage.mcap_store import is_mcap

    try:
        if is_mcap(Path(file)):
            return None
        tm = load_tagmap(tags) if tags else default_tagmap_for(file)
    except (HrsgError, OSError, ValueError):
        return None
    return tm.unit_model


def done_result(root: Path, t: TaskSpec) -> dict[str, Any] | None:
    """The task's result when it is done with this key (status ok), else None."""
    p = root / "tasks" / t.folder / RESULT
    try:
        r = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if r.get("key") != t.key or (r.get("row") or {}).get("status") != "ok":
        return None
    return dict(r)


def run_fleet(spec: FleetSpec, out: str | Path, engine: Engine, *, quiet: bool = False,
              say: Callable[[str], None] | None = None) -> FleetOutcome:
    """The whole of ``hrsg fleet run`` (module docstring) on ``engine``."""
    root = Path(out).resolve()
    root.mkdir(parents=True, exist_ok=True)

    def _say(text: str) -> None:
        if not quiet:
            print(text, file=sys.stderr, flush=True)

    tell = say or _say
    software = software_id()
    t0 = time.perf_counter()
    index = index_files(spec, root, engine, tell)
    t_index = time.perf_counter() - t0
    tasks, bad = plan(spec, index, software)
    labels = run_labels(spec.runs)
    results: dict[str, dict[str, Any]] = {}
    todo: list[TaskSpec] = []
    for t in tasks:
        r = done_result(root, t)
        if r is not None:
            results[t.folder] = r
        else:
            todo.append(t)
    res = FleetOutcome(rows=[], planned=len(tasks), skipped=len(results), ran=len(todo),
                       index_s=t_index, workers=engine.workers)
    tell(f"fleet: {len(tasks)} task(s) for {len(spec.units)} unit(s) ({', '.join(labels)}); "
         f"{len(results)} done before, {len(todo)} to run on {engine.name} "
         f"({engine.workers} worker(s))")
    prog = Progress(len(tasks), quiet)
    for t in tasks:
        if t.folder in results:
            prog.step(t.folder, skipped=True)
    by_folder = {t.folder: t for t in tasks}

    def done(c: Call, o: Outcome) -> None:
        t = by_folder[c.id]
        if o.ok:
            r = dict(o.value)
        else:  # raised on every attempt: a failed row with the last error
            r = {"row": failed_row(labels, t.unit, t.start_ns, t.end_ns, t.key,
                                   f"failed after {o.attempts} attempt(s): {o.error}"),
                 "timings": {}, "key": t.key}
        r["attempts"] = o.attempts
        r["wall_s"] = o.wall_s
        results[t.folder] = r
        res.task_wall_s.append(o.wall_s)
        ts = (r.get("timings") or {}).get("task_s")
        if ts is not None:
            res.task_s.append(float(ts))
        prog.step(t.folder, failed=r["row"]["status"] != "ok")

    t1 = time.perf_counter()
    res.run_wall0 = time.time()
    try:
        engine.run([Call(t.folder, TASK_FN, (t, str(root))) for t in todo], done)
    finally:
        prog.close()
    res.run_s = time.perf_counter() - t1
    rows = bad + [results[t.folder]["row"] for t in tasks if t.folder in results]
    res.rows = sort_rows(rows)
    res.failed = sum(1 for r in res.rows if r["status"] != "ok")
    write_dataset(root / DATASET, res.rows, labels)
    (root / RUN_LOG).write_text(json.dumps({
        "fleet": spec.path, "software": software, "engine": engine.name,
        "workers": engine.workers, "planned": res.planned, "skipped": res.skipped,
        "ran": res.ran, "failed": res.failed, "index_s": res.index_s, "run_s": res.run_s,
        "task_s": res.task_s}, indent=1) + "\n", encoding="utf-8")
    res.summary = unit_summary(spec, res.rows)
    return res


def _f(x: Any) -> float:
    return 0.0 if x is None else float(x)


def unit_summary(spec: FleetSpec, rows: list[dict[str, Any]]) -> list[str]:
    """One line per unit: periods, ok/failed, leak findings, what-if savings."""
    lines = []
    for u in spec.units:
        rs = [r for r in rows if r["unit"] == u.name]
        ok = [r for r in rs if r["status"] == "ok"]
        bad = [r for r in rs if r["status"] != "ok"]
        text = f"{u.name}: {len(rs)} period(s), {len(ok)} ok, {len(bad)} failed"
        conf = [r for r in ok if r.get("leak_state") == "confirmed"]
        if conf:
            causes = sorted({str(r.get("leak_cause")) for r in conf})
            text += (f"; leak confirmed in {len(conf)} (cause {', '.join(causes)}, max "
                     f"{max(_f(r.get('leak_max_kg_s')) for r in conf):.2f} kg/s, "
                     f"{sum(_f(r.get('leak_water_kg')) for r in conf):,.0f} kg passed)")
        elif ok:
            text += "; no leak confirmed"
        off = [r for r in ok if r.get("leak_cause") == "meter_offset"
               and r.get("leak_meter_offset_kg_s") is not None]
        if off:
            mo = [float(r["leak_meter_offset_kg_s"]) for r in off]
            text += (f"; spray meter offset in {len(off)} (about {sum(mo) / len(mo):+.2f} "
                     "kg/s, not a leak)")
        sav = [r for r in ok if r.get("savings_spray_kg") is not None]
        if sav:
            text += (f"; twin: spray saved {sum(_f(r['savings_spray_kg']) for r in sav):,.0f} "
                     f"kg, alarm minutes saved "
                     f"{sum(_f(r.get('savings_alarm_min')) for r in sav):,.1f}")
        if bad:
            first = bad[0]
            when = "" if first["start"] is None else f" {iso(int(first['start']))}"
            text += f"\n  failed{when}: {first['error']}"
        lines.append(text)
    return lines
