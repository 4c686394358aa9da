"""PI-style exception reporting and swinging-door compression of one tag's samples.

A PI/AVEVA historian stores a tag in two stages:

1. *Exception reporting* (at the interface): a sample is sent when it differs from the last
   sent value by more than ``exc_dev``, or ``exc_max_s`` after the last one; when an
   exception follows a quiet stretch the sample before it is sent too (so the archive keeps
   the start of the change).
2. *Swinging-door compression* (at the archive): an event is archived only when the events
   since the last archived point no longer fit within ``+-comp_dev`` of one straight line
   from it, or when ``comp_max_s`` would pass since the last archived point.

Linear interpolation between archived analog points stays within ``comp_dev + 2 exc_dev`` of
every original sample, and archived points are at most ``comp_max_s`` apart (both tested).
Step tags (commands, setpoints; resampled by holding) use exception reporting only: the held
value is within ``exc_dev`` of every original sample.

Bad samples (NaN) are never compressed: the last good sample before them is archived, the
bad state is archived where it starts and repeated every ``comp_max_s`` while it lasts, and
the first good sample after it starts a new door. A gap (samples missing: more than 1.5
periods between consecutive times) ends the door the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Deadband:
    """Per-tag historian settings, in the tag's export units."""

    exc_dev: float  # exception deviation [export units]
    comp_dev: float  # compression deviation [export units]; unused for step tags
    exc_max_s: float = 60.0  # longest time between exception reports [s]; <= comp_max_s
    comp_max_s: float = 60.0  # longest time between archived points [s]
    step: bool = False  # step tag: exception reporting only, value held between points

    def __post_init__(self) -> None:
        if self.exc_dev < 0 or self.comp_dev < 0:
            raise ValueError("deadbands must be >= 0")
        if not 0 < self.exc_max_s <= self.comp_max_s:
            raise ValueError("need 0 < exc_max_s <= comp_max_s")


def _runs(t: list[float], bad: list[bool]) -> list[tuple[int, int, bool]]:
    """Split sample indices into maximal runs [i, j) of one kind (good/bad), no gap inside."""
    n = len(t)
    period = min((t[k + 1] - t[k] for k in range(n - 1)), default=1.0)
    gap = 1.5 * period
    runs: list[tuple[int, int, bool]] = []
    i = 0
    for k in range(1, n + 1):
        if k == n or bad[k] != bad[i] or t[k] - t[k - 1] > gap:
            runs.append((i, k, bad[i]))
            i = k
    return runs


def _good_run(t: list[float], v: list[float], db: Deadband) -> list[int]:
    """Archived indices of one contiguous run of good samples (relative to the run)."""
    n = len(t)
    # Exception stage.
    sent = [0]
    last_v, last_t = v[0], t[0]
    for k in range(1, n):
        if abs(v[k] - last_v) > db.exc_dev or t[k] - last_t >= db.exc_max_s:
            if not db.step and sent[-1] < k - 1:
                sent.append(k - 1)  # the sample before the exception
            sent.append(k)
            last_v, last_t = v[k], t[k]
    if db.step:
        if sent[-1] != n - 1:
            sent.append(n - 1)
        return sent
    # Swinging door over the exception events.
    keep = [0]
    a = 0  # anchor: last archived
    h = -1  # held: latest event, not yet archived
    s_hi = s_lo = 0.0
    dev = db.comp_dev
    for k in sent[1:]:
        dt = t[k] - t[a]
        if h < 0:
            s_hi = (v[k] + dev - v[a]) / dt
            s_lo = (v[k] - dev - v[a]) / dt
            h = k
            continue
        slope = (v[k] - v[a]) / dt
        if slope > s_hi or slope < s_lo or dt > db.comp_max_s:
            keep.append(h)  # the door closed on the held event: archive it
            a = h
            dt = t[k] - t[a]
            s_hi = (v[k] + dev - v[a]) / dt
            s_lo = (v[k] - dev - v[a]) / dt
        else:
            s_hi = min(s_hi, (v[k] + dev - v[a]) / dt)
            s_lo = max(s_lo, (v[k] - dev - v[a]) / dt)
        h = k
    if h > a:
        keep.append(h)  # the held snapshot is archived when the run ends...
    if keep[-1] != n - 1:
        keep.append(n - 1)  # ...and so is the run's last sample (within exc_dev of it)
    return keep


def compress(t_s: ArrayLike, value: ArrayLike, db: Deadband) -> NDArray[np.int64]:
    """Indices (increasing) of the samples a PI archive keeps.

    t_s: (n,) sample times [s], strictly increasing (missing samples = a gap);
    value: (n,) values in export units, NaN = bad. Returns an (m,) int64 index array.
    """
    t = [float(x) for x in np.asarray(t_s, dtype=float)]
    v = [float(x) for x in np.asarray(value, dtype=float)]
    if not t:
        return np.zeros(0, dtype=np.int64)
    bad = [x != x for x in v]
    keep: list[int] = []
    for i, j, is_bad in _runs(t, bad):
        if is_bad:
            last = -np.inf
            for k in range(i, j):
                if t[k] - last >= db.comp_max_s:
                    keep.append(k)
                    last = t[k]
        else:
            keep.extend(i + r for r in _good_run(t[i:j], v[i:j], db))
    return np.asarray(keep, dtype=np.int64)
