"""KPIs of a recorded run: join its streams on the tick grid and score them (pipeline.kpi).

The tick grid is the ``sample`` stream's ``t_ns`` (the command stream's when a run has no
samples). Other streams join by exact ``t_ns`` (DESIGN section 2: every message carries the
t_ns of the plant sample it derives from). What a run lacks is reported as a note and its
KPIs are None; nothing here raises on a partial run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import PurePath
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from pipeline import kpi
from pipeline.errors import ConfigError
from pipeline.report.run import RunData

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LEAK_STATE_CODES: dict[str, int] = {"normal": 0, "suspected": 1, "confirmed": 2}
UNUSABLE_QUALITIES = frozenset({"bad", "stale"})  # values of this quality are not scored


@dataclass(frozen=True)
class AnalysisConfig:
    """Options of ``hrsg analyze`` / ``compare`` (TOML table ``[analysis]``)."""

    hh_c: float = 523.0  # high-high alarm limit on T_sh_out [degC]
    setpoint_c: float | None = None  # setpoint [degC] when the run has no T_sp; None = none
    settle_band_c: float = 1.0  # settled when |e| stays within this band [degC]
    settle_hold_s: float = 60.0  # ... for at least this long [s]
    steady_after_s: float = 900.0  # steady state: this long after start or a load change [s]
    load_step_mw: float = 5.0  # a GT load change of at least this is a disturbance [MW]
    load_quiet_s: float = 300.0  # load quiet this long re-arms the change detector [s]
    valve_deadband_kg_s: float = 0.05  # valve reversal hysteresis [kg/s]
    u_max_kg_s: float = 10.0  # full valve stroke, for travel in % [kg/s]
    max_gap_s: float | None = None  # integrals do not bridge gaps longer than this [s];
    #                                 None = the run's own tick x 3, at least 30 s
    alarm_states: tuple[str, ...] = ("confirmed",)  # LeakStatus states that count as alarm
    leak_min_kg_s: float = 0.0  # a true leak above this is "present" [kg/s]
    assume_no_leak: bool = False  # no truth: declare the run leak-free (alarms are false)
    command_source: str = "auto"  # spray scored: auto (advisory if recorded) | advisory | dcs
    controller: str | None = None  # command stream: only this controller kind; None = any


def config_from_mapping(
    data: Mapping[str, Any], base: AnalysisConfig | None = None, *, file: str | None = None
) -> AnalysisConfig:
    """An :class:`AnalysisConfig` from a TOML ``[analysis]`` table (keys = field names).

    Unknown keys and wrong types raise :class:`~pipeline.errors.ConfigError` naming the key.
    Fields not given keep their value in ``base`` (the defaults when None).
    """
    cfg = base or AnalysisConfig()
    known = {f.name: f for f in fields(AnalysisConfig)}
    changes: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"unknown key analysis.{key}; known: {', '.join(known)}",
                              file=file)
        current = getattr(cfg, key)
        if key == "alarm_states":
            ok = isinstance(value, list) and all(v in LEAK_STATE_CODES for v in value)
            if not ok:
                raise ConfigError("analysis.alarm_states must be a list of normal, suspected, "
                                  "confirmed", file=file)
            value = tuple(value)
        elif isinstance(current, bool) or key == "assume_no_leak":
            if not isinstance(value, bool):
                raise ConfigError(f"analysis.{key} must be true or false", file=file)
        elif isinstance(current, float) or key in ("setpoint_c", "max_gap_s"):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"analysis.{key} must be a number", file=file)
            value = float(value)
        elif key in ("command_source", "controller"):
            if not isinstance(value, str):
                raise ConfigError(f"analysis.{key} must be a string", file=file)
            if key == "command_source" and value not in ("auto", "advisory", "dcs"):
                raise ConfigError("analysis.command_source must be auto, advisory or dcs",
                                  file=file)
        changes[key] = value
    return replace(cfg, **changes)


@dataclass
class Trace:
    """A named series for plots: UTC ns times and values (NaN = missing)."""

    t_ns: IntArray
    y: FloatArray


@dataclass
class Analysis:
    """What :func:`analyze` found: KPIs, aligned series, events, notes."""

    label: str  # short name shown in reports ("A", "baseline", the file name)
    kpis: dict[str, Any]  # KPI key -> value (None when not computable); see kpi.KPI_INFO
    context: dict[str, Any]  # how they were computed: sources, time range, run metadata
    series: dict[str, Trace] = field(default_factory=dict)
    events: pd.DataFrame | None = None  # t_ns, source, kind, severity, text
    notes: list[str] = field(default_factory=list)  # what is missing or was assumed
    run: RunData | None = None

    def to_json(self) -> dict[str, Any]:
        """KPIs at top level, plus ``context`` and ``notes``; NaN/inf become null."""
        out: dict[str, Any] = {k: _jsonable(v) for k, v in self.kpis.items()}
        out["context"] = _jsonable(self.context)
        out["notes"] = list(self.notes)
        return out


def _jsonable(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def _f(x: Any) -> FloatArray:
    a: FloatArray = np.asarray(x, dtype=np.float64)
    return a


def _utc(t_ns: int | None) -> str | None:
    if t_ns is None:
        return None
    return pd.Timestamp(t_ns, unit="ns", tz="UTC").isoformat()


def _col(df: pd.DataFrame, name: str) -> FloatArray | None:
    """A column as float64 (None -> NaN), or None when absent or entirely missing."""
    if name not in df.columns:
        return None
    a: FloatArray = pd.to_numeric(df[name], errors="coerce").to_numpy(
        dtype=np.float64, na_value=np.nan
    )
    return a if bool(np.isfinite(a).any()) else None


def _signal(sample: pd.DataFrame, name: str) -> FloatArray | None:
    """``values.NAME`` with unusable-quality samples masked to NaN."""
    v = _col(sample, f"values.{name}")
    if v is None:
        return None
    q = f"quality.{name}"
    if q in sample.columns:
        bad = sample[q].isin(list(UNUSABLE_QUALITIES)).to_numpy(dtype=bool)
        v = np.where(bad, np.nan, v)
    return v if bool(np.isfinite(v).any()) else None


def _align(grid_ns: IntArray, df: pd.DataFrame, name: str) -> FloatArray | None:
    """Column ``name`` of ``df`` on ``grid_ns`` by exact t_ns (last message of a t_ns wins)."""
    v = _col(df, name)
    if v is None:
        return None
    s = pd.Series(v, index=df["t_ns"].to_numpy(dtype=np.int64))
    s = s[~s.index.duplicated(keep="last")]
    return _f(s.reindex(grid_ns).to_numpy(dtype=np.float64, na_value=np.nan))


def _ints(df: pd.DataFrame) -> IntArray:
    a: IntArray = df["t_ns"].to_numpy(dtype=np.int64)
    return a


def _sorted(df: pd.DataFrame | None) -> pd.DataFrame | None:
    if df is None or "t_ns" not in df.columns or len(df) == 0:
        return None
    return df.sort_values("t_ns", kind="stable").reset_index(drop=True)


def analyze(
    run: RunData,
    cfg: AnalysisConfig | None = None,
    truth: pd.DataFrame | None = None,
    label: str = "",
) -> Analysis:
    """Score one run.

    ``truth`` (optional): the simulation's truth table, columns ``t_ns`` [UTC ns] and
    ``leak_kg_s`` [kg/s] at least (``hrsg simulate``'s ``FILE.truth.csv``).

    Temperatures come from the sample stream (measured, or the plant's in twin mode); the
    scored spray demand is the recorded advisory command where present (``command_source``
    "advisory") and the DCS ``u_cmd`` of the sample otherwise ("dcs").
    """
    cfg = cfg or AnalysisConfig()
    notes: list[str] = list(run.warnings)
    series: dict[str, Trace] = {}
    sample = _sorted(run.table("sample"))
    command = _sorted(run.table("command"))
    leak = _sorted(run.table("leak"))
    estimate = _sorted(run.table("estimate"))
    gains = _sorted(run.table("gains"))

    ctx: dict[str, Any] = {
        "file": run.path,
        "file_sha256": run.sha256,
        "complete": run.complete,
        "unit": run.unit,
        "run": dict(run.run_info),
        "streams": {t.stream: t.messages for t in run.topics if t.unit == run.unit},
        "hh_c": cfg.hh_c,
        "alarm_states": list(cfg.alarm_states),
    }

    controller = mode = None
    if command is not None:
        if cfg.controller is not None and "controller" in command.columns:
            command = command[command["controller"] == cfg.controller]
            command = command.reset_index(drop=True) if len(command) else None
            if command is None:
                notes.append(f"no command of controller {cfg.controller!r} in the run")
        elif "controller" in command.columns and command["controller"].nunique() > 1:
            kinds = command["controller"].value_counts()
            keep = str(kinds.index[0])
            notes.append(
                f"commands of several controllers ({', '.join(map(str, kinds.index))}); "
                f"scoring {keep!r} (choose with --controller)"
            )
            command = command[command["controller"] == keep].reset_index(drop=True)
    if command is not None:
        if "controller" in command.columns:
            controller = str(command["controller"].iloc[0])
        if "mode" in command.columns:
            mode = str(command["mode"].iloc[0])
    ctx["controller"], ctx["mode"] = controller, mode

    if sample is not None:
        grid = _ints(sample)
    elif command is not None:
        grid = _ints(command)
        notes.append("no sample stream: temperature KPIs are null")
    else:
        grid = np.zeros(0, dtype=np.int64)
        notes.append("no sample or command stream: control KPIs are null")
    t0 = int(grid[0]) if len(grid) else 0
    t_s = (grid - t0).astype(np.float64) / 1e9
    period_s = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 1.0
    max_gap_s = cfg.max_gap_s if cfg.max_gap_s is not None else max(30.0, 3.0 * period_s)
    ctx["period_s"] = period_s  # every integral follows the run's own tick
    ctx["max_gap_s"] = max_gap_s
    nan = np.full(len(grid), np.nan)
    ctx["start_utc"] = _utc(int(grid[0])) if len(grid) else None
    ctx["end_utc"] = _utc(int(grid[-1])) if len(grid) else None

    def sig(name: str) -> FloatArray | None:
        return _signal(sample, name) if sample is not None else None

    temp, sp, u_cmd = sig("T_sh_out"), sig("T_sp"), sig("u_cmd")
    m_spray, p_gt = sig("m_spray"), sig("P_gt")
    if sample is not None and temp is None:
        notes.append("T_sh_out missing from the samples: temperature KPIs are null")
    setpoint: FloatArray | float | None = sp
    ctx["setpoint_source"] = "T_sp" if sp is not None else None
    if sp is None and cfg.setpoint_c is not None:
        setpoint = cfg.setpoint_c
        ctx["setpoint_source"] = f"configured {cfg.setpoint_c:g} degC"
        notes.append(f"no T_sp in the samples: setpoint taken as {cfg.setpoint_c:g} degC")
    elif sp is None and temp is not None:
        notes.append("no T_sp in the samples and no --setpoint: error-based KPIs are null")

    u_adv = _align(grid, command, "u_kg_s") if command is not None else None
    want = cfg.command_source
    if want not in ("auto", "advisory", "dcs"):
        raise ValueError(f"command_source must be auto, advisory or dcs, not {want!r}")
    spray: FloatArray | None
    if want in ("auto", "advisory") and u_adv is not None:
        spray, source = u_adv, "advisory"
    elif want in ("auto", "dcs") and u_cmd is not None:
        spray, source = u_cmd, "dcs"
        if want == "auto" and command is None:
            notes.append("no command stream: spray KPIs from the DCS u_cmd of the samples")
    else:
        spray, source = None, None
        notes.append(f"no spray demand ({want}) recorded: spray and valve KPIs are null")
    ctx["command_source"] = source

    dist: list[float] = []
    if p_gt is not None:
        dist = kpi.load_changes(t_s, p_gt, cfg.load_step_mw, cfg.load_quiet_s)
    ctx["disturbance_source"] = "P_gt" if p_gt is not None else None
    ctx["disturbances_utc"] = [_utc(t0 + round(d * 1e9)) for d in dist]

    k: dict[str, Any] = kpi.control_kpis(
        t_s, temp if temp is not None else nan, setpoint, spray, cfg.hh_c,
        disturbances_t_s=dist, settle_band_c=cfg.settle_band_c,
        settle_hold_s=cfg.settle_hold_s, steady_after_s=cfg.steady_after_s,
        valve_deadband_kg_s=cfg.valve_deadband_kg_s, u_max_kg_s=cfg.u_max_kg_s,
        max_gap_s=max_gap_s,
    )
    k["command_source"] = source
    k["dcs_spray_kg"] = kpi.integrate(t_s, u_cmd, max_gap_s) if u_cmd is not None else None
    k["measured_spray_kg"] = (
        kpi.integrate(t_s, m_spray, max_gap_s) if m_spray is not None else None
    )

    # Advisory vs DCS: the DCS demand the controller saw (dcs_u_kg_s), else the sample's.
    dcs_for_cmp = None
    if command is not None:
        dcs_for_cmp = _align(grid, command, "dcs_u_kg_s")
    if dcs_for_cmp is None:
        dcs_for_cmp = u_cmd
    if u_adv is not None and dcs_for_cmp is not None:
        k.update(kpi.advisory_kpis(t_s, u_adv, dcs_for_cmp, max_gap_s))
    else:
        k.update(kpi.advisory_kpis(t_s, nan, nan))

    # Leak detector, scored against the truth when there is one.
    truth_used = None
    if leak is not None and "state" in leak.columns:
        lt = _ints(leak)
        lt_s = (lt - t0).astype(np.float64) / 1e9
        states = leak["state"].astype(str)
        alarm = states.isin(list(cfg.alarm_states)).to_numpy(dtype=bool)
        est = _col(leak, "leak_kg_s")
        tt_s = tl = None
        if truth is not None and "t_ns" in truth.columns and "leak_kg_s" in truth.columns:
            tt_s = (truth["t_ns"].to_numpy(dtype=np.int64) - t0).astype(np.float64) / 1e9
            tl = truth["leak_kg_s"].to_numpy(dtype=np.float64)
            truth_used = "truth file"
        elif cfg.assume_no_leak:
            truth_used = "assumed leak-free"
        k.update(kpi.leak_kpis(
            lt_s, alarm, leak_est_kg_s=est, truth_t_s=tt_s, truth_leak_kg_s=tl,
            leak_min_kg_s=cfg.leak_min_kg_s, assume_no_leak=cfg.assume_no_leak,
        ))
        if truth_used is None:
            notes.append(
                "no truth for the leak: detection delay, false alarms and magnitude error "
                "are null (give --truth, or --assume-no-leak for a leak-free run)"
            )
        codes = _f(states.map(LEAK_STATE_CODES).to_numpy(dtype=np.float64, na_value=np.nan))
        series["leak_state"] = Trace(lt, codes)
        for name, col in (("leak_residual", "residual_kg_s"), ("leak_statistic", "statistic"),
                          ("leak_threshold", "threshold"), ("leak_est", "leak_kg_s")):
            v = _col(leak, col)
            if v is not None:
                series[name] = Trace(lt, v)
    else:
        k.update(kpi.leak_kpis(np.zeros(0), np.zeros(0, dtype=bool)))
        k["alarms"] = k["alarm_time_s"] = None  # no detector recorded: unknown, not zero
        notes.append("no leak stream: leak KPIs are null")
    if truth is not None and "t_ns" in truth.columns and "leak_kg_s" in truth.columns:
        series["leak_truth"] = Trace(
            truth["t_ns"].to_numpy(dtype=np.int64), truth["leak_kg_s"].to_numpy(np.float64)
        )
    ctx["leak_truth"] = truth_used

    # Series for the plots.
    for name, v in (("T_sh_out", temp), ("T_sp", sp), ("u_cmd", u_cmd), ("m_spray", m_spray),
                    ("P_gt", p_gt), ("u_adv", u_adv)):
        if v is not None:
            series[name] = Trace(grid, v)
    if estimate is not None:
        for name, col in (("x1_est", "x1"), ("leak_est_ukf", "leak_kg_s")):
            v = _col(estimate, col)
            if v is not None:
                series[name] = Trace(_ints(estimate), v)
    if gains is not None:
        for col in ("kp", "ki", "kff", "weight_norm", "weight_max_abs", "loss"):
            v = _col(gains, col)
            if v is not None:
                series[col] = Trace(_ints(gains), v)

    events = _sorted(run.table("event"))
    if events is not None:
        cols = [c for c in ("t_ns", "source", "kind", "severity", "text") if c in events.columns]
        events = events[cols]
    notes += _not_computed(k, str(ctx["run"].get("services", "")))
    return Analysis(label=label or PurePath(run.path).name, kpis=k, context=ctx, series=series,
                    events=events, notes=notes, run=run)


def _not_computed(k: dict[str, Any], services: str) -> list[str]:
    """One note naming the KPIs that are null, and the services the recording ran (its
    ``hrsg.run`` metadata), so a run without some services says what it cannot score."""
    notes: list[str] = []
    data_bound = set()
    if k.get("false_alarms_per_day", 0) is None and k.get("false_alarms") is not None \
            and k.get("leak_free_s") == 0:  # the services ran; the data has no such time
        data_bound.add("false_alarms_per_day")
        notes.append("not computed: false alarms per day (the truth has a leak on every tick: "
                     "no leak-free time to count false alarms over)")
    null = [info.label for key, info in kpi.KPI_INFO.items()
            if key in k and k[key] is None and key not in data_bound]
    if not null:
        return notes
    ran = f" (the recording ran {services.replace(',', ', ')})" if services else ""
    return [f"not computed{ran}: {'; '.join(dict.fromkeys(null))}", *notes]


@dataclass(frozen=True)
class ComparedKpi:
    """One KPI of two runs side by side."""

    key: str
    a: Any
    b: Any
    diff: float | None  # b - a
    pct: float | None  # 100 (b - a) / |a|; None when a is 0 or either is not a number
    better: str | None  # "a", "b" or None (equal, not comparable, or no better direction)


def compare(a: Analysis, b: Analysis) -> list[ComparedKpi]:
    """KPIs of ``a`` and ``b`` in :data:`pipeline.kpi.KPI_INFO` order, with differences."""
    rows: list[ComparedKpi] = []
    for key, info in kpi.KPI_INFO.items():
        va, vb = a.kpis.get(key), b.kpis.get(key)
        num = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (va, vb))
        diff = pct = None
        better = None
        if num:
            fa, fb = float(va), float(vb)  # type: ignore[arg-type]
            diff = fb - fa
            pct = 100.0 * diff / abs(fa) if fa != 0 else None
            if info.better == "lower" and fa != fb:
                better = "a" if fa < fb else "b"
            elif info.better == "higher" and fa != fb:
                better = "a" if fa > fb else "b"
        rows.append(ComparedKpi(key, va, vb, diff, pct, better))
    return rows


def compare_json(a: Analysis, b: Analysis) -> dict[str, Any]:
    """``{"a": ..., "b": ..., "diff": {key: b - a}, "pct": {...}, "better": {...}}``."""
    rows = compare(a, b)
    out: dict[str, Any] = {
        "a": a.to_json(),
        "b": b.to_json(),
        "labels": {"a": a.label, "b": b.label},
        "diff": {r.key: r.diff for r in rows if r.diff is not None},
        "pct": {r.key: r.pct for r in rows if r.pct is not None},
        "better": {r.key: r.better for r in rows if r.better is not None},
    }
    result: dict[str, Any] = _jsonable(out)
    return result
