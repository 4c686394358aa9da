"""Spray water from the desuperheater's energy balance (issue 15), IAPWS-IF97 enthalpies.

Where the DSH inlet and outlet steam temperatures and the spray water temperature are
measured, the water that enters the DSH follows from its energy balance, independently of
the valve curve and of the spray flow meter (steady state; flows kg/s, enthalpies kJ/kg)::

    m h_s(T_in, p) + w h_w(T_spray, p_w) = (m + w) h_s(T_out, p) + Q_loss

    w = (m (h_s(T_in) - h_s(T_out)) - Q_loss) / (h_s(T_out) - h_w(T_spray))

``m`` the steam flow into the DSH (``m_steam``), ``p`` the steam pressure (``p_steam``),
``p_w = p + spray_overpressure_bar`` the spray water's (the feed-pump side; 25 bar more or
less moves ``h_w`` by about 2 kJ/kg, under 0.1 % of ``h_out - h_w``), ``Q_loss`` the heat the
DSH loses to its surroundings [kW]. A leak is water that passed the seat: the balance sees it
as the meter does. A meter offset is not water: the balance does not see it. So

    m_spray - w        the meter against the balance: an offset of the meter (or an error of
                       the balance: heat loss, a thermocouple's bias), never a leak
    w - valve(v)       the water against the valve curve: a leak (or an error of the curve)

Enthalpies come from the plant's IAPWS-IF97 tables (:mod:`pipeline.plant.steam`), built at
grid pressures ``grid_bar`` apart and interpolated linearly in pressure between the two
around ``p`` (the tables themselves are 0.5 degC / 1 degC grids; together within 0.3 kJ/kg of
``iapws`` over the operating range, tested). The balance is undefined for wet steam at the
outlet: ``T_out`` must lie ``min_superheat_c`` above saturation.

:func:`flow_sensitivity` gives the balance's error per degC of error in the DSH temperature
difference (``dw / dT_out``): a thermocouple's bias of ``b`` degC shifts ``w`` by about
``m cp b / (h_out - h_w)``, which is what bounds how well the balance can tell a meter offset
present from the start from its own error (:mod:`pipeline.leakage.detector`).

Pure (the ``iapws`` package is imported when the first table is built); the tables of a
:class:`SteamProperties` are its own (no module state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.plant.steam import SteamTables, steam_tables

Vec = NDArray[np.float64]
GRID_BAR = 2.0  # pressure grid of the tables [bar]
SPRAY_OVERPRESSURE_BAR = 25.0  # spray water above the steam pressure [bar]
MIN_SUPERHEAT_C = 5.0  # outlet steam this far above saturation at least [degC]
P_RANGE_BAR = (5.0, 200.0)  # pressures the tables are built for [bar]


class SteamProperties:
    """IAPWS-IF97 enthalpies of steam and spray water at any pressure in ``P_RANGE_BAR``.

    ``h_steam(T, p)``, ``h_water(T, p)`` (the water at ``p + spray_overpressure_bar``),
    ``t_sat(p)``: linear in ``p`` between tables ``grid_bar`` apart, each built once (about
    0.1 s) when a pressure first needs it.
    """

    def __init__(self, grid_bar: float = GRID_BAR,
                 spray_overpressure_bar: float = SPRAY_OVERPRESSURE_BAR) -> None:
        if not (grid_bar > 0 and spray_overpressure_bar >= 0):
            raise ValueError("grid_bar must be > 0 and spray_overpressure_bar >= 0")
        self.grid_bar = float(grid_bar)
        self.spray_overpressure_bar = float(spray_overpressure_bar)
        self._tables: dict[int, SteamTables] = {}

    def _table(self, i: int) -> SteamTables:
        t = self._tables.get(i)
        if t is None:
            p = i * self.grid_bar
            t = self._tables[i] = steam_tables(p, p + self.spray_overpressure_bar)
        return t

    def _bracket(self, p_bar: float) -> tuple[SteamTables, SteamTables, float]:
        lo, hi = P_RANGE_BAR
        if not lo <= p_bar <= hi:
            raise ValueError(f"steam pressure {p_bar:g} bar outside {lo:g}-{hi:g} bar")
        s = p_bar / self.grid_bar
        i = math.floor(s)
        return self._table(i), self._table(i + 1), s - i

    def t_sat(self, p_bar: float) -> float:
        """Saturation temperature at ``p_bar`` [degC]."""
        a, b, x = self._bracket(p_bar)
        return a.T_sat_c + x * (b.T_sat_c - a.T_sat_c)

    def h_steam(self, T_c: float, p_bar: float) -> float:
        """Superheated steam at (T, p) [kJ/kg]."""
        a, b, x = self._bracket(p_bar)
        return a.h_steam(T_c) + x * (b.h_steam(T_c) - a.h_steam(T_c))

    def h_water(self, T_c: float, p_bar: float) -> float:
        """Spray water at ``T_c`` and ``p_bar + spray_overpressure_bar`` [kJ/kg]."""
        a, b, x = self._bracket(p_bar)
        return a.h_water(T_c) + x * (b.h_water(T_c) - a.h_water(T_c))

    def cp_steam(self, T_c: float, p_bar: float) -> float:
        """dh/dT of the steam at (T, p) [kJ/(kg K)]."""
        a, b, x = self._bracket(p_bar)
        return a.cp_steam(T_c) + x * (b.cp_steam(T_c) - a.cp_steam(T_c))


def spray_water(props: SteamProperties, m_steam: float, T_in: float, T_out: float,
                T_spray: float, p_bar: float, heat_loss_kw: float = 0.0,
                min_superheat_c: float = MIN_SUPERHEAT_C) -> float | None:
    """Water into the DSH from its energy balance (module docstring) [kg/s], or None where
    the balance is undefined: a non-finite input, a pressure outside ``P_RANGE_BAR``, wet
    steam at the outlet (``T_out < t_sat + min_superheat_c``), no steam flow, or spray water
    no colder than the outlet steam."""
    vals = (m_steam, T_in, T_out, T_spray, p_bar, heat_loss_kw)
    if not all(math.isfinite(v) for v in vals) or m_steam <= 0.0:
        return None
    lo, hi = P_RANGE_BAR
    if not lo <= p_bar <= hi:
        return None
    a, b, x = props._bracket(p_bar)
    t_sat = a.T_sat_c + x * (b.T_sat_c - a.T_sat_c)
    if T_out < t_sat + min_superheat_c or T_in < t_sat + min_superheat_c:
        return None
    h_in = a.h_steam(T_in) + x * (b.h_steam(T_in) - a.h_steam(T_in))
    h_out = a.h_steam(T_out) + x * (b.h_steam(T_out) - a.h_steam(T_out))
    h_w = a.h_water(T_spray) + x * (b.h_water(T_spray) - a.h_water(T_spray))
    den = h_out - h_w
    if den <= 0.0:
        return None
    return (m_steam * (h_in - h_out) - heat_loss_kw) / den


def spray_series(props: SteamProperties, m_steam: ArrayLike, T_in: ArrayLike,
                 T_out: ArrayLike, T_spray: ArrayLike, p_bar: ArrayLike,
                 heat_loss_kw: float = 0.0, min_superheat_c: float = MIN_SUPERHEAT_C) -> Vec:
    """:func:`spray_water` of each tick of (n,) arrays; NaN where undefined."""
    cols: Sequence[Vec] = [np.asarray(x, dtype=float) for x in (m_steam, T_in, T_out,
                                                                 T_spray, p_bar)]
    n = len(cols[0])
    out = np.full(n, np.nan)
    for k, (m, ti, to, ts, p) in enumerate(zip(*(c.tolist() for c in cols), strict=True)):
        w = spray_water(props, m, ti, to, ts, p, heat_loss_kw, min_superheat_c)
        if w is not None:
            out[k] = w
    return out


def flow_sensitivity(props: SteamProperties, m_steam: float, T_in: float, T_out: float,
                     T_spray: float, p_bar: float) -> float | None:
    """``|dw / dT_out|`` [kg/s per degC]: the balance's flow error per degC of error in the
    DSH outlet (or, nearly the same, inlet) temperature,
    ``m cp_out (h_in - h_w) / (h_out - h_w)^2``; None where the balance is undefined."""
    w = spray_water(props, m_steam, T_in, T_out, T_spray, p_bar, 0.0, 0.0)
    if w is None:
        return None
    h_in = props.h_steam(T_in, p_bar)
    h_out = props.h_steam(T_out, p_bar)
    h_w = props.h_water(T_spray, p_bar)
    cp = props.cp_steam(T_out, p_bar)
    return m_steam * cp * (h_in - h_w) / (h_out - h_w) ** 2
