"""Physics-informed gain adaptation (torch): network, differentiable model, loss, offline
training and online adaptation.

    cfg = PinnConfig()                                   # or checkpoint.load(path).config
    state = online.initial_state(cfg, net)               # net: GainNet or None (untrained)
    state, out = online.step(cfg, state, PinnInputs(t_ns, ...))
    out.gains -> PiffGains for pipeline.control;  out.message(seq) -> messages.Gains

Modules: :mod:`.config` (PinnConfig, no torch), :mod:`.series` (numpy rows, features and
the model residual), :mod:`.model` (torch twin of the paper's equations), :mod:`.network`
(GainNet), :mod:`.loss` (tracking + mu * physics), :mod:`.online`, :mod:`.train`,
:mod:`.checkpoint`, :mod:`.data` (training series from simulations).
"""

from __future__ import annotations

from pipeline.pinn.checkpoint import Checkpoint, load, save
from pipeline.pinn.config import PinnConfig
from pipeline.pinn.network import GainNet
from pipeline.pinn.online import GainsOut, PinnInputs, PinnState, initial_state, step
from pipeline.pinn.series import Series
from pipeline.pinn.train import TrainOptions, TrainReport, train

__all__ = [
    "Checkpoint",
    "GainNet",
    "GainsOut",
    "PinnConfig",
    "PinnInputs",
    "PinnState",
    "Series",
    "TrainOptions",
    "TrainReport",
    "initial_state",
    "load",
    "save",
    "step",
    "train",
]
