"""Shared fixtures: short closed-loop runs of the paper's model (the PINN's own physics)."""

from __future__ import annotations

import pytest
import torch

from pipeline.pinn.config import PinnConfig
from pipeline.pinn.data import paper_model_series
from pipeline.pinn.series import Series
from pipeline.plant.model import PaperParams

torch.set_num_threads(1)

EXTENDED = PaperParams(h_evap_c=560.0, ua=48.0, K2=1.0e-4, K3=1 / 300.0)

# Small windows keep the tests fast; the physics is the same.
SMALL = dict(window_s=240.0, horizon_steps=6, rollout_dt_s=10.0, delay_s=20.0,
             window_stride_s=20.0)


# Short holds and an early leak, so that half an hour exercises every term.
BUSY = dict(hold_s=(60.0, 240.0), first_leak_s=(120.0, 600.0))


def busy_series(hours: float, seed: int, params: PaperParams | None = None) -> Series:
    s, _ = paper_model_series(hours, seed=seed, params=params, **BUSY)  # type: ignore[arg-type]
    return s


@pytest.fixture(scope="session")
def paper_series() -> Series:
    return busy_series(0.5, seed=3)


@pytest.fixture
def cfg() -> PinnConfig:
    return PinnConfig(**SMALL)  # type: ignore[arg-type]
