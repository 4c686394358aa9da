"""PINN checkpoints: the network's weights with the config they were trained under and a
record of the training data (hashes), in one ``torch.save`` file loaded with
``weights_only=True`` (plain data and tensors only; no code is unpickled).

Layout (a dict)::

    format      "hrsg-pinn/1"
    config      PinnConfig.as_dict()
    state_dict  GainNet.state_dict()
    data        [{"name": str, "sha256": str, "rows": int, ...}, ...]
    train       {"epochs": int, "seed": int, "loss": float, ...}
    torch       torch.__version__ of the writer
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import torch

from pipeline.errors import InputError
from pipeline.pinn.config import PinnConfig
from pipeline.pinn.network import GainNet

FORMAT = "hrsg-pinn/1"


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint."""

    net: GainNet
    config: PinnConfig
    data: tuple[Mapping[str, Any], ...] = ()
    train: Mapping[str, Any] = field(default_factory=dict)


def save(
    dest: str | Path | BinaryIO,
    net: GainNet,
    cfg: PinnConfig,
    data: Sequence[Mapping[str, Any]] = (),
    train: Mapping[str, Any] | None = None,
) -> None:
    """Write a checkpoint to a path or a binary file."""
    blob = {
        "format": FORMAT,
        "config": cfg.as_dict(),
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "data": [dict(d) for d in data],
        "train": dict(train or {}),
        "torch": str(torch.__version__),
    }
    torch.save(blob, dest)


def load(src: str | Path | BinaryIO, name: str | None = None) -> Checkpoint:
    """Read a checkpoint; a file that is not one raises InputError naming ``name``/path."""
    where = name or (str(src) if isinstance(src, (str, Path)) else None)
    try:
        blob = torch.load(src, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise InputError(f"not a PINN checkpoint ({type(exc).__name__})", file=where) from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise InputError(f"not a PINN checkpoint (format {FORMAT!r} expected)", file=where)
    try:
        cfg = PinnConfig.from_dict(blob["config"])
        net = GainNet(cfg)
        net.load_state_dict(blob["state_dict"])
    except (KeyError, ValueError, RuntimeError) as exc:
        raise InputError(f"checkpoint does not match this version: {exc}", file=where) from exc
    return Checkpoint(net=net, config=cfg, data=tuple(blob.get("data", ())),
                      train=dict(blob.get("train", {})))
