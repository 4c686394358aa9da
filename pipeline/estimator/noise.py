"""Measurement-noise levels from a window of normal operation, for the estimator's ``R``.

A slowly varying signal plus white noise ``y_k = s_k + e_k``: the second difference
``d2_k = y_{k+1} - 2 y_k + y_{k-1}`` removes ``s`` up to its curvature and has variance
``6 sigma_e^2``, so the robust estimate is::

    sigma_e = 1.4826 * median(|d2 - median(d2)|) / sqrt(6)

(MAD scaled to a Gaussian std). Only triples of consecutive usable samples count. A signal
interpolated between sparse historian points has little second difference, so the result is
floored at ``floor`` (the instrument's resolution, given by the caller).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def measurement_noise_std(y: ArrayLike, usable: ArrayLike | None = None, floor: float = 0.0
                          ) -> float:
    """Robust white-noise std of samples ``y`` (n,) [signal units]; ``usable`` (n,) bool.

    Returns ``floor`` when fewer than 10 usable triples exist.
    """
    v = np.asarray(y, dtype=float)
    ok = np.isfinite(v) if usable is None else (np.asarray(usable, dtype=bool) & np.isfinite(v))
    if len(v) < 3:
        return float(floor)
    d2 = v[2:] - 2.0 * v[1:-1] + v[:-2]
    good = ok[2:] & ok[1:-1] & ok[:-2]
    d2 = d2[good]
    if len(d2) < 10:
        return float(floor)
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return max(1.4826 * mad / math.sqrt(6.0), float(floor))
