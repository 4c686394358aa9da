"""The hand-written Adam of the online path equals torch.optim.Adam bit for bit, and the
online path no longer imports torch._dynamo (what made the gains service start slowly)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from pipeline.pinn.adam import Adam
from pipeline.pinn.config import PinnConfig
from pipeline.pinn.loss import make_batch, valid_starts
from pipeline.pinn.network import GainNet
from pipeline.pinn.online import adam_step
from pipeline.pinn.series import masked_residual, water

from .conftest import EXTENDED, busy_series


def _params(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


@pytest.mark.parametrize("lr", [2e-3, 0.05])
def test_adam_equals_torch_adam_bit_for_bit_on_the_pinn_loss(cfg: PinnConfig, lr: float
                                                              ) -> None:
    s = busy_series(0.4, seed=21, params=EXTENDED)
    v = s.values
    resid = masked_residual(cfg, v, s.valid)
    starts = valid_starts(cfg, s.valid, np.arange(cfg.first_start, len(v), 45))
    w = water(cfg, v)
    batches = [make_batch(cfg, v, resid, w, starts[i::3]) for i in range(3)]
    ours, theirs = GainNet(cfg, seed=4), GainNet(cfg, seed=4)
    opt_a = Adam(ours.parameters(), lr=lr)
    opt_b = torch.optim.Adam(theirs.parameters(), lr=lr, foreach=True)
    for k in range(25):  # clipping and the |theta| <= 1 projection are in adam_step
        la = adam_step(cfg, ours, opt_a, batches[k % 3])
        lb = adam_step(cfg, theirs, opt_b, batches[k % 3])
        assert la.total.item() == lb.total.item()
        for a, b in zip(_params(ours), _params(theirs), strict=True):
            assert torch.equal(a, b)
    moved = max(float((a - b).abs().max()) for a, b in
                zip(_params(ours), _params(GainNet(cfg, seed=4)), strict=True))
    assert moved > 1e-4  # the steps did change the weights


def test_parameters_without_a_gradient_are_skipped_like_torch() -> None:
    torch.manual_seed(0)
    a = [torch.nn.Parameter(torch.randn(3, dtype=torch.float64)) for _ in range(2)]
    b = [torch.nn.Parameter(x.detach().clone()) for x in a]
    opt_a, opt_b = Adam(a, lr=0.1), torch.optim.Adam(b, lr=0.1, foreach=True)
    for k in range(6):
        for ps, opt in ((a, opt_a), (b, opt_b)):
            opt.zero_grad(set_to_none=True)
            used = ps[: 1 + (k % 2)]  # the second parameter gets a gradient every other step
            sum(((p - 0.5 * k) ** 2).sum() for p in used).backward()
            opt.step()
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x.detach(), y.detach())
    assert opt_a.steps == {0: 6, 1: 3}


def test_gains_core_does_not_import_dynamo() -> None:
    code = ("import sys, torch; from services.stages.gains import GainsCore; "
            "from pipeline.messages import PlantSample; c = GainsCore(); "
            "v = dict(T_sh_out=517.0, T_dsh_out=420.0, T_gt=600.0, m_steam=65.0, u_cmd=2.0, "
            "T_sp=517.0, T_dsh_in=430.0, T_spray=150.0); "
            "[c.step(PlantSample(t_ns=k * 10**9, seq=k, values=v, quality={}), 0.0) "
            "for k in range(400)]; "
            "assert c.state.steps > 0, c.state.steps; "
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
