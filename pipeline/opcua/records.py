"""Data-change values -> the historian reader's RECORD rows (``pipeline.historian.spill``).

One OPC UA value (a data-change notification, or a HistoryRead value) becomes one record:
``t`` its source timestamp [UTC ns] (the server timestamp when the source gives none: the
caller says so once, in an event), ``value`` canonical units through the signal's unit,
scale and offset (:func:`pipeline.historian.units.affine_for`), ``raw`` the value as
served, ``qual`` from the StatusCode (:mod:`pipeline.opcua.status`), ``sid`` the index of
the status text in the caller's table, ``line`` the arrival number (duplicates of one
timestamp: the later arrival wins, as the later line does in a file).

A value that is not a number where a number is expected (a String, a null Variant) is a
bad record (value NaN, quality bad), counted by the caller: never a crash. Booleans count
as numbers (0/1), as a historian exports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.historian.spill import RECORD
from pipeline.historian.types import Q_BAD, SignalMap
from pipeline.historian.units import affine_for, lookup
from pipeline.opcua.status import quality_of_status


@dataclass(frozen=True)
class Conversion:
    """``value = a * served + b`` [canonical units] for one signal."""

    a: float
    b: float

    @classmethod
    def of(cls, sm: SignalMap) -> Conversion:
        unit = lookup(sm.unit)
        if unit is None:  # the tag-map parser has checked it
            raise ValueError(f"unknown unit {sm.unit!r}")
        a, b = affine_for(unit, scale=sm.scale, offset=sm.offset,
                          full_scale_kg_s=sm.full_scale_kg_s)
        return cls(a, b)


def as_number(value: object) -> float | None:
    """The served value as a float, or None when it is not a finite number."""
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float):
        x = float(value)
        return x if math.isfinite(x) else None
    return None


def make_records(t_ns: list[int], values: list[object], status: list[int], sid: list[int],
                 line0: int, conv: Conversion) -> tuple[NDArray[np.void], int]:
    """RECORD rows of one signal's values; also the number that were not numbers (each one
    a bad record). ``line0`` is the arrival number of the first."""
    n = len(t_ns)
    recs = np.zeros(n, dtype=RECORD)
    not_numbers = 0
    raw = np.full(n, np.nan)
    qual = np.zeros(n, dtype=np.int8)
    for i in range(n):
        x = as_number(values[i])
        q = quality_of_status(status[i])
        if x is None:
            if values[i] is not None or q != Q_BAD:  # a bad status with no value is normal
                not_numbers += 1
            q = Q_BAD
        else:
            raw[i] = x
        qual[i] = q
    recs["t"] = np.asarray(t_ns, dtype=np.int64)
    recs["line"] = np.arange(line0, line0 + n, dtype=np.int64)
    recs["raw"] = raw
    value = conv.a * raw + conv.b
    value[qual == Q_BAD] = np.nan  # a bad value is null (bad until the next good one)
    recs["value"] = value
    recs["qual"] = qual
    recs["sid"] = np.asarray(sid, dtype=np.int32)
    return recs, not_numbers
