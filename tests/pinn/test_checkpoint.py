"""Checkpoint round trip (save -> load -> identical outputs), its record of config and data,
and a clear error for files that are not checkpoints."""

from __future__ import annotations

import io
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.errors import InputError
from pipeline.pinn import checkpoint
from pipeline.pinn.config import PinnConfig
from pipeline.pinn.network import GainNet, flat_parameters
from pipeline.pinn.series import Series
from pipeline.pinn.train import TrainOptions, train
from pipeline.plant.model import PaperParams


def test_round_trip_gives_identical_outputs(paper_series: Series, cfg: PinnConfig) -> None:
    cfg = replace(cfg, params=PaperParams(h_evap_c=500.0), valve_demand=(0.0, 2.0, 10.0),
                  valve_flow=(0.0, 1.0, 10.0), spray_delay_s=10.0, kp_range=(0.2, 1.0))
    net, report = train(cfg, [paper_series], TrainOptions(epochs=2, seed=4))
    buf = io.BytesIO()
    checkpoint.save(buf, net, cfg, data=[{"name": "x", "sha256": paper_series.sha256()}],
                    train=report.as_dict())
    buf.seek(0)
    ck = checkpoint.load(buf, name="mem.pt")
    assert ck.config == cfg
    assert ck.data[0]["sha256"] == paper_series.sha256()
    assert ck.train["epochs"] == 2
    torch.testing.assert_close(flat_parameters(ck.net), flat_parameters(net), rtol=0, atol=0)
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(32, 8)))
    with torch.no_grad():
        assert torch.equal(ck.net(x), net(x))


def test_file_round_trip_and_size(tmp_path: Path, cfg: PinnConfig) -> None:
    p = tmp_path / "m.pt"
    checkpoint.save(p, GainNet(cfg), cfg)
    assert p.stat().st_size < 100_000
    assert checkpoint.load(p).config == cfg


def test_not_a_checkpoint_is_an_input_error(tmp_path: Path) -> None:
    p = tmp_path / "junk.pt"
    p.write_bytes(b"not a torch file at all")
    with pytest.raises(InputError, match=r"junk\.pt: not a PINN checkpoint"):
        checkpoint.load(p)
    q = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, q)
    with pytest.raises(InputError, match="format"):
        checkpoint.load(q)


def test_config_dict_round_trip() -> None:
    cfg = PinnConfig(kp_range=(0.2, 0.9), params=PaperParams(ua=30.0), setpoint_c=515.0)
    assert PinnConfig.from_dict(cfg.as_dict()) == cfg
    with pytest.raises(ValueError, match="unknown PINN option"):
        PinnConfig.from_dict({"nope": 1})
