"""Supervisor behind ``hrsg up``: every service in its own process, restarted when it fails.

One ``hrsg serve NAME`` child per service (the same code as ``--processes``), each on its
own Zenoh session, started through a :class:`~services.ops.launcher.Launcher`. The
supervisor, on its injected clock:

- restarts a child that exits with a failure (:func:`services.runtime.exits.restartable`:
  any status but 0 and 2, or a signal) after an exponential backoff
  (:func:`services.ops.restart.backoff_s`); after ``max_restarts`` failures in a row it
  gives up and stops the run; a child that exits 2 (bad input or configuration) is never
  restarted (the run stops: ``fatal``);
- watches liveliness tokens and heartbeats (:class:`~services.runtime.liveness.Liveness`,
  heartbeats matched by pid): a child whose process is alive but whose loop has not
  heartbeat for ``heartbeat_timeout_s``, or whose token has been gone that long, is hung:
  SIGKILL, then restarted like a crash. A hung subscriber stalls every reliable publisher
  (congestion control BLOCK), and a service blocked in a put cannot beat either: its pulse
  thread (:class:`~services.runtime.threads.Pulse`) then sends ``stalled`` heartbeats on a
  publisher that never blocks, and such a service counts as hung only after
  ``stall_timeout_s`` (``supervisor.backpressure`` is reported once per stall); likewise,
  while no sample moves, a silent service counts as hung only when its process is stopped
  or after ``stall_timeout_s``; after one such kill the others get a full timeout;
- reports each restart, hang and give-up as an :class:`~pipeline.messages.Event` on
  ``hrsg/<unit>/event`` (``source = "supervisor"``); its own Heartbeat (restarts in
  ``processed``, ticks lost in ``dropped``, per child state in ``detail``) on
  ``hrsg/<unit>/health/supervisor``;
- counts loss on the watched streams of the run (:mod:`services.ops.losses`);
- forwards a stop request once as SIGTERM (twice: forced), waits ``stop_timeout_s``, then
  SIGKILLs what is left: the source ends with ``interrupted``, the services finish, the
  recorder closes a complete file.

A restarted source resumes after the last sample the supervisor saw, a restarted recorder
writes a new file (:func:`services.ops.restart.restart_config`). Once the source has
announced its end, a failed service is not restarted (it could never see the end again);
the recorder then counts it as lost.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgspec

from pipeline.errors import ConfigError
from pipeline.messages import Event, Heartbeat, Severity, encode
from services.ops.launcher import ChildProcess, Launcher, SubprocessLauncher
from services.ops.losses import Loss, LossCounter, RawCursor, loss_dict
from services.ops.restart import (
    SUPERVISOR,
    SupervisorOptions,
    backoff_s,
    restart_config,
    supervisor_options,
)
from services.runtime import exits
from services.runtime.config import RunConfig, to_json
from services.runtime.liveness import Liveness
from services.runtime.service import worth_reporting
from services.runtime.stop import StopControl
from services.runtime.topology import topology_of
from services.transport import keys
from services.transport.bus import Bus, Publisher, Subscription, Token
from services.transport.clock import Clock
from services.transport.zenoh_options import ZenohOptions, free_tcp_port

log = logging.getLogger(__name__)

MAX_LOSS_EVENTS = 50  # gap/resumed events published in full, then every 100th


class _SeqHead(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0
    seq: int = -1


class _HbHead(msgspec.Struct, forbid_unknown_fields=False):
    service: str = ""
    pid: int = 0
    t_ns: int = 0
    status: str = ""


_seq_head = msgspec.json.Decoder(_SeqHead)
_hb_head = msgspec.json.Decoder(_HbHead)


@dataclass
class Child:
    """One supervised service and its process (times on the supervisor's clock [s])."""

    name: str
    state: str = "pending"  # pending | running | backoff | done | failed | gave_up
    proc: ChildProcess | None = None
    pid: int = 0
    attempt: int = 0  # processes started so far
    restarts: int = 0  # processes started after the first
    failures: int = 0  # consecutive failures (reset after stable_after_s up)
    started_s: float = 0.0
    restart_at_s: float = 0.0
    token: bool = False
    token_lost_s: float | None = None
    last_hb_s: float | None = None  # last heartbeat from its loop (progress)
    last_alive_s: float | None = None  # last heartbeat of any kind (stalled ones too)
    stalled_since_s: float | None = None  # first stalled heartbeat since its last loop one
    stalled_beats: int = 0  # stalled heartbeats (held in a put by backpressure)
    held_reported: bool = False  # supervisor.backpressure published for this stall
    heartbeats: int = 0  # of this process; the 2nd comes from its loop (past the barrier)
    last_t_ns: int = 0  # plant time of its last heartbeat
    returncodes: list[int] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)  # why each restart
    result_paths: list[Path] = field(default_factory=list)
    killed_for: str | None = None  # "hung" | "token_lost" | "no_start" when we SIGKILLed it

    def detail(self) -> dict[str, Any]:
        return {"state": self.state, "pid": self.pid, "restarts": self.restarts,
                "failures": self.failures, "stalled": self.stalled_since_s is not None,
                "stalled_beats": self.stalled_beats}


