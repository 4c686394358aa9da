"""Leak-detector service: ``sample`` (+ ``estimate``) -> ``leak``, and the alarm queryable.

Per tick ``t`` of the sample stream it joins, by ``t_ns``, the estimator's ``estimate(t)``
when the estimator takes part in the run (:class:`services.runtime.stream.TickJoin`: a tick
waits until the estimate of that tick, a later one, or the estimator's end has arrived, so
the result never depends on timing or process layout), runs
:func:`pipeline.leakage.step` with the estimate's ``leak_kg_s`` and ``var["leak_kg_s"]``
(None when the estimator skipped the tick or is not in the run: the detector then uses its
own residual alone) and publishes one ``LeakStatus`` on ``hrsg/<unit>/leak``, every tick.
The detector's transition events (``leak.suspected``, ``leak.confirmed``, ``leak.returned``,
``leak.cleared``, ``leak.normal``, ``leak.meter_offset``, ``leak.meter_fault``,
``leak.meter_ok``, ...) go out as Events of this service; ``leak.setup`` (info) on the first
tick gives the detector's threshold, drift and valve statistics.

**Queryable** ``hrsg/<unit>/leak/ack`` (JSON payload or selector parameters)::

    {"op": "ack", "user": "jdoe", "note": "field check ordered"}   # or "acknowledge"
    {"op": "shelve", "duration_s": 3600, "user": "jdoe"}           # at most 8 h (AlarmConfig)
    {"op": "unshelve", "user": "jdoe"}
    {"op": "status"}

``ack``, ``shelve`` and ``unshelve`` are queued and take effect at the next tick (plant time
``t_ns`` of that tick), where they are recorded as Events of this service (``leak.acknowledged``,
``leak.cleared``, ``leak.shelved`` with ``until_t_ns``, ``leak.unshelved``, or ``leak.command``
when there was nothing to do) carrying ``user`` and ``note``: the MCAP shows who acknowledged
what, and at which plant time. The reply (JSON) says what was queued and the alarm's status
as of the last tick; errors are error replies ``{"ok": false, "error": ...}``. When commands
arrive depends on people and wall time, so a run with acknowledgements is not reproducible
in the way a run without them is.

A bad message (undecodable, out of order, an estimate for a tick that never came) is counted
in ``dropped``, reported as ``message.rejected`` and skipped.

Options, ``[services.leakage]``::

    use_estimate = true             # join the estimator's f when the estimator runs
    [services.leakage.detector]     # LeakConfig fields to override (min_leak_kg_s, ...)
    [services.leakage.detector.alarm]   # AlarmConfig: on_delay_s, off_delay_s, latching, ...
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgspec

from pipeline import leakage
from pipeline.errors import InputError
from pipeline.identify.window import NS
from pipeline.leakage import AlarmConfig, LeakConfig, cusum
from pipeline.leakage.valvefit import describe_extrapolation as valve_note
from pipeline.messages import LeakStatus, PlantSample, StateEstimate, encode
from services.runtime.config import RunConfig
from services.runtime.loader import Options, options, overrides
from services.stages.model import ModelService, RunModel
from services.transport import keys
from services.transport.bus import Bus, PendingQuery, Publisher, QueryInbox
from services.transport.clock import Clock

OPS = ("ack", "acknowledge", "shelve", "unshelve", "status")
MAX_TEXT = 200  # longest user / note kept [characters]
MAX_QUEUED = 64  # commands waiting for the next tick at most


class LeakageOptions(Options, frozen=True):
    """``[services.leakage]`` of a site TOML (or ``RunConfig.services_cfg``)."""

    use_estimate: bool = True  # join the estimator's leak estimate when the estimator runs
    max_pending_ticks: int = 256  # samples read ahead of the join at most [ticks]
    detector: dict[str, Any] = msgspec.field(default_factory=dict)  # LeakConfig overrides

    def __post_init__(self) -> None:
        if self.max_pending_ticks < 1:
            raise ValueError("max_pending_ticks must be >= 1")
        det = dict(self.detector)
        alarm = det.pop("alarm", None)
        overrides(LeakConfig, det, "services.leakage.detector",
                  skip=("valve", "params"))  # names and types checked here
        if alarm is not None:
            if not isinstance(alarm, dict):
                raise ValueError("[services.leakage.detector.alarm] must be a table")
            overrides(AlarmConfig, alarm, "services.leakage.detector.alarm")

    @classmethod
    def from_run(cls, cfg: RunConfig) -> LeakageOptions:
        return options(cfg, "leakage", cls)


@dataclass(frozen=True)
class Command:
    """An operator command waiting for the next tick."""

    op: str  # acknowledge | shelve | unshelve
    duration_s: float | None = None  # shelve: for how long [plant s]
    user: str = ""  # who asked (free text, for the record)
    note: str = ""


def parse_command(req: Mapping[str, Any]) -> Command | None:
    """A Command from a query's parameters/payload; None for ``status``.

    Raises ValueError with the reason for a malformed request.
    """
    op = str(req.get("op", "status")).strip().lower()
    if op not in OPS:
        raise ValueError(f"unknown op {op!r}: ack, shelve, unshelve, status")
    if op == "status":
        return None
    user = str(req.get("user", ""))[:MAX_TEXT]
    note = str(req.get("note", ""))[:MAX_TEXT]
    if op == "shelve":
        if "duration_s" not in req:
            raise ValueError("shelve needs duration_s (plant seconds)")
        d = float(req["duration_s"])
        if not (d > 0 and math.isfinite(d)):
            raise ValueError("duration_s must be a positive number of seconds")
        return Command("shelve", d, user, note)
    return Command("acknowledge" if op == "ack" else op, None, user, note)


class LeakageService(ModelService):
    """Publishes ``leak`` per sample and serves the leak/ack queryable (module docstring)."""

    held_role = "detection held"  # what a held tick means (the run summary)

    name = "leakage"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock,
                 prepared: PreparedThreshold | None = None) -> None:
        super().__init__(cfg, bus, clock)
        self.prepared = prepared  # the start-up's CUSUM threshold (prepare)
        self.opts = LeakageOptions.from_run(cfg)
        self.streams = ("estimate",) if (self.opts.use_estimate
                                          and "estimator" in cfg.services) else ()
        self.max_pending = max(1, self.opts.max_pending_ticks)
        self.configure(self.run_model)
        self.commands: deque[Command] = deque()
        self.commands_applied = 0
        self.ticks_by_state: dict[str, int] = {"normal": 0, "suspected": 0, "confirmed": 0}
        self.first_confirmed_t_ns: int | None = None
        self.last: LeakStatus | None = None
        self._seq = 0
        self._announced = False
        self._pub: Publisher | None = None
        self._ack: QueryInbox | None = None

    def configure(self, rm: RunModel) -> None:
        self.lcfg = rm.leak_config(self.opts.detector)
        p = self.prepared
        h = p.h if p is not None and p.key == threshold_key(self.lcfg) else None
        self.state = leakage.init(self.lcfg, h=h)  # derives the CUSUM threshold unless given

    def setup_outputs(self) -> None:
        self._pub = self.bus.publisher(keys.leak(self.unit))
        self._ack = self.bus.queryable(keys.leak_ack(self.unit))

    def close_outputs(self) -> None:
        if self._ack is not None:
            self._ack.close()
        if self._pub is not None:
            self._pub.close()

    # --- the queryable ----------------------------------------------------------------
    def between_polls(self) -> None:
        self._serve_queries()  # between poll slices (at most 50 ms apart)

    def _serve_queries(self) -> bool:
        inbox = self._ack
        if inbox is None:
            return False
        served = False
        while (q := inbox.try_recv()) is not None:
            served = True
            self._answer(q)
        return served

    def _answer(self, q: PendingQuery) -> None:
        req: dict[str, Any] = dict(q.parameters)
        if q.payload:
            try:
                body = json.loads(q.payload)
            except (json.JSONDecodeError, UnicodeDecodeError):
                q.reply_err(_json({"ok": False, "error": "payload is not JSON"}))
                return
            if not isinstance(body, dict):
                q.reply_err(_json({"ok": False, "error": "payload must be a JSON object"}))
                return
            req.update(body)
        try:
            cmd = parse_command(req)
        except (ValueError, TypeError) as exc:
            q.reply_err(_json({"ok": False, "error": str(exc)}))
            return
        if cmd is not None:
            if self.ended:
                q.reply_err(_json({"ok": False, "error": "the leak detector has finished"}))
                return
            if len(self.commands) >= MAX_QUEUED:
                q.reply_err(_json({"ok": False, "error": "too many commands waiting for the "
                                   "next tick"}))
                return
            self.commands.append(cmd)
        reply: dict[str, Any] = {"ok": True, "op": "status" if cmd is None else cmd.op}
        if cmd is not None:
            reply.update(queued=True, applies="at the next tick", pending=len(self.commands))
            if cmd.op == "shelve":
                reply["max_shelve_s"] = self.lcfg.alarm.max_shelve_s
        reply["status"] = self.alarm_status()
        q.reply(_json(reply))

    def alarm_status(self) -> dict[str, Any]:
        """The alarm's status as of the last tick (the queryable's reply)."""
        s = self.last
        a = self.state.alarm
        return {
            "t_ns": None if s is None else s.t_ns,
            "state": None if s is None else s.state,
            "cause": None if s is None else s.cause,
            "leak_kg_s": None if s is None else s.leak_kg_s,
            "latched": a.latched, "acknowledged": a.acked and a.active,
            "annunciated": a.annunciated, "shelved_until_ns": a.shelved_until_ns,
            "pending_commands": len(self.commands), "finished": self.ended,
            "warming_up": self.warming_up,
        }

    def _apply_commands(self, t_ns: int) -> None:
        while self.commands:
            c = self.commands.popleft()
            if c.op == "acknowledge":
                self.state, evs = leakage.acknowledge(self.lcfg, self.state, t_ns)
            elif c.op == "shelve":
                assert c.duration_s is not None
                until = t_ns + round(c.duration_s * NS)
                self.state, evs = leakage.shelve(self.lcfg, self.state, t_ns, until)
            else:
                self.state, evs = leakage.unshelve(self.lcfg, self.state, t_ns)
            self.commands_applied += 1
            who: dict[str, Any] = {"op": c.op, "user": c.user, "note": c.note}
            if c.duration_s is not None:
                who["duration_s"] = c.duration_s
            by = f" by {c.user}" if c.user else ""
            if not evs:
                self.publish_event("leak.command", f"leak alarm {c.op}{by}: nothing to do "
                                   "(the alarm was not in a state it applies to)", t_ns,
                                   "info", who)
            for ev in evs:
                self.publish_event(ev.kind, ev.text + by, t_ns, ev.severity,
                                   {**dict(ev.data), **who})

    # --- the tick ---------------------------------------------------------------------
    def on_tick(self, sample: PlantSample, got: dict[str, Any]) -> None:
        assert self._pub is not None
        t = sample.t_ns
        if not self._announced:
            self._announced = True
            if not self.warming_up:
                self._announce(t)
        fitted = self.warm_step(sample)
        if fitted is not None:
            self.configure(fitted)
            self._announce(t)
        if self.warming_up:
            self._publish(LeakStatus(t_ns=t, residual_kg_s=None, leak_kg_s=0.0, statistic=0.0,
                                     state="normal", cause="none", fault="warming_up"))
            return
        self._apply_commands(t)
        e: StateEstimate | None = got.get("estimate")
        f = None if e is None else e.leak_kg_s
        var = None if e is None else e.var.get("leak_kg_s")
        try:
            self.state, out = leakage.step(self.lcfg, self.state, t, sample.values,
                                           sample.quality, f, var)
        except (InputError, ValueError, ArithmeticError) as exc:
            self.reject(keys.sample(self.unit), f"leakage: {exc}", t)
            return
        msg = out.message(self._seq)
        self._publish(msg)
        if msg.state == "confirmed" and self.first_confirmed_t_ns is None:
            self.first_confirmed_t_ns = t
        for ev in out.events:
            self.publish_event(ev.kind, ev.text, ev.t_ns, ev.severity, dict(ev.data))

    def _publish(self, msg: LeakStatus) -> None:
        assert self._pub is not None
        msg.seq = self._seq
        self._pub.put(encode(msg))
        self._seq += 1
        self.last = msg
        self.ticks_by_state[msg.state] = self.ticks_by_state.get(msg.state, 0) + 1
        self.count_tick(None if msg.fault is None else f"meter fault {msg.fault}"
                        if msg.fault != "warming_up" else "warming up")

    def _announce(self, t_ns: int) -> None:
        c, st, rm = self.lcfg, self.state, self.run_model
        vf = rm.valve_fit
        text = (f"leak detector: CUSUM threshold {st.h:.3f} kg/s, drift {st.nu:.3f} kg/s, "
                f"residual sigma {c.sigma_kg_s:.3f} (long-run {c.sigma_lr:.3f}) kg/s")
        if vf is not None and rm.judges_standing_flow:
            text += (f"; flow at a shut valve {vf.zero_flow_kg_s:.3f} +- "
                     f"{vf.zero_flow_se_kg_s:.3f} kg/s is judged as a fault (leak or offset)")
        elif vf is not None and vf.extrapolated:
            text += "; " + valve_note(vf).removeprefix("valve: ")
        self.publish_event("leak.setup", text, t_ns, "info", {
            "threshold_kg_s": st.h, "drift_kg_s": st.nu, "sigma_kg_s": c.sigma_kg_s,
            "sigma_lr_kg_s": c.sigma_lr, "period_s": c.period_s,
            "min_leak_kg_s": c.min_leak_kg_s, "false_alarms_per_day": c.false_alarms_per_day,
            "valve_lag_s": c.valve_lag_s, "valve_demand": list(c.valve.demand),
            "valve_flow": list(c.valve.flow),
            "standing_flow_kg_s": None if vf is None else vf.zero_flow_kg_s,
            "standing_flow_is_fault": rm.standing_flow_is_fault,
            "judges_standing_flow": rm.judges_standing_flow,
            "uses_estimate": bool(self.streams), "model_sha256": rm.sha256})

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(statuses=self._seq, ticks_by_state=dict(self.ticks_by_state),
                 first_confirmed_t_ns=self.first_confirmed_t_ns,
                 commands_applied=self.commands_applied, commands_pending=len(self.commands),
                 threshold_kg_s=self.state.h, model=self.run_model.source)
        return r


def _json(obj: Any) -> bytes:
    return json.dumps(obj).encode()


@dataclass(frozen=True)
class PreparedThreshold:
    """The CUSUM threshold of a detector configuration, computed at start-up."""

    key: tuple[float, float, float, float]  # threshold_key() of the configuration
    h: float  # the threshold [kg/s]


def threshold_key(lcfg: LeakConfig) -> tuple[float, float, float, float]:
    """What the CUSUM threshold depends on: (ARL0 [ticks], drift, sigma, long-run sigma)."""
    return (cusum.arl0_ticks(lcfg.false_alarms_per_day, lcfg.period_s), lcfg.nu,
            lcfg.sigma_kg_s, lcfg.sigma_lr)


def prepare(cfg: RunConfig, model: RunModel | None) -> PreparedThreshold | None:
    """The CUSUM threshold of the run's detector (scipy: 0.3-0.5 s to import), computed at
    start-up beside the model's identification (services.runtime.startup) and handed to
    :func:`build`; None without a model yet (live feed)."""
    if model is None:
        return None
    lcfg = model.leak_config(LeakageOptions.from_run(cfg).detector)
    return PreparedThreshold(threshold_key(lcfg), lcfg.threshold())


def build(cfg: RunConfig, bus: Bus, clock: Clock,
          prepared: PreparedThreshold | None = None) -> LeakageService:
    """Factory of the stage (services.runtime.topology); ``prepared``: :func:`prepare`'s."""
    return LeakageService(cfg, bus, clock, prepared)
