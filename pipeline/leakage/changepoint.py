"""Where a fault starts inside an identification window (issue 15).

``hrsg replay`` identifies the model from the first hours of the file it replays; in a
post-event analysis the event is in that file, and a valve curve fitted across a leak's
onset learns the leak (the DCS closes the valve by about the leak, so the curve bends to
pass the same flow at a smaller demand), while the residual's scale, inflated by the step,
sets an absurd CUSUM threshold. :func:`find_change` walks the window forward instead, block
by block (``block_s``) after a first stretch (``initial_s``), on two residuals:

- **valve**: ``r = m - observed_curve(v)``, the meter against the valve curve fitted so far
  (with its installed characteristic and extrapolation band,
  :func:`~pipeline.leakage.valvefit.fit_valve_curve`), the band allowed for beyond the fitted
  range (``dz = sign(r) max(|r| - k band(v), 0)``, as the detector does): a leak or a meter
  offset. Beyond the fitted range below it a positive shift only counts (the signature of a
  leak the DCS closed the valve against), above it twice the shift; where the balance judges
  the block and the meter stays on it, a positive shift only counts anywhere (less water
  than the curve is no leak, and a meter offset would move the balance). Where the first
  stretch holds the demand at one value (a valve held shut: no curve can be fitted), the
  meter's level there is the reference at exactly that demand (any other opening may pass
  flow), and a block at another demand cannot be judged by the valve (it is learnt from
  when the balance has nothing against it; the first curve then finds the valve's lag);
- **balance** (where the energy balance is measured, :mod:`pipeline.leakage.energy`):
  ``d = m - w_E``, the meter against the water the DSH temperatures imply, against its level
  in the first stretch: independent of the valve curve, so a meter offset shows whatever the
  demand did (a leak does not: it is water, seen by both).

A block whose mean shift exceeds both ``min_shift_kg_s`` and ``z`` standard errors (the
long-run scale of that residual over the block's ticks) is a change; its onset is the tick
that best splits that residual over this block and the one before into two means (a step
that began late in the one before shows in full in this one). A block clearly without one
(half of both limits, on every residual that can judge it) extends the data the curve is
refitted on whenever it took the demand beyond the range fitted so far. The window is then
cut before the onset; a change inside the first stretch cannot be told apart and is not
reported (a meter offset present from the start among them). Pure numpy; the refits run on
at most ``MAX_FIT_SAMPLES`` evenly spaced samples.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.leakage.valvefit import (
    DEFAULT_LAGS_S,
    ValveFit,
    fit_valve_curve,
    lagged_demand,
    long_run_std,
)

Vec = NDArray[np.float64]
Mask = NDArray[np.bool_]
MAX_FIT_SAMPLES = 4000
LEVEL_TOL = 0.02  # demand beyond the fitted range by this share of full scale is new


@dataclass(frozen=True)
class ChangeFinding:
    """A change of the valve residual, or of the meter against the balance, in a window."""

    index: int  # first tick of the changed behaviour (into the window's arrays)
    shift_kg_s: float  # mean residual after the onset minus before it (+: more flow)
    z: float  # the block test's statistic
    fitted_until: int  # ticks the curve had been fitted on when the change was seen
    channel: str = "valve"  # "valve": meter vs valve curve; "balance": meter vs energy balance


@dataclass
class _Valve:
    """What the valve residual is judged against: a fitted curve, or a held demand's level."""

    fit: ValveFit | None  # None: the level model
    level: float = 0.0  # level model: the meter at the held demand [kg/s]
    at: float = 0.0  # level model: the held demand
    lr: float = 0.0  # long-run residual std [kg/s]
    lo: float = 0.0  # demand range fitted
    hi: float = 0.0


def _fit(u: Vec, m: Vec, ok: Mask, end: int, period_s: float, full_scale: float | None,
         lags: tuple[float, ...]) -> ValveFit:
    step = max(1, math.ceil(end / MAX_FIT_SAMPLES))
    sel = slice(0, end, step)
    # a decimated series is no longer one tick apart: the lag is applied beforehand
    return fit_valve_curve(u[sel], m[sel], ok[sel], period_s=period_s * step,
                           full_scale=full_scale, lags_s=lags)


