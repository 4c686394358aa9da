"""Offline pretraining of the PINN (``hrsg train``): Adam on the loss of
:mod:`pipeline.pinn.loss` over rollout windows cut from training series.

Each epoch shuffles every valid window start (spaced ``window_stride_s``) with a seeded
generator and takes one Adam step per minibatch of ``batch_windows`` windows, clipping the
gradient norm and projecting every parameter to ``|theta| <= weight_bound`` after each step
(the same constraint as online). Deterministic under ``seed``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.pinn.config import PinnConfig
from pipeline.pinn.loss import loss, make_batch, valid_starts
from pipeline.pinn.network import GainNet, flat_parameters, project
from pipeline.pinn.online import adam_step
from pipeline.pinn.series import Series, masked_residual, water

# (epoch done, epochs, mean loss of the epoch)
EpochProgress = Callable[[int, int, float], None]


@dataclass(frozen=True)
class TrainOptions:
    """Offline training options. Units in the comments."""

    epochs: int = 20  # passes over all windows [-]
    batch_windows: int = 128  # windows per Adam step [-]
    lr: float = 1e-2  # Adam learning rate [-]
    window_stride_s: float = 20.0  # spacing of window starts in the training series [s]
    grad_clip: float = 1.0  # gradient-norm clip [-]
    seed: int = 0  # network initialisation and shuffling [-]

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_windows < 1 or not self.lr > 0:
            raise ValueError("epochs >= 0, batch_windows >= 1 and lr > 0 are required")


@dataclass(frozen=True)
class TrainReport:
    """What training did. Losses are means over an epoch's minibatches."""

    epochs: int
    steps: int  # Adam steps
    windows: int  # valid windows in the data
    rows: int  # rows of training data
    loss_history: tuple[float, ...]  # mean total loss per epoch
    final_loss: float | None  # on all windows after training (None without windows)
    final_tracking: float | None
    final_physics: float | None
    weight_max_abs: float

    def as_dict(self) -> dict[str, object]:
        return {
            "epochs": self.epochs, "steps": self.steps, "windows": self.windows,
            "rows": self.rows, "loss_history": list(self.loss_history),
            "final_loss": self.final_loss, "final_tracking": self.final_tracking,
            "final_physics": self.final_physics, "weight_max_abs": self.weight_max_abs,
        }


def train(
    cfg: PinnConfig,
    series: Sequence[Series],
    opts: TrainOptions,
    net: GainNet | None = None,
    progress: EpochProgress | None = None,
) -> tuple[GainNet, TrainReport]:
    """Pretrain ``net`` (a fresh network seeded with ``opts.seed`` when None) on ``series``.
    Raises ValueError when the data hold no valid window."""
    data = Series.concat(list(series))
    if data.period_s != cfg.period_s:
        raise ValueError(f"series period {data.period_s} s differs from the config's "
                         f"{cfg.period_s} s")
    values = data.values
    resid = masked_residual(cfg, values, data.valid)
    w = water(cfg, values)
    stride = max(1, round(opts.window_stride_s / cfg.period_s))
    starts = valid_starts(cfg, data.valid, np.arange(cfg.first_start, len(values), stride))
    if len(starts) == 0:
        raise ValueError(
            f"training data hold no valid window of {cfg.min_window_ticks * cfg.period_s:g} s")
    net = net if net is not None else GainNet(cfg, seed=opts.seed)
    project(net, cfg.weight_bound)
    opt = torch.optim.Adam(net.parameters(), lr=opts.lr, foreach=True)
    rng = np.random.default_rng(opts.seed)
    history: list[float] = []
    steps = 0
    for epoch in range(opts.epochs):
        order = rng.permutation(starts)
        total = 0.0
        nb = 0
        for b in range(0, len(order), opts.batch_windows):
            batch = make_batch(cfg, values, resid, w, np.sort(order[b:b + opts.batch_windows]))
            parts = adam_step(cfg, net, opt, batch, opts.grad_clip)
            total += parts.total.item()
            nb += 1
            steps += 1
        history.append(total / nb)
        if progress is not None:
            progress(epoch + 1, opts.epochs, history[-1])
    with torch.no_grad():
        final = loss(cfg, net, make_batch(cfg, values, resid, w, starts))
    theta = flat_parameters(net)
    return net, TrainReport(
        epochs=opts.epochs, steps=steps, windows=len(starts), rows=len(data),
        loss_history=tuple(history), final_loss=final.total.item(),
        final_tracking=final.tracking.item(), final_physics=final.physics.item(),
        weight_max_abs=float(theta.abs().max()),
    )
