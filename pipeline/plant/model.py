"""The paper's superheater + desuperheater model (DESIGN section 5), with the leak ``f``.

States ``x1`` (SH outlet temperature, degC) and ``x2`` (DSH outlet temperature, degC); input
``u`` (commanded spray, kg/s); fault ``f >= 0`` (leak, kg/s)::

    dx1/dt = K2 [ K1 d1 + d7 (x2 - x1) - d3 ]                      (SH energy balance)
    dx2/dt = K3 [ (d2 + u + f)(d4 - x2) - (u + f)(d4 - d5) + m_in d6 ] + dx2_NARX
    d7 = d2 + u + f                     outlet flow, kg/s
    d1 = d1_0 + g1 (T_gt - T_gt0)       heat input (GT exhaust proxy)
    d4 = d4_0 + g4 (T_gt - T_gt0)       DSH inlet temperature, when not measured

Two optional physical extensions, both zero by default so the defaults are the paper's
equations exactly:

* ``h_evap_c`` adds the spray water's heat of evaporation to the mixing term, expressed as a
  temperature (latent heat / steam Cp, degC): ``(u + f)(d4 - d5 + h_evap_c)``. The paper's
  constant-Cp mixing ignores it, which under-predicts the cooling per kg/s several-fold.
* ``ua`` lets the heat picked up in the final SH fall as the steam gets hotter (a heat
  exchanger, not a fixed heat source): ``K1 d1 - ua ((x1 + x2)/2 - t_ref)``, kg/s. It gives
  the attenuation a real final SH has between DSH-outlet and SH-outlet disturbances.

Everything is written with plain arithmetic so the same functions take floats or numpy
arrays (broadcasting). The torch twin used by the PINN mirrors :func:`derivatives`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

ArrayOrFloat = TypeVar("ArrayOrFloat", float, NDArray[np.float64])

# NARX hook: dx2 correction from (params, x1, x2, u, f, disturbances) -> degC/s.
NarxTerm = Callable[..., Any]


@dataclass(frozen=True)
class PaperParams:
    """Parameters of the paper's model. Units in brackets; defaults give a plausible HRSG
    final SH at the paper's nominal point (65 kg/s steam, 517 degC, spray about 2.5 kg/s)."""

    K1: float = 1.0  # H/Cp: heat input d1 -> SH energy balance [kg/s per unit of d1 * degC]
    K2: float = 1.0 / 7000.0  # 1/(rho_s V_s): lumped SH steam + metal inertia [1/kg]
    K3: float = 1.0 / 450.0  # 1/m_out: lumped DSH mixing volume inertia [1/kg]
    d1_0: float = 3972.0  # heat input at T_gt0 [kg/s * degC after K1]
    g1: float = 19.0  # heat input per degC of GT exhaust [kg/s * degC / degC]
    T_gt0: float = 600.0  # GT exhaust reference temperature [degC]
    d4_0: float = 470.0  # DSH inlet temperature at T_gt0, when not measured [degC]
    g4: float = 0.55  # DSH inlet temperature per degC of GT exhaust [-]
    d3: float = 0.0  # metal heat storage term [kg/s * degC]; steady state 0
    m_in: float = 0.0  # weight of dT_dsh_in/dt in the DSH balance [kg]
    h_evap_c: float = 0.0  # spray heat of evaporation as a temperature [degC]; 0 = paper
    ua: float = 0.0  # SH heat-pickup fall-off with steam temperature [kg/s]; 0 = paper
    t_ref: float = 480.0  # reference mean steam temperature for ``ua`` [degC]
    u_max: float = 10.0  # spray valve limit [kg/s]

    def with_(self, **changes: float) -> PaperParams:
        """A copy with some fields changed."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, float]) -> PaperParams:
        """Build from a mapping of field names; unknown names are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise KeyError(f"unknown model parameter(s): {', '.join(unknown)}")
        return cls(**{k: float(v) for k, v in data.items()})


@dataclass(frozen=True)
class Disturbances:
    """Measured disturbances of one instant (floats) or a trajectory (arrays).

    ``T_dsh_in`` None means: use the ``d4_0 + g4 (T_gt - T_gt0)`` relation.
    """

    T_gt: Any  # GT exhaust temperature [degC]
    m_steam: Any  # d2, inlet steam flow [kg/s]
    T_spray: Any  # d5, spray water temperature [degC]
    T_dsh_in: Any = None  # d4, DSH inlet temperature [degC]
    dT_dsh_in_dt: Any = 0.0  # d6, [degC/s]


def heat_input(p: PaperParams, T_gt: ArrayOrFloat) -> ArrayOrFloat:
    """d1 = d1_0 + g1 (T_gt - T_gt0)."""
    return p.d1_0 + p.g1 * (T_gt - p.T_gt0)


