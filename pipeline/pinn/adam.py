"""Adam on a module's parameters, without ``torch.optim`` (the online path's optimiser).

Constructing a ``torch.optim.Optimizer`` imports ``torch._dynamo`` (1-3 s, most of the gains
service's start-up). This is the same algorithm as ``torch.optim.Adam(params, lr,
foreach=True)`` with the default betas, eps, no weight decay, no amsgrad, computed by the
same ``torch._foreach_*`` kernels in the same order, so the parameters it produces are
bit-for-bit those of torch's (tested against it). Per parameter ``p`` with gradient ``g``,
step count ``t`` (counted per parameter, from 1)::

    m = lerp(m, g, 1 - beta1)                    (m + (1 - beta1)(g - m))
    v = beta2 v + (1 - beta2) g^2
    p = p - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

Parameters without a gradient are skipped (and their count does not advance), as torch
does. ``zero_grad(set_to_none=True)`` and ``step()`` are the ``torch.optim`` calls
:func:`pipeline.pinn.online.adam_step` makes, so either optimiser can be passed there.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import torch
from torch import Tensor


class Stepper(Protocol):
    """What :func:`pipeline.pinn.online.adam_step` needs of an optimiser (this Adam or any
    ``torch.optim.Optimizer``)."""

    def zero_grad(self, set_to_none: bool = True) -> None: ...
    def step(self) -> None: ...


class Adam:
    """``torch.optim.Adam(params, lr=lr, foreach=True)`` (module docstring)."""

    def __init__(self, params: Iterable[Tensor], lr: float, betas: tuple[float, float] = (
            0.9, 0.999), eps: float = 1e-8) -> None:
        self.params = list(params)
        if not lr >= 0.0 or not eps >= 0.0 or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"Adam: invalid lr {lr}, betas {betas} or eps {eps}")
        self.lr = float(lr)
        self.beta1, self.beta2 = float(betas[0]), float(betas[1])
        self.eps = float(eps)
        self.exp_avg: dict[int, Tensor] = {}  # first moment, per parameter (by position)
        self.exp_avg_sq: dict[int, Tensor] = {}  # second moment
        self.steps: dict[int, int] = {}  # steps taken, per parameter

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.detach_()
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One update of every parameter that has a gradient."""
        idx = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not idx:
            return
        params = [self.params[i] for i in idx]
        grads: list[Tensor] = [p.grad for p in params]  # type: ignore[misc]
        for i, p in zip(idx, params, strict=True):
            if i not in self.steps:
                self.steps[i] = 0
                self.exp_avg[i] = torch.zeros_like(p, memory_format=torch.preserve_format)
                self.exp_avg_sq[i] = torch.zeros_like(p, memory_format=torch.preserve_format)
            self.steps[i] += 1
        exp_avgs = [self.exp_avg[i] for i in idx]
        exp_avg_sqs = [self.exp_avg_sq[i] for i in idx]
        b1, b2 = self.beta1, self.beta2
        torch._foreach_lerp_(exp_avgs, grads, 1 - b1)
        torch._foreach_mul_(exp_avg_sqs, b2)
        torch._foreach_addcmul_(exp_avg_sqs, grads, grads, 1 - b2)
        # torch keeps the count as a float32 tensor and reads it back with .item()
        counts = [float(self.steps[i]) for i in idx]
        bias1 = [1 - b1**t for t in counts]
        bias2 = [1 - b2**t for t in counts]
        step_size = [(self.lr / bc) * -1 for bc in bias1]
        bias2_sqrt = [bc**0.5 for bc in bias2]
        denom = torch._foreach_sqrt(exp_avg_sqs)
        torch._foreach_div_(denom, bias2_sqrt)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(params, exp_avgs, denom, step_size)
