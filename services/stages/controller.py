"""Controller service: ``sample`` (+ ``gains``, ``estimate`` or ``leak``) -> ``command``.

Per tick ``t`` of the sample stream it joins, by ``t_ns``, the streams it waits for
(:func:`wait_streams`): the PINN's ``gains(t)`` for ``proposed``, the leak estimate
``estimate(t)`` (or the detector's ``leak(t)``) for the leak compensation; then runs
:func:`pipeline.control.step` and publishes one ``ControlCommand`` on
``hrsg/<unit>/command``, every tick, frozen ticks included. The join is deterministic
(:class:`services.runtime.stream.TickJoin`): a tick waits until every stream it needs has
delivered that tick, a later tick (that one is missing) or has ended, so the commands do
not depend on timing, speed or process layout.

Modes: ``twin`` in ``--mode twin`` (the plant service applies the command); otherwise
``shadow`` (advisory, tracking the DCS's ``u_cmd`` for a bumpless transfer). ``active``
only labels the output as the one that would be applied (nothing in this project writes
to a DCS) and needs both ``mode = "active"`` in ``[services.controller]`` and the
environment flag ``HRSG_ALLOW_ACTIVE=1``.

Watchdog events from the core (``control.frozen``, ``control.resumed``, ``control.mode``)
are published as Events of this service. A bad message (undecodable, out of order, a
secondary message for a tick that never came) is counted in ``dropped``, reported as
``message.rejected`` and skipped.

The join and the loop are :class:`services.runtime.stream.JoinedService`'s (shared with the
gains, estimator, leak detector and model services).
"""

from __future__ import annotations

import os
from dataclasses import replace
from typing import Any

import msgspec

from pipeline.control import (
    CONTROLLER_KINDS,
    CommandOut,
    ControllerConfig,
    ControllerState,
    PiffGains,
    initial_state,
    inputs_from_sample,
    step,
)
from pipeline.control.controller import Mode
from pipeline.errors import ConfigError
from pipeline.messages import Gains, PlantSample, encode
from services.runtime.config import RunConfig, run_period_s
from services.runtime.loader import Options, options
from services.runtime.stream import LEAK_SOURCES, JoinedService, leak_of, resolve_leak_source
from services.runtime.topology import PIPELINE
from services.transport import keys
from services.transport.bus import Bus, Publisher
from services.transport.clock import Clock

ACTIVE_ENV = "HRSG_ALLOW_ACTIVE"  # must be "1" for mode = "active"


class ControllerServiceOptions(Options, frozen=True):
    """``[services.controller]`` of a site TOML (or ``RunConfig.services_cfg``)."""

    mode: str = "shadow"  # output mode outside twin runs: shadow | active (needs the env flag)
    leak_source: str = "auto"  # auto | estimate | leak | none (module docstring)
    wait_for: tuple[str, ...] | None = None  # streams joined per tick; None = wait_streams()
    max_pending_ticks: int = 256  # samples read ahead of the join at most [ticks]
    law_table: dict[str, Any] = msgspec.field(default_factory=dict, name="law")  # law fields

    def __post_init__(self) -> None:
        if self.mode not in ("shadow", "active"):
            raise ValueError(f"mode must be shadow or active, not {self.mode!r}")
        if self.leak_source not in LEAK_SOURCES:
            raise ValueError(f"leak_source must be one of {', '.join(LEAK_SOURCES)}, "
                             f"not {self.leak_source!r}")
        if self.max_pending_ticks < 1:
            raise ValueError("max_pending_ticks must be >= 1")
        known = [s.name for s in PIPELINE.streams]
        bad = [s for s in self.wait_for or () if s not in known]
        if bad:
            raise ValueError(f"wait_for: unknown stream(s) {', '.join(bad)}; known: "
                             f"{', '.join(known)}")

    def law(self, controller: str, period_s: float = 1.0) -> ControllerConfig:
        """``[services.controller.law]`` as the control law of a run of ``controller`` at
        the run's tick ``period_s`` (unless the table sets its own)."""
        law_t = dict(self.law_table)
        law_t.setdefault("period_s", period_s)  # the run's own tick
        if law_t.setdefault("controller", controller) != controller:
            raise ConfigError(f"[services.controller.law] controller = "
                              f"{law_t['controller']!r} disagrees with the run's controller "
                              f"{controller!r} (set it once, top-level or --controller)")
        try:
            return ControllerConfig.from_dict(law_t)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"[services.controller.law]: {exc}") from None

    def check(self, cfg: RunConfig) -> None:
        """What depends on the run: its controller, the environment flag of active mode."""
        if cfg.controller not in CONTROLLER_KINDS:
            raise ConfigError(f"controller must be one of {', '.join(CONTROLLER_KINDS)}, "
                              f"not {cfg.controller!r}")
        self.law(cfg.controller)
        if self.mode == "active" and os.environ.get(ACTIVE_ENV) != "1":
            raise ConfigError(f"[services.controller] mode = \"active\" also needs the "
                              f"environment flag {ACTIVE_ENV}=1 (active only labels the "
                              "output; nothing is written to a DCS)")

    @classmethod
    def from_run(cls, cfg: RunConfig) -> ControllerServiceOptions:
        opts = options(cfg, "controller", cls)
        opts.check(cfg)
        return opts


