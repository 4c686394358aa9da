"""Splitting a fleet into tasks, and the hash that names each task.

A task is one unit and one period ``[start, end)``: periods are whole multiples of
``split`` since 1970-01-01 UTC (``1d``: UTC days) that hold some of the unit's data, cut
to ``[fleet] start/end`` when given. The task replays its files from ``start - warmup``
(outputs before ``start`` discarded) to the last tick before ``end``; the identification
window (no unit model: the model is identified, as ``hrsg replay --start`` does, from the first
``fit_hours`` of the slice) may reach beyond ``end``, so the files read are those that
overlap ``[start - warmup, max(end, start - warmup + fit_hours)]``.

The task key is the SHA-256 of everything its result depends on: the software (version
and source digest), the unit, the period, warm-up, runs, identification window, and the
content digests of its files, tag map, model (the fleet file's, or the tag map's
``[unit] model``), plant, PINN and truth files. A rerun skips a
task whose key has a result and redoes one whose key changed.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

from pipeline.fleet.spec import FleetSpec, UnitSpec

NS = 1_000_000_000


@dataclass(frozen=True)
class FileInfo:
    """One historian file as indexed (first pass of the driver, cached by size and mtime)."""

    path: str  # absolute path
    sha256: str  # of the file's bytes ("" when unreadable)
    size: int  # bytes
    mtime_ns: int  # modification time [ns] (the cache key, with size)
    start_ns: int | None  # first tick [UTC ns]; None when the file gave no tick
    end_ns: int | None  # last tick [UTC ns]
    ticks: int  # ticks the reader gives
    error: str | None = None  # one-line error when the file cannot be read


@dataclass(frozen=True)
class TaskSpec:
    """One unit-period: everything a worker needs (picklable, JSON-able)."""

    unit: str  # unit name
    start_ns: int  # period start, inclusive [UTC ns]
    end_ns: int  # period end, exclusive [UTC ns]
    warm_start_ns: int  # first tick replayed: start - warmup [UTC ns]
    read_end_ns: int  # last instant read, inclusive (identification window) [UTC ns]
    files: tuple[str, ...]  # files overlapping [warm_start, read_end], in time order
    tags: str | None  # tag map (None: beside each file)
    model: str | None  # unit model file (None: identified from the slice)
    plant: str | None  # twin plant spec (None: high-fidelity)
    runs: tuple[str, ...]  # run entries, canonical text ("shadow", "twin:proposed", ...)
    fit_hours: float  # identification window [h]
    pinn_model: str | None  # PINN checkpoint (None: the shipped one)
    reports: bool  # write the task's HTML report
    key: str = ""  # SHA-256 of the inputs (task_key); set by plan()
    unit_model: str | None = None  # the tag map's [unit] model, when ``model`` is None
    #                                (what the replay of the first file uses); in the key

    @property
    def folder(self) -> str:
        """``<unit>/<start>`` below ``DIR/tasks`` (start as ``20240101T000000Z``)."""
        return f"{self.unit}/{stamp(self.start_ns)}"


def stamp(t_ns: int) -> str:
    """UTC ``YYYYMMDDTHHMMSSZ`` of ``t_ns`` (a folder name)."""
    dt = datetime(1970, 1, 1) + timedelta(microseconds=t_ns // 1000)
    return dt.strftime("%Y%m%dT%H%M%SZ")


def iso(t_ns: int) -> str:
    """UTC ISO time of ``t_ns`` (seconds resolution, ``Z``)."""
    dt = datetime(1970, 1, 1) + timedelta(microseconds=t_ns // 1000)
    return dt.strftime("%Y-%m-%dT%H:%M:%SZ")


def periods(lo_ns: int, hi_ns: int, split_ns: int) -> list[tuple[int, int]]:
    """``[start, end)`` periods of ``split_ns`` (aligned to multiples of it) covering
    ``[lo_ns, hi_ns)``, cut to it."""
    if hi_ns <= lo_ns:
        return []
    out = []
    k = lo_ns // split_ns
    while k * split_ns < hi_ns:
        a, b = max(k * split_ns, lo_ns), min((k + 1) * split_ns, hi_ns)
        if b > a:
            out.append((a, b))
        k += 1
    return out


def unit_tasks(spec: FleetSpec, unit: UnitSpec, files: Sequence[FileInfo]
               ) -> list[TaskSpec]:
    """The tasks of one unit from its indexed files (unreadable files left out: the
    driver reports them). Keys are not set here (:func:`task_key`)."""
    good = sorted((f for f in files if f.error is None and f.start_ns is not None
                   and f.end_ns is not None), key=lambda f: (f.start_ns or 0, f.path))
    if not good:
        return []
    d0 = min(f.start_ns for f in good if f.start_ns is not None)
    d1 = max(f.end_ns for f in good if f.end_ns is not None)
    lo = d0 if spec.start_ns is None else max(spec.start_ns, d0)
    hi = d1 + 1 if spec.end_ns is None else min(spec.end_ns, d1 + 1)
    fit_ns = round(spec.fit_hours * 3600 * NS)
    out = []
    for a, b in periods(lo, hi, spec.split_ns):
        # a period is cut by [fleet] start/end only, not by where the data begins or ends
        if spec.start_ns is None:
            a = a - a % spec.split_ns
        if spec.end_ns is None and b % spec.split_ns:
            b = b - b % spec.split_ns + spec.split_ns
        w = a - spec.warmup_ns
        r = max(b - 1, w + fit_ns)
        use = tuple(f.path for f in good
                    if f.start_ns is not None and f.end_ns is not None
                    and f.end_ns >= w and f.start_ns <= r)
        if not use:
            continue
        out.append(TaskSpec(
            unit=unit.name, start_ns=a, end_ns=b, warm_start_ns=w, read_end_ns=r, files=use,
            tags=unit.tags, model=unit.model, plant=unit.plant,
            runs=tuple(k.text for k in spec.runs), fit_hours=spec.fit_hours,
            pinn_model=spec.pinn_model, reports=spec.reports))
    return out


def task_key(task: TaskSpec, digests: Mapping[str, str], software: str) -> str:
    """SHA-256 (hex) of the task's inputs, configuration and software (module docstring).

    ``digests``: content SHA-256 of every path the task reads (files, tag map, model,
    plant file, PINN, truth files; a path missing from it counts by name alone)."""
    def d(p: str | None) -> str | None:
        return None if p is None else digests.get(p, "name:" + p.rsplit("/", 1)[-1])

    doc = {
        "format": "hrsg-fleet-task/1",
        "software": software,
        "unit": task.unit,
        "start_ns": task.start_ns,
        "end_ns": task.end_ns,
        "warm_start_ns": task.warm_start_ns,
        "read_end_ns": task.read_end_ns,
        "files": [d(f) for f in task.files],
        "truth": [digests.get(f + ".truth.csv") for f in task.files],
        "tags": d(task.tags),
        "model": d(task.model),
        "unit_model": d(task.unit_model),
        "plant": (task.plant if task.plant is None or task.plant not in digests
                  else digests[task.plant]),
        "runs": list(task.runs),
        "fit_hours": task.fit_hours,
        "pinn_model": d(task.pinn_model),
        "reports": task.reports,
    }
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()
