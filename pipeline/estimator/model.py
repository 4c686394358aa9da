"""The estimator's discrete process and measurement models (the paper's equations, DESIGN 5).

State ``x = [x1, x2, f]``: SH outlet temperature (degC), DSH outlet temperature (degC), leak
(kg/s). Over one tick interval ``[t_{k-1}, t_k]`` the inputs of tick ``k-1`` are held (zero-order
hold) and the continuous model is integrated with classical RK4 in ``n`` equal substeps::

    w   = q_v + f                      water sprayed: valve flow q_v = valve(v) plus leak, kg/s
    D   = d2 + w                       DSH outlet steam flow d7, kg/s
    dx1 = K2 [ K1 d1 - ua ((x1 + x2)/2 - t_ref) + D (x2 - x1) - d3 ]
    dx2 = K3 [ D (d4 - x2) - w (d4 - d5 + h_evap_c) + m_in d6 ]
    df  = 0                            (random walk: the process noise Q drives it)

``n = ceil(dt lambda_max / courant)`` where ``lambda_max = max(K2 (D + ua/2), K3 D)`` (1/s) are
the model's two eigenvalues (its Jacobian in (x1, x2) is upper triangular), so RK4 stays far
inside its stability region for any tick length (1 s simulations, 30 s real exports).

Measurements (rows in :data:`MEASUREMENTS` order)::

    z = [ T_sh_out, T_dsh_out, m_spray ] = [ x1, x2, valve(v_k) + f ] + noise

linear in the state, ``H`` rows of the identity with the valve flow as a known offset.
``v`` is the DCS demand after the identified first-order valve lag ``v_k = v_{k-1} +
(1 - exp(-dt/tau)) (u_k - v_{k-1})`` (``tau = 0``: ``v_k = u_k``), the same recursion the
valve-curve fit and the leak detector use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve

MEASUREMENTS: tuple[str, str, str] = ("T_sh_out", "T_dsh_out", "m_spray")
STATE_NAMES: tuple[str, str, str] = ("x1", "x2", "leak_kg_s")
MAX_SUBSTEPS = 2000  # hard cap on RK4 substeps per tick (a multi-hour gap re-initialises)


@dataclass(frozen=True, slots=True)
class Held:
    """Inputs held over the next tick interval (values of the tick that starts it).

    Units: degC for temperatures, kg/s for flows, degC/s for ``dT_dsh_in_dt``.
    """

    u_cmd: float  # DCS spray demand [kg/s or % as the valve curve was identified]
    v_lag: float  # demand after the valve lag [same unit as u_cmd]
    q_valve: float  # valve flow valve(v_lag) [kg/s]
    T_gt: float  # GT exhaust temperature [degC]
    m_steam: float  # d2, DSH inlet steam flow [kg/s]
    T_dsh_in: float | None  # d4 [degC]; None = d4_0 + g4 (T_gt - T_gt0)
    T_spray: float  # d5 [degC]
    dT_dsh_in_dt: float  # d6 [degC/s]


@dataclass(frozen=True, slots=True)
class StepConstants:
    """Per-interval constants of the right-hand side (see module docstring)."""

    c1: float  # K1 d1 + ua t_ref - d3 [kg/s degC]
    half_ua: float  # ua / 2 [kg/s]
    d2_q: float  # d2 + q_v [kg/s]
    q_v: float  # valve flow [kg/s]
    d4: float  # DSH inlet temperature [degC]
    e: float  # d4 - d5 + h_evap_c [degC]
    g: float  # m_in d6 [kg degC/s]
    K2: float  # [1/kg]
    K3: float  # [1/kg]


def constants(p: PaperParams, held: Held) -> StepConstants:
    """Fold the held inputs and parameters into the constants of one interval."""
    d1 = p.d1_0 + p.g1 * (held.T_gt - p.T_gt0)  # heat input
    d4 = p.d4_0 + p.g4 * (held.T_gt - p.T_gt0) if held.T_dsh_in is None else held.T_dsh_in
    return StepConstants(
        c1=p.K1 * d1 + p.ua * p.t_ref - p.d3,
        half_ua=0.5 * p.ua,
        d2_q=held.m_steam + held.q_valve,
        q_v=held.q_valve,
        d4=d4,
        e=d4 - held.T_spray + p.h_evap_c,
        g=p.m_in * held.dT_dsh_in_dt,
        K2=p.K2,
        K3=p.K3,
    )


def substeps(c: StepConstants, f: float, dt_s: float, courant: float) -> int:
    """RK4 substeps for an interval of ``dt_s``: ``ceil(dt lambda_max / courant)``, >= 1."""
    D = c.d2_q + max(f, 0.0) + 1e-9
    lam = max(c.K2 * (D + c.half_ua), c.K3 * D)
    return max(1, min(MAX_SUBSTEPS, math.ceil(dt_s * lam / courant)))


def rk4(c: StepConstants, x1: float, x2: float, f: float, h: float, n: int) -> tuple[float, float]:
    """``n`` RK4 substeps of length ``h`` of (dx1, dx2) at fixed leak ``f``; plain floats."""
    K2, K3, c1, hu, g = c.K2, c.K3, c.c1, c.half_ua, c.g
    D = c.d2_q + f  # outlet flow d2 + q_v + f
    w = c.q_v + f  # water sprayed
    b = c.d4 * D - w * c.e + g  # dx2 = K3 (b - D x2)
    h2 = 0.5 * h
    h6 = h / 6.0
    for _ in range(n):
        a1 = K2 * (c1 - hu * (x1 + x2) + D * (x2 - x1))
        b1 = K3 * (b - D * x2)
        y1, y2 = x1 + h2 * a1, x2 + h2 * b1
        a2 = K2 * (c1 - hu * (y1 + y2) + D * (y2 - y1))
        b2 = K3 * (b - D * y2)
        y1, y2 = x1 + h2 * a2, x2 + h2 * b2
        a3 = K2 * (c1 - hu * (y1 + y2) + D * (y2 - y1))
        b3 = K3 * (b - D * y2)
        y1, y2 = x1 + h * a3, x2 + h * b3
        a4 = K2 * (c1 - hu * (y1 + y2) + D * (y2 - y1))
        b4 = K3 * (b - D * y2)
        x1 = x1 + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        x2 = x2 + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    return x1, x2


def fx(
    p: PaperParams, x: NDArray[np.float64], dt_s: float, held: Held, n: int
) -> NDArray[np.float64]:
    """Transition of one state ``x`` (3,) over ``dt_s`` in ``n`` RK4 substeps -> (3,).

    This is the per-point form handed to filterpy's UKF in the differential tests;
    :func:`fx_sigmas` is the same arithmetic over all sigma points at once.
    """
    c = constants(p, held)
    a, b = rk4(c, float(x[0]), float(x[1]), float(x[2]), dt_s / n, n)
    return np.array([a, b, float(x[2])])


def fx_sigmas(
    c: StepConstants, X: NDArray[np.float64], dt_s: float, n: int
) -> NDArray[np.float64]:
    """Transition of every row of ``X`` (m, 3) -> (m, 3); the leak column is unchanged."""
    h = dt_s / n
    rows = X.tolist()
    out = [(*rk4(c, r[0], r[1], r[2], h, n), r[2]) for r in rows]
    return np.array(out)


def hx(x: NDArray[np.float64], q_valve: float, rows: tuple[int, ...]) -> NDArray[np.float64]:
    """Measurement function: the ``rows`` of ``[x1, x2, q_valve + f]`` -> (len(rows),)."""
    full = (float(x[0]), float(x[1]), q_valve + float(x[2]))
    return np.array([full[i] for i in rows])


def lag_step(v_prev: float, u: float, dt_s: float, tau_s: float) -> float:
    """First-order lag ``v_k = v_{k-1} + (1 - exp(-dt/tau)) (u_k - v_{k-1})``; tau 0 = none."""
    if tau_s <= 0.0:
        return u
    return v_prev + (1.0 - math.exp(-dt_s / tau_s)) * (u - v_prev)


def valve_flow(valve: ValveCurve, v: float) -> float:
    """Scalar valve flow (kg/s) of the lagged demand ``v`` (fast path of ValveCurve.flow_of)."""
    d = valve.demand
    q = valve.flow
    if v <= d[0]:
        y = q[0] + (q[1] - q[0]) / (d[1] - d[0]) * (v - d[0])
    elif v >= d[-1]:
        y = q[-1] + (q[-1] - q[-2]) / (d[-1] - d[-2]) * (v - d[-1])
    else:
        i = 1
        while d[i] < v:
            i += 1
        y = q[i - 1] + (q[i] - q[i - 1]) / (d[i] - d[i - 1]) * (v - d[i - 1])
    return y if y > 0.0 else 0.0