def wait_streams(cfg: RunConfig, controller: str, leak_source: str,
                 explicit: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """Streams the controller joins per tick: ``gains`` for ``proposed``, and the stream of
    the (resolved) leak source for ``proposed``; ``explicit`` overrides."""
    if explicit is not None:
        return explicit
    out: list[str] = []
    if controller == "proposed":
        out.append("gains")
        src = resolve_leak_source(cfg, leak_source)
        if src != "none":
            out.append(src)
    return tuple(out)


# ---------------------------------------------------------------------------------------
# The controller


class ControllerCore:
    """The controller of one run without the bus: sample + gains + leak -> CommandOut.

    The service and ``benchmarks/control_eval.py`` both drive this, so the benchmark's
    pure-core loop computes exactly what the service publishes.
    """

    def __init__(self, law: ControllerConfig, mode: Mode) -> None:
        self.law = law
        self.mode: Mode = mode
        self.state: ControllerState = initial_state(law)

    def step(self, sample: PlantSample, gains: Gains | None, leak_kg_s: float | None
             ) -> CommandOut:
        g = None if gains is None else PiffGains(kp=gains.kp, ki=gains.ki, kff=gains.kff)
        inp = inputs_from_sample(sample.t_ns, sample.values, sample.quality, mode=self.mode,
                                 leak_kg_s=leak_kg_s, gains=g)
        self.state, out = step(self.law, self.state, inp)
        return out


def with_valve(law: ControllerConfig, cfg: RunConfig) -> ControllerConfig:
    """``law`` with the installed valve curve of the run's prepared model (the curve the
    estimator and the detector use) for its output characterizer, unless the law table
    sets one or the run has no prepared model (a live warm-up: none, c(u) = u)."""
    if law.controller == "baseline" or law.valve_demand is not None or cfg.model is None:
        return law
    from services.stages.model import RunModel

    curve = RunModel.from_prepared(cfg.model).valve_curve()
    return replace(law, valve_demand=tuple(curve.demand), valve_flow=tuple(curve.flow))


def run_mode(cfg: RunConfig, opts: ControllerServiceOptions) -> Mode:
    """``twin`` in twin runs, else the configured shadow or active."""
    if cfg.mode == "twin":
        return "twin"
    return "active" if opts.mode == "active" else "shadow"


class ControllerService(JoinedService):
    """Publishes ``command`` per sample (module docstring)."""

    held_role = "frozen (advisory held)"  # what a held tick means (the run summary)

    name = "controller"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = ControllerServiceOptions.from_run(cfg)
        self.leak_source = resolve_leak_source(cfg, self.opts.leak_source)
        self.streams = wait_streams(cfg, cfg.controller, self.opts.leak_source,
                                    self.opts.wait_for)
        if cfg.controller == "proposed" and "gains" not in self.streams:
            raise ConfigError("the proposed controller needs the gains stream "
                              "([services.controller] wait_for must include gains)")
        if self.leak_source != "none" and cfg.controller == "proposed" \
                and self.leak_source not in self.streams:
            raise ConfigError(f"leak_source {self.leak_source} is not in wait_for")
        self.max_pending = max(1, self.opts.max_pending_ticks)
        self.mode = run_mode(cfg, self.opts)
        self.core = ControllerCore(with_valve(self.opts.law(cfg.controller, run_period_s(cfg)),
                                              cfg), self.mode)
        self.frozen_ticks = 0
        self._seq = 0
        self._pub: Publisher | None = None

    def setup_outputs(self) -> None:
        self._pub = self.bus.publisher(keys.command(self.unit))

    def close_outputs(self) -> None:
        if self._pub is not None:
            self._pub.close()

    def on_tick(self, sample: PlantSample, got: dict[str, Any]) -> None:
        assert self._pub is not None
        leak = leak_of(self.leak_source, got) if self.cfg.controller == "proposed" else None
        out = self.core.step(sample, got.get("gains"), leak)
        self._pub.put(encode(out.message(self._seq)))
        self._seq += 1
        self.frozen_ticks += out.frozen
        self.count_tick(out.reason if out.frozen else None)
        for ev in out.events:
            self.publish_event(ev.kind, ev.text, out.t_ns, ev.severity, dict(ev.data))

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(commands=self._seq, frozen_ticks=self.frozen_ticks, mode=self.mode,
                 controller=self.cfg.controller, leak_source=self.leak_source)
        return r


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> ControllerService:
    """Factory of the stage (services.runtime.topology)."""
    return ControllerService(cfg, bus, clock)


def with_controller_options(cfg: RunConfig, **options: Any) -> RunConfig:
    """``cfg`` with ``[services.controller]`` options set (tests, benchmarks)."""
    sc = dict(cfg.services_cfg)
    sc["controller"] = {**sc.get("controller", {}), **options}
    return replace(cfg, services_cfg=sc)
