"""Online adaptation: the loss falls on a fixed window, weights stay within |theta| <= 1, bad
inputs freeze it, outputs are finite and deterministic; the online features and residual are
the offline ones."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import jsonschema
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import schemas
from pipeline.messages import encode
from pipeline.pinn import online
from pipeline.pinn.config import PinnConfig
from pipeline.pinn.loss import loss, make_batch, valid_starts
from pipeline.pinn.network import GainNet, NumpyMirror, flat_parameters
from pipeline.pinn.online import GainsOut, PinnInputs, adam_step
from pipeline.pinn.series import (
    MST,
    SP,
    TGT,
    TIN,
    TSPR,
    X1,
    X2,
    F,
    Series,
    U,
    features,
    features_one,
    masked_residual,
    water,
)

from .conftest import EXTENDED, SMALL, busy_series

S = 1_000_000_000


def inputs(s: Series) -> list[PinnInputs]:
    v = s.values
    return [
        PinnInputs(t_ns=k * S, T_sh_out_c=r[X1], T_dsh_out_c=r[X2], T_gt_c=r[TGT],
                   m_steam_kg_s=r[MST], u_kg_s=r[U], leak_kg_s=r[F], T_sp_c=r[SP],
                   T_dsh_in_c=r[TIN], T_spray_c=r[TSPR])
        for k, r in enumerate(v)
    ]


def run(cfg: PinnConfig, ins: list[PinnInputs], net: GainNet | None = None
        ) -> tuple[online.PinnState, list[GainsOut]]:
    state = online.initial_state(cfg, net)
    outs = []
    for x in ins:
        state, o = online.step(cfg, state, x)
        outs.append(o)
    return state, outs


def test_online_features_and_residual_equal_offline(paper_series: Series,
                                                    cfg: PinnConfig) -> None:
    cfg = replace(cfg, adapt_every=0, spray_delay_s=5.0)
    state, _ = run(cfg, inputs(paper_series)[:700])
    hv, hr, _ = state.hist.window()
    off_r = masked_residual(cfg, paper_series.values[:700], paper_series.valid[:700])
    np.testing.assert_allclose(hr, off_r[-len(hr):], rtol=0, atol=1e-12)
    k = 699
    np.testing.assert_allclose(features_one(cfg, hv, hr),
                               features(cfg, paper_series.values[:700], off_r, [k])[0],
                               rtol=1e-12, atol=1e-12)


def test_numpy_mirror_equals_network(cfg: PinnConfig) -> None:
    net = GainNet(cfg, seed=5)
    x = np.random.default_rng(0).normal(size=(16, 8)) * 3
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    m = NumpyMirror(net)
    np.testing.assert_allclose(np.array([m(r) for r in x]), ref, rtol=1e-12)


def fixed_batch(cfg: PinnConfig, s: Series):  # type: ignore[no-untyped-def]
    v = s.values
    resid = masked_residual(cfg, v, s.valid)
    starts = valid_starts(cfg, s.valid, np.arange(cfg.first_start, len(v), 60))
    return make_batch(cfg, v, resid, water(cfg, v), starts)


def test_adaptation_reduces_the_loss_on_a_fixed_window(cfg: PinnConfig) -> None:
    # Data from a plant unlike the PINN's model (extended physics): both terms have work.
    batch = fixed_batch(cfg, busy_series(0.4, seed=21, params=EXTENDED))
    net = GainNet(cfg, seed=1)
    opt = torch.optim.Adam(net.parameters(), lr=0.02, foreach=True)
    first = adam_step(cfg, net, opt, batch)
    for _ in range(59):
        adam_step(cfg, net, opt, batch)
    with torch.no_grad():
        last = loss(cfg, net, batch)
    assert last.total.item() < 0.5 * first.total.item()
    assert last.physics.item() < 0.1 * first.physics.item()
    assert flat_parameters(net).abs().max().item() <= cfg.weight_bound


def test_adaptation_improves_tracking_when_the_model_is_right(cfg: PinnConfig) -> None:
    # On trajectories of the PINN's own model the physics term is zero: every step works
    # on the closed-loop tracking of the rollout.
    batch = fixed_batch(cfg, busy_series(0.4, seed=22))
    net = GainNet(cfg, seed=1)
    opt = torch.optim.Adam(net.parameters(), lr=0.01, foreach=True)
    first = adam_step(cfg, net, opt, batch)
    for _ in range(39):
        adam_step(cfg, net, opt, batch)
    with torch.no_grad():
        last = loss(cfg, net, batch)
    assert first.physics.item() < 1e-12
    assert last.tracking.item() < 0.9 * first.tracking.item()


def test_weights_stay_within_the_bound_even_with_a_huge_step(paper_series: Series) -> None:
    cfg = PinnConfig(**{**SMALL, "lr": 5.0, "adapt_every": 5})  # type: ignore[arg-type]
    state, outs = run(cfg, inputs(paper_series)[:900])
    assert state.steps > 50
    assert max(o.weight_max_abs for o in outs) <= 1.0
    assert flat_parameters(state.net).abs().max().item() <= 1.0
    for o in outs:
        assert cfg.kp_range[0] <= o.kp <= cfg.kp_range[1]
        assert cfg.ki_range[0] <= o.ki <= cfg.ki_range[1]
        assert cfg.kff_range[0] <= o.kff <= cfg.kff_range[1]


def test_bad_inputs_freeze_and_nothing_is_nan(paper_series: Series, cfg: PinnConfig) -> None:
    cfg = replace(cfg, adapt_every=10)
    ins = inputs(paper_series)[:900]
    for k in range(500, 520):
        ins[k] = replace(ins[k], T_sh_out_c=float("nan") if k % 2 else None)
    ins[600] = replace(ins[600], leak_kg_s=None)
    ins[601] = replace(ins[601], t_ns=ins[590].t_ns)  # out of order
    state, outs = run(cfg, ins)
    for k in range(500, 520):
        o = outs[k]
        assert o.frozen and o.reason == "T_sh_out bad or missing" and not o.adapting
        assert (o.kp, o.ki, o.kff) == (outs[499].kp, outs[499].ki, outs[499].kff)  # held
    assert [e.kind for e in outs[500].events] == ["gains.frozen"]
    assert outs[600].frozen and outs[601].frozen and "out of order" in (outs[601].reason or "")
    assert any(e.kind == "gains.resumed" for o in outs[520:600] for e in o.events)
    # Windows holding the bad ticks are skipped, others still learned from.
    assert any(o.adapting for o in outs[520:700])
    for o in outs:
        nums = [o.kp, o.ki, o.kff, o.weight_norm, o.weight_max_abs]
        nums += [x for x in (o.loss, o.tracking_loss, o.physics_loss, o.lyapunov_v)
                 if x is not None]
        assert all(math.isfinite(x) for x in nums)
    assert np.all(np.isfinite(state.hist.window()[0]))


def test_lyapunov_v_is_reported_and_matches_its_definition(paper_series: Series,
                                                           cfg: PinnConfig) -> None:
    state, outs = run(cfg, inputs(paper_series)[:600])
    o = outs[-1]
    r = paper_series.values[599]
    drift = float(((flat_parameters(state.net) - state.theta0) ** 2).sum())
    assert o.lyapunov_v == pytest.approx(0.5 * (r[X1] - r[SP]) ** 2 + 0.5 * drift, rel=1e-9)
    # The adaptation schedule: every tick valid, so one Adam step on every adapt_every-th
    # tick once the history holds a rollout window (min_window_ticks rows). The last tick,
    # the 600th, is one of them.
    assert not any(x.frozen for x in outs)
    due = [k for k in range(600)
           if (k + 1) % cfg.adapt_every == 0 and k + 1 >= cfg.min_window_ticks]
    assert [k for k, x in enumerate(outs) if x.adapting] == due
    assert o.adapting is True and o.steps == len(due) == state.steps


def test_deterministic_under_a_seed(paper_series: Series, cfg: PinnConfig) -> None:
    ins = inputs(paper_series)[:500]
    _, a = run(cfg, ins)
    _, b = run(cfg, ins)
    assert a == b
    _, c = run(replace(cfg, seed=1), ins)
    assert [o.raw for o in c] != [o.raw for o in a]


def test_gains_message_fields(paper_series: Series, cfg: PinnConfig) -> None:
    _, outs = run(cfg, inputs(paper_series)[:400])
    m = outs[-1].message(seq=7)
    assert m.seq == 7 and m.kp == outs[-1].kp and m.weight_max_abs <= 1.0
    assert m.lyapunov_v == outs[-1].lyapunov_v
    assert m.steps == outs[-1].steps > 0 and m.frozen is False and m.reason is None
    jsonschema.validate(json.loads(encode(m)), schemas.load("Gains"))


@settings(max_examples=50, deadline=None)
@given(x=arrays(np.float64, (8,), elements=st.floats(-1e6, 1e6)))
def test_gains_always_inside_their_safe_ranges(x: np.ndarray) -> None:
    cfg = PinnConfig()
    g = NumpyMirror(GainNet(cfg, seed=3))(x)
    lo = np.array([cfg.kp_range[0], cfg.ki_range[0], cfg.kff_range[0]])
    hi = np.array([cfg.kp_range[1], cfg.ki_range[1], cfg.kff_range[1]])
    assert np.all(g >= lo) and np.all(g <= hi) and np.all(np.isfinite(g))
