"""Gas turbine and upstream HRSG sections: GT load -> the final SH's boundary conditions.

A reduced-order model of what sits upstream of the final superheater, driven by the GT load
``P`` (MW). Each output is a static map of the load, seen through the lag of the plant
section that produces it (all lags first order, exact exponential discretisation)::

    T_gt*    = T_gt0 + k_T (P - P0)                    GT exhaust temperature   lag tau_T
    m_gas*   = m_gas0 + k_g (P - P0)                   exhaust gas flow         lag tau_g
    m_steam* = m_steam0 + k_s (P - P0)                 HP steam production      two lags
                                                       tau_e1 (evaporator metal and water),
                                                       tau_e2 (drum pressure storage)
    T_dsh_in* = T_in0 + a_T (T_gt - T_gt0)             primary SH outlet        lag tau_in
              + a_g (m_gas - m_gas0) - a_s (m_steam - m_steam0)
    T_spray* = T_w0 + k_w (P - P0)                     economiser / feedwater   lag tau_w
    p_steam* = p0 + k_p (P - P0)                       HP drum pressure         lag tau_p

The primary SH sees the exhaust at once but its steam flow only after the evaporator lag, so a
load increase first heats the DSH inlet more than it does at steady state: the plant
behaviour that makes a fixed-gain PI overshoot on GT ramps. The final-SH effect of the gas
temperature and flow is in :mod:`pipeline.plant.hifi`; with its defaults a +25 MW step
raises the open-loop SH outlet by about 10 degC (DESIGN section 5).

Step API: ``state = initial_state(p, P_mw)``; ``state, out = step(p, state, P_mw, dt_s)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class GTParams:
    """GT and upstream-HRSG parameters; defaults: a ~200 MW-class GT feeding 65 kg/s of HP
    steam at its 150 MW reference load."""

    P0_mw: float = 150.0  # reference GT load [MW]
    P_min_mw: float = 60.0  # lowest load the maps are meant for [MW]; loads are clipped
    P_max_mw: float = 210.0  # highest load the maps are meant for [MW]
    T_gt0_c: float = 600.0  # exhaust temperature at P0 [degC]
    k_T_c_per_mw: float = 0.6  # exhaust temperature rise per MW [degC/MW]
    tau_T_s: float = 15.0  # exhaust temperature lag (combustion + thermocouple rake) [s]
    m_gas0_kg_s: float = 480.0  # exhaust gas flow at P0 [kg/s]
    k_gas_kg_s_per_mw: float = 1.2  # exhaust flow per MW [kg/s/MW]
    tau_gas_s: float = 5.0  # exhaust flow lag (IGV and compressor) [s]
    m_steam0_kg_s: float = 65.0  # HP steam flow at P0 [kg/s]
    k_steam_kg_s_per_mw: float = 0.22  # HP steam flow per MW [kg/s/MW]
    tau_evap1_s: float = 35.0  # evaporator metal and water heat storage lag [s]
    tau_evap2_s: float = 80.0  # drum pressure (steam storage) lag [s]
    T_in0_c: float = 423.0  # DSH inlet (primary SH outlet) temperature at P0 [degC]
    a_T: float = 0.55  # DSH inlet rise per degC of exhaust temperature [-]
    a_gas_c_per_kg_s: float = 0.05  # DSH inlet rise per kg/s of exhaust flow [degC s/kg]
    a_steam_c_per_kg_s: float = 0.9  # DSH inlet fall per kg/s of steam flow [degC s/kg]
    tau_in_s: float = 60.0  # primary SH metal lag [s]
    T_w0_c: float = 165.0  # spray-water temperature at P0 [degC]
    k_w_c_per_mw: float = 0.2  # spray-water temperature per MW [degC/MW]
    tau_w_s: float = 300.0  # economiser / feedwater heater lag [s]
    p0_bar: float = 100.0  # HP steam pressure at P0 [bar]
    k_p_bar_per_mw: float = 0.05  # sliding-pressure slope [bar/MW]
    tau_p_s: float = 120.0  # drum pressure lag [s]

    def with_(self, **changes: float) -> GTParams:
        """A copy with some fields changed."""
        return replace(self, **changes)


@dataclass(frozen=True)
class GTState:
    """Lagged outputs of the GT/HRSG chain (the state of each first-order lag)."""

    T_gt_c: float  # GT exhaust temperature [degC]
    m_gas_kg_s: float  # exhaust gas flow [kg/s]
    m_evap_kg_s: float  # evaporator steam generation (first lag) [kg/s]
    m_steam_kg_s: float  # HP steam flow to the DSH (second lag) [kg/s]
    T_dsh_in_c: float  # DSH inlet temperature [degC]
    T_spray_c: float  # spray-water temperature [degC]
    p_steam_bar: float  # HP steam pressure [bar]


@dataclass(frozen=True)
class GTOutputs:
    """Boundary conditions of the final SH + DSH at one instant."""

    P_gt_mw: float  # GT load [MW] (the input, clipped to the model's range)
    T_gt_c: float  # GT exhaust temperature [degC]
    m_gas_kg_s: float  # exhaust gas flow [kg/s]
    m_steam_kg_s: float  # HP steam flow into the DSH [kg/s]
    T_dsh_in_c: float  # DSH inlet steam temperature [degC]
    T_spray_c: float  # spray-water temperature [degC]
    p_steam_bar: float  # HP steam pressure [bar]


def _clip_load(p: GTParams, P_mw: float) -> float:
    return min(max(P_mw, p.P_min_mw), p.P_max_mw)


def _dsh_inlet_target(p: GTParams, T_gt: float, m_gas: float, m_steam: float) -> float:
    return (
        p.T_in0_c
        + p.a_T * (T_gt - p.T_gt0_c)
        + p.a_gas_c_per_kg_s * (m_gas - p.m_gas0_kg_s)
        - p.a_steam_c_per_kg_s * (m_steam - p.m_steam0_kg_s)
    )


def initial_state(p: GTParams, P_mw: float) -> GTState:
    """Steady state at constant load ``P_mw``."""
    P = _clip_load(p, P_mw)
    dP = P - p.P0_mw
    T_gt = p.T_gt0_c + p.k_T_c_per_mw * dP
    m_gas = p.m_gas0_kg_s + p.k_gas_kg_s_per_mw * dP
    m_steam = p.m_steam0_kg_s + p.k_steam_kg_s_per_mw * dP
    return GTState(
        T_gt_c=T_gt,
        m_gas_kg_s=m_gas,
        m_evap_kg_s=m_steam,
        m_steam_kg_s=m_steam,
        T_dsh_in_c=_dsh_inlet_target(p, T_gt, m_gas, m_steam),
        T_spray_c=p.T_w0_c + p.k_w_c_per_mw * dP,
        p_steam_bar=p.p0_bar + p.k_p_bar_per_mw * dP,
    )


def outputs(p: GTParams, s: GTState, P_mw: float) -> GTOutputs:
    """The outputs carried by state ``s`` (load ``P_mw`` passed through, clipped)."""
    return GTOutputs(
        P_gt_mw=_clip_load(p, P_mw),
        T_gt_c=s.T_gt_c,
        m_gas_kg_s=s.m_gas_kg_s,
        m_steam_kg_s=s.m_steam_kg_s,
        T_dsh_in_c=s.T_dsh_in_c,
        T_spray_c=s.T_spray_c,
        p_steam_bar=s.p_steam_bar,
    )


def _lag(x: float, target: float, dt_s: float, tau_s: float) -> float:
    """Exact first-order lag update over ``dt_s`` with the input held: x -> target."""
    return target + (x - target) * math.exp(-dt_s / tau_s)


def step(p: GTParams, s: GTState, P_mw: float, dt_s: float) -> tuple[GTState, GTOutputs]:
    """Advance every lag by ``dt_s`` seconds with the load ``P_mw`` held; returns the new
    state and its outputs (module docstring equations)."""
    P = _clip_load(p, P_mw)
    dP = P - p.P0_mw
    T_gt = _lag(s.T_gt_c, p.T_gt0_c + p.k_T_c_per_mw * dP, dt_s, p.tau_T_s)
    m_gas = _lag(s.m_gas_kg_s, p.m_gas0_kg_s + p.k_gas_kg_s_per_mw * dP, dt_s, p.tau_gas_s)
    m_evap = _lag(
        s.m_evap_kg_s, p.m_steam0_kg_s + p.k_steam_kg_s_per_mw * dP, dt_s, p.tau_evap1_s
    )
    m_steam = _lag(s.m_steam_kg_s, m_evap, dt_s, p.tau_evap2_s)
    T_in = _lag(s.T_dsh_in_c, _dsh_inlet_target(p, T_gt, m_gas, m_steam), dt_s, p.tau_in_s)
    T_w = _lag(s.T_spray_c, p.T_w0_c + p.k_w_c_per_mw * dP, dt_s, p.tau_w_s)
    p_st = _lag(s.p_steam_bar, p.p0_bar + p.k_p_bar_per_mw * dP, dt_s, p.tau_p_s)
    new = GTState(T_gt, m_gas, m_evap, m_steam, T_in, T_w, p_st)
    return new, outputs(p, new, P)
