"""Peak-preserving decimation of long series for plots.

A 24 h run at 1 s is 86,400 points per trace; a browser plot needs a few thousand. Plain
subsampling would hide exactly what a plant engineer looks for (the overshoot peak, the
spray spike), so each bucket keeps its minimum and its maximum sample, and one missing
sample when it has any, so line gaps stay gaps.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def minmax_indices(y: NDArray[np.float64], max_points: int) -> NDArray[np.int64]:
    """Indices (increasing) of the samples kept from ``y`` (n,).

    All of them when ``n <= max_points``; otherwise ``y`` is cut into
    ``b = max(1, max_points // 2)`` consecutive buckets of ``ceil(n / b)`` samples and each
    bucket keeps the index of its minimum, of its maximum (first occurrence) and of its first
    NaN, if any. At most ``3 b`` indices; the global minimum and maximum are always kept.
    """
    n = len(y)
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    b = max(1, max_points // 2)
    size = -(-n // b)
    pad = b * size - n
    v = np.concatenate([np.asarray(y, dtype=np.float64), np.full(pad, np.nan)]).reshape(b, size)
    nan = np.isnan(v)
    base = np.arange(b, dtype=np.int64) * size
    lo = base + np.argmin(np.where(nan, np.inf, v), axis=1)
    hi = base + np.argmax(np.where(nan, -np.inf, v), axis=1)
    has_nan = nan.any(axis=1)
    gap = (base + np.argmax(nan, axis=1))[has_nan]
    idx = np.unique(np.concatenate([lo, hi, gap]))
    out: NDArray[np.int64] = idx[idx < n].astype(np.int64)
    return out


def decimate(
    t: NDArray[np.int64], y: FloatArray, max_points: int = 2000
) -> tuple[NDArray[np.int64], FloatArray]:
    """``(t, y)`` reduced by :func:`minmax_indices`; shapes (m,), m <= 1.5 max_points."""
    idx = minmax_indices(y, max_points)
    return t[idx], y[idx]
