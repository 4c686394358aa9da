"""Offline pretraining: the loss falls, weights stay bounded, runs are deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.pinn.config import PinnConfig
from pipeline.pinn.network import flat_parameters
from pipeline.pinn.series import Series
from pipeline.pinn.train import TrainOptions, train

from .conftest import EXTENDED, busy_series


def test_training_reduces_the_loss_and_keeps_weights_bounded(cfg: PinnConfig) -> None:
    s = busy_series(0.5, seed=31, params=EXTENDED)
    seen: list[tuple[int, int, float]] = []
    net, rep = train(cfg, [s], TrainOptions(epochs=12, batch_windows=32, lr=0.02, seed=2),
                     progress=lambda e, n, x: seen.append((e, n, x)))
    assert [e for e, _, _ in seen] == list(range(1, 13))
    assert rep.steps == 12 * int(np.ceil(rep.windows / 32))
    assert rep.loss_history[-1] < 0.5 * rep.loss_history[0]
    assert rep.final_loss is not None and rep.final_loss < rep.loss_history[0]
    assert flat_parameters(net).abs().max().item() <= 1.0 and rep.weight_max_abs <= 1.0


def test_training_is_deterministic(paper_series: Series, cfg: PinnConfig) -> None:
    a, ra = train(cfg, [paper_series], TrainOptions(epochs=2, seed=5))
    b, rb = train(cfg, [paper_series], TrainOptions(epochs=2, seed=5))
    assert ra == rb
    assert torch.equal(flat_parameters(a), flat_parameters(b))


def test_several_series_and_no_window(paper_series: Series, cfg: PinnConfig) -> None:
    _, rep = train(cfg, [paper_series, busy_series(0.2, seed=9)], TrainOptions(epochs=1))
    assert rep.rows == len(paper_series) + int(0.2 * 3600) + 2
    short = Series(values=paper_series.values[:50], valid=paper_series.valid[:50])
    with pytest.raises(ValueError, match="no valid window"):
        train(cfg, [short], TrainOptions(epochs=1))
