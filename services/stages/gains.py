"""Gains service: the online PINN. ``sample`` (+ the leak estimate) -> ``gains``.

Per tick ``t`` of the sample stream it joins, by ``t_ns``, the leak estimate of the same
tick when the run has one (``estimate(t)`` from the estimator, or the leak detector's
``leak(t)``; :func:`services.runtime.stream.resolve_leak_source`), runs one
:func:`pipeline.pinn.online.step` (one Adam step every ``adapt_every`` ticks, weights
projected to ``|theta| <= 1``) and publishes one ``Gains`` message on ``hrsg/<unit>/gains``
(DESIGN fields plus ``weight_max_abs``, the loss terms, ``lyapunov_v``, ``frozen``), every
tick. ``gains.frozen`` / ``gains.resumed`` events when adaptation stops on bad inputs and
resumes. It never waits for the command of the same tick (the controller of tick k takes
the gains of tick k), so the closed loop of ``--mode twin`` has no cycle.

The spray fed to the PINN is the sample's ``u_cmd``: the DCS's demand in shadow mode, the
command the twin plant applied over the previous tick in twin mode.

Options, ``[services.gains]``::

    checkpoint = "recordings/models/pinn-small.pt"   # PINN checkpoint; "none" = untrained
    leak_source = "auto"                             # auto | estimate | leak | none
    max_pending_ticks = 256
    [services.gains.pinn]                            # PinnConfig fields to override
    adapt_every = 60

``torch.set_num_threads(1)``: the service is one thread; more threads cost more than they
give for a 3 x 12 network, and one thread keeps the results bit-for-bit reproducible.
Runs only with ``--controller proposed`` (registry).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError, InputError
from pipeline.messages import Gains, PlantSample, StateEstimate, encode
from pipeline.signals import is_usable
from services.runtime.config import RunConfig, run_period_s
from services.runtime.loader import Options, options
from services.runtime.stream import LEAK_SOURCES, JoinedService, leak_of, resolve_leak_source
from services.transport import keys
from services.transport.bus import Bus, Publisher
from services.transport.clock import Clock

REPO = Path(__file__).resolve().parents[2]
DEFAULT_CHECKPOINT = REPO / "recordings" / "models" / "pinn-small.pt"


class GainsOptions(Options, frozen=True):
    """``[services.gains]`` of a site TOML (or ``RunConfig.services_cfg``)."""

    checkpoint: str | None = str(DEFAULT_CHECKPOINT)  # PINN checkpoint; "none" = untrained
    leak_source: str = "auto"  # auto | estimate | leak | none
    max_pending_ticks: int = 256  # samples read ahead of the join at most [ticks]
    pinn: dict[str, Any] | None = None  # PinnConfig fields overriding the checkpoint's

    def __post_init__(self) -> None:
        if self.leak_source not in LEAK_SOURCES:
            raise ValueError(f"leak_source must be one of {', '.join(LEAK_SOURCES)}, "
                             f"not {self.leak_source!r}")
        if self.max_pending_ticks < 1:
            raise ValueError("max_pending_ticks must be >= 1")

    @property
    def checkpoint_file(self) -> str | None:
        """The checkpoint to load; None for an untrained network (``"none"`` or ``""``)."""
        ck = self.checkpoint
        return None if ck is None or ck.lower() in ("", "none") else ck

    @classmethod
    def from_run(cls, cfg: RunConfig) -> GainsOptions:
        return options(cfg, "gains", cls)


MAX_X2_STD_C = 10.0  # the estimator's x2 stands in for T_dsh_out while its std is below [degC]


def estimated_x2(estimate: StateEstimate | None) -> tuple[float | None, float | None]:
    """The estimator's DSH outlet temperature and its std [degC] (None when absent)."""
    if estimate is None:
        return None, None
    var = estimate.var.get("x2")
    if var is None or not math.isfinite(var) or not math.isfinite(estimate.x2):
        return None, None
    return float(estimate.x2), math.sqrt(max(var, 0.0))


def pinn_inputs(sample: PlantSample, leak_kg_s: float | None,
                estimate: StateEstimate | None = None) -> Any:
    """``PinnInputs`` of one sample (bad-quality signals -> None, as the controller does).
    Where T_dsh_out is not usable, the estimator's x2 of the same tick stands in for it
    while its std is below ``MAX_X2_STD_C`` (an unmeasured state is estimated, not missing).
    """
    from pipeline.pinn.online import PinnInputs

    v, q = sample.values, sample.quality
    x: list[float | None] = []
    for name in _PINN_SIGNALS:
        val = v.get(name)
        x.append(None if val is None or not is_usable(q.get(name, "good")) else float(val))
    if x[1] is None:
        x2, std = estimated_x2(estimate)
        if x2 is not None and std is not None and std <= MAX_X2_STD_C:
            x[1] = x2
    return PinnInputs(
        t_ns=sample.t_ns, T_sh_out_c=x[0], T_dsh_out_c=x[1], T_gt_c=x[2], m_steam_kg_s=x[3],
        u_kg_s=x[4], leak_kg_s=leak_kg_s, T_sp_c=x[5], T_dsh_in_c=x[6], T_spray_c=x[7])


_PINN_SIGNALS = ("T_sh_out", "T_dsh_out", "T_gt", "m_steam", "u_cmd", "T_sp", "T_dsh_in",
                 "T_spray")  # pinn_inputs' order


