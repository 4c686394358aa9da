"""Unit conversion of historian values to the canonical units of :mod:`pipeline.signals`.

Every conversion here is affine, ``canonical = a * exported + b``; the tag map's ``scale`` and
``offset`` are applied after it (``value = canonical * scale + offset``), so a signal's whole
conversion is one affine map, :func:`affine_for`.

Canonical units: temperatures degC, mass flows kg/s, power MW, pressure bar. ``%`` is
percent of a valve's travel or of a flow meter's range and becomes kg/s through
``full_scale_kg_s`` (kg/s at 100 %). Pressures are converted as numbers only: gauge and
absolute are not told apart (use ``offset`` for that).
"""

from __future__ import annotations

from dataclasses import dataclass

LB_KG = 0.45359237  # kg per pound (exact, international avoirdupois pound)
PSI_BAR = 0.0689475729  # bar per psi


@dataclass(frozen=True)
class Unit:
    name: str  # spelling used in messages (DESIGN section 6)
    canonical: str  # canonical unit it converts to
    a: float  # canonical = a * exported + b
    b: float = 0.0


_UNITS: tuple[Unit, ...] = (
    Unit("degC", "degC", 1.0),
    Unit("degF", "degC", 5.0 / 9.0, -32.0 * 5.0 / 9.0),  # (F - 32) * 5/9
    Unit("K", "degC", 1.0, -273.15),
    Unit("kg/s", "kg/s", 1.0),
    Unit("kg/h", "kg/s", 1.0 / 3600.0),
    Unit("t/h", "kg/s", 1000.0 / 3600.0),  # metric tonnes per hour
    Unit("klb/h", "kg/s", 1000.0 * LB_KG / 3600.0),
    Unit("lb/h", "kg/s", LB_KG / 3600.0),
    Unit("lb/s", "kg/s", LB_KG),
    Unit("%", "kg/s", 1.0),  # times full_scale_kg_s / 100, see affine_for
    Unit("MW", "MW", 1.0),
    Unit("kW", "MW", 1e-3),
    Unit("bar", "bar", 1.0),
    Unit("mbar", "bar", 1e-3),
    Unit("MPa", "bar", 10.0),
    Unit("kPa", "bar", 1e-2),
    Unit("Pa", "bar", 1e-5),
    Unit("psi", "bar", PSI_BAR),
)

# Accepted spellings (compared case-insensitively, spaces removed) -> unit.
_ALIASES: dict[str, str] = {
    "degc": "degC", "°c": "degC", "c": "degC", "celsius": "degC", "deg.c": "degC",
    "degf": "degF", "°f": "degF", "f": "degF", "fahrenheit": "degF",
    "k": "K", "kelvin": "K",
    "kg/s": "kg/s", "kg/sec": "kg/s", "kgs": "kg/s",
    "kg/h": "kg/h", "kg/hr": "kg/h",
    "t/h": "t/h", "t/hr": "t/h", "tph": "t/h", "th": "t/h",
    "klb/h": "klb/h", "klb/hr": "klb/h", "kpph": "klb/h", "klbs/h": "klb/h", "klbs/hr": "klb/h",
    "lb/h": "lb/h", "lb/hr": "lb/h", "pph": "lb/h", "lbs/hr": "lb/h",
    "lb/s": "lb/s",
    "%": "%", "pct": "%", "percent": "%",
    "mw": "MW", "kw": "kW",
    "bar": "bar", "mbar": "mbar", "mpa": "MPa", "kpa": "kPa", "pa": "Pa", "psi": "psi",
}
_BY_NAME: dict[str, Unit] = {u.name: u for u in _UNITS}


def known_units() -> tuple[str, ...]:
    """Canonical spellings of every accepted unit."""
    return tuple(u.name for u in _UNITS)


def lookup(unit: str) -> Unit | None:
    """The unit for a spelling (case-insensitive, spaces ignored, ``°`` accepted); None if
    unknown. ``MW``/``mW`` and ``mbar``/``Mbar`` are read as MW and mbar."""
    key = unit.strip().replace(" ", "").lower()
    name = _ALIASES.get(key)
    return _BY_NAME[name] if name is not None else None


def affine_for(
    unit: Unit, *, scale: float = 1.0, offset: float = 0.0, full_scale_kg_s: float | None = None
) -> tuple[float, float]:
    """``(a, b)`` with ``value = a * exported + b`` in canonical units, tag-map scale and offset
    included: ``value = (u.a * x + u.b) * scale + offset`` (``%``: ``u.a = full_scale/100``).
    """
    a, b = unit.a, unit.b
    if unit.name == "%":
        if full_scale_kg_s is None:
            raise ValueError("unit % needs full_scale_kg_s")
        a = full_scale_kg_s / 100.0
    return a * scale, b * scale + offset