@dataclass
class SupervisorOutcome:
    """What ``hrsg up`` reports at the end."""

    children: dict[str, dict[str, Any]]  # name -> state, restarts, returncodes, reasons
    results: dict[str, list[dict[str, Any]]]  # name -> the result JSON of every process
    restarts: int
    lost_messages: int  # over every watched stream (seq gaps + estimated restarts)
    losses: list[dict[str, Any]]
    interrupted: bool
    gave_up: str | None  # the service that exhausted its restarts
    fatal: str | None  # the service that exited with status 2 (bad input), and its error
    wall_s: float
    undecodable: int = 0  # watched-stream messages without a readable seq head

    @property
    def ok(self) -> bool:
        return self.gave_up is None and self.fatal is None

    def format(self) -> str:
        lines = [f"hrsg up: {len(self.children)} services, {self.restarts} restarts, "
                 f"{self.lost_messages} messages lost on watched streams, "
                 f"{self.wall_s:.1f} s" + (" - interrupted" if self.interrupted else "")]
        for name, c in self.children.items():
            extra = f", restarted for: {', '.join(c['reasons'])}" if c["reasons"] else ""
            lines.append(f"  {name:<12} {c['state']:<8} exit {c['returncodes']}{extra}")
        if self.gave_up:
            lines.append(f"gave up on {self.gave_up} after repeated failures")
        if self.fatal:
            lines.append(f"stopped: {self.fatal}")
        return "\n".join(lines)


