"""One row of the fleet dataset per unit-period: KPIs, leak findings, frozen fractions and
what-if savings (``DIR/fleet.parquet``, DESIGN section 6).

Columns (:func:`columns`), in this order, every one present in every row (None = not
computable, or the task failed):

- ``unit``, ``start``, ``end`` (the period, end exclusive; UTC ns here, timestamps in
  Parquet), ``task`` (its
  key), ``status`` (``ok`` | ``failed``), ``error`` (the one-line error), ``ticks`` (ticks
  of the period in the first run);
- per run label ``L`` (``shadow``, ``twin_proposed``, ``twin_baseline``, ...): ``L_ticks``,
  every KPI of :data:`pipeline.kpi.KPI_INFO` as ``L_<kpi>``, ``L_gains_frozen_frac`` and
  ``L_control_frozen_frac`` (fraction of ticks the PINN adaptation, the control law was
  frozen), and per service ``S`` of :data:`HELD_SERVICES` ``L_S_held_frac`` (the fraction
  of its outputs over the period that were held or frozen: the services' own
  ``count_tick``, as ``hrsg replay``'s summary reports it; None when ``S`` is not in the
  run) and ``L_S_held_reason`` (its most frequent reason, None when never held);
- leak findings of the first run that has a leak detector (shadow, normally):
  ``leak_state`` (worst state reached), ``leak_cause`` (most frequent cause while not
  normal), ``leak_confirmed_s``, ``leak_first_confirmed``, ``leak_kg_s`` (mean estimate
  while confirmed), ``leak_max_kg_s``, ``leak_water_kg`` (estimated water passed while
  confirmed with cause ``leak``: the evidence the report ranks by),
  ``leak_meter_offset_kg_s`` (mean meter-offset estimate while the cause said so);
- what-if, with ``twin:baseline`` and ``twin:proposed`` both run: ``savings_spray_kg``
  (baseline - proposed spray water), ``savings_alarm_min`` (baseline - proposed minutes
  above the high-high limit), ``savings_rmse_c``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.kpi import KPI_INFO

BASE_COLUMNS = ("unit", "start", "end", "task", "status", "error", "ticks")
HELD_SERVICES = ("estimator", "leakage", "gains", "controller")  # held fractions of these
RUN_EXTRA = ("ticks", "gains_frozen_frac", "control_frozen_frac",
             *(f"{s}_held_frac" for s in HELD_SERVICES),
             *(f"{s}_held_reason" for s in HELD_SERVICES))
LEAK_COLUMNS = ("leak_state", "leak_cause", "leak_confirmed_s", "leak_first_confirmed",
                "leak_kg_s", "leak_max_kg_s", "leak_water_kg", "leak_meter_offset_kg_s")
SAVINGS_COLUMNS = ("savings_spray_kg", "savings_alarm_min", "savings_rmse_c")
STRING_COLUMNS = frozenset({"unit", "task", "status", "error", "leak_state", "leak_cause"})
TIME_COLUMNS = frozenset({"start", "end", "leak_first_confirmed"})  # UTC ns in rows
STATE_ORDER = ("normal", "suspected", "confirmed")


def run_kpi_keys() -> tuple[str, ...]:
    """The KPI keys kept per run (every numeric KPI of DESIGN section 7)."""
    return tuple(KPI_INFO)


def columns(labels: Sequence[str]) -> tuple[str, ...]:
    """Every column of a dataset whose tasks run ``labels``, in order."""
    cols = list(BASE_COLUMNS)
    for lab in labels:
        cols += [f"{lab}_{k}" for k in RUN_EXTRA]
        cols += [f"{lab}_{k}" for k in run_kpi_keys()]
    cols += LEAK_COLUMNS
    if "twin_baseline" in labels and "twin_proposed" in labels:
        cols += SAVINGS_COLUMNS
    return tuple(cols)


def column_kind(name: str) -> str:
    """``str``, ``time`` (UTC ns; a timestamp in Parquet) or ``float``."""
    if name in STRING_COLUMNS or name.endswith("_held_reason"):
        return "str"
    if name in TIME_COLUMNS:
        return "time"
    return "float"


@dataclass(frozen=True)
class LeakFindings:
    """What the leak detector said over a period (:func:`leak_findings`)."""

    state: str  # worst state reached: normal | suspected | confirmed
    cause: str | None  # most frequent cause over the ticks not normal; None: always normal
    confirmed_s: float  # time in state confirmed [s]
    first_confirmed_ns: int | None  # first confirmed tick [UTC ns]
    leak_kg_s: float | None  # mean leak estimate while confirmed [kg/s]
    leak_max_kg_s: float | None  # largest leak estimate while confirmed [kg/s]
    water_kg: float  # sum of estimate x tick over confirmed ticks with cause leak [kg]
    meter_offset_kg_s: float | None  # mean meter-offset estimate where the cause said so


def leak_findings(t_ns: NDArray[np.int64], state: Sequence[str], cause: Sequence[str],
                  leak_kg_s: NDArray[np.float64],
                  meter_offset_kg_s: NDArray[np.float64]) -> LeakFindings:
    """Findings of one period from the LeakStatus stream: t_ns (n,), state (n,), cause (n,),
    leak_kg_s (n,) and meter_offset_kg_s (n,, NaN where absent). Each tick stands for the
    interval to the next (the last: the median spacing)."""
    n = len(t_ns)
    if n == 0:
        return LeakFindings("normal", None, 0.0, None, None, None, 0.0, None)
    dt = np.diff(t_ns).astype(np.float64) / 1e9
    last = float(np.median(dt)) if len(dt) else 1.0
    dt = np.append(dt, last)
    st = np.asarray(state, dtype=object)
    ca = np.asarray(cause, dtype=object)
    worst = max((STATE_ORDER.index(s) for s in set(st.tolist()) if s in STATE_ORDER),
                default=0)
    conf = st == "confirmed"
    abnormal = st != "normal"
    cause_mode: str | None = None
    if abnormal.any():
        vals, counts = np.unique(ca[abnormal].astype(str), return_counts=True)
        order = sorted(zip(counts.tolist(), vals.tolist(), strict=True),
                       key=lambda x: (-x[0], x[1]))
        cause_mode = str(order[0][1])
    f = np.where(np.isfinite(leak_kg_s), leak_kg_s, 0.0)
    is_leak = conf & (ca == "leak")
    mo = meter_offset_kg_s[(ca == "meter_offset") & np.isfinite(meter_offset_kg_s)]
    return LeakFindings(
        state=STATE_ORDER[worst], cause=cause_mode,
        confirmed_s=float(dt[conf].sum()),
        first_confirmed_ns=int(t_ns[np.argmax(conf)]) if conf.any() else None,
        leak_kg_s=float(f[conf].mean()) if conf.any() else None,
        leak_max_kg_s=float(f[conf].max()) if conf.any() else None,
        water_kg=float((f[is_leak] * dt[is_leak]).sum()),
        meter_offset_kg_s=float(mo.mean()) if len(mo) else None)


def _num(v: Any) -> float | None:
    if v is None or isinstance(v, bool | str):
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class RunResult:
    """What one run of a task gives the row."""

    label: str  # run label (shadow, twin_proposed, ...)
    ticks: int  # ticks of the period
    kpis: Mapping[str, Any]  # the analysis KPIs (pipeline.report.analysis.Analysis.kpis)
    gains_frozen: int  # ticks the PINN adaptation was frozen
    control_frozen: int  # ticks the control law was frozen
    leak: LeakFindings | None  # None: no leak detector in the run
    held: Mapping[str, Mapping[str, int]] = field(default_factory=dict)  # service ->
    #                      its held or frozen ticks of the period, by reason
    service_ticks: Mapping[str, int] = field(default_factory=dict)  # service -> its
    #                      outputs over the period (the services that ran)


def task_row(labels: Sequence[str], unit: str, start_ns: int, end_ns: int, key: str,
             runs: Sequence[RunResult]) -> dict[str, Any]:
    """The dataset row of a task that completed."""
    row: dict[str, Any] = dict.fromkeys(columns(labels))
    row.update(unit=unit, start=start_ns, end=end_ns, task=key, status="ok",
               error=None, ticks=runs[0].ticks if runs else 0)
    by = {r.label: r for r in runs}
    for r in runs:
        p = r.label
        row[f"{p}_ticks"] = float(r.ticks)
        n = max(r.ticks, 1)
        row[f"{p}_gains_frozen_frac"] = r.gains_frozen / n
        row[f"{p}_control_frozen_frac"] = r.control_frozen / n
        for svc in HELD_SERVICES:
            if svc in r.service_ticks:
                held = r.held.get(svc, {})
                row[f"{p}_{svc}_held_frac"] = sum(held.values()) / max(r.service_ticks[svc], 1)
                row[f"{p}_{svc}_held_reason"] = min(held, key=lambda k: (-held[k], k)) \
                    if held else None
        for k in run_kpi_keys():
            row[f"{p}_{k}"] = _num(r.kpis.get(k))
    lf = next((r.leak for r in runs if r.leak is not None), None)
    if lf is not None:
        row.update(leak_state=lf.state, leak_cause=lf.cause, leak_confirmed_s=lf.confirmed_s,
                   leak_first_confirmed=lf.first_confirmed_ns, leak_kg_s=lf.leak_kg_s,
                   leak_max_kg_s=lf.leak_max_kg_s, leak_water_kg=lf.water_kg,
                   leak_meter_offset_kg_s=lf.meter_offset_kg_s)
    b, p_ = by.get("twin_baseline"), by.get("twin_proposed")
    if b is not None and p_ is not None:
        def diff(k: str, scale: float = 1.0) -> float | None:
            x, y = _num(b.kpis.get(k)), _num(p_.kpis.get(k))
            return None if x is None or y is None else (x - y) / scale
        row["savings_spray_kg"] = diff("spray_used_kg")
        row["savings_alarm_min"] = diff("time_above_hh_s", 60.0)
        row["savings_rmse_c"] = diff("rmse_c")
    return row


def failed_row(labels: Sequence[str], unit: str, start_ns: int | None, end_ns: int | None,
               key: str, error: str) -> dict[str, Any]:
    """The dataset row of a task (or a unit's unreadable file) that failed."""
    row: dict[str, Any] = dict.fromkeys(columns(labels))
    row.update(unit=unit, start=start_ns, end=end_ns, task=key, status="failed",
               error=error, ticks=0)
    return row


def sort_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Rows in a fixed order: unit, then start (failed rows without a period first)."""
    return sorted((dict(r) for r in rows),
                  key=lambda r: (str(r["unit"]), -1 if r["start"] is None
                                 else int(r["start"]), str(r["task"])))