def _of_fit(fit: ValveFit) -> _Valve:
    return _Valve(fit, lr=fit.residual_lr_std_kg_s, lo=fit.demand_min, hi=fit.demand_max)


def _held(x: Vec, at: float) -> bool:
    """Every demand in ``x`` is the held one: a held (shut) DCS output is one value; any
    other opening may pass flow (a quick-opening trim passes a good part of its flow in the
    first per cent of travel), so it is not "the same" demand."""
    return bool(np.all(np.abs(x - at) <= 1e-9 * max(1.0, abs(at))))


def _level(u: Vec, m: Vec, ok: Mask) -> _Valve | None:
    """The level model of a stretch whose demand does not vary; None when it does."""
    us, ms = u[ok], m[ok]
    if len(us) < 20 or not _held(us, float(us[0])):
        return None
    level = float(np.median(ms))
    lr = long_run_std(ms - level)
    if not math.isfinite(lr):
        lr = float(np.std(ms))
    return _Valve(None, level=level, at=float(us[0]), lr=max(lr, 1e-6), lo=float(us[0]),
                  hi=float(us[0]))


def _residual(vl: _Valve, vv: Vec, mm: Vec, band_sigmas: float) -> tuple[Vec, bool]:
    """(residual of the meter against ``vl``, whether ``vl`` can judge these demands)."""
    if vl.fit is None:
        return mm - vl.level, _held(vv, vl.at)
    fit = vl.fit
    r = mm - fit.observed_curve().flow_at(vv)
    if fit.band is not None:
        a = band_sigmas * np.interp(vv, fit.band.demand, fit.band.sigma)
        r = np.sign(r) * np.maximum(np.abs(r) - a, 0.0)
    return r, True