def dsh_inlet(p: PaperParams, T_gt: ArrayOrFloat) -> ArrayOrFloat:
    """d4 = d4_0 + g4 (T_gt - T_gt0), the DSH inlet temperature when it is not measured."""
    return p.d4_0 + p.g4 * (T_gt - p.T_gt0)


def derivatives(
    p: PaperParams,
    x1: Any,
    x2: Any,
    u: Any,
    f: Any,
    d: Disturbances,
    narx: NarxTerm | None = None,
) -> tuple[Any, Any]:
    """(dx1/dt, dx2/dt) in degC/s of the paper's equations (module docstring)."""
    d1 = heat_input(p, d.T_gt)
    d2 = d.m_steam
    d4 = dsh_inlet(p, d.T_gt) if d.T_dsh_in is None else d.T_dsh_in
    d5 = d.T_spray
    w = u + f  # water actually sprayed: commanded plus leak
    d7 = d2 + w  # outlet steam flow
    pickup = p.K1 * d1 - p.ua * (0.5 * (x1 + x2) - p.t_ref)  # heat picked up in the final SH
    dx1 = p.K2 * (pickup + d7 * (x2 - x1) - p.d3)
    dx2 = p.K3 * ((d2 + w) * (d4 - x2) - w * (d4 - d5 + p.h_evap_c) + p.m_in * d.dT_dsh_in_dt)
    if narx is not None:
        dx2 = dx2 + narx(p, x1, x2, u, f, d)
    return dx1, dx2


def steady_state(p: PaperParams, u: float, f: float, d: Disturbances) -> tuple[float, float]:
    """Equilibrium (x1, x2) for constant inputs (no NARX term, d3 and d6 as given).

    From dx2 = 0: x2 = d4 - w (d4 - d5 + h_evap_c) / (d2 + w) (+ m_in d6 / (d2 + w)).
    From dx1 = 0: x1 (d7 + ua/2) = K1 d1 + ua (t_ref - x2/2) + d7 x2 - d3.
    """
    d1 = float(heat_input(p, float(d.T_gt)))
    d4 = float(dsh_inlet(p, float(d.T_gt)) if d.T_dsh_in is None else d.T_dsh_in)
    w = u + f
    d7 = float(d.m_steam) + w
    x2 = d4 + (-w * (d4 - float(d.T_spray) + p.h_evap_c) + p.m_in * float(d.dT_dsh_in_dt)) / d7
    x1 = (p.K1 * d1 + p.ua * (p.t_ref - 0.5 * x2) + d7 * x2 - p.d3) / (d7 + 0.5 * p.ua)
    return x1, x2


def rk4_step(
    p: PaperParams,
    x1: Any,
    x2: Any,
    u: Any,
    f: Any,
    d: Disturbances,
    dt_s: float,
    narx: NarxTerm | None = None,
) -> tuple[Any, Any]:
    """One classical Runge-Kutta step of length ``dt_s`` with inputs held over the step."""
    k1a, k1b = derivatives(p, x1, x2, u, f, d, narx)
    k2a, k2b = derivatives(p, x1 + 0.5 * dt_s * k1a, x2 + 0.5 * dt_s * k1b, u, f, d, narx)
    k3a, k3b = derivatives(p, x1 + 0.5 * dt_s * k2a, x2 + 0.5 * dt_s * k2b, u, f, d, narx)
    k4a, k4b = derivatives(p, x1 + dt_s * k3a, x2 + dt_s * k3b, u, f, d, narx)
    return (
        x1 + dt_s / 6.0 * (k1a + 2 * k2a + 2 * k3a + k4a),
        x2 + dt_s / 6.0 * (k1b + 2 * k2b + 2 * k3b + k4b),
    )


def simulate(
    p: PaperParams,
    x0: tuple[float, float],
    u: NDArray[np.float64],
    f: NDArray[np.float64],
    d: Disturbances,
    dt_s: float,
    narx: NarxTerm | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Free-run simulation over ``n = len(u)`` steps; disturbance fields are arrays of n
    (or scalars). Returns x1, x2 arrays of n: the state at the start of each step."""
    n = len(u)

    def at(v: Any, k: int) -> Any:
        return v[k] if isinstance(v, np.ndarray) else v

    x1 = np.empty(n)
    x2 = np.empty(n)
    a, b = float(x0[0]), float(x0[1])
    for k in range(n):
        x1[k], x2[k] = a, b
        dk = Disturbances(
            T_gt=at(d.T_gt, k),
            m_steam=at(d.m_steam, k),
            T_spray=at(d.T_spray, k),
            T_dsh_in=None if d.T_dsh_in is None else at(d.T_dsh_in, k),
            dT_dsh_in_dt=at(d.dT_dsh_in_dt, k),
        )
        a, b = rk4_step(p, a, b, float(u[k]), float(f[k]), dk, dt_s, narx)
    return x1, x2
