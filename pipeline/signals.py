"""Canonical signal names, their units and how they are resampled (DESIGN section 3)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray


class Resample(StrEnum):
    """How a signal is brought onto the tick grid."""

    LINEAR = "linear"  # analog measurement: linear between recorded values
    HOLD = "hold"  # command or setpoint: last value held (zero-order hold)


@dataclass(frozen=True)
class SignalInfo:
    name: str  # canonical signal name, as in message ``values``
    unit: str  # canonical unit after conversion
    resample: Resample  # interpolation rule on the tick grid
    description: str


SIGNALS: dict[str, SignalInfo] = {
    s.name: s
    for s in (
        SignalInfo("T_sh_out", "degC", Resample.LINEAR, "final SH outlet steam temperature (x1)"),
        SignalInfo("T_dsh_out", "degC", Resample.LINEAR, "DSH outlet steam temperature (x2)"),
        SignalInfo("T_dsh_in", "degC", Resample.LINEAR, "DSH inlet steam temperature (d4)"),
        SignalInfo("T_spray", "degC", Resample.LINEAR, "spray water temperature (d5)"),
        SignalInfo("m_steam", "kg/s", Resample.LINEAR, "steam flow into the DSH (d2)"),
        SignalInfo("u_cmd", "kg/s", Resample.HOLD, "DCS spray demand"),
        SignalInfo("m_spray", "kg/s", Resample.LINEAR, "measured spray water flow"),
        SignalInfo("T_gt", "degC", Resample.LINEAR, "GT exhaust temperature"),
        SignalInfo("P_gt", "MW", Resample.LINEAR, "GT load"),
        SignalInfo("T_sp", "degC", Resample.HOLD, "SH outlet temperature setpoint"),
        SignalInfo("m_fuel", "kg/s", Resample.LINEAR, "fuel flow (optional)"),
        SignalInfo("p_steam", "bar", Resample.LINEAR, "steam pressure (optional)"),
    )
}

REQUIRED_SIGNALS: tuple[str, ...] = (
    "T_sh_out",
    "T_dsh_out",
    "T_dsh_in",
    "T_spray",
    "m_steam",
    "u_cmd",
    "m_spray",
    "T_gt",
    "P_gt",
    "T_sp",
)
OPTIONAL_SIGNALS: tuple[str, ...] = ("m_fuel", "p_steam")

# Who cannot do their job on a tick where the signal is stale or bad (for the warnings of
# ``hrsg inspect`` and ``hrsg replay``; pipeline.historian.timing). Model inputs the estimator
# holds or defaults when missing (T_dsh_in, T_spray, P_gt) are not listed; nor is the gain
# service's use of T_dsh_out, for which the estimator's x2 stands in (ESTIMATED_BY).
USED_BY: dict[str, tuple[str, ...]] = {
    "T_sh_out": ("the estimator", "the controller", "the gain service"),
    "T_sp": ("the controller", "the gain service"),
    "T_gt": ("the controller's feedforward", "the gain service"),
    "m_steam": ("the gain service",),
    "T_dsh_out": ("the leak detector's leak-or-meter-offset test",),
    "u_cmd": ("the leak detector", "the estimator", "the gain service"),
    "m_spray": ("the leak detector", "the estimator"),
}
# Signals an unmeasured state estimate stands in for, and who uses it.
ESTIMATED_BY: dict[str, str] = {
    "T_dsh_out": "the gain service uses the estimator's x2 instead",
}

# Sample quality codes (PlantSample.quality values).
QUALITIES: tuple[str, ...] = ("good", "bad", "questionable", "substituted", "stale")
GOOD_QUALITIES: frozenset[str] = frozenset({"good", "substituted"})


# The same rule on quality codes (the historian reader's Q_* = index in QUALITIES).
USABLE_CODES: tuple[int, ...] = tuple(i for i, q in enumerate(QUALITIES) if q in GOOD_QUALITIES)


def is_usable(quality: str | None) -> bool:
    """True when a value of this quality may feed a measurement update or a control law."""
    return quality in GOOD_QUALITIES


def usable_value(values: Mapping[str, float | None], quality: Mapping[str, str], name: str
                 ) -> float | None:
    """The value of ``name`` in a sample if present, finite and of usable quality (a
    signal without a quality entry counts as good), else None."""
    v = values.get(name)
    if v is None or not is_usable(quality.get(name, "good")):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def usable_codes(codes: NDArray[np.int8]) -> NDArray[np.bool_]:
    """Element-wise :func:`is_usable` of quality codes (array of ``Q_*``)."""
    return np.isin(codes, USABLE_CODES)