class GainsCore:
    """The PINN of one run without the bus: sample + leak -> GainsOut (the service and the
    benchmark's pure-core loop both drive this)."""

    def __init__(self, checkpoint: str | Path | None = DEFAULT_CHECKPOINT,
                 overrides: Mapping[str, Any] | None = None,
                 period_s: float | None = None) -> None:
        import torch

        from pipeline.pinn import checkpoint as ckpt
        from pipeline.pinn import online
        from pipeline.pinn.config import PinnConfig, for_period
        from pipeline.pinn.network import GainNet

        torch.set_num_threads(1)
        self._online = online
        if checkpoint is None:
            cfg, net = PinnConfig(), None
        else:
            try:
                ck = ckpt.load(checkpoint)
            except FileNotFoundError:
                raise InputError("PINN checkpoint not found", file=str(checkpoint)) from None
            cfg, net = ck.config, ck.net
        if overrides:
            try:
                cfg = PinnConfig.from_dict({**cfg.as_dict(), **dict(overrides)})
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"[services.gains.pinn]: {exc}") from None
            if net is not None:
                fresh = GainNet(cfg)  # the weights kept, the gain ranges (buffers) new
                kept = {k: v for k, v in net.state_dict().items() if k not in ("lo", "span")}
                fresh.load_state_dict(kept, strict=False)
                net = fresh
        if period_s is not None and "period_s" not in (overrides or {}):
            cfg = for_period(cfg, period_s)  # the run's own tick, the checkpoint's times kept
        self.cfg = cfg
        self.state = online.initial_state(cfg, net)

    def step(self, sample: PlantSample, leak_kg_s: float | None,
             estimate: StateEstimate | None = None) -> Any:
        """One tick: ``GainsOut`` (``.message(seq)``, ``.gains``, ``.events``); ``estimate``
        (the estimator's message of the tick) stands in for an unmeasured T_dsh_out."""
        self.state, out = self._online.step(self.cfg, self.state,
                                            pinn_inputs(sample, leak_kg_s, estimate))
        return out


class GainsService(JoinedService):
    """Publishes ``gains`` per sample (module docstring)."""

    held_role = "frozen (gains held, no adaptation)"  # what a held tick means (the run summary)

    name = "gains"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = GainsOptions.from_run(cfg)
        self.leak_source = resolve_leak_source(cfg, self.opts.leak_source)
        streams = [] if self.leak_source == "none" else [self.leak_source]
        if "estimator" in cfg.services and "estimate" not in streams:
            streams.append("estimate")  # its x2 where T_dsh_out is not measured
        self.streams = tuple(streams)
        self._said_estimated = False
        self.max_pending = max(1, self.opts.max_pending_ticks)
        self.core = GainsCore(self.opts.checkpoint_file, self.opts.pinn, run_period_s(cfg))
        self._seq = 0
        self.adapt_steps = 0
        self.frozen_ticks = 0
        self.max_weight_abs = 0.0
        self._pub: Publisher | None = None

    def setup_outputs(self) -> None:
        self._pub = self.bus.publisher(keys.gains(self.unit))

    def close_outputs(self) -> None:
        if self._pub is not None:
            self._pub.close()

    def on_tick(self, sample: PlantSample, got: dict[str, Any]) -> None:
        assert self._pub is not None
        est_msg: StateEstimate | None = got.get("estimate")
        if not self._said_estimated and est_msg is not None and not is_usable(
                sample.quality.get("T_dsh_out", "good" if sample.values.get("T_dsh_out")
                                   is not None else "bad")):
            x2, std = estimated_x2(est_msg)
            if x2 is not None and std is not None:
                self._said_estimated = True  # once: the event and the result say so
                self.publish_event(
                    "gains.estimated_input", f"T_dsh_out not measured: the gain service uses "
                    f"the estimator's x2 instead (now {x2:.1f} degC, std {std:.2f} degC; "
                    f"frozen while its std exceeds {MAX_X2_STD_C:g} degC)", sample.t_ns,
                    "info", {"signal": "T_dsh_out", "from": "estimate.x2", "std_c": std})
        out = self.core.step(sample, leak_of(self.leak_source, got), est_msg)
        msg: Gains = out.message(self._seq)
        self._pub.put(encode(msg))
        self._seq += 1
        self.adapt_steps = msg.steps
        self.frozen_ticks += msg.frozen
        self.count_tick((msg.reason or "frozen") if msg.frozen else None)
        self.max_weight_abs = max(self.max_weight_abs, msg.weight_max_abs)
        for ev in out.events:
            self.publish_event(ev.kind, ev.text, out.t_ns, ev.severity, dict(ev.data))

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(gains=self._seq, adapt_steps=self.adapt_steps, frozen_ticks=self.frozen_ticks,
                 max_weight_abs=self.max_weight_abs, leak_source=self.leak_source,
                 checkpoint=self.opts.checkpoint_file, estimated_inputs=(
                     ["T_dsh_out"] if self._said_estimated else []))
        return r


def prewarm(cfg: RunConfig) -> None:
    """Import torch and the PINN ahead of :func:`build` (services.runtime.registry.prewarm)."""
    import pipeline.pinn.online  # noqa: F401  (torch: about 1 s)


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> GainsService:
    """Factory of the stage (services.runtime.topology)."""
    return GainsService(cfg, bus, clock)


def with_gains_options(cfg: RunConfig, **options: Any) -> RunConfig:
    """``cfg`` with ``[services.gains]`` options set (tests, benchmarks)."""
    sc = dict(cfg.services_cfg)
    sc["gains"] = {**sc.get("gains", {}), **options}
    return replace(cfg, services_cfg=sc)
