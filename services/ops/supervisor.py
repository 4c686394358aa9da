"""Supervisor behind ``hrsg up``: every service in its own process, restarted when it fails.

One ``hrsg serve NAME`` child per service (the same code as ``--processes``), each on its
own Zenoh session. The supervisor

- restarts a child that exits with a failure (any status but 0 and 2, or a signal) after
  an exponential backoff ``delay = min(backoff_max_s, backoff_initial_s * factor**(n-1))``
  where ``n`` counts failures since the child last ran ``stable_after_s`` without failing;
  after ``max_restarts`` such failures in a row it gives up and stops the run;
- watches liveliness tokens (``hrsg/<unit>/health/<name>``) and heartbeats: a child whose
  process is alive but whose heartbeat (matched by pid) has not come for
  ``heartbeat_timeout_s``, or whose token has been gone that long, is hung: SIGKILL, then
  restarted like a crash. A hung subscriber stalls every reliable publisher (congestion
  control BLOCK), and a service blocked in a put cannot beat either: its pulse thread
  (:class:`~services.runtime.service.Pulse`) then sends ``stalled`` heartbeats on a publisher that
  never blocks, and such a service counts as hung only after ``stall_timeout_s``
  (``supervisor.backpressure`` is reported once per stall); likewise, while no sample
  moves, a silent service counts as hung only when its process is stopped or after
  ``stall_timeout_s``; after one such kill the others get a full timeout to speak again;
- reports each restart, hang and give-up as an :class:`~pipeline.messages.Event` on
  ``hrsg/<unit>/event`` (``source = "supervisor"``); its own Heartbeat (restarts in
  ``processed``, ticks lost in ``dropped``, per child state in ``detail``) on
  ``hrsg/<unit>/health/supervisor``;
- counts loss on the watched streams from their ``seq``: a jump (``seq > last + 1``) is a
  gap (``supervisor.gap``, ``missing = seq - last - 1``); a publisher that restarted
  (``seq <= last``) resumes at a later ``t_ns``: ``supervisor.resumed`` with the ticks it
  skipped, estimated from the sample period;
- forwards SIGINT/SIGTERM once as SIGTERM (twice: forced), waits ``stop_timeout_s``, then
  SIGKILLs what is left: the replay ends with ``interrupted``, the services finish, the
  recorder closes a complete file.

A restarted source resumes after the last sample the supervisor saw: the replay with
``start`` just after that tick and its ``seq`` continued (``ReplayOptions.first_seq``, and
``first_raw_seq`` for the raw stream: one past the last raw row at or before that tick, see
:class:`RawCursor`), the live tail likewise (``services_cfg["_resume"]``). A restarted
recorder writes a new file ``OUT.rN.mcap`` (the killed one keeps what it had flushed).
Once the source has announced its end, a failed service is not restarted (it could never
see the end again); the recorder then counts it as lost.

Pure parts (backoff, loss accounting) are plain functions and classes, tested without
processes; :class:`Supervisor` is the shell.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import tempfile
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import msgspec

from pipeline.errors import ConfigError
from pipeline.messages import Event, Heartbeat, Severity, encode
from services.runtime.config import RunConfig, to_json
from services.runtime.service import (
    REPLAY_END_KIND,
    StopControl,
    child_command,
    decode_event_head,
    worth_reporting,
)
from services.transport import keys
from services.transport.bus import Bus, Publisher, Subscription, Token
from services.transport.clock import Clock
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port

log = logging.getLogger(__name__)

SUPERVISOR = "supervisor"  # Event.source, health key chunk
RESUME_KEY = "_resume"  # services_cfg entry handed to a restarted source
EXIT_FATAL = 2  # a child that exits 2 had bad input or configuration: never restarted
MAX_LOSS_EVENTS = 50  # gap/resumed events published in full, then every 100th
WATCH_DEFAULT = ("sample", "estimate", "leak", "gains", "command")


@dataclass(frozen=True)
class SupervisorOptions:
    """``[services.supervisor]`` of the site TOML (and ``hrsg up`` flags)."""

    only: tuple[str, ...] = ()  # services this supervisor runs; () = every service of the site
    backoff_initial_s: float = 0.5  # delay before the first restart [s]
    backoff_factor: float = 2.0  # each further consecutive failure multiplies it
    backoff_max_s: float = 30.0  # longest delay between restarts [s]
    stable_after_s: float = 30.0  # a child up this long has its failure count reset [s]
    max_restarts: int = 10  # consecutive failures before giving up (the run stops)
    heartbeat_timeout_s: float = 10.0  # alive but silent this long: hung, SIGKILL [s]
    stall_timeout_s: float = 120.0  # ... but while no sample moves (backpressure), this long
    startup_grace_s: float = 60.0  # a (re)started child has this long to get past the startup
    #                                barrier (its second heartbeat) [s]
    stop_timeout_s: float = 30.0  # after SIGTERM, wait this long before SIGKILL [s]
    watch: tuple[str, ...] = WATCH_DEFAULT  # streams whose seq gaps are counted
    poll_s: float = 0.02  # main loop period [s]

    def __post_init__(self) -> None:
        if self.backoff_initial_s < 0 or self.backoff_max_s < self.backoff_initial_s:
            raise ConfigError("[services.supervisor]: need 0 <= backoff_initial_s <= "
                              "backoff_max_s")
        if self.backoff_factor < 1:
            raise ConfigError("[services.supervisor]: backoff_factor must be >= 1")
        if self.max_restarts < 0 or self.heartbeat_timeout_s <= 0:
            raise ConfigError("[services.supervisor]: max_restarts >= 0 and "
                              "heartbeat_timeout_s > 0 required")


def supervisor_options(cfg: RunConfig, only: Sequence[str] = ()) -> SupervisorOptions:
    """Options from ``cfg.services_cfg["supervisor"]``; ``only`` (command line) wins."""
    table = dict(cfg.services_cfg.get(SUPERVISOR, {}))
    for k in ("only", "watch"):
        if k in table:
            table[k] = tuple(str(x) for x in table[k])
    if only:
        table["only"] = tuple(only)
    try:
        opts = msgspec.convert(table, type=SupervisorOptions, strict=False)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"[services.supervisor]: {exc}") from None
    unknown = [n for n in opts.only if n not in cfg.services]
    if unknown:
        raise ConfigError(f"--only: {', '.join(unknown)} not part of this configuration (it "
                          f"runs: {', '.join(cfg.services) or 'nothing'})")
    return opts


def _stopped(pid: int) -> bool:
    """True when the process is stopped (SIGSTOP, a debugger): certainly not working."""
    try:
        import psutil

        return bool(psutil.Process(pid).status() == psutil.STATUS_STOPPED)
    except Exception:  # gone, or psutil unavailable: not known to be stopped
        return False


def backoff_s(opts: SupervisorOptions, failures: int) -> float:
    """Delay before restart number ``failures`` (1 = first) of a run of failures [s]:
    ``min(backoff_max_s, backoff_initial_s * backoff_factor ** (failures - 1))``."""
    if failures <= 0:
        return 0.0
    return float(min(opts.backoff_max_s,
                     opts.backoff_initial_s * opts.backoff_factor ** (failures - 1)))


# ---------------------------------------------------------------------------------------
# Loss accounting on watched streams (pure)


@dataclass(frozen=True)
class Loss:
    """Messages a stream lost, seen from one subscriber."""

    key: str
    kind: str  # "gap": seq jumped; "resumed": the publisher restarted at a later t_ns
    missing: int  # messages (ticks) lost; for "resumed" estimated from the sample period
    from_seq: int  # last seq seen before
    to_seq: int  # first seq seen after
    before_t_ns: int  # t_ns of the message before the loss
    after_t_ns: int  # t_ns of the message after it


@dataclass
class _StreamState:
    seq: int
    t_ns: int


class LossCounter:
    """Per-key ``seq`` continuity: :meth:`observe` returns a :class:`Loss` or None.

    ``period_ns`` (the sample period, learned from the ``sample`` stream as the smallest
    positive ``t_ns`` step) turns a publisher restart into ticks skipped:
    ``missing = round((t_after - t_before) / period) - 1``, at least 0.
    """

    def __init__(self) -> None:
        self.streams: dict[str, _StreamState] = {}
        self.period_ns: int | None = None
        self.messages = 0
        self.missing = 0  # total messages lost over every key
        self.losses = 0  # number of Loss records

    def observe(self, key: str, seq: int, t_ns: int, is_sample: bool = False) -> Loss | None:
        self.messages += 1
        st = self.streams.get(key)
        if st is None:
            self.streams[key] = _StreamState(seq, t_ns)
            return None
        if is_sample and t_ns > st.t_ns:
            dt = t_ns - st.t_ns
            if seq == st.seq + 1 and (self.period_ns is None or dt < self.period_ns):
                self.period_ns = dt
        loss: Loss | None = None
        if seq > st.seq + 1:
            loss = Loss(key, "gap", seq - st.seq - 1, st.seq, seq, st.t_ns, t_ns)
        elif seq <= st.seq and t_ns > st.t_ns:
            skipped = 0
            if self.period_ns:
                skipped = max(0, round((t_ns - st.t_ns) / self.period_ns) - 1)
            loss = Loss(key, "resumed", skipped, st.seq, seq, st.t_ns, t_ns)
        st.seq = seq
        st.t_ns = max(st.t_ns, t_ns)
        if loss is not None:
            self.losses += 1
            self.missing += loss.missing
        return loss


class RawCursor:
    """Where a restarted source's raw stream continues: :meth:`next_seq` is one past the
    last raw row at or before the last sample seen.

    The raw rows of tick k carry ``t_ns`` in ``(t_{k-1}, t_k]`` and are published before
    sample k (docs/internals.md, replay internals); rows of a tick whose sample was not
    seen may have come already (they are re-sent by the restarted source, with the same
    ``seq``). Arrival order between the two streams does not matter: a raw row later than
    the last sample waits (``ahead``, bounded) until a sample at or after it is seen.
    """

    def __init__(self, max_ahead: int = 65536) -> None:
        self.last_seq = -1  # seq of the last raw row at or before the last sample seen
        self.sample_t_ns: int | None = None  # t_ns of the last sample seen
        self._ahead: deque[tuple[int, int]] = deque(maxlen=max_ahead)  # (t_ns, seq)

    def raw(self, t_ns: int, seq: int) -> None:
        if self.sample_t_ns is not None and t_ns <= self.sample_t_ns:
            self.last_seq = max(self.last_seq, seq)
        else:
            self._ahead.append((t_ns, seq))

    def sample(self, t_ns: int) -> None:
        self.sample_t_ns = t_ns if self.sample_t_ns is None else max(self.sample_t_ns, t_ns)
        ahead = self._ahead
        while ahead and ahead[0][0] <= self.sample_t_ns:
            self.last_seq = max(self.last_seq, ahead.popleft()[1])

    def next_seq(self) -> int:
        return self.last_seq + 1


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


# ---------------------------------------------------------------------------------------
# Restart plans: what a restarted child is told


def iso_after(t_ns: int) -> str:
    """ISO-8601 UTC time 1 us after ``t_ns`` (a replay ``start`` just after that tick)."""
    us = t_ns // 1000 + 1
    dt = datetime.fromtimestamp(us // 1_000_000, tz=UTC).replace(microsecond=us % 1_000_000)
    return dt.isoformat()


def restart_config(cfg: RunConfig, name: str, attempt: int, last_sample: tuple[int, int] | None,
                   next_raw_seq: int = 0) -> RunConfig:
    """The run configuration of restart number ``attempt`` of service ``name``.

    - replay: starts just after the last sample seen ``(t_ns, seq)``, ``seq`` continued
      (``ReplayOptions.first_seq = seq + 1``, ``first_raw_seq = next_raw_seq``);
    - tail: ``services_cfg["_resume"]`` holds the same; the tail skips ticks up to it;
    - recorder: a new file ``OUT.rN.mcap`` beside ``OUT.mcap``;
    - every other service: unchanged (it picks up the streams where they are).
    """
    sc = {k: dict(v) for k, v in cfg.services_cfg.items()}
    if name in ("replay", "tail") and last_sample is not None:
        t_ns, seq = last_sample
        sc[RESUME_KEY] = {"service": name, "after_t_ns": t_ns, "next_seq": seq + 1,
                          "next_raw_seq": next_raw_seq}
        if name == "replay" and cfg.replay is not None:
            cfg = replace(cfg, replay=replace(cfg.replay, start=iso_after(t_ns), paused=False,
                                              first_seq=seq + 1, first_raw_seq=next_raw_seq))
    if name == "recorder" and cfg.record is not None:
        out = Path(cfg.record.out)
        new = out.with_name(f"{out.stem}.r{attempt}{out.suffix or '.mcap'}")
        cfg = replace(cfg, record=replace(cfg.record, out=str(new)))
    return replace(cfg, services_cfg=sc)


def resumed_replay(cfg: RunConfig, bus: Bus, clock: Clock) -> Any:
    """Registry factory of a restarted replay (run specs written before
    ``ReplayOptions.first_seq`` existed name it): the replay with ``first_seq`` and
    ``first_raw_seq`` taken from ``services_cfg["_resume"]`` where the options leave them 0.
    :func:`restart_config` now sets the options themselves and registers no factory."""
    from services.stages.replay import ReplayService

    resume = cfg.services_cfg.get(RESUME_KEY, {})
    rp = cfg.replay
    if rp is not None and resume:
        rp = replace(rp, first_seq=rp.first_seq or int(resume.get("next_seq", 0)),
                     first_raw_seq=rp.first_raw_seq or int(resume.get("next_raw_seq", 0)))
        cfg = replace(cfg, replay=rp)
    return ReplayService(cfg, bus, clock)


def supervised_recorder(cfg: RunConfig, bus: Bus, clock: Clock) -> Any:
    """Registry factory of the recorder under the supervisor: a service whose token comes
    back (restarted) is no longer counted as lost, so the recording goes on until it ends.

    The plain recorder keeps a vanished service as lost for good (right for a one-shot
    run, where nothing comes back), and would finish once every service had vanished once.
    """
    from services.stages.recorder import RecorderService

    class SupervisedRecorder(RecorderService):
        def _watch_liveliness(self) -> None:
            super()._watch_liveliness()
            self.lost_services -= self._alive

    return SupervisedRecorder(cfg, bus, clock)


# ---------------------------------------------------------------------------------------
# The shell


@dataclass
class Child:
    """One supervised service and its process."""

    name: str
    state: str = "pending"  # pending | running | backoff | done | failed | gave_up
    proc: subprocess.Popen[bytes] | None = None
    pid: int = 0
    attempt: int = 0  # processes started so far
    restarts: int = 0  # processes started after the first
    failures: int = 0  # consecutive failures (reset after stable_after_s up)
    started_mono: float = 0.0
    restart_at: float = 0.0
    token: bool = False
    token_lost_mono: float | None = None
    last_hb_mono: float | None = None  # last heartbeat from its loop (progress)
    last_alive_mono: float | None = None  # last heartbeat of any kind (stalled ones too)
    stalled_since_mono: float | None = None  # first stalled heartbeat since its last loop one
    stalled_beats: int = 0  # stalled heartbeats (held in a put by backpressure)
    held_reported: bool = False  # supervisor.backpressure published for this stall
    heartbeats: int = 0  # of this process; the 2nd comes from its loop (past the barrier)
    last_t_ns: int = 0  # plant time of its last heartbeat
    returncodes: list[int] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)  # why each restart
    result_paths: list[Path] = field(default_factory=list)
    stop_sent: int = 0
    killed_for: str | None = None  # "hung" | "token_lost" | "no_start" when we SIGKILLed it

    def detail(self) -> dict[str, Any]:
        return {"state": self.state, "pid": self.pid, "restarts": self.restarts,
                "failures": self.failures, "stalled": self.stalled_since_mono is not None,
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

    ``bus_opener`` and ``command`` are injected by tests; by default the supervisor opens
    a router session on a free loopback port (plus the site's ``listen``) when the site
    connects nowhere, and children are peers connected to it; when the site's Zenoh
    options connect to a router (or name a config file), supervisor and children all use
    those options (children without listen endpoints: they meet only through the router).
    """

    def __init__(self, cfg: RunConfig, opts: SupervisorOptions, clock: Clock,
                 command: Callable[[str, Path, Path], list[str]] | None = None,
                 quiet: bool = True, verbose: int = 0) -> None:
        self.cfg = cfg
        self.opts = opts
        self.clock = clock
        self.unit = cfg.unit
        self.names = tuple(n for n in cfg.services if not opts.only or n in opts.only)
        self.children = {n: Child(n) for n in self.names}
        self.loss = LossCounter()
        self.undecodable = 0  # watched-stream messages without a readable seq head
        self.losses: list[Loss] = []
        self._command = command or (lambda name, spec, result: child_command(
            name, spec, result, quiet, verbose))
        self.source_ended = False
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
        self._subs: list[Subscription] = []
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
        self._hung_grace_until = 0.0  # no hang detection before this (monotonic s)
        self._last_sample_mono = 0.0  # when the last sample was seen (monotonic s)
        self._unrecorded_since: tuple[int, int] | None = None  # (t_ns, seq) of the first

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
        self._bus = bus if bus is not None else ZenohBus.open(self._bus_opts)
        b = self._bus
        self._event_pub = b.publisher(keys.event(self.unit))
        self._health_pub = b.health_publisher(keys.health(self.unit, SUPERVISOR))
        self._live = b.subscribe_liveliness(keys.health_all(self.unit))
        self._hb = b.subscribe(keys.health_all(self.unit), capacity=8192)
        self._ev = b.subscribe(keys.event(self.unit), capacity=65536)
        # (subscription, stream, count its losses): the watched streams, and the raw stream
        # of a source this supervisor may restart (its seq continues, RawCursor)
        self._watched: list[tuple[Subscription, str, bool]] = []
        streams = [(s, True) for s in self.opts.watch]
        if "raw" not in self.opts.watch and ("replay" in self.names or "tail" in self.names):
            streams.append(("raw", False))
        for stream, count in streams:
            key = f"{keys.prefix(self.unit)}/{keys.check_service(stream)}"
            self._watched.append((b.subscribe(key, capacity=65536), stream, count))
        self._subs = [self._live, self._hb, self._ev, *(s for s, _, _ in self._watched)]
        self._token = b.declare_token(keys.health(self.unit, SUPERVISOR))
        self._tmp = tempfile.TemporaryDirectory(prefix="hrsg-up-")

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.close()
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
        if c.name == "recorder" and "recorder" not in cfg.services_cfg.get("extra", {}):
            sc = dict(cfg.services_cfg)
            sc["extra"] = {**sc.get("extra", {}),
                           "recorder": "services.ops.supervisor:supervised_recorder"}
            cfg = replace(cfg, services_cfg=sc)
        if c.attempt > 0:
            cfg = restart_config(cfg, c.name, c.attempt, self.last_sample,
                                 self.raw_cursor.next_seq())
        spec = Path(self._tmp.name) / f"{c.name}.{c.attempt}.json"
        spec.write_bytes(to_json(cfg))
        result = Path(self._tmp.name) / f"{c.name}.{c.attempt}.result.json"
        c.result_paths.append(result)
        c.proc = subprocess.Popen(self._command(c.name, spec, result), start_new_session=True)
        c.pid = c.proc.pid
        c.attempt += 1
        c.state = "running"
        c.started_mono = time.monotonic()
        c.token = False
        c.token_lost_mono = None
        c.last_hb_mono = None
        c.last_alive_mono = None
        c.stalled_since_mono = None
        c.held_reported = False
        c.heartbeats = 0
        c.killed_for = None
        c.stop_sent = 0
        log.info("started %s (pid %d, attempt %d)", c.name, c.pid, c.attempt)

    def _kill(self, c: Child, why: str) -> None:
        if c.proc is not None and c.proc.poll() is None:
            c.killed_for = why
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.proc.pid, signal.SIGKILL)

    def _on_exit(self, c: Child, rc: int, stopping: bool) -> None:
        c.returncodes.append(rc)
        c.proc = None
        c.token = False
        if c.name == "recorder":
            self._recorder_token(False)  # before its token's delete arrives
        now = time.monotonic()
        if rc == 0 and c.killed_for is None:
            c.state = "done"
            return
        if stopping:
            c.state = "done" if rc == 0 else "failed"
            return
        err = self._child_error(c)
        if rc == EXIT_FATAL:
            c.state = "failed"
            self.fatal = f"{c.name}: {err or 'bad input or configuration (exit 2)'}"
            self.publish_event("supervisor.fatal", f"supervisor: {c.name} exited with status 2 "
                               f"(bad input or configuration), not restarted: {err}",
                               "critical", {"service": c.name, "returncode": rc})
            return
        reason = c.killed_for or ("killed by signal " + str(-rc) if rc < 0 else f"exit {rc}")
        if self.source_ended and c.name not in ("replay", "tail"):
            c.state = "failed"
            self.publish_event("supervisor.not_restarted",
                               f"supervisor: {c.name} failed ({reason}) after the source "
                               "ended; not restarted", "warning",
                               {"service": c.name, "reason": reason, "returncode": rc})
            return
        if now - c.started_mono >= self.opts.stable_after_s:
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
        c.restart_at = now + delay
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
        now = time.monotonic()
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
                    self._last_sample_mono = now
                    if self.recorder_expected and self._recorder_seen and not self.recorder_up:
                        self.unrecorded_samples += 1
                        if self._unrecorded_since is None:
                            self._unrecorded_since = (h.t_ns, h.seq)
                loss = self.loss.observe(r.key, h.seq, h.t_ns, is_sample)
                if loss is not None:
                    self._report_loss(loss)
        while (r := self._live.try_recv()) is not None:
            name = keys.service_of_health(r.key)
            if name == "recorder":
                self._recorder_token(r.kind == "put")
            c = self.children.get(name or "")
            if c is None or c.state != "running":
                continue
            if r.kind == "put":
                c.token = True
                c.token_lost_mono = None
            elif c.token:
                c.token = False
                c.token_lost_mono = now
        while (r := self._hb.try_recv()) is not None:
            try:
                hb = _hb_head.decode(r.payload)
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue
            c = self.children.get(hb.service)
            if c is not None and c.state == "running" and hb.pid == c.pid:
                c.last_alive_mono = now
                if hb.status == "stalled":  # alive, its loop held in a put (Pulse)
                    c.stalled_beats += 1
                    if c.stalled_since_mono is None:
                        c.stalled_since_mono = now
                    continue
                c.stalled_since_mono = None
                c.held_reported = False
                c.last_hb_mono = now
                c.heartbeats += 1
                if hb.t_ns:
                    c.last_t_ns = hb.t_ns
        while (r := self._ev.try_recv()) is not None:
            head = decode_event_head(r.payload)
            if head is not None and head.kind == REPLAY_END_KIND \
                    and not head.data.get("interrupted"):
                self.source_ended = True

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
            if now - c.started_mono > o.startup_grace_s:
                self._kill(c, "no_start")
            return
        if now < self._hung_grace_until:
            return
        silent = None if c.last_hb_mono is None else now - c.last_hb_mono
        held = (c.stalled_since_mono is not None and c.last_alive_mono is not None
                and now - c.last_alive_mono <= o.heartbeat_timeout_s)
        if silent is not None and silent > o.heartbeat_timeout_s and held:
            # Its loop is held in a put (its pulse says so): a consumer is slower than the
            # stream. Backpressure, reported once, and hung only after stall_timeout_s.
            if silent <= o.stall_timeout_s and not _stopped(c.pid):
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
            stalled = now - self._last_sample_mono > o.heartbeat_timeout_s
            if not (stalled and silent <= o.stall_timeout_s) or _stopped(c.pid):
                log.info("%s silent for %.1f s (pipeline %s)", c.name, silent,
                         "stalled" if stalled else "moving")
                self._kill(c, "hung")
            else:
                return
        elif c.token_lost_mono is not None and now - c.token_lost_mono > o.heartbeat_timeout_s:
            self._kill(c, "token_lost")
        else:
            return
        # A hung subscriber holds every reliable publisher back (congestion control BLOCK),
        # so the others fall silent too: give them a full timeout after this kill.
        self._hung_grace_until = now + o.heartbeat_timeout_s

    # --- the loop ---------------------------------------------------------------------
    def run(self, stop: StopControl, timeout_s: float | None = None) -> SupervisorOutcome:
        """Start every child, supervise until all have ended (or a stop), return."""
        t0 = time.monotonic()
        if self._bus is None:
            self.open()
        for c in self.children.values():
            self._spawn(c)
        next_hb = 0.0
        forwarded = 0
        stop_at: float | None = None
        deadline = None if timeout_s is None else t0 + timeout_s
        try:
            while True:
                now = time.monotonic()
                self._drain()
                if (self.gave_up or self.fatal) and not stop.soft.is_set():
                    stop.soft.set()
                if deadline is not None and now > deadline:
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
                        elif now >= c.restart_at:
                            self._spawn(c)
                if stopping:
                    if stop_at is None:
                        stop_at = now
                    want = 2 if stop.force.is_set() else 1
                    while forwarded < want:
                        forwarded += 1
                        for c in self.children.values():
                            if c.proc is not None and c.proc.poll() is None:
                                with contextlib.suppress(ProcessLookupError):
                                    c.proc.send_signal(signal.SIGTERM)
                    if now - stop_at > self.opts.stop_timeout_s:
                        for c in self.children.values():
                            self._kill(c, "stop_timeout")
                if all(c.proc is None and c.state not in ("backoff", "pending", "running")
                       for c in self.children.values()):
                    break
                if now >= next_hb:
                    next_hb = now + self.cfg.heartbeat_period_s
                    self.heartbeat("stopping" if stopping else "running")
                self.clock.sleep(self.opts.poll_s)
        finally:
            for c in self.children.values():
                if c.proc is not None and c.proc.poll() is None:
                    self._kill(c, "supervisor_exit")
                    c.proc.wait()
            self._drain()
            with contextlib.suppress(Exception):
                self.heartbeat("stopping")
        return self._outcome(stop, time.monotonic() - t0)

    def _outcome(self, stop: StopControl, wall_s: float) -> SupervisorOutcome:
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
            gave_up=self.gave_up, fatal=self.fatal, wall_s=wall_s,
            undecodable=self.undecodable)


def loss_dict(loss: Loss) -> dict[str, Any]:
    """A :class:`Loss` as a JSON-able dict."""
    return {"key": loss.key, "kind": loss.kind, "missing": loss.missing,
            "from_seq": loss.from_seq, "to_seq": loss.to_seq,
            "before_t_ns": loss.before_t_ns, "after_t_ns": loss.after_t_ns}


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
    "iso_after",
    "loss_dict",
    "restart_config",
    "resumed_replay",
    "run_supervised",
    "supervised_recorder",
    "supervisor_options",
]

