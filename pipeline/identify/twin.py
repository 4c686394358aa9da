"""A plant made of a fitted model, for the twin (``hrsg replay --mode twin --plant ...``).

The pure part is :func:`model_step` over an explicit :class:`ModelState`; :class:`FittedPlant`
wraps it in DESIGN section 4's plant protocol (built with no arguments,
``reset(first) -> measured``, ``step(u_kg_s, disturbances, dt_s) -> measured``).

Which model file: ``FittedPlant.from_file(path)``, ``FittedPlant(model)``, or, for the
``--plant module:Class`` route that builds the class with no arguments, the environment
variable ``HRSG_PLANT_MODEL``::

    HRSG_PLANT_MODEL=model.toml hrsg replay FILE --mode twin \
        --plant pipeline.identify.twin:FittedPlant

Per step: the demand goes through the fitted valve curve (linear ``u`` clipped to
``[0, u_max]`` when the model has none), the leak ``disturbances["leak_kg_s"]`` (when
given) adds to it, the model advances with RK4 (sub-stepped for stability) and the NARX term
(only when ``dt_s`` equals the period it was fitted at, since its lags count ticks).
Missing or NaN disturbances hold their last value, then the model file's defaults
(``T_dsh_in`` excepted: without it the model's own ``d4 = d4_0 + g4 (T_gt - T_gt0)``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.errors import InputError
from pipeline.identify.modelfile import FittedModel, load_model
from pipeline.identify.narx import LaggedDisturbances, NarxLags
from pipeline.identify.simulate import substeps
from pipeline.plant.model import rk4_step, steady_state

ENV_VAR = "HRSG_PLANT_MODEL"
INPUTS = ("T_gt", "m_steam", "T_spray", "T_dsh_in")
FALLBACK = {"T_gt": 600.0, "m_steam": 65.0, "T_spray": 165.0}  # when the file has no default


@dataclass(frozen=True)
class ModelState:
    """State of the fitted model between ticks."""

    x1: float  # SH outlet temperature [degC]
    x2: float  # DSH outlet temperature [degC]
    lags: NarxLags | None  # NARX history (None without a NARX term)
    inputs: Mapping[str, float]  # last good disturbance values (held when missing)


def _finite(v: object) -> float | None:
    if v is None:
        return None
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def hold_inputs(model: FittedModel, held: Mapping[str, float],
                values: Mapping[str, float]) -> dict[str, float]:
    """Disturbance values of this tick: the new finite ones, else the held, else defaults."""
    out = dict(held)
    for k in INPUTS:
        v = _finite(values.get(k))
        if v is not None:
            out[k] = v
        elif k not in out and k in FALLBACK:
            # T_dsh_in has no default: without it the model's d4 = d4_0 + g4 (T_gt - T_gt0)
            out[k] = model.default(k, FALLBACK[k])
    return out


def _disturbances(inputs: Mapping[str, float], lags: NarxLags | None) -> LaggedDisturbances:
    return LaggedDisturbances(
        T_gt=inputs["T_gt"],
        m_steam=inputs["m_steam"],
        T_spray=inputs["T_spray"],
        T_dsh_in=inputs.get("T_dsh_in"),
        narx_lags=lags,
    )


def valve_flow(model: FittedModel, u_kg_s: float) -> float:
    """Water through the valve for demand ``u_kg_s`` [kg/s]."""
    u = min(max(u_kg_s, 0.0), model.params.u_max)
    return model.valve.flow_of(u) if model.valve is not None else u


def initial_state(model: FittedModel, first: Mapping[str, float]) -> ModelState:
    """Start at the first tick's measured temperatures where they are given and finite,
    else at the model's equilibrium for the first tick's inputs."""
    inputs = hold_inputs(model, {}, first)
    u = _finite(first.get("u_cmd")) or 0.0
    f = _finite(first.get("leak_kg_s")) or 0.0
    d = _disturbances(inputs, None)
    e1, e2 = steady_state(model.params, valve_flow(model, u), f, d)
    x1 = _finite(first.get("T_sh_out"))
    x2 = _finite(first.get("T_dsh_out"))
    x1 = e1 if x1 is None else x1
    x2 = e2 if x2 is None else x2
    lags = None
    if model.narx is not None:
        lags = model.narx.initial_lags(x2, valve_flow(model, u) + f)
    return ModelState(x1=x1, x2=x2, lags=lags, inputs=inputs)


def model_step(
    model: FittedModel, state: ModelState, u_kg_s: float, leak_kg_s: float,
    values: Mapping[str, float], dt_s: float,
) -> ModelState:
    """Advance the fitted model by ``dt_s`` with the demand, leak and disturbances held.

    x(t + dt) by RK4 of :func:`pipeline.plant.model.derivatives` with ``u = valve(u_cmd)``,
    ``f = leak``, in ``n`` sub-steps (``h * rate <= 0.5``); plus the NARX term when
    ``dt_s`` matches its period within 1 %.
    """
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    p = model.params
    inputs = hold_inputs(model, state.inputs, values)
    q = valve_flow(model, u_kg_s)
    f = max(leak_kg_s, 0.0)
    narx = model.narx
    use_narx = (narx is not None and state.lags is not None
                and abs(dt_s - narx.period_s) <= 0.01 * narx.period_s)
    d = _disturbances(inputs, state.lags if use_narx else None)
    n = substeps(p, inputs["m_steam"], q + f, dt_s)
    h = dt_s / n
    x1, x2 = state.x1, state.x2
    for _ in range(n):
        x1, x2 = rk4_step(p, x1, x2, q, f, d, h, narx if use_narx else None)
    lags = state.lags
    if use_narx and narx is not None and lags is not None:
        lags = narx.push(lags, state.x2, q + f)
    return replace(state, x1=float(x1), x2=float(x2), lags=lags, inputs=inputs)


class FittedPlant:
    """DESIGN section 4 plant protocol on a fitted model (module docstring)."""

    def __init__(self, model: FittedModel | None = None) -> None:
        if model is None:
            path = os.environ.get(ENV_VAR)
            if not path:
                raise InputError(
                    f"FittedPlant needs a model file: set {ENV_VAR}=model.toml (written by "
                    "`hrsg fit`) or build it with FittedPlant.from_file(path)"
                )
            model = load_model(path)
        self.model = model
        self.state = initial_state(model, {})
        self._u = 0.0
        self._leak = 0.0

    @classmethod
    def from_file(cls, path: str | Path) -> FittedPlant:
        """A plant from a model file written by ``hrsg fit``."""
        return cls(load_model(path))

    def _measured(self) -> dict[str, float]:
        q = valve_flow(self.model, self._u)
        return {
            "T_sh_out": self.state.x1,
            "T_dsh_out": self.state.x2,
            "m_spray": q + self._leak,
            "u_cmd": self._u,
        }

    def reset(self, first: Mapping[str, float]) -> dict[str, float]:
        """Start from the first tick's historian values (see :func:`initial_state`)."""
        self.state = initial_state(self.model, first)
        self._u = _finite(first.get("u_cmd")) or 0.0
        self._leak = max(_finite(first.get("leak_kg_s")) or 0.0, 0.0)
        return self._measured()

    def step(self, u_kg_s: float, disturbances: Mapping[str, float], dt_s: float
             ) -> dict[str, float]:
        """Advance one tick with the controller's spray demand; returns measured signals."""
        u = _finite(u_kg_s)
        self._u = self._u if u is None else u
        leak = _finite(disturbances.get("leak_kg_s"))
        if leak is not None:
            self._leak = max(leak, 0.0)
        self.state = model_step(self.model, self.state, self._u, self._leak, disturbances,
                                dt_s)
        return self._measured()
