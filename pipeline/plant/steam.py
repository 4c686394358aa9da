"""IAPWS-IF97 enthalpy tables for the plant's fast scalar property lookups.

The high-fidelity plant evaluates steam and water enthalpies several times per 1 s tick, so
the IAPWS-IF97 equations (package ``iapws``, about 250 us per state point) are tabulated once
per pressure on uniform grids and read back by linear interpolation in plain Python floats:

* superheated steam ``h(T)`` and its inverse ``T(h)`` at the steam pressure (region 2),
* compressed water ``h(T)`` at the spray-water pressure (region 1).

Grids: steam every 0.5 degC from ``T_sat + 2`` to 720 degC, water every 1 degC from 5 degC to
``T_sat - 2``; the inverse ``T(h)`` on a uniform 0.5 kJ/kg grid built from the forward table.
Interpolation error is below 0.01 degC away from the saturation line (tested against
``iapws``). Outside a grid the end segment is extrapolated linearly. Enthalpy in kJ/kg,
temperature in degC, pressure in bar.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

T_STEAM_MAX_C = 720.0  # top of the steam tables [degC]
T_WATER_MIN_C = 5.0  # bottom of the water table [degC]
DT_STEAM_C = 0.5  # steam grid step [degC]
DT_WATER_C = 1.0  # water grid step [degC]
DH_STEAM_KJ_KG = 0.5  # inverse-table grid step [kJ/kg]


def saturation_temperature_c(p_bar: float) -> float:
    """Saturation temperature at ``p_bar`` (IAPWS-IF97), degC."""
    from iapws import IAPWS97  # imported when used: it pulls in scipy (and argparse)

    return float(IAPWS97(P=p_bar / 10.0, x=1.0).T) - 273.15


def iapws_h_steam(T_c: float, p_bar: float) -> float:
    """Reference (slow) IAPWS-IF97 specific enthalpy of steam or water at (T, p), kJ/kg."""
    from iapws import IAPWS97

    return float(IAPWS97(P=p_bar / 10.0, T=T_c + 273.15).h)


def if97_h(T_c: float, p_bar: float) -> float:
    """IAPWS-IF97 specific enthalpy at (T, p), kJ/kg: the value of :func:`iapws_h_steam`
    (``iapws`` picks the region, and regions 1 and 2 are evaluated by its own basic
    equations, as ``IAPWS97(P, T)`` does) without the transport and other properties an
    ``IAPWS97`` object also computes: about 4x faster, for building the tables."""
    from iapws import iapws97

    T, P = T_c + 273.15, p_bar / 10.0
    region = iapws97._Bound_TP(T, P)
    if region == 1:
        return float(iapws97._Region1(T, P)["h"])
    if region == 2:
        return float(iapws97._Region2(T, P)["h"])
    return iapws_h_steam(T_c, p_bar)  # regions 3 and 5: the full object


def iapws_T_from_h(h_kj_kg: float, p_bar: float) -> float:
    """Reference (slow) IAPWS-IF97 temperature at (p, h), degC."""
    from iapws import IAPWS97

    return float(IAPWS97(P=p_bar / 10.0, h=h_kj_kg).T) - 273.15


class _Uniform:
    """Piecewise-linear y(x) on a uniform grid x0 + i dx, linear extrapolation at both ends."""

    __slots__ = ("dx", "inv_dx", "n", "slope", "x0", "y")

    def __init__(self, x0: float, dx: float, y: list[float]) -> None:
        self.x0 = x0
        self.dx = dx
        self.inv_dx = 1.0 / dx
        self.y = y
        self.n = len(y)
        self.slope = [(y[i + 1] - y[i]) * self.inv_dx for i in range(self.n - 1)]

    def __call__(self, x: float) -> float:
        s = (x - self.x0) * self.inv_dx
        i = int(s)
        if i < 0 or s < 0.0:
            i = 0
        elif i > self.n - 2:
            i = self.n - 2
        return self.y[i] + self.slope[i] * (x - self.x0 - i * self.dx)

    def derivative(self, x: float) -> float:
        s = (x - self.x0) * self.inv_dx
        i = min(max(int(s), 0), self.n - 2)
        return self.slope[i]


@dataclass(frozen=True)
class SteamTables:
    """Tabulated IF97 properties at one steam pressure and one spray-water pressure.

    Call :func:`steam_tables` (cached) rather than building this directly.
    """

    p_bar: float  # steam pressure of the tables [bar]
    p_water_bar: float  # spray-water pressure of the water table [bar]
    T_sat_c: float  # saturation temperature at p_bar [degC]
    _h_of_T: _Uniform  # superheated steam h(T) [kJ/kg]
    _T_of_h: _Uniform  # superheated steam T(h) [degC]
    _hw_of_T: _Uniform  # compressed water h(T) [kJ/kg]

    def h_steam(self, T_c: float) -> float:
        """Superheated steam enthalpy at the table pressure, kJ/kg, for ``T_c`` degC."""
        return self._h_of_T(T_c)

    def T_steam(self, h_kj_kg: float) -> float:
        """Superheated steam temperature at the table pressure, degC, for ``h`` kJ/kg."""
        return self._T_of_h(h_kj_kg)

    def cp_steam(self, T_c: float) -> float:
        """Isobaric heat capacity dh/dT of the steam at ``T_c``, kJ/(kg K) (table slope)."""
        return self._h_of_T.derivative(T_c)

    def h_water(self, T_c: float) -> float:
        """Compressed (spray) water enthalpy at the water pressure, kJ/kg, for ``T_c`` degC."""
        return self._hw_of_T(T_c)

    def mix(self, m_steam_kg_s: float, T_steam_c: float, w_kg_s: float, T_water_c: float) -> float:
        """Adiabatic mixing of steam and spray water; returns the outlet temperature, degC.

        Enthalpy balance: ``(m + w) h_out = m h_s(T_steam) + w h_w(T_water)``; the water is
        heated, evaporated and superheated to the common outlet state.
        """
        h = (m_steam_kg_s * self.h_steam(T_steam_c) + w_kg_s * self.h_water(T_water_c)) / (
            m_steam_kg_s + w_kg_s
        )
        return self.T_steam(h)


def steam_tables(p_bar: float = 100.0, p_water_bar: float = 125.0) -> SteamTables:
    """The IF97 tables of a pressure pair (about 0.1 s to build, and 0.3 s to import
    ``iapws`` and scipy the first time). Memoised per pressures (a pure function: the same
    tables whether remembered or not); tables built in another process are passed in
    (``HifiPlant(tables=...)``), not planted here.

    p_bar: steam pressure [bar]; p_water_bar: spray-water pressure [bar] (feed-pump side).
    """
    return _steam_tables(float(p_bar), float(p_water_bar))


@functools.lru_cache(maxsize=8)
def _steam_tables(p_bar: float, p_water_bar: float) -> SteamTables:
    return _build_tables(p_bar, p_water_bar)


def _build_tables(p_bar: float, p_water_bar: float) -> SteamTables:
    t_sat = saturation_temperature_c(p_bar)
    t_sat_w = saturation_temperature_c(p_water_bar)
    # Steam grid from just above saturation, aligned to the grid step.
    t0 = float(np.ceil((t_sat + 2.0) / DT_STEAM_C) * DT_STEAM_C)
    ts = np.arange(t0, T_STEAM_MAX_C + DT_STEAM_C / 2, DT_STEAM_C)
    hs = [if97_h(float(t), p_bar) for t in ts]
    h_of_T = _Uniform(t0, DT_STEAM_C, hs)
    # Inverse table on a uniform enthalpy grid, from the (monotone) forward table.
    h0 = float(np.ceil(hs[0] / DH_STEAM_KJ_KG) * DH_STEAM_KJ_KG)
    hg = np.arange(h0, hs[-1], DH_STEAM_KJ_KG)
    tg = np.interp(hg, np.asarray(hs), ts)
    T_of_h = _Uniform(h0, DH_STEAM_KJ_KG, [float(v) for v in tg])
    # Water grid, kept below the water's own saturation temperature (region 1).
    tw = np.arange(T_WATER_MIN_C, np.floor(t_sat_w - 2.0) + 0.5, DT_WATER_C)
    hw = [if97_h(float(t), p_water_bar) for t in tw]
    hw_of_T = _Uniform(T_WATER_MIN_C, DT_WATER_C, hw)
    return SteamTables(p_bar, p_water_bar, t_sat, h_of_T, T_of_h, hw_of_T)