class Supervisor:
    """Runs the services of ``cfg`` (or ``opts.only``) as supervised child processes.

    ``launcher`` starts the children (default: OS processes, :class:`SubprocessLauncher`);
    ``open(bus)`` takes a bus instead of opening a Zenoh session. By default the
    supervisor opens a router session on a free loopback port (plus the site's ``listen``)
    when the site connects nowhere, and children are peers connected to it; when the
    site's Zenoh options connect to a router (or name a config file), supervisor and
    children all use those options (children without listen endpoints: they meet only
    through the router). :meth:`run` is :meth:`start` then :meth:`step` until it returns
    False, sleeping ``poll_s`` on the clock between steps.
    """

    def __init__(self, cfg: RunConfig, opts: SupervisorOptions, clock: Clock,
                 launcher: Launcher | None = None, quiet: bool = True, verbose: int = 0,
                 command: Callable[[str, Path, Path], list[str]] | None = None) -> None:
        self.cfg = cfg
        self.opts = opts
        self.clock = clock
        self.unit = cfg.unit
        self.launcher: Launcher = launcher or SubprocessLauncher(quiet, verbose, command)
        self.topology = topology_of(cfg)
        self.sources = self.topology.sources()
        self.names = tuple(n for n in cfg.services if not opts.only or n in opts.only)
        self.children = {n: Child(n) for n in self.names}
        self.loss = LossCounter()
        self.undecodable = 0  # watched-stream messages without a readable seq head
        self.losses: list[Loss] = []
        self.source_ended = False  # a source announced its end (not interrupted)
        self.last_sample: tuple[int, int] | None = None  # (t_ns, seq) of the last sample seen
        self.raw_cursor = RawCursor()  # where a restarted source's raw seq continues
        self.gave_up: str | None = None
        self.fatal: str | None = None
        self._event_seq = 0
        self._hb_seq = 0
        self._bus: Bus | None = None
        self._event_pub: Publisher | None = None
        self._health_pub: Publisher | None = None
        self._token: Token | None = None
        self._live: Liveness | None = None
        self._ends_seen = 0
        self._hb: Subscription | None = None
        self._watched: list[tuple[Subscription, str, bool]] = []
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self.child_zenoh: ZenohOptions = cfg.zenoh
        self._bus_opts: ZenohOptions = cfg.zenoh
        # The recorder (here or on another host): what it did not see is counted, and our
        # events from while it was down are published again when its token is back.
        self.recorder_expected = "recorder" in cfg.services
        self.recorder_up = False
        self._recorder_seen = False
        self._unrecorded_events: list[bytes] = []
        self.unrecorded_samples = 0  # samples seen here while the recorder was down
        self._hung_grace_until = 0.0  # no hang detection before this [s]
        self._last_sample_s = 0.0  # when the last sample was seen [s]
        self._unrecorded_since: tuple[int, int] | None = None  # (t_ns, seq) of the first
        self._t0 = 0.0
        self._next_hb = 0.0
        self._forwarded = 0  # SIGTERMs forwarded to the children
        self._stop_at: float | None = None

    def now(self) -> float:
        """The supervisor's clock [s]."""
        return self.clock.monotonic_ns() / 1e9

    # --- session layout ---------------------------------------------------------------
    def _layout(self) -> None:
        z = self.cfg.zenoh
        if z.connect or z.config_file is not None or z.mode not in (None, "router"):
            # A deployment with a router elsewhere: everyone uses the site's options;
            # children do not listen (they meet only through the router).
            self._bus_opts = replace(z, listen=z.listen if z.listen is not None else ())
            self.child_zenoh = replace(z, listen=())
        else:
            hub = f"tcp/127.0.0.1:{free_tcp_port()}"
            self._bus_opts = ZenohOptions(mode="router", listen=(hub, *(z.listen or ())),
                                          block_close_s=z.block_close_s)
            self.child_zenoh = ZenohOptions(mode="peer", connect=(hub,),
                                            listen=("tcp/127.0.0.1:0",),
                                            block_close_s=z.block_close_s)

    def open(self, bus: Bus | None = None) -> None:
        """Open the session (or take ``bus``), declare subscribers, publishers, token."""
        self._layout()
        if bus is None:
            from services.transport.zenoh_bus import ZenohBus

            bus = ZenohBus.open(self._bus_opts)
        self._bus = b = bus
        self._event_pub = b.publisher(keys.event(self.unit))
        self._health_pub = b.health_publisher(keys.health(self.unit, SUPERVISOR))
        self._live = Liveness(b, self.unit, self.clock)
        self._hb = b.subscribe(keys.health_all(self.unit), capacity=8192)
        # (subscription, stream, count its losses): the watched streams, and the raw stream
        # of a source this supervisor may restart (its seq continues, RawCursor)
        watch = self.opts.watch if self.opts.watch is not None \
            else self.topology.watched(self.cfg.services)
        streams = [(s, True) for s in watch]
        if "raw" not in watch and self.sources & set(self.names):
            streams.append(("raw", False))
        self._watched = [(b.subscribe(keys.stream(self.unit, s), capacity=65536), s, count)
                         for s, count in streams]
        self._token = b.declare_token(keys.health(self.unit, SUPERVISOR))
        self._tmp = tempfile.TemporaryDirectory(prefix="hrsg-up-")

    def close(self) -> None:
        for s in (self._hb, *(s for s, _, _ in self._watched)):
            if s is not None:
                with contextlib.suppress(Exception):
                    s.close()
        if self._live is not None:
            self._live.close()
        if self._token is not None:
            self._token.close()
        for p in (self._event_pub, self._health_pub):
            if p is not None:
                p.close()
        if self._bus is not None:
            self._bus.close()
        if self._tmp is not None:
            self._tmp.cleanup()

    # --- publishing -------------------------------------------------------------------
    def _t(self) -> int:
        return self.last_sample[0] if self.last_sample else 0

    def publish_event(self, kind: str, text: str, severity: Severity,
                      data: dict[str, Any]) -> None:
        if severity == "info":
            log.info("%s", text)
        else:
            log.warning("%s", text)
        ev = Event(t_ns=self._t(), source=SUPERVISOR, kind=kind, severity=severity, text=text,
                   seq=self._event_seq, data=data)
        self._event_seq += 1
        payload = encode(ev)
        if self._event_pub is not None:
            self._event_pub.put(payload)
        if self.recorder_expected and not self.recorder_up:
            self._unrecorded_events.append(payload)  # published again once it is back

    def heartbeat(self, status: str = "running") -> None:
        hb = Heartbeat(service=SUPERVISOR, status=status,
                       processed=sum(c.restarts for c in self.children.values()),
                       dropped=self.loss.missing, t_ns=self._t(), seq=self._hb_seq,
                       wall_ns=self.clock.wall_ns(), pid=os.getpid(),
                       detail={n: c.detail() for n, c in self.children.items()})
        self._hb_seq += 1
        if self._health_pub is not None:
            self._health_pub.put(encode(hb))

    # --- children ---------------------------------------------------------------------
    def _spawn(self, c: Child) -> None:
        assert self._tmp is not None
        cfg = replace(self.cfg, processes=True, zenoh=self.child_zenoh)
        if c.attempt > 0:
            cfg = restart_config(cfg, c.name, c.attempt, self.last_sample,
                                 self.raw_cursor.next_seq(), self.sources)
        spec = Path(self._tmp.name) / f"{c.name}.{c.attempt}.json"
        spec.write_bytes(to_json(cfg))
        result = Path(self._tmp.name) / f"{c.name}.{c.attempt}.result.json"
        c.result_paths.append(result)
        c.proc = self.launcher.start(c.name, spec, result)
        c.pid = c.proc.pid
        c.attempt += 1
        c.state = "running"
        c.started_s = self.now()
        c.token = False
        c.token_lost_s = None
        c.last_hb_s = None
        c.last_alive_s = None
        c.stalled_since_s = None
        c.held_reported = False
        c.heartbeats = 0
        c.killed_for = None
        log.info("started %s (pid %d, attempt %d)", c.name, c.pid, c.attempt)

    def _kill(self, c: Child, why: str) -> None:
        if c.proc is not None and c.proc.poll() is None:
            c.killed_for = why
            c.proc.kill()

    def _on_exit(self, c: Child, rc: int, stopping: bool) -> None:
        c.returncodes.append(rc)
        c.proc = None
        c.token = False
        if c.name == "recorder":
            self._recorder_token(False)  # before its token's delete arrives
        now = self.now()
        if rc == exits.OK and c.killed_for is None:
            c.state = "done"
            return
        if stopping:
            c.state = "done" if rc == exits.OK else "failed"
            return
        err = self._child_error(c)
        if not exits.restartable(rc) and c.killed_for is None:
            c.state = "failed"
            self.fatal = f"{c.name}: {err or 'bad input or configuration (exit 2)'}"
            self.publish_event("supervisor.fatal", f"supervisor: {c.name} exited with status 2 "
                               f"(bad input or configuration), not restarted: {err}",
                               "critical", {"service": c.name, "returncode": rc})
            return
        reason = c.killed_for or ("killed by signal " + str(-rc) if rc < 0 else f"exit {rc}")
        if self.source_ended and c.name not in self.sources:
            c.state = "failed"
            self.publish_event("supervisor.not_restarted",
                               f"supervisor: {c.name} failed ({reason}) after the source "
                               "ended; not restarted", "warning",
                               {"service": c.name, "reason": reason, "returncode": rc})
            return
        if now - c.started_s >= self.opts.stable_after_s:
            c.failures = 0
        c.failures += 1
        if c.failures > self.opts.max_restarts:
            c.state = "gave_up"
            self.gave_up = c.name
            self.publish_event("supervisor.giveup", f"supervisor: {c.name} failed {c.failures} "
                               f"times in a row ({reason}); giving up, stopping the run",
                               "critical", {"service": c.name, "failures": c.failures,
                                            "reason": reason, "returncode": rc})
            return
        delay = backoff_s(self.opts, c.failures)
        c.state = "backoff"
        c.restart_at_s = now + delay
        c.reasons.append(reason)
        c.restarts += 1
        self.publish_event(
            "supervisor.restart",
            f"supervisor: {c.name} {reason}; restart {c.restarts} in {delay:.1f} s"
            + (f" (error: {err})" if err else ""), "alarm",
            {"service": c.name, "reason": reason, "returncode": rc, "restart": c.restarts,
             "failures": c.failures, "backoff_s": delay, "last_t_ns": c.last_t_ns,
             "error": err})

    @staticmethod
    def _child_error(c: Child) -> str | None:
        if not c.result_paths or not c.result_paths[-1].exists():
            return None
        try:
            data = json.loads(c.result_paths[-1].read_bytes())
        except (OSError, ValueError):
            return None
        err = data.get("error")
        return None if err is None else str(err)

    # --- watching ---------------------------------------------------------------------
    def _drain(self) -> None:
        now = self.now()
        # Streams first, liveliness after: a sample routed before the recorder's token came
        # back is counted as unrecorded (never the other way round).
        for sub, stream, count in self._watched:
            is_sample = stream == "sample"
            n = 0
            while n < 50_000 and (r := sub.try_recv()) is not None:
                n += 1
                try:
                    h = _seq_head.decode(r.payload)
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    self._undecodable(r.key, str(exc))
                    continue
                if h.seq < 0:
                    continue
                if stream == "raw":
                    self.raw_cursor.raw(h.t_ns, h.seq)
                    if not count:
                        continue
                if is_sample:
                    self.last_sample = (h.t_ns, h.seq)
                    self.raw_cursor.sample(h.t_ns)
                    self._last_sample_s = now
                    if self.recorder_expected and self._recorder_seen and not self.recorder_up:
                        self.unrecorded_samples += 1
                        if self._unrecorded_since is None:
                            self._unrecorded_since = (h.t_ns, h.seq)
                loss = self.loss.observe(r.key, h.seq, h.t_ns, is_sample)
                if loss is not None:
                    self._report_loss(loss)
        live = self._live
        assert live is not None and self._hb is not None
        for name, what in live.update():
            if what not in ("alive", "gone"):
                continue
            if name == "recorder":
                self._recorder_token(what == "alive")
            c = self.children.get(name)
            if c is None or c.state != "running":
                continue
            if what == "alive":
                c.token = True
                c.token_lost_s = None
            elif c.token:
                c.token = False
                c.token_lost_s = now
        for end in live.ends[self._ends_seen:]:
            if not end.interrupted:
                self.source_ended = True
        self._ends_seen = len(live.ends)
        while (r := self._hb.try_recv()) is not None:
            try:
                hb = _hb_head.decode(r.payload)
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue
            c = self.children.get(hb.service)
            if c is not None and c.state == "running" and hb.pid == c.pid:
                c.last_alive_s = now
                if hb.status == "stalled":  # alive, its loop held in a put (Pulse)
                    c.stalled_beats += 1
                    if c.stalled_since_s is None:
                        c.stalled_since_s = now
                    continue
                c.stalled_since_s = None
                c.held_reported = False
                c.last_hb_s = now
                c.heartbeats += 1
                if hb.t_ns:
                    c.last_t_ns = hb.t_ns

    def _undecodable(self, key: str, reason: str) -> None:
        """A message on a watched stream without a readable ``t_ns``/``seq``: it cannot be
        checked for loss. Counted and reported (the first few, then every 1000th)."""
        self.undecodable += 1
        n = self.undecodable
        if worth_reporting(n, 10, 1000):
            self.publish_event("supervisor.undecodable",
                               f"supervisor: {key}: a message without a readable seq head "
                               f"({reason}); {n} so far", "warning",
                               {"key": key, "reason": reason, "undecodable": n})

    def _recorder_token(self, alive: bool) -> None:
        if alive == self.recorder_up:
            return
        self.recorder_up = alive
        if not alive:
            return
        self._recorder_seen = True
        if self._unrecorded_since is not None and self.last_sample is not None:
            n = self.unrecorded_samples
            t0, s0 = self._unrecorded_since
            self._unrecorded_since = None
            self.publish_event("supervisor.unrecorded",
                               f"supervisor: the recorder was down for {n} samples (seq {s0} "
                               f"to {self.last_sample[1]}); they are not in the recording",
                               "warning", {"samples": n, "from_seq": s0,
                                           "to_seq": self.last_sample[1], "from_t_ns": t0,
                                           "to_t_ns": self.last_sample[0]})
            self.unrecorded_samples = 0
        if self._event_pub is not None:
            for payload in self._unrecorded_events:
                self._event_pub.put(payload)
        self._unrecorded_events = []

    def _report_loss(self, loss: Loss) -> None:
        self.losses.append(loss)
        n = len(self.losses)
        if not worth_reporting(n, MAX_LOSS_EVENTS, 100):
            return
        what = (f"{loss.missing} messages lost (seq {loss.from_seq} -> {loss.to_seq})"
                if loss.kind == "gap" else
                f"publisher restarted (seq {loss.from_seq} -> {loss.to_seq}), about "
                f"{loss.missing} ticks skipped")
        self.publish_event(f"supervisor.{loss.kind}", f"supervisor: {loss.key}: {what}",
                           "warning", {"key": loss.key, "missing": loss.missing,
                                       "from_seq": loss.from_seq, "to_seq": loss.to_seq,
                                       "before_t_ns": loss.before_t_ns,
                                       "after_t_ns": loss.after_t_ns,
                                       "total_missing": self.loss.missing})

    def _check(self, c: Child, now: float) -> None:
        """Hung detection for a running child whose process is alive."""
        if c.killed_for is not None:
            return
        o = self.opts
        if c.heartbeats < 2:
            # Starting: a service sends one heartbeat, then waits at the startup barrier
            # (silent) until every service of the run is up; only its loop beats again.
            if now - c.started_s > o.startup_grace_s:
                self._kill(c, "no_start")
            return
        if now < self._hung_grace_until:
            return
        silent = None if c.last_hb_s is None else now - c.last_hb_s
        held = (c.stalled_since_s is not None and c.last_alive_s is not None
                and now - c.last_alive_s <= o.heartbeat_timeout_s)
        stopped = c.proc is not None and c.proc.stopped()
        if silent is not None and silent > o.heartbeat_timeout_s and held:
            # Its loop is held in a put (its pulse says so): a consumer is slower than the
            # stream. Backpressure, reported once, and hung only after stall_timeout_s.
            if silent <= o.stall_timeout_s and not stopped:
                if not c.held_reported:
                    c.held_reported = True
                    self.publish_event(
                        "supervisor.backpressure",
                        f"supervisor: {c.name} has been held in a put for {silent:.0f} s "
                        f"(a consumer is slower than the stream); hung after "
                        f"{o.stall_timeout_s:.0f} s", "warning",
                        {"service": c.name, "held_s": round(silent, 1),
                         "stall_timeout_s": o.stall_timeout_s})
                return
            log.info("%s held in a put for %.1f s", c.name, silent)
            self._kill(c, "hung")
        elif silent is not None and silent > o.heartbeat_timeout_s:
            # The whole pipeline waiting (no new sample) is backpressure behind a slow or
            # restarting consumer, not a hang of this one: unless the process is stopped,
            # it only counts as hung after stall_timeout_s.
            pipeline_stalled = now - self._last_sample_s > o.heartbeat_timeout_s
            if not (pipeline_stalled and silent <= o.stall_timeout_s) or stopped:
                log.info("%s silent for %.1f s (pipeline %s)", c.name, silent,
                         "stalled" if pipeline_stalled else "moving")
                self._kill(c, "hung")
            else:
                return
        elif c.token_lost_s is not None and now - c.token_lost_s > o.heartbeat_timeout_s:
            self._kill(c, "token_lost")
        else:
            return
        # A hung subscriber holds every reliable publisher back (congestion control BLOCK),
        # so the others fall silent too: give them a full timeout after this kill.
        self._hung_grace_until = now + o.heartbeat_timeout_s

    # --- the loop ---------------------------------------------------------------------
    def start(self) -> None:
        """Open the session if not yet open, and start every child."""
        if self._bus is None:
            self.open()
        self._t0 = self.now()
        for c in self.children.values():
            self._spawn(c)

    def step(self, stop: StopControl, deadline_s: float | None = None) -> bool:
        """One round: drain what arrived, reap, check, restart, forward a stop request,
        heartbeat. False once every child has ended for good."""
        now = self.now()
        self._drain()
        if (self.gave_up or self.fatal) and not stop.soft.is_set():
            stop.soft.set()
        if deadline_s is not None and now > deadline_s:
            stop.force.set()
            stop.soft.set()
        stopping = stop.soft.is_set()
        for c in self.children.values():
            if c.proc is not None:
                rc = c.proc.poll()
                if rc is not None:
                    self._on_exit(c, rc, stopping)
                elif not stopping:
                    self._check(c, now)
            if c.state == "backoff":
                if stopping:
                    c.state = "failed"
                elif now >= c.restart_at_s:
                    self._spawn(c)
        if stopping:
            if self._stop_at is None:
                self._stop_at = now
            want = 2 if stop.force.is_set() else 1
            while self._forwarded < want:
                self._forwarded += 1
                for c in self.children.values():
                    if c.proc is not None and c.proc.poll() is None:
                        c.proc.terminate()
            if now - self._stop_at > self.opts.stop_timeout_s:
                for c in self.children.values():
                    self._kill(c, "stop_timeout")
        if all(c.proc is None and c.state not in ("backoff", "pending", "running")
               for c in self.children.values()):
            return False
        if now >= self._next_hb:
            self._next_hb = now + self.cfg.heartbeat_period_s
            self.heartbeat("stopping" if stopping else "running")
        return True

    def run(self, stop: StopControl, timeout_s: float | None = None) -> SupervisorOutcome:
        """Start every child, supervise until all have ended (or a stop), return."""
        self.start()
        deadline = None if timeout_s is None else self._t0 + timeout_s
        try:
            while self.step(stop, deadline):
                self.clock.sleep(self.opts.poll_s)
        finally:
            for c in self.children.values():
                if c.proc is not None and c.proc.poll() is None:
                    self._kill(c, "supervisor_exit")
                    c.proc.wait()
            self._drain()
            with contextlib.suppress(Exception):
                self.heartbeat("stopping")
        return self.outcome(stop)

    def outcome(self, stop: StopControl) -> SupervisorOutcome:
        results: dict[str, list[dict[str, Any]]] = {}
        for n, c in self.children.items():
            res = []
            for p in c.result_paths:
                if p.exists():
                    with contextlib.suppress(OSError, ValueError):
                        res.append(json.loads(p.read_bytes()))
            results[n] = res
        children = {n: {"state": c.state, "restarts": c.restarts,
                        "returncodes": list(c.returncodes), "reasons": list(c.reasons)}
                    for n, c in self.children.items()}
        losses = [loss_dict(x) for x in self.losses]
        return SupervisorOutcome(
            children=children, results=results,
            restarts=sum(c.restarts for c in self.children.values()),
            lost_messages=self.loss.missing, losses=losses,
            interrupted=stop.soft.is_set() and not (self.gave_up or self.fatal),
            gave_up=self.gave_up, fatal=self.fatal, wall_s=self.now() - self._t0,
            undecodable=self.undecodable)


def run_supervised(cfg: RunConfig, opts: SupervisorOptions, clock: Clock,
                   stop: StopControl | None = None, quiet: bool = True, verbose: int = 0,
                   timeout_s: float | None = None) -> SupervisorOutcome:
    """Open, run, close: what ``hrsg up`` calls (SIGINT/SIGTERM handled by the caller)."""
    if not cfg.services:
        raise ConfigError("nothing to run: the site configuration has no services")
    sup = Supervisor(cfg, opts, clock, quiet=quiet, verbose=verbose)
    stop = stop or StopControl()
    try:
        sup.open()
        return sup.run(stop, timeout_s=timeout_s)
    finally:
        sup.close()


__all__ = [
    "Child",
    "Loss",
    "LossCounter",
    "RawCursor",
    "Supervisor",
    "SupervisorOptions",
    "SupervisorOutcome",
    "backoff_s",
    "loss_dict",
    "restart_config",
    "run_supervised",
    "supervisor_options",
]
