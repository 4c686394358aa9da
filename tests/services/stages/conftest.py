"""Fixtures: short simulated runs of the high-fidelity plant under its DCS, as samples and
as historian exports (``hrsg simulate``'s writer), shared by the tests of this folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.messages import PlantSample
from pipeline.scenarios import simulate_scenario
from pipeline.scenarios.export import write_export

torch.set_num_threads(1)


def samples_of(name: str, hours: float, seed: int = 0) -> list[PlantSample]:
    """The measured signals of a simulated run, one PlantSample per tick (all good)."""
    r = simulate_scenario(name, hours=hours, seed=seed)
    sigs = list(r.measured)
    cols = np.column_stack([r.measured[s] for s in sigs]).tolist()
    return [PlantSample(t_ns=int(t), seq=k, values=dict(zip(sigs, row, strict=True)),
                        quality=dict.fromkeys(sigs, "good"))
            for k, (t, row) in enumerate(zip(r.t_ns.tolist(), cols, strict=True))]


@pytest.fixture(scope="session")
def ramp_samples() -> list[PlantSample]:
    """12 minutes of ramp-6mw around its load ramp (the DCS in the loop)."""
    return samples_of("ramp-6mw", hours=0.2)


@pytest.fixture(scope="session")
def leak_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20-minute leak-persistent export (long CSV + tag map + truth), as `hrsg simulate`
    writes it; 1 200 ticks."""
    out = tmp_path_factory.mktemp("twin") / "leak.csv"
    write_export(simulate_scenario("leak-persistent", hours=1 / 3, seed=1), out)
    return out


@pytest.fixture(scope="session")
def ramp_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20-minute ramp-6mw export with its +25 MW ramp (the truth file too)."""
    out = tmp_path_factory.mktemp("twin") / "ramp.csv"
    write_export(simulate_scenario("ramp-6mw", hours=1 / 3, seed=2), out)
    return out
