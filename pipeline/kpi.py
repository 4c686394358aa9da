"""Key performance indicators of a run (DESIGN section 7), computed from plain arrays.

Everything here is a pure function of numpy arrays (time in seconds, values in the units
their names carry), so ``hrsg analyze`` and the closed-loop benchmarks use the same
definitions. Missing values are NaN; a KPI that the data cannot give is ``None``.

Conventions shared by every function:

- ``t_s`` is an increasing time vector [s] (any origin), shape (n,).
- A signal is taken as *piecewise linear* between consecutive samples. An interval
  ``[t_k, t_k+1]`` counts only when both end values are finite and
  ``0 < t_k+1 - t_k <= max_gap_s``; longer gaps (or a missing value) are not bridged.
- Integrals (IAE, spray used, time above a limit) are exact for that piecewise-linear signal:
  trapezoids, with the crossing point interpolated where the signal crosses zero or a limit.
- Counts and means over samples (RMSE, steady-state error) use the finite samples only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

DAY_S = 86_400.0  # seconds per day, for "per day" rates


@dataclass(frozen=True)
class KpiInfo:
    """How a KPI is shown: label, unit and which direction is better."""

    label: str  # short human label
    unit: str  # unit of the value ("" when dimensionless)
    better: str | None  # "lower", "higher" or None when neither is better
    definition: str  # one line: what exactly is computed


# Every KPI key a report may show, in display order. Keys are a contract (JSON output).
KPI_INFO: dict[str, KpiInfo] = {
    "rmse_c": KpiInfo("RMSE of e", "degC", "lower", "sqrt(mean(e^2)), e = T_sh_out - T_sp"),
    "mae_c": KpiInfo("mean |e|", "degC", "lower", "mean(|e|) over all samples"),
    "peak_temp_c": KpiInfo("peak T_sh_out", "degC", "lower", "max(T_sh_out)"),
    "peak_overshoot_c": KpiInfo(
        "peak overshoot", "degC", "lower", "max(0, max(e)): highest excursion above setpoint"
    ),
    "time_above_hh_s": KpiInfo(
        "time above high-high", "s", "lower", "time with T_sh_out > hh_c (linear crossings)"
    ),
    "hh_excursions": KpiInfo(
        "high-high excursions", "", "lower", "upward crossings of hh_c by T_sh_out"
    ),
    "steady_state_error_c": KpiInfo(
        "steady-state error", "degC", "lower",
        "mean(|e|) over samples at least steady_after_s after the start or a load change",
    ),
    "steady_state_bias_c": KpiInfo(
        "steady-state bias", "degC", None, "mean(e) over the same steady samples"
    ),
    "iae": KpiInfo("IAE", "degC s", "lower", "integral of |e| dt"),
    "settling_time_s": KpiInfo(
        "settling time (worst)", "s", "lower",
        "longest time from a load change until |e| <= settle_band_c for good",
    ),
    "disturbances": KpiInfo("load changes", "", None, "GT load changes >= step_mw detected"),
    "spray_used_kg": KpiInfo(
        "spray water used", "kg", "lower", "integral of the spray demand u dt"
    ),
    "valve_travel_kg": KpiInfo(
        "valve travel", "kg/s", "lower",
        "sum of |du| over the demand, in kg/s of flow (name kept for the contract)",
    ),
    "valve_travel_pct": KpiInfo(
        "valve travel", "% stroke", "lower", "100 * sum|du| / u_max_kg_s"
    ),
    "valve_reversals": KpiInfo(
        "valve reversals", "", "lower", "direction changes of u larger than the deadband"
    ),
    "dcs_spray_kg": KpiInfo("DCS spray demand", "kg", None, "integral of u_cmd dt"),
    "measured_spray_kg": KpiInfo("measured spray", "kg", None, "integral of m_spray dt"),
    "leak_detection_delay_s": KpiInfo(
        "leak detection delay", "s", "lower",
        "first alarm at or after the true leak onset, minus the onset",
    ),
    "false_alarms": KpiInfo(
        "false alarms", "", "lower", "alarm rising edges while no true leak is present"
    ),
    "false_alarms_per_day": KpiInfo(
        "false alarms per day", "1/d", "lower", "false_alarms / leak-free days observed"
    ),
    "alarms": KpiInfo("alarms raised", "", None, "rising edges of the alarm state"),
    "alarm_time_s": KpiInfo("time in alarm", "s", None, "total time in the alarm state"),
    "leak_magnitude_error_kg_s": KpiInfo(
        "leak magnitude error", "kg/s", "lower",
        "mean |leak estimate - true leak| while a leak is present, after detection",
    ),
    "leak_magnitude_bias_kg_s": KpiInfo(
        "leak magnitude bias", "kg/s", None, "mean(leak estimate - true leak), same samples"
    ),
    "advisory_dcs_mae_kg_s": KpiInfo(
        "advisory vs DCS, mean |diff|", "kg/s", None, "mean |u_advisory - u_dcs|"
    ),
    "advisory_dcs_rms_kg_s": KpiInfo(
        "advisory vs DCS, RMS diff", "kg/s", None, "sqrt(mean((u_advisory - u_dcs)^2))"
    ),
    "advisory_dcs_max_abs_kg_s": KpiInfo(
        "advisory vs DCS, max |diff|", "kg/s", None, "max |u_advisory - u_dcs|"
    ),
    "advisory_dcs_bias_kg_s": KpiInfo(
        "advisory vs DCS, bias", "kg/s", None, "mean(u_advisory - u_dcs)"
    ),
    "advisory_dcs_spray_diff_kg": KpiInfo(
        "advisory minus DCS spray", "kg", None, "integral of (u_advisory - u_dcs) dt"
    ),
}


# --------------------------------------------------------------------------- primitives


def _f64(x: ArrayLike) -> FloatArray:
    a: FloatArray = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"expected a 1-D array, got shape {a.shape}")
    return a


def _check_t(t_s: FloatArray, *ys: FloatArray) -> None:
    for y in ys:
        if y.shape != t_s.shape:
            raise ValueError(f"array of shape {y.shape} does not match t_s {t_s.shape}")


def _intervals(t_s: FloatArray, y: FloatArray, max_gap_s: float) -> BoolArray:
    """Mask (n-1,) of intervals that count: both ends finite, 0 < dt <= max_gap_s."""
    dt = np.diff(t_s)
    fin = np.isfinite(y)
    ok: BoolArray = fin[:-1] & fin[1:] & (dt > 0) & (dt <= max_gap_s)
    return ok


def integrate(t_s: ArrayLike, y: ArrayLike, max_gap_s: float = 30.0) -> float:
    """Trapezoidal integral of ``y`` over ``t_s`` [units of y times s].

    ``sum_k (y_k + y_k+1)/2 (t_k+1 - t_k)`` over the intervals that count (module doc).
    """
    t, v = _f64(t_s), _f64(y)
    _check_t(t, v)
    if len(t) < 2:
        return 0.0
    ok = _intervals(t, v, max_gap_s)
    area = 0.5 * (v[:-1] + v[1:]) * np.diff(t)
    return float(np.sum(area[ok]))


def integrate_abs(t_s: ArrayLike, y: ArrayLike, max_gap_s: float = 30.0) -> float:
    """Integral of ``|y|`` dt, exact for a piecewise-linear ``y`` [units of y times s].

    Per interval with end values a, b and length dt:
    ``(|a| + |b|)/2 dt`` when a and b have the same sign, else ``(a^2 + b^2) / (2(|a|+|b|)) dt``
    (the two triangles either side of the zero crossing).
    """
    t, v = _f64(t_s), _f64(y)
    _check_t(t, v)
    if len(t) < 2:
        return 0.0
    ok = _intervals(t, v, max_gap_s)
    a, b, dt = v[:-1][ok], v[1:][ok], np.diff(t)[ok]
    same = a * b >= 0
    s = np.abs(a) + np.abs(b)
    with np.errstate(invalid="ignore", divide="ignore"):
        cross = np.where(s > 0, (a * a + b * b) / (2.0 * s), 0.0)
    area = np.where(same, 0.5 * s, cross) * dt
    return float(np.sum(area))


def time_above(t_s: ArrayLike, y: ArrayLike, limit: float, max_gap_s: float = 30.0) -> float:
    """Time [s] during which the piecewise-linear ``y`` is strictly above ``limit``.

    Per interval with a = y_k - limit, b = y_k+1 - limit: dt when both are > 0; the part
    ``dt * a / (a - b)`` (or ``dt * b / (b - a)``) on the high side when the limit is crossed.
    """
    t, v = _f64(t_s), _f64(y)
    _check_t(t, v)
    if len(t) < 2:
        return 0.0
    ok = _intervals(t, v, max_gap_s)
    a, b, dt = v[:-1][ok] - limit, v[1:][ok] - limit, np.diff(t)[ok]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(
            (a > 0) & (b > 0), 1.0,
            np.where((a > 0) & (b <= 0), a / (a - b),
                     np.where((a <= 0) & (b > 0), b / (b - a), 0.0)),
        )
    return float(np.sum(frac * dt))


def upcrossings(y: ArrayLike, limit: float) -> int:
    """Number of times ``y`` goes from ``<= limit`` to ``> limit`` (NaN samples skipped).

    A series that starts above the limit counts that as one excursion.
    """
    v = _f64(y)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return 0
    above = v > limit
    return int(above[0]) + int(np.count_nonzero(above[1:] & ~above[:-1]))


def rmse(e: ArrayLike) -> float | None:
    """Root mean square of the finite samples of ``e``: ``sqrt(mean(e^2))``; None if none."""
    v = _f64(e)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return None
    return float(np.sqrt(np.mean(v * v)))


def travel(u: ArrayLike) -> float:
    """Total variation ``sum |u_k+1 - u_k|`` over consecutive finite samples (units of u)."""
    v = _f64(u)
    d = np.diff(v)
    return float(np.sum(np.abs(d[np.isfinite(d)])))


def reversals(u: ArrayLike, deadband: float) -> int:
    """Direction changes of ``u`` with hysteresis ``deadband`` (units of u), NaN skipped.

    The last extreme is tracked; a move of more than ``deadband`` against the current
    direction from that extreme counts one reversal and starts the opposite direction. The
    first move of more than ``deadband`` sets the initial direction and is not a reversal.
    """
    v = _f64(u)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return 0
    count, direction, anchor = 0, 0, float(v[0])
    for x in v[1:].tolist():
        if direction == 0:  # no direction yet: wait for the first move beyond the deadband
            if abs(x - anchor) > deadband:
                direction, anchor = (1 if x > anchor else -1), x
        elif direction * (x - anchor) > 0:  # moving on in the same direction: new extreme
            anchor = x
        elif abs(x - anchor) > deadband:  # back from the extreme by more than the deadband
            count, direction, anchor = count + 1, -direction, x
    return count


def settling_time(
    t_s: ArrayLike,
    e: ArrayLike,
    t_start_s: float,
    band: float,
    hold_s: float,
    t_end_s: float | None = None,
) -> float | None:
    """Time [s] from ``t_start_s`` until ``|e|`` enters ``band`` and stays inside it.

    Over the finite samples with ``t_start_s <= t < t_end_s`` (end of data when None): the
    settling instant is the first sample after the last sample with ``|e| > band`` (or
    ``t_start_s`` itself when none is outside). None when the last sample is outside the
    band, or when the signal is seen inside the band for less than ``hold_s`` afterwards
    (not settled, or not enough data to tell). Resolution: one sample.
    """
    t, v = _f64(t_s), _f64(e)
    _check_t(t, v)
    end = np.inf if t_end_s is None else t_end_s
    m = (t >= t_start_s) & (t < end) & np.isfinite(v)
    tw, ew = t[m], v[m]
    if len(tw) == 0:
        return None
    outside = np.flatnonzero(np.abs(ew) > band)
    if len(outside) == 0:
        t_settle = t_start_s
    elif outside[-1] == len(ew) - 1:
        return None
    else:
        t_settle = float(tw[outside[-1] + 1])
    if float(tw[-1]) - t_settle < hold_s:
        return None
    return t_settle - t_start_s


def load_changes(
    t_s: ArrayLike, load_mw: ArrayLike, step_mw: float = 5.0, quiet_s: float = 300.0
) -> list[float]:
    """Onset times [s] of GT load changes of at least ``step_mw`` (the disturbances).

    Walks the finite samples with a reference load (the first sample). A change is detected
    at the first sample with ``|P - P_ref| >= step_mw``; its onset is the last earlier
    sample with ``|P - P_ref| <= step_mw / 5`` (where the ramp left the reference). The
    detector re-arms once the load has moved less than ``step_mw / 5`` over the trailing
    ``quiet_s`` seconds, taking the load there as the new reference.
    """
    t, p = _f64(t_s), _f64(load_mw)
    _check_t(t, p)
    m = np.isfinite(p)
    t, p = t[m], p[m]
    if len(t) == 0:
        return []
    tol = step_mw / 5.0
    onsets: list[float] = []
    ref, armed, last_near = float(p[0]), True, 0
    lo = 0  # start of the trailing quiet window
    for k in range(len(t)):
        pk = float(p[k])
        if armed:
            dev = abs(pk - ref)
            if dev <= tol:
                last_near = k
            if dev >= step_mw:
                onsets.append(float(t[last_near]))
                armed = False
                lo = k
        else:
            while t[lo] < t[k] - quiet_s:
                lo += 1
            window = p[lo : k + 1]
            if t[k] - t[lo] >= quiet_s * 0.99 and float(window.max() - window.min()) < tol:
                ref, armed, last_near = pk, True, k
    return onsets


def steady_mask(
    t_s: ArrayLike, disturbances_t_s: Sequence[float], steady_after_s: float
) -> BoolArray:
    """Samples at least ``steady_after_s`` after the start and after the latest disturbance."""
    t = _f64(t_s)
    if len(t) == 0:
        return np.zeros(0, dtype=np.bool_)
    marks = np.sort(np.asarray([t[0], *disturbances_t_s], dtype=np.float64))
    idx = np.searchsorted(marks, t, side="right") - 1
    last = marks[np.clip(idx, 0, len(marks) - 1)]
    mask: BoolArray = (t - last) >= steady_after_s
    return mask


def alarm_episodes(t_s: ArrayLike, active: ArrayLike) -> list[tuple[float, float]]:
    """Maximal runs of ``active`` samples as ``(start_s, end_s)``.

    ``end_s`` is the time of the first inactive sample after the run, or of the last sample
    when the run lasts to the end of the data.
    """
    t = _f64(t_s)
    a = np.asarray(active, dtype=np.bool_)
    _check_t(t, a.astype(np.float64))
    if len(t) == 0:
        return []
    pad = np.concatenate(([False], a, [False]))
    starts = np.flatnonzero(pad[1:-1] & ~pad[:-2])
    stops = np.flatnonzero(~pad[2:] & pad[1:-1])  # last active index of each run
    out: list[tuple[float, float]] = []
    for s, e in zip(starts.tolist(), stops.tolist(), strict=True):
        end = float(t[e + 1]) if e + 1 < len(t) else float(t[e])
        out.append((float(t[s]), end))
    return out


# --------------------------------------------------------------------------- KPI groups


def control_kpis(
    t_s: ArrayLike,
    temp_c: ArrayLike,
    setpoint_c: ArrayLike | float | None,
    spray_kg_s: ArrayLike | None,
    hh_c: float = 523.0,
    *,
    disturbances_t_s: Sequence[float] = (),
    settle_band_c: float = 1.0,
    settle_hold_s: float = 60.0,
    steady_after_s: float = 900.0,
    valve_deadband_kg_s: float = 0.05,
    u_max_kg_s: float = 10.0,
    max_gap_s: float = 30.0,
) -> dict[str, Any]:
    """Control KPIs of one run of the SH outlet temperature loop.

    Inputs, shape (n,): ``t_s`` time [s]; ``temp_c`` T_sh_out [degC]; ``setpoint_c`` T_sp
    [degC] (array, a constant, or None when unknown); ``spray_kg_s`` the spray demand u
    [kg/s] whose use and travel are scored (None when there is none). NaN = missing.

    With ``e = temp_c - setpoint_c``:

    - ``rmse_c = sqrt(mean(e^2))``, ``mae_c = mean(|e|)`` over finite samples;
    - ``peak_temp_c = max(temp_c)``; ``peak_overshoot_c = max(0, max(e))``;
    - ``time_above_hh_s``: time with ``temp_c > hh_c`` (linear crossings, :func:`time_above`);
      ``hh_excursions``: upward crossings of ``hh_c``;
    - ``iae = integral |e| dt`` [degC s] (:func:`integrate_abs`);
    - ``steady_state_error_c = mean(|e|)`` and ``steady_state_bias_c = mean(e)`` over the
      samples at least ``steady_after_s`` after the start and after the latest disturbance
      (:func:`steady_mask`); None when no sample qualifies;
    - ``settling_time_s``: worst :func:`settling_time` over ``disturbances_t_s``, each
      evaluated up to the next disturbance (None when any did not settle, or none given);
      ``settling_times_s`` the list;
    - ``spray_used_kg = integral u dt``; ``valve_travel_kg = sum |du|`` [kg/s];
      ``valve_travel_pct = 100 sum|du| / u_max_kg_s``; ``valve_reversals`` with hysteresis
      ``valve_deadband_kg_s`` (:func:`reversals`).

    KPIs that need what is missing are None. Keys are always all present.
    """
    t = _f64(t_s)
    x = _f64(temp_c)
    _check_t(t, x)
    sp: FloatArray | None
    if setpoint_c is None:
        sp = None
    elif np.ndim(setpoint_c) == 0:
        sp = np.full_like(t, float(setpoint_c))  # type: ignore[arg-type]
    else:
        sp = _f64(setpoint_c)
        _check_t(t, sp)

    out: dict[str, Any] = {
        "samples": len(t),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "hh_c": hh_c,
    }
    xf = x[np.isfinite(x)]
    out["temp_samples"] = len(xf)
    out["peak_temp_c"] = float(xf.max()) if len(xf) else None
    out["time_above_hh_s"] = time_above(t, x, hh_c, max_gap_s) if len(xf) else None
    out["hh_excursions"] = upcrossings(x, hh_c) if len(xf) else None

    e = x - sp if sp is not None else None
    ef = e[np.isfinite(e)] if e is not None else np.zeros(0)
    have_e = e is not None and len(ef) > 0
    out["rmse_c"] = rmse(ef) if have_e else None
    out["mae_c"] = float(np.mean(np.abs(ef))) if have_e else None
    out["peak_overshoot_c"] = max(0.0, float(ef.max())) if have_e else None
    out["iae"] = integrate_abs(t, e, max_gap_s) if have_e and e is not None else None

    dist = sorted(float(d) for d in disturbances_t_s)
    out["disturbances"] = len(dist)
    out["disturbances_t_s"] = dist
    if have_e and e is not None:
        steady = steady_mask(t, dist, steady_after_s) & np.isfinite(e)
        es = e[steady]
        out["steady_state_error_c"] = float(np.mean(np.abs(es))) if len(es) else None
        out["steady_state_bias_c"] = float(np.mean(es)) if len(es) else None
        times = [
            settling_time(t, e, d, settle_band_c, settle_hold_s,
                          dist[i + 1] if i + 1 < len(dist) else None)
            for i, d in enumerate(dist)
        ]
        out["settling_times_s"] = times
        out["settling_time_s"] = (
            max(v for v in times if v is not None) if times and None not in times else None
        )
    else:
        out["steady_state_error_c"] = out["steady_state_bias_c"] = None
        out["settling_times_s"] = []
        out["settling_time_s"] = None

    if spray_kg_s is not None:
        u = _f64(spray_kg_s)
        _check_t(t, u)
        have_u = bool(np.isfinite(u).any())
    else:
        have_u = False
    if have_u:
        out["spray_used_kg"] = integrate(t, u, max_gap_s)
        trav = travel(u)
        out["valve_travel_kg"] = trav
        out["valve_travel_pct"] = 100.0 * trav / u_max_kg_s if u_max_kg_s > 0 else None
        out["valve_reversals"] = reversals(u, valve_deadband_kg_s)
    else:
        out["spray_used_kg"] = out["valve_travel_kg"] = None
        out["valve_travel_pct"] = out["valve_reversals"] = None
    return out


def leak_kpis(
    t_s: ArrayLike,
    alarm: ArrayLike,
    *,
    leak_est_kg_s: ArrayLike | None = None,
    truth_t_s: ArrayLike | None = None,
    truth_leak_kg_s: ArrayLike | None = None,
    leak_min_kg_s: float = 0.0,
    assume_no_leak: bool = False,
) -> dict[str, Any]:
    """Leak-detector KPIs from its alarm timeline, scored against the true leak when known.

    Inputs: ``t_s`` (n,) detector tick times [s]; ``alarm`` (n,) bool, True while the
    detector is in its alarm state (``confirmed`` by default, chosen by the caller);
    ``leak_est_kg_s`` (n,) the detector's leak magnitude estimate [kg/s]; ``truth_t_s`` (m,),
    ``truth_leak_kg_s`` (m,) the true leak [kg/s], on the same clock as ``t_s``.

    A true leak is *present* at time t when the last truth sample at or before t exceeds
    ``leak_min_kg_s`` (zero-order hold). Leak episodes are the maximal present intervals.

    - ``alarms``: alarm rising edges; ``alarm_time_s``: time in alarm (sample to sample);
    - ``leak_detection_delay_s``: for the first leak episode, the time of the first alarm
      sample at or after its onset minus the onset (0 when an alarm is already active);
      None when no truth or no leak; ``leak_detected`` False when never alarmed after onset;
      ``leak_detection_delays_s`` one value per episode (None when missed);
    - ``false_alarms``: rising edges at a time with no leak present;
      ``false_alarms_per_day = false_alarms / (leak-free time observed / 86400 s)``;
    - ``leak_magnitude_error_kg_s = mean |estimate - truth|`` and ``leak_magnitude_bias_kg_s
      = mean(estimate - truth)`` over the samples with a leak present at or after detection.

    Without truth, ``assume_no_leak=True`` declares the run leak-free (every alarm is false);
    otherwise the truth-based KPIs are None.
    """
    t = _f64(t_s)
    a = np.asarray(alarm, dtype=np.bool_)
    if a.shape != t.shape:
        raise ValueError(f"alarm of shape {a.shape} does not match t_s {t.shape}")
    out: dict[str, Any] = {}
    episodes = alarm_episodes(t, a)
    out["alarms"] = len(episodes)
    dt = np.diff(t)
    out["alarm_time_s"] = float(np.sum(dt[a[:-1]])) if len(t) > 1 else 0.0
    present: BoolArray | None = None
    truth_at_t: FloatArray = np.full_like(t, np.nan)
    if truth_t_s is not None and truth_leak_kg_s is not None:
        tt, tl = _f64(truth_t_s), _f64(truth_leak_kg_s)
        _check_t(tt, tl)
        order = np.argsort(tt, kind="stable")
        tt, tl = tt[order], tl[order]
        idx = np.searchsorted(tt, t, side="right") - 1
        held = np.where(idx >= 0, tl[np.clip(idx, 0, max(len(tl) - 1, 0))], np.nan)
        present = np.nan_to_num(held, nan=0.0) > leak_min_kg_s
        truth_at_t = np.where(idx >= 0, held, np.nan)
    elif assume_no_leak:
        present = np.zeros_like(a)
        truth_at_t = np.zeros_like(t)

    keys = ("leak_detection_delay_s", "leak_detected", "false_alarms", "false_alarms_per_day",
            "leak_magnitude_error_kg_s", "leak_magnitude_bias_kg_s", "leak_free_s")
    if present is None or len(t) == 0:
        out.update(dict.fromkeys(keys))
        out["leak_detection_delays_s"] = []
        out["leak_episodes"] = None
        return out

    starts = np.flatnonzero(a & ~np.concatenate(([False], a[:-1])))
    out["false_alarms"] = int(np.count_nonzero(~present[starts]))
    leak_free_s = float(np.sum(dt[~present[:-1]])) if len(t) > 1 else 0.0
    out["leak_free_s"] = leak_free_s
    out["false_alarms_per_day"] = (
        out["false_alarms"] / (leak_free_s / DAY_S) if leak_free_s > 0 else None
    )
    leak_eps = alarm_episodes(t, present)
    out["leak_episodes"] = len(leak_eps)
    delays: list[float | None] = []
    after = np.zeros_like(a)
    for on, off in leak_eps:
        end = off if off > on else np.inf
        hit = np.flatnonzero(a & (t >= on) & (t <= end))
        if len(hit) == 0:
            delays.append(None)
            continue
        t_hit = float(t[hit[0]])
        delays.append(t_hit - on)
        after |= present & (t >= t_hit) & (t <= end)
    out["leak_detection_delays_s"] = delays
    if leak_eps:
        out["leak_detection_delay_s"] = delays[0]
        out["leak_detected"] = delays[0] is not None
    else:
        out["leak_detection_delay_s"] = None
        out["leak_detected"] = None
    if leak_est_kg_s is not None and bool(after.any()):
        est = _f64(leak_est_kg_s)
        _check_t(t, est)
        err = (est - truth_at_t)[after]
        err = err[np.isfinite(err)]
        out["leak_magnitude_error_kg_s"] = float(np.mean(np.abs(err))) if len(err) else None
        out["leak_magnitude_bias_kg_s"] = float(np.mean(err)) if len(err) else None
    else:
        out["leak_magnitude_error_kg_s"] = out["leak_magnitude_bias_kg_s"] = None
    return out


def advisory_kpis(
    t_s: ArrayLike, advisory_kg_s: ArrayLike, dcs_kg_s: ArrayLike, max_gap_s: float = 30.0
) -> dict[str, Any]:
    """How far the advisory spray demand is from what the DCS commanded, per tick.

    With ``d = advisory_kg_s - dcs_kg_s`` [kg/s] over samples where both are finite:
    ``advisory_dcs_mae_kg_s = mean |d|``, ``advisory_dcs_rms_kg_s = sqrt(mean d^2)``,
    ``advisory_dcs_max_abs_kg_s = max |d|``, ``advisory_dcs_bias_kg_s = mean d``, and
    ``advisory_dcs_spray_diff_kg = integral d dt`` (:func:`integrate`). None when no sample
    has both.
    """
    t, ua, ud = _f64(t_s), _f64(advisory_kg_s), _f64(dcs_kg_s)
    _check_t(t, ua, ud)
    d = ua - ud
    df = d[np.isfinite(d)]
    keys = ("advisory_dcs_mae_kg_s", "advisory_dcs_rms_kg_s", "advisory_dcs_max_abs_kg_s",
            "advisory_dcs_bias_kg_s", "advisory_dcs_spray_diff_kg")
    if len(df) == 0:
        return dict.fromkeys(keys)
    return {
        "advisory_dcs_mae_kg_s": float(np.mean(np.abs(df))),
        "advisory_dcs_rms_kg_s": rmse(df),
        "advisory_dcs_max_abs_kg_s": float(np.max(np.abs(df))),
        "advisory_dcs_bias_kg_s": float(np.mean(df)),
        "advisory_dcs_spray_diff_kg": integrate(t, d, max_gap_s),
    }
