"""Estimator service: ``sample`` -> ``estimate``, the UKF of :mod:`pipeline.estimator`.

Per PlantSample (in ``seq`` order) one :func:`pipeline.estimator.step` and one
``StateEstimate`` on ``hrsg/<unit>/estimate`` (DESIGN fields: ``x1``, ``x2``, ``leak_kg_s``,
``var``, ``nis``; plus ``nis_dof``, ``innovation``, ``rejected``, ``skipped``, ``inflated``,
``reinitialised``), every tick, ticks with no usable measurement included (predict only).
The filter is configured from the run's model (:mod:`services.stages.model`: ``--model`` or
identified from the first hours of the input); the same model reaches the leak detector.

Events (``source = "estimator"``), all in plant time, none carrying wall time:

- ``model.ready`` (info) on the first tick: where the model comes from, its SHA-256, the
  parameters, the valve statistics, the noise levels, the warnings (``model.warmup`` first
  on a live feed without a model, then ``model.ready`` when the warm-up has identified it);
- ``estimate.rejected`` (warning): the first gate rejection after a quiet spell at once,
  then one summary per ``reject_summary_s`` of plant time with the counts per measurement
  (never one event per tick);
- ``estimate.inflated`` (warning): a measurement rejected ``reject_persist_ticks`` running
  was accepted with its state variance inflated (a real change: a leak starting, a model
  offset); at most one per measurement per ``inflate_event_min_s``, the rest counted in the
  next summary;
- ``estimate.reinitialised`` (warning): a gap longer than ``max_dt_s`` or a non-finite result
  restarted the filter from the measurements.

Out-of-order or undecodable samples are counted in ``dropped``, reported as
``message.rejected`` and skipped (:class:`services.runtime.stream.JoinedService`).

Options, ``[services.estimator]``::

    reject_summary_s = 900.0       # summary period of gate rejections [plant s]
    inflate_event_min_s = 60.0     # least spacing of estimate.inflated per measurement [s]
    [services.estimator.filter]    # EstimatorConfig fields to override (q_x1, gate_prob, ...)
"""

from __future__ import annotations

import math
from typing import Any

import msgspec

from pipeline import estimator as est
from pipeline.errors import InputError
from pipeline.identify.window import NS
from pipeline.messages import PlantSample, Severity, encode
from services.runtime.config import RunConfig
from services.runtime.loader import Options, options, overrides
from services.stages.model import ModelService, RunModel
from services.transport import keys
from services.transport.bus import Bus, Publisher
from services.transport.clock import Clock


class EstimatorOptions(Options, frozen=True):
    """``[services.estimator]`` of a site TOML (or ``RunConfig.services_cfg``)."""

    reject_summary_s: float = 900.0  # one summary of gate rejections per this plant time [s]
    inflate_event_min_s: float = 60.0  # least spacing of estimate.inflated per row [s]
    max_pending_ticks: int = 256  # samples read ahead at most [ticks]
    filter: dict[str, Any] = msgspec.field(default_factory=dict)  # EstimatorConfig overrides

    def __post_init__(self) -> None:
        if not (self.reject_summary_s > 0 and self.inflate_event_min_s >= 0):
            raise ValueError("reject_summary_s must be > 0 and inflate_event_min_s >= 0")
        if self.max_pending_ticks < 1:
            raise ValueError("max_pending_ticks must be >= 1")
        overrides(est.EstimatorConfig, self.filter, "services.estimator.filter",
                  skip=("params", "valve"))  # names and types checked here

    @classmethod
    def from_run(cls, cfg: RunConfig) -> EstimatorOptions:
        return options(cfg, "estimator", cls)


Ev = tuple[str, Severity, str, dict[str, Any]]  # kind, severity, text, data of one event


class EventLimiter:
    """Turns the filter's per-tick diagnostics into few events (module docstring).

    Pure bookkeeping on plant time: :meth:`tick` returns ``(kind, severity, text, data)``
    tuples to publish for one tick; :meth:`flush` the pending summary at the end.
    """

    def __init__(self, summary_s: float, inflate_min_s: float) -> None:
        self.summary_ns = round(summary_s * NS)
        self.inflate_min_ns = round(inflate_min_s * NS)
        self.window_start: int | None = None  # t_ns of the rejection that opened the window
        self.counts: dict[str, int] = {}  # rejections in the window after the first
        self.ticks = 0  # ticks of the window with a rejection, after the first
        self.suppressed: dict[str, int] = {}  # inflations not reported in the window
        self.last_inflate: dict[str, int] = {}  # row -> t_ns of its last inflation event
        self.total_rejected: dict[str, int] = {}
        self.total_inflated: dict[str, int] = {}

    def tick(self, eo: est.EstimateOut) -> list[Ev]:
        out: list[Ev] = []
        t = eo.t_ns
        if self.window_start is not None and t - self.window_start >= self.summary_ns:
            out += self.flush(t)
        for row in eo.rejected:
            self.total_rejected[row] = self.total_rejected.get(row, 0) + 1
        if eo.rejected:
            if self.window_start is None:
                self.window_start = t
                innov = {r: eo.innovation.get(r) for r in eo.rejected}
                out.append(("estimate.rejected", "warning",
                            f"estimator: {', '.join(eo.rejected)} gated out (innovation "
                            + ", ".join(f"{r} {v:+.3g}" for r, v in innov.items()
                                        if v is not None) + ")",
                            {"rows": list(eo.rejected), "innovation": innov,
                             "summary": False}))
            else:
                self.ticks += 1
                for row in eo.rejected:
                    self.counts[row] = self.counts.get(row, 0) + 1
        for row in eo.inflated:
            self.total_inflated[row] = self.total_inflated.get(row, 0) + 1
            last = self.last_inflate.get(row)
            if last is None or t - last >= self.inflate_min_ns:
                self.last_inflate[row] = t
                v = eo.innovation.get(row)
                out.append(("estimate.inflated", "warning",
                            f"estimator: {row} rejected persistently, accepted with its "
                            f"variance inflated (innovation {v:+.3g})" if v is not None else
                            f"estimator: {row} accepted with its variance inflated",
                            {"row": row, "innovation": v}))
            else:
                if self.window_start is None:
                    self.window_start = t
                self.suppressed[row] = self.suppressed.get(row, 0) + 1
        return out

    def flush(self, t_ns: int) -> list[Ev]:
        """The summary of the open window (if anything happened after its first event)."""
        out: list[Ev] = []
        if self.window_start is not None and (self.counts or self.suppressed):
            parts = [f"{r} {n}" for r, n in sorted(self.counts.items())]
            text = (f"estimator: {sum(self.counts.values())} more gate rejection(s) in "
                    f"{self.ticks} tick(s) over {(t_ns - self.window_start) / NS:.0f} s"
                    + (f" ({', '.join(parts)})" if parts else ""))
            if self.suppressed:
                text += f"; {sum(self.suppressed.values())} inflation(s) not reported singly"
            out.append(("estimate.rejected", "warning", text,
                        {"summary": True, "counts": dict(sorted(self.counts.items())),
                         "ticks": self.ticks, "window_start_ns": self.window_start,
                         "inflated_unreported": dict(sorted(self.suppressed.items()))}))
        self.window_start = None
        self.counts = {}
        self.ticks = 0
        self.suppressed = {}
        return out


