"""Control laws: the paper's PI + feedforward, ``baseline``, ``ff``, ``proposed``; watchdog
and shadow tracking. Pure core: ``step(cfg, state, inputs) -> (state, CommandOut)``.

    cfg = ControllerConfig(controller="proposed")
    state = initial_state(cfg)
    state, cmd = step(cfg, state, ControllerInputs(t_ns, T_sh_out_c=..., ...))
    cmd.message(seq) -> pipeline.messages.ControlCommand;  cmd.events -> what to publish
"""

from __future__ import annotations

from pipeline.control.baseline import BaselineConfig, BaselineState
from pipeline.control.controller import (
    CONTROLLER_KINDS,
    MODES,
    CommandOut,
    ControlEvent,
    ControllerConfig,
    ControllerInputs,
    ControllerKind,
    ControllerState,
    Mode,
    check_inputs,
    initial_state,
    inputs_from_sample,
    step,
)
from pipeline.control.law import LawLimits, LawOut, LawState, PiffGains, law_step

__all__ = [
    "CONTROLLER_KINDS",
    "MODES",
    "BaselineConfig",
    "BaselineState",
    "CommandOut",
    "ControlEvent",
    "ControllerConfig",
    "ControllerInputs",
    "ControllerKind",
    "ControllerState",
    "LawLimits",
    "LawOut",
    "LawState",
    "Mode",
    "PiffGains",
    "check_inputs",
    "initial_state",
    "inputs_from_sample",
    "law_step",
    "step",
]
