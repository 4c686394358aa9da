"""Where a fault starts inside an identification window (issue 15).

``hrsg replay`` identifies the model from the first hours of the file it replays; in a
post-event analysis the event is in that file, and a valve curve fitted across a leak's
onset learns the leak (the DCS closes the valve by about the leak, so the curve bends to
pass the same flow at a smaller demand). :func:`find_change` walks the window forward
instead: the valve curve (with its installed characteristic and extrapolation band,
:func:`~pipeline.leakage.valvefit.fit_valve_curve`) is fitted on a first stretch, then each
following block's flow residual ``r = m - observed_curve(v)`` is tested against it, the
band allowed for beyond the fitted range (``dz = sign(r) max(|r| - k band(v), 0)``, as the
detector does). A block whose mean ``dz`` exceeds both ``min_shift_kg_s`` and ``z`` standard
errors (the long-run residual scale over the block's ticks) is a change (beyond the fitted
range: below it a positive shift only, the signature of a leak the DCS closed the valve
against; above it twice the shift): its onset is the
tick that best splits the residual of that block and the one before into two means. A
block clearly without one (half of both limits) extends the data the curve is refitted on
whenever it took the demand beyond the range fitted so far; a block in between is not
learnt from (a change that began late in it shows in full in the next). The window is then
cut before the onset; a change inside the first stretch cannot be told apart and is not
reported. Pure numpy; the refits run on at most ``MAX_FIT_SAMPLES`` evenly spaced samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.leakage.valvefit import ValveFit, fit_valve_curve, lagged_demand

Vec = NDArray[np.float64]
MAX_FIT_SAMPLES = 4000


@dataclass(frozen=True)
class ChangeFinding:
    """A change of the valve residual inside a window."""

    index: int  # first tick of the changed behaviour (into the window's arrays)
    shift_kg_s: float  # mean residual change after the onset (+: more flow than the valve)
    z: float  # the block test's statistic
    fitted_until: int  # ticks the curve had been fitted on when the change was seen


def _fit(u: Vec, m: Vec, ok: NDArray[np.bool_], end: int, period_s: float,
         full_scale: float | None,
         lags: tuple[float, ...]) -> ValveFit:
    step = max(1, math.ceil(end / MAX_FIT_SAMPLES))
    sel = slice(0, end, step)
    # a decimated series is no longer one tick apart: the lag is applied beforehand
    return fit_valve_curve(u[sel], m[sel], ok[sel], period_s=period_s * step,
                           full_scale=full_scale, lags_s=lags)


def find_change(u: Vec, m: Vec, ok: NDArray[np.bool_], period_s: float, *,
                full_scale: float | None = None, initial_s: float = 1200.0,
                block_s: float = 300.0, z: float = 6.0, min_shift_kg_s: float = 0.1,
                band_sigmas: float = 2.0) -> ChangeFinding | None:
    """The first change of the valve residual after ``initial_s`` (module docstring), or
    None. ``u``, ``m`` (n,) demand and measured spray, ``ok`` both usable."""
    n = len(u)
    first = round(initial_s / period_s)
    blk = max(3, round(block_s / period_s))
    if n < first + blk or int(ok[:first].sum()) < 20:
        return None
    try:
        fit = fit_valve_curve(u[:first], m[:first], ok[:first], period_s=period_s,
                              full_scale=full_scale)
    except InputError:
        return None
    lag = fit.lag_s
    v = lagged_demand(np.where(np.isfinite(u), u, np.nan), period_s, lag)
    lo, hi = fit.demand_min, fit.demand_max
    fs = fit.full_scale or max(10.0, float(np.nanmax(u)))
    start = first
    while start + blk <= n:
        end = start + blk
        sel = ok[start:end] & np.isfinite(v[start:end])
        if sel.sum() >= 3:
            vv = v[start:end][sel]
            r = m[start:end][sel] - fit.observed_curve().flow_at(vv)
            if fit.band is not None:
                a = band_sigmas * np.interp(vv, fit.band.demand, fit.band.sigma)
                r = np.sign(r) * np.maximum(np.abs(r) - a, 0.0)
            mean = float(np.mean(r))
            se = fit.residual_lr_std_kg_s / math.sqrt(len(r))
            zz = abs(mean) / max(se, 1e-12)
            med = float(np.median(vv))
            # Beyond the fitted range the characteristic is extrapolated: below it only more
            # flow than the valve passes counts (a leak's signature: the DCS closed the
            # valve by about the leak; less flow there is the seat's dead zone the
            # characteristic may miss); above it only twice the shift.
            need = 2.0 * min_shift_kg_s if med > hi else min_shift_kg_s
            sign_ok = mean > 0 or med >= lo
            if sign_ok and abs(mean) > need and zz > z:
                return ChangeFinding(_onset(v, m, ok, fit, max(start - blk, 0), end), mean,
                                     zz, start)
            blk_lo, blk_hi = float(np.min(vv)), float(np.max(vv))
            quiet = abs(mean) < 0.5 * min_shift_kg_s and zz < 0.5 * z  # clearly no change
            if quiet and (blk_lo < lo - 0.02 * fs or blk_hi > hi + 0.02 * fs):  # new demand
                try:
                    fit = _fit(v, m, ok, end, period_s, full_scale, (0.0,))
                    lo, hi = fit.demand_min, fit.demand_max
                except InputError:
                    pass
        start = end
    return None


def _onset(v: Vec, m: Vec, ok: NDArray[np.bool_], fit: ValveFit, a: int, b: int) -> int:
    """The tick in [a, b) that best splits the residual into two means (least squares)."""
    idx = np.flatnonzero(ok[a:b] & np.isfinite(v[a:b])) + a
    if len(idx) < 4:
        return a
    r = m[idx] - fit.observed_curve().flow_at(v[idx])
    c = np.cumsum(r)
    tot = c[-1]
    k = np.arange(1, len(r))
    left = c[:-1] / k
    right = (tot - c[:-1]) / (len(r) - k)
    gain = k * (len(r) - k) / len(r) * (left - right) ** 2
    return int(idx[int(np.argmax(gain)) + 1])