def find_change(u: Vec, m: Vec, ok: Mask, period_s: float, *,
                water: Vec | None = None, full_scale: float | None = None,
                initial_s: float = 1200.0, block_s: float = 300.0, z: float = 6.0,
                min_shift_kg_s: float = 0.1, band_sigmas: float = 2.0) -> ChangeFinding | None:
    """The first change of the valve residual, or of the meter against the energy balance,
    after ``initial_s`` (module docstring), or None. ``u``, ``m`` (n,) demand and measured
    spray, ``ok`` both usable; ``water`` (n,) the balance's water
    (:func:`pipeline.leakage.energy.spray_series`, NaN where undefined), None: not measured."""
    n = len(u)
    first = round(initial_s / period_s)
    blk = max(3, round(block_s / period_s))
    if n < first + blk or int(ok[:first].sum()) < 20:
        return None
    fs = full_scale or max(10.0, float(np.nanmax(u)))
    vl: _Valve | None
    try:
        vl = _of_fit(fit_valve_curve(u[:first], m[:first], ok[:first], period_s=period_s,
                                     full_scale=full_scale))
        lag = vl.fit.lag_s if vl.fit is not None else 0.0
    except InputError:
        vl, lag = _level(u[:first], m[:first], ok[:first]), 0.0
    u_raw = np.where(np.isfinite(u), u, np.nan)
    v = lagged_demand(u_raw, period_s, lag)
    # The meter against the balance: its level over the first stretch is the reference.
    d = None if water is None else np.where(ok & np.isfinite(water), m - (
        water if water is not None else 0.0), np.nan)
    d_ref = d_lr = math.nan
    if d is not None:
        d0 = d[:first][np.isfinite(d[:first])]
        if len(d0) >= 20:
            d_ref = float(np.median(d0))
            lr = long_run_std(d[:first] - d_ref, np.isfinite(d[:first]))
            d_lr = max(lr if math.isfinite(lr) else float(np.std(d0)), 1e-6)
    start = first
    while start + blk <= n:
        end = start + blk
        changed: ChangeFinding | None = None
        quiet = True
        on_balance = False  # the balance judged this block: the meter moved by < half a shift
        # balance channel
        if math.isfinite(d_ref) and d is not None:
            db = d[start:end]
            db = db[np.isfinite(db)]
            if len(db) >= 3:
                mean = float(np.mean(db)) - d_ref
                zz = abs(mean) / max(d_lr / math.sqrt(len(db)), 1e-12)
                if abs(mean) > min_shift_kg_s and zz > z:
                    k, shift = _onset(d - d_ref, max(start - blk, 0), end)
                    changed = ChangeFinding(k, shift, zz, start, "balance")
                quiet = abs(mean) < 0.5 * min_shift_kg_s and zz < 0.5 * z
                on_balance = abs(mean) < 0.5 * min_shift_kg_s
        # valve channel
        sel = ok[start:end] & np.isfinite(v[start:end])
        judged = False
        if changed is None and vl is not None and sel.sum() >= 3:
            vv = v[start:end][sel]
            r, judged = _residual(vl, vv, m[start:end][sel], band_sigmas)
            if judged:
                mean = float(np.mean(r))
                zz = abs(mean) / max(vl.lr / math.sqrt(len(r)), 1e-12)
                med = float(np.median(vv))
                # Beyond the fitted range the characteristic is extrapolated: below it only
                # more flow than the valve passes counts (a leak's signature: the DCS closed
                # the valve by about the leak; less flow there is the seat's dead zone the
                # characteristic may miss); above it only twice the shift. Less flow than
                # the curve with the meter still on the balance is neither a leak (more
                # water) nor a meter offset (the balance would see it): the curve's misfit
                # (a positioner's lag unlike a dead time, a range seen on one ramp only).
                need = 2.0 * min_shift_kg_s if med > vl.hi else min_shift_kg_s
                sign_ok = mean > 0 or (med >= vl.lo and not on_balance)
                if sign_ok and abs(mean) > need and zz > z:
                    k, shift = _onset(_raw_residual(vl, v, m, ok), max(start - blk, 0), end)
                    changed = ChangeFinding(k, shift, zz, start)
                quiet = quiet and abs(mean) < 0.5 * min_shift_kg_s and zz < 0.5 * z
        if changed is not None:
            return changed
        if quiet:
            vv_all = v[start:end][sel]
            if len(vv_all) and (vl is None or not judged or float(np.min(vv_all)) < vl.lo
                                - LEVEL_TOL * fs or float(np.max(vv_all)) > vl.hi
                                + LEVEL_TOL * fs):  # new demand: learn from it
                with contextlib.suppress(InputError):  # too little to fit yet: keep the last
                    if vl is None or vl.fit is None:
                        # a held demand has no lag: the first curve finds it (a ramp seen
                        # with the wrong lag bends the curve, and the next steady block
                        # reads as a change)
                        first_fit = _fit(u_raw, m, ok, end, period_s, full_scale,
                                         DEFAULT_LAGS_S)
                        v = lagged_demand(u_raw, period_s, first_fit.lag_s)
                        vl = _of_fit(first_fit)
                    else:
                        vl = _of_fit(_fit(v, m, ok, end, period_s, full_scale, (0.0,)))
        start = end
    return None


def _raw_residual(vl: _Valve, v: Vec, m: Vec, ok: Mask) -> Vec:
    """The meter against ``vl`` on every tick (NaN where unusable), the band not allowed for."""
    out = np.full(len(v), np.nan)
    sel = ok & np.isfinite(v)
    if vl.fit is None:
        out[sel] = m[sel] - vl.level
    else:
        out[sel] = m[sel] - vl.fit.observed_curve().flow_at(v[sel])
    return out


def _onset(r: Vec, a: int, b: int) -> tuple[int, float]:
    """The tick in [a, b) that best splits the finite residual ``r`` into two means (least
    squares), and the difference of the two means (after - before)."""
    idx = np.flatnonzero(np.isfinite(r[a:b])) + a
    if len(idx) < 4:
        return a, float(np.mean(r[idx])) if len(idx) else 0.0
    x = r[idx]
    c = np.cumsum(x)
    tot = c[-1]
    k = np.arange(1, len(x))
    left = c[:-1] / k
    right = (tot - c[:-1]) / (len(x) - k)
    gain = k * (len(x) - k) / len(x) * (left - right) ** 2
    j = int(np.argmax(gain))
    return int(idx[j + 1]), float(right[j] - left[j])
