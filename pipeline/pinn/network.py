"""The gain network: an MLP (the paper's 3 hidden layers of 12 tanh units) mapping the
normalised features (:func:`pipeline.pinn.series.features`, 8 inputs) to the gains, each
squashed into its configured safe range::

    z = W4 tanh(W3 tanh(W2 tanh(W1 x + b1) + b2) + b3) + b4          (B, 3)
    (Kp, Ki, Kff) = lo + (hi - lo) sigmoid(z)

The module also carries the model correction ``corr`` (5 parameters, :mod:`pipeline.pinn.model`)
so that every learned number is one parameter set ``theta``, projected to
``|theta| <= weight_bound`` after each optimiser step (:func:`project`).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from pipeline.pinn.config import N_CORRECTION, N_FEATURES, PinnConfig

DTYPE = torch.float64


class GainNet(nn.Module):
    """features (B, 8) -> gains (B, 3) in the safe ranges; plus the model correction."""

    lo: Tensor  # lower ends of the gain ranges (3,)
    span: Tensor  # hi - lo (3,)

    def __init__(self, cfg: PinnConfig, seed: int | None = None) -> None:
        super().__init__()
        h = cfg.hidden
        sizes = [N_FEATURES] + [h] * cfg.layers
        mods: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            mods += [nn.Linear(a, b, dtype=DTYPE), nn.Tanh()]
        mods.append(nn.Linear(h, 3, dtype=DTYPE))
        self.mlp = nn.Sequential(*mods)
        self.corr = nn.Parameter(torch.zeros(N_CORRECTION, dtype=DTYPE))
        lo = torch.tensor([cfg.kp_range[0], cfg.ki_range[0], cfg.kff_range[0]], dtype=DTYPE)
        hi = torch.tensor([cfg.kp_range[1], cfg.ki_range[1], cfg.kff_range[1]], dtype=DTYPE)
        self.register_buffer("lo", lo)
        self.register_buffer("span", hi - lo)
        self._init(cfg, cfg.seed if seed is None else seed)

    def _init(self, cfg: PinnConfig, seed: int) -> None:
        """Uniform +-1/sqrt(fan_in) weights from a seeded generator; the output layer small,
        its bias set so the untrained network gives (kp0, ki0, kff0)."""
        gen = torch.Generator().manual_seed(seed)
        linears = [m for m in self.mlp if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for j, lin in enumerate(linears):
                a = 1.0 / math.sqrt(lin.in_features)
                if j == len(linears) - 1:
                    a *= 0.1
                lin.weight.copy_((torch.rand(lin.weight.shape, generator=gen, dtype=DTYPE) * 2
                                  - 1) * a)
                lin.bias.copy_((torch.rand(lin.bias.shape, generator=gen, dtype=DTYPE) * 2
                                - 1) * a)
            g0 = torch.tensor([cfg.kp0, cfg.ki0, cfg.kff0], dtype=DTYPE)
            frac = ((g0 - self.lo) / self.span).clamp(1e-3, 1 - 1e-3)
            linears[-1].bias.copy_(torch.log(frac / (1 - frac)))
        project(self, cfg.weight_bound)

    def forward(self, x: Tensor) -> Tensor:
        z = self.mlp(x)
        return self.lo + self.span * torch.sigmoid(z)


def project(net: nn.Module, bound: float) -> None:
    """Clamp every parameter to [-bound, bound] in place (the paper's |theta| <= 1)."""
    with torch.no_grad():
        for p in net.parameters():
            p.clamp_(-bound, bound)


def flat_parameters(net: nn.Module) -> Tensor:
    """All parameters as one detached vector (theta)."""
    return torch.cat([p.detach().reshape(-1) for p in net.parameters()])


class NumpyMirror:
    """The network's forward pass in numpy for one input vector (the online path, several
    times cheaper than a torch call at this size); rebuild it after every weight update."""

    def __init__(self, net: GainNet) -> None:
        lins = [m for m in net.mlp if isinstance(m, nn.Linear)]
        self.layers = [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy())
                       for m in lins]
        self.lo = net.lo.numpy().copy()
        self.span = net.span.numpy().copy()
        self._hidden = tuple(self.layers[:-1])
        self._last = self.layers[-1]

    def __call__(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """features (8,) -> gains (3,), as ``GainNet.forward`` (the same operations,
        in place where they would allocate: the same floats)."""
        for Wh, bh in self._hidden:
            x = Wh @ x
            x += bh
            np.tanh(x, out=x)
        W, b = self._last
        z = W @ x
        z += b
        np.negative(z, out=z)
        np.exp(z, out=z)
        z += 1.0
        np.divide(self.span, z, out=z)
        z += self.lo
        return z