class EstimatorService(ModelService):
    """Publishes ``estimate`` per sample (module docstring)."""

    held_role = "predict only (no measurement update)"  # what a held tick means (the run summary)

    name = "estimator"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = EstimatorOptions.from_run(cfg)
        self.streams = ()
        self.max_pending = max(1, self.opts.max_pending_ticks)
        self.configure(self.run_model)
        self.limiter = EventLimiter(self.opts.reject_summary_s, self.opts.inflate_event_min_s)
        self._seq = 0
        self._announced = False
        self._pub: Publisher | None = None
        self.reinitialisations = 0
        self._nis_sum = 0.0
        self._dof_sum = 0
        self._nis_n = 0

    def configure(self, rm: RunModel) -> None:
        """Build the filter from ``rm`` (its first step starts it from the measurements)."""
        self.ecfg = rm.estimator_config(self.opts.filter)
        self.state = est.init(self.ecfg)

    def setup_outputs(self) -> None:
        self._pub = self.bus.publisher(keys.estimate(self.unit))

    def close_outputs(self) -> None:
        if self._pub is not None:
            self._pub.close()

    def on_tick(self, sample: PlantSample, got: dict[str, Any]) -> None:
        assert self._pub is not None
        t = sample.t_ns
        if not self._announced:
            self._announced = True
            if self.warming_up:
                self.publish_event("model.warmup", "estimator: no model given; running on "
                                   "the paper defaults while the first "
                                   f"{self.model_opts.fit_hours:g} h are buffered to "
                                   "identify one", t, "warning",
                                   {"fit_hours": self.model_opts.fit_hours})
            else:
                self._announce(t)
        fitted = self.warm_step(sample)
        if fitted is not None:
            self.configure(fitted)
            self._announce(t)
        was_started = self.state.started
        try:
            self.state, eo = est.step(self.ecfg, self.state, t, sample.values, sample.quality)
        except (InputError, ValueError, ArithmeticError) as exc:
            self.reject(keys.sample(self.unit), f"estimator: {exc}", t)
            return
        self._pub.put(encode(eo.message(self._seq)))
        self._seq += 1
        self.count_tick(None if eo.nis_dof or eo.reinitialised else
                        "rows rejected" if eo.rejected else
                        "no measurement: " + (", ".join(eo.skipped) or "none usable"))
        if eo.nis is not None and math.isfinite(eo.nis):
            self._nis_sum += eo.nis
            self._dof_sum += eo.nis_dof
            self._nis_n += 1
        if eo.reinitialised and was_started:  # not the filter's first start
            self.reinitialisations += 1
            self.publish_event("estimate.reinitialised", "estimator: restarted from the "
                               "measurements (a long gap or a non-finite result)", t,
                               "warning", {"x1": eo.x1, "x2": eo.x2})
        for kind, sev, text, data in self.limiter.tick(eo):
            self.publish_event(kind, text, t, sev, data)

    def _announce(self, t_ns: int) -> None:
        rm = self.run_model
        sev: Severity = "warning" if rm.source == "prior" else "info"
        self.publish_event("model.ready", rm.describe(), t_ns, sev, rm.summary())

    def finish(self, t_ns: int | None = None, data: dict[str, Any] | None = None) -> None:
        if not self.ended:
            t = self.last_t_ns if t_ns is None else t_ns
            for kind, sev, text, d in self.limiter.flush(t):
                self.publish_event(kind, text, t, sev, d)
        super().finish(t_ns, {"estimates": self._seq, **(data or {})})

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(estimates=self._seq, rejected=dict(self.limiter.total_rejected),
                 inflated=dict(self.limiter.total_inflated),
                 reinitialised=self.reinitialisations,
                 mean_nis=self._nis_sum / self._nis_n if self._nis_n else None,
                 mean_nis_dof=self._dof_sum / self._nis_n if self._nis_n else None,
                 model=self.run_model.source, model_sha256=self.run_model.sha256)
        return r


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> EstimatorService:
    """Factory of the stage (services.runtime.topology)."""
    return EstimatorService(cfg, bus, clock)
