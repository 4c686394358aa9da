"""A user's plant for the twin tests (DESIGN section 4 protocol): a first-order lag whose
exact discrete solution the tests compare with.

    T* = T_base + g (T_gt - 600) - K (w),     w = u + leak           [degC]
    T(t + dt) = T* + (T(t) - T*) exp(-dt / tau)                       (inputs held over dt)

``T_base`` is set at reset so that the first tick's spray holds the first tick's setpoint.
Every call is recorded (``calls``) so that tests can check what the twin handed over.
"""

from __future__ import annotations

import math
from typing import Any

K_C_PER_KG_S = 7.0  # steady-state gain of the spray [degC per kg/s]
G_GT = 0.5  # steady-state gain of the GT exhaust temperature [-]
TAU_S = 60.0  # time constant [s]


class FirstOrderPlant:
    """Built with no arguments (``--plant tests.services.stages.user_plant:FirstOrderPlant``)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any, dict[str, float], float]] = []
        self.T = 517.0
        self.T_base = 517.0
        self.u = 0.0
        self.leak = 0.0
        self.T_gt = 600.0

    def _target(self) -> float:
        return self.T_base + G_GT * (self.T_gt - 600.0) - K_C_PER_KG_S * (self.u + self.leak)

    def _measured(self) -> dict[str, float]:
        return {"T_sh_out": self.T, "T_dsh_out": self.T - 90.0, "m_spray": self.u + self.leak,
                "u_cmd": self.u}

    def reset(self, first: dict[str, float]) -> dict[str, float]:
        self.calls.append(("reset", None, dict(first), 0.0))
        self.u = first.get("u_cmd", 0.0)
        self.leak = first.get("leak_kg_s", 0.0)
        self.T_gt = first.get("T_gt", 600.0)
        sp = first.get("T_sp", 517.0)
        self.T_base = sp + K_C_PER_KG_S * (self.u + self.leak) - G_GT * (self.T_gt - 600.0)
        self.T = sp
        return self._measured()

    def step(self, u_kg_s: float, disturbances: dict[str, float], dt_s: float
             ) -> dict[str, float]:
        self.calls.append(("step", u_kg_s, dict(disturbances), dt_s))
        self.u = min(max(u_kg_s, 0.0), 10.0)
        self.leak = disturbances.get("leak_kg_s", self.leak)
        self.T_gt = disturbances.get("T_gt", self.T_gt)
        target = self._target()
        self.T = target + (self.T - target) * math.exp(-dt_s / TAU_S)
        return self._measured()


class TemperatureOnlyPlant(FirstOrderPlant):
    """Reports the SH outlet temperature only (the twin fills in u_cmd)."""

    def _measured(self) -> dict[str, float]:
        return {"T_sh_out": self.T}


class NotAPlant:
    """Returns a list from step (a broken user plant)."""

    def reset(self, first: dict[str, float]) -> dict[str, float]:
        return {"T_sh_out": 517.0}

    def step(self, u_kg_s: float, disturbances: dict[str, float], dt_s: float) -> Any:
        return [u_kg_s]


class NeedsArguments:
    def __init__(self, gain: float) -> None:
        self.gain = gain
