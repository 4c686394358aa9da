"""The ``baseline`` controller: the plant's present DCS, the fixed-gain cascade PI of
:mod:`pipeline.plant.dcs` (no feedforward, no leak compensation), as one of our controllers.

This adapter adds what the other controllers have: a bumpless start from a given demand and,
in shadow mode, tracking of the real DCS's output (the slave integrator is pulled toward
``u_dcs`` with time constant ``track_tau_s``, as :func:`pipeline.control.law.law_step`
does for the PI + FF law)::

    I2 <- I2 + a (u_dcs - u),   a = min(dt / track_tau_s, 1)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace
from typing import Any

from pipeline.plant import dcs
from pipeline.plant.dcs import CascadePIConfig, CascadePIOutput, CascadePIState

BaselineConfig = CascadePIConfig  # the DCS's tuning and limits (pipeline.plant.dcs)
BaselineState = CascadePIState


def baseline_config(data: Mapping[str, Any]) -> CascadePIConfig:
    """From a TOML table of :class:`CascadePIConfig` fields; unknown keys: ValueError."""
    known = {f.name for f in fields(CascadePIConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown baseline option(s): {', '.join(unknown)}")
    return CascadePIConfig(**{k: float(v) for k, v in data.items()})


def baseline_start(
    cfg: CascadePIConfig, T_sh_out_c: float, T_dsh_out_c: float, u_kg_s: float, T_sp_c: float
) -> CascadePIState:
    """A state as if the loop had been steady at demand ``u_kg_s`` (bumpless start)."""
    return dcs.initial_state(cfg, T_sh_out_c, T_dsh_out_c, u_kg_s, T_sp_c)


def baseline_step(
    cfg: CascadePIConfig,
    state: CascadePIState,
    T_sh_out_c: float,
    T_dsh_out_c: float,
    T_sp_c: float,
    dt_s: float,
    u_ref_kg_s: float | None = None,
    track_tau_s: float = 0.0,
) -> tuple[CascadePIState, CascadePIOutput]:
    """One DCS execution; with ``u_ref_kg_s`` (shadow) the slave integrator then tracks it."""
    state, out = dcs.step(cfg, state, dcs.CascadePIInputs(T_sh_out_c, T_dsh_out_c, T_sp_c, dt_s))
    if u_ref_kg_s is not None:
        a = 1.0 if track_tau_s <= dt_s else dt_s / track_tau_s
        i2 = state.i_slave_kg_s + a * (u_ref_kg_s - out.u_kg_s)
        i2 = min(max(i2, cfg.u_min_kg_s), cfg.u_max_kg_s)
        state = replace(state, i_slave_kg_s=i2)
    return state, out
