"""Spray-valve installed characteristic: DCS demand -> water flow through the valve.

A monotone piecewise-linear curve. The DCS demand ``u`` is in kg/s (or in % of travel, when
the curve was identified against a percentage); the flow is kg/s. A leak is water that flows
when the curve says none should: the measured spray is ``flow(u) + f``. On a real plant the
curve is identified from data (:mod:`pipeline.identify`), its value at zero demand being the
leak (or a meter offset) extrapolated to a shut valve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class ValveCurve:
    """``flow = interp(u, demand, flow)``, linear beyond the last points, never negative.

    demand: strictly increasing breakpoints of the DCS demand (kg/s or %).
    flow: non-decreasing valve flow at those breakpoints (kg/s), leak excluded.
    """

    demand: tuple[float, ...] = (0.0, 10.0)
    flow: tuple[float, ...] = (0.0, 10.0)

    def __post_init__(self) -> None:
        d = np.asarray(self.demand, dtype=float)
        q = np.asarray(self.flow, dtype=float)
        if d.ndim != 1 or d.shape != q.shape or len(d) < 2:
            raise ValueError("valve curve needs at least two (demand, flow) points")
        if np.any(np.diff(d) <= 0):
            raise ValueError("valve curve demand breakpoints must increase strictly")
        if np.any(np.diff(q) < 0):
            raise ValueError("valve curve flow must not decrease with demand")

    @classmethod
    def linear(cls, gain: float = 1.0, u_max: float = 10.0) -> ValveCurve:
        """Ideal linear valve: flow = gain * u on [0, u_max]."""
        return cls((0.0, u_max), (0.0, gain * u_max))

    def flow_at(self, u: ArrayLike) -> NDArray[np.float64]:
        """Valve flow for demand ``u`` (array or scalar), linear extrapolation, clipped >= 0."""
        d = np.asarray(self.demand)
        q = np.asarray(self.flow)
        x = np.asarray(u, dtype=float)
        y = np.interp(x, d, q)
        lo = x < d[0]
        hi = x > d[-1]
        if np.any(lo):
            s = (q[1] - q[0]) / (d[1] - d[0])
            y = np.where(lo, q[0] + s * (x - d[0]), y)
        if np.any(hi):
            s = (q[-1] - q[-2]) / (d[-1] - d[-2])
            y = np.where(hi, q[-1] + s * (x - d[-1]), y)
        result: NDArray[np.float64] = np.maximum(y, 0.0)
        return result

    def flow_of(self, u: float) -> float:
        """Scalar :meth:`flow_at`."""
        return float(self.flow_at(u))

    def slope(self, u: float) -> float:
        """d flow / d demand at ``u`` (the local valve gain)."""
        d = np.asarray(self.demand)
        q = np.asarray(self.flow)
        i = int(np.clip(np.searchsorted(d, u, side="right") - 1, 0, len(d) - 2))
        return float((q[i + 1] - q[i]) / (d[i + 1] - d[i]))
