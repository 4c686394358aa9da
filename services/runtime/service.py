"""Service base class, startup barrier, and the two runners (threads, processes).

A service (docs/internals.md, "Bus and services") is built as ``build(cfg, bus, clock)``,
then driven by a runner:

    svc.start()                 # declare subscribers and publishers, then the liveliness token
    startup_barrier(...)        # wait until every service of the run has its token up
    while svc.poll(timeout_s):  # handle what has arrived; False when finished
        svc.maybe_heartbeat()
    svc.stop()                  # flush, undeclare

End of a finite replay: the replay publishes ``Event(kind="replay.end", data={"last_seq",
"last_t_ns"})``; each service, once it has processed that tick, calls :meth:`Service.finish`
(``Event(kind="service.end")``); the recorder finishes when every other service of the run
has ended (or its token has gone: it crashed). A stop request (Ctrl-C, SIGTERM) makes the
replay end early with ``interrupted=true``; the same protocol then closes the run, so the
MCAP is complete. A second request forces every service to stop at once.

Runners: :func:`run_in_threads` (one thread per service, one shared session: the default of
``hrsg replay``, and what ``hrsg serve NAME`` runs with a single service) and
:func:`run_in_processes` (``--processes``: one ``hrsg serve NAME`` child per service, each
with its own Zenoh peer session connected to a router session held by the parent).
"""

from __future__ import annotations

import abc
import contextlib
import json
import logging
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any

import msgspec

from pipeline.errors import HrsgError
from pipeline.messages import Event, Heartbeat, Severity, encode
from services.runtime.config import RunConfig, to_json
from services.transport import keys
from services.transport.bus import Bus, Publisher, Subscription, Token
from services.transport.clock import Clock
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port

log = logging.getLogger(__name__)

END_KIND = "service.end"  # Event.kind a service publishes once it has processed the last tick
REPLAY_END_KIND = "replay.end"  # Event.kind the replay publishes after its last tick
REJECTED_KIND = "message.rejected"
REJECT_EVENTS_IN_FULL = 10  # first rejections reported one by one, then every 1000th


def worth_reporting(n: int, in_full: int, every: int) -> bool:
    """Rate limit for the n-th (from 1) occurrence of a repeated condition: the first
    ``in_full`` are reported one by one, then every ``every``-th, so a flood of bad input
    cannot flood the event stream (every occurrence is still counted by the caller)."""
    return n <= in_full or n % every == 0


class StartupError(HrsgError):
    """Services of a run did not come up (startup barrier timed out)."""


class _EventHead(msgspec.Struct, forbid_unknown_fields=False):
    kind: str = ""
    source: str = ""
    t_ns: int = 0
    data: dict[str, Any] = msgspec.field(default_factory=dict)


_event_head = msgspec.json.Decoder(_EventHead)


def decode_event_head(payload: bytes) -> _EventHead | None:
    """Kind, source, t_ns and data of an Event payload; None if it is not one."""
    try:
        return _event_head.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None


class _Outbox:
    """Publishes from a helper thread, for a service that also consumes what it publishes.

    The recorder subscribes to ``hrsg/**``, so its own events come back to its own queue:
    publishing them from its own thread while that queue is full would block it forever.
    (Heartbeats go on a publisher that never blocks.)
    """

    def __init__(self) -> None:
        self._q: queue.Queue[tuple[Publisher, bytes] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="outbox", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            pub, payload = item
            try:
                pub.put(payload)
            except Exception:  # the session may be closing; health data only
                log.debug("outbox put failed", exc_info=True)

    def put(self, pub: Publisher, payload: bytes) -> None:
        self._q.put((pub, payload))

    def close(self, timeout_s: float = 2.0) -> None:
        self._q.put(None)
        self._thread.join(timeout_s)


class Service(abc.ABC):
    """Base of every service: lifecycle, counters, heartbeat, events, end of stream.

    Subclasses set ``name``, implement :meth:`setup` (declare subscribers and publishers)
    and :meth:`poll` (abstract: a service without it fails when built, not mid-run), and
    may implement :meth:`teardown` and :meth:`result`.
    """

    name: str = "service"
    consumes_own_output = False  # True: publish health/events from a helper thread

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        self.cfg = cfg
        self.bus = bus
        self.clock = clock
        self.unit = cfg.unit
        self.processed = 0  # messages (or ticks) processed since start
        self.dropped = 0  # messages lost or rejected
        self.status = "starting"  # starting | running | stalled | stopping | error
        self.last_t_ns = 0  # event time of the last processed tick [UTC ns]
        self.replay_end: tuple[int, int] | None = None  # (last_seq, last_t_ns) once announced
        self.ended = False  # service.end published
        self._stop = threading.Event()
        self._force = threading.Event()
        self._event_seq = 0
        self._hb_seq = 0
        self._next_hb_ns = 0
        self._hb_period_ns = max(1, round(cfg.heartbeat_period_s * 1e9))
        self._event_pub: Publisher | None = None
        self._health_pub: Publisher | None = None  # never blocks (Bus.health_publisher)
        self._hb_lock = threading.Lock()  # seq: the loop's heartbeats and the pulse's
        self._token: Token | None = None
        self._outbox: _Outbox | None = None
        self._stopped = False
        self.cpu_s = 0.0  # CPU time of the service's thread, set by the runner [s]

    # --- lifecycle ------------------------------------------------------------------
    def start(self) -> None:
        """Declare publishers and subscribers (:meth:`setup`), then the liveliness token."""
        self._event_pub = self.bus.publisher(keys.event(self.unit))
        # Heartbeats never wait: a heartbeat held behind a full queue would make a working
        # service look hung to a supervisor; one dropped for a full subscriber is only a
        # gap in the health data. A service that consumes its own output (the recorder)
        # does not send them to its own session: it would wait on its own full queue.
        self._health_pub = self.bus.health_publisher(keys.health(self.unit, self.name),
                                                     local=not self.consumes_own_output)
        if self.consumes_own_output:
            self._outbox = _Outbox()
        self.setup()
        self._token = self.bus.declare_token(keys.health(self.unit, self.name))
        self.status = "running"
        self.heartbeat()

    def setup(self) -> None:  # noqa: B027 (an optional hook: by default nothing to declare)
        """Declare subscribers, publishers, queryables (subclasses)."""

    @abc.abstractmethod
    def poll(self, timeout_s: float) -> bool:
        """Handle what has arrived, waiting at most ``timeout_s``; False when finished."""

    shares_thread = False  # True: run_in_threads drives it with the others that share one

    def upstream(self) -> set[str]:
        """Services whose output this one waits for (the shared thread's order)."""
        return set()

    def pump_once(self) -> tuple[bool, bool]:
        """Handle what has arrived without waiting: (still running, had work). Services
        that share a thread (``shares_thread``) say whether they had work; here, not
        knowing, the answer is yes, so a runner never waits on our account."""
        return self.poll(0.0), True

    def teardown(self) -> None:  # noqa: B027 (an optional hook: by default nothing to close)
        """Flush and close what :meth:`setup` opened (subclasses)."""

    def stop(self) -> None:
        """Tear down, send a last heartbeat, undeclare. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        if self.status != "error":
            self.status = "stopping"
        try:
            self.teardown()
        finally:
            with contextlib.suppress(Exception):
                self.heartbeat()
            if self._outbox is not None:
                self._outbox.close()
            if self._token is not None:
                self._token.close()
            for pub in (self._event_pub, self._health_pub):
                if pub is not None:
                    pub.close()

    def request_stop(self, force: bool = False) -> None:
        """Ask the service to finish (thread-safe). ``force``: stop now, no draining."""
        self._stop.set()
        if force:
            self._force.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    @property
    def force_requested(self) -> bool:
        return self._force.is_set()

    def result(self) -> dict[str, Any]:
        """What the service reports to the runner at the end (JSON-able)."""
        return {"name": self.name, "status": self.status, "processed": self.processed,
                "dropped": self.dropped, "last_t_ns": self.last_t_ns, "cpu_s": self.cpu_s}

    # --- publishing helpers -----------------------------------------------------------
    def _put(self, pub: Publisher | None, payload: bytes) -> None:
        if pub is None:
            return
        if self._outbox is not None:
            self._outbox.put(pub, payload)
        else:
            pub.put(payload)

    def publish_event(
        self, kind: str, text: str, t_ns: int, severity: Severity = "info",
        data: dict[str, Any] | None = None,
    ) -> None:
        """Publish an Event from this service (``seq`` counts this service's events)."""
        ev = Event(t_ns=t_ns, source=self.name, kind=kind, severity=severity, text=text,
                   seq=self._event_seq, data=data or {})
        self._event_seq += 1
        self._put(self._event_pub, encode(ev))

    def reject(self, key: str, reason: str, t_ns: int = 0) -> None:
        """A bad message: count it in ``dropped``, report it as an Event, skip it.

        The first few are reported one by one, then one summary event per 1000, so a
        stream of garbage cannot flood the event stream.
        """
        self.dropped += 1
        n = self.dropped
        if worth_reporting(n, REJECT_EVENTS_IN_FULL, 1000):
            self.publish_event(
                REJECTED_KIND, f"{self.name}: rejected message on {key}: {reason}"
                + ("" if n <= REJECT_EVENTS_IN_FULL else f" ({n} rejected so far)"),
                t_ns, "warning", {"key": key, "reason": reason, "rejected": n},
            )

    def _beat(self, status: str, detail: dict[str, Any] | None = None) -> None:
        if self._health_pub is None:
            return
        with self._hb_lock:
            seq = self._hb_seq
            self._hb_seq += 1
        hb = Heartbeat(service=self.name, status=status, processed=self.processed,
                       dropped=self.dropped, t_ns=self.last_t_ns, seq=seq,
                       wall_ns=self.clock.wall_ns(), pid=os.getpid(), detail=detail or {})
        self._health_pub.put(encode(hb))

    def heartbeat(self) -> None:
        self._next_hb_ns = self.clock.monotonic_ns() + self._hb_period_ns
        self._beat(self.status)

    def heartbeat_overdue(self) -> bool:
        """The loop has missed its heartbeat by a full period (it is busy or held)."""
        return self.clock.monotonic_ns() >= self._next_hb_ns + self._hb_period_ns

    def stalled_heartbeat(self, blocked_s: float) -> None:
        """Heartbeat from another thread (:class:`Pulse`) while the service's loop is held
        in a put by backpressure: status ``stalled``, ``detail.blocked_put_s``, so a
        supervisor can tell a service waiting for a slow consumer from a hung one."""
        with contextlib.suppress(Exception):  # the session may be closing; health only
            self._beat("stalled", {"blocked_put_s": round(blocked_s, 3)})

    def maybe_heartbeat(self) -> None:
        if self.clock.monotonic_ns() >= self._next_hb_ns:
            self.heartbeat()

    # --- end of stream ------------------------------------------------------------------
    def note_event(self, payload: bytes) -> _EventHead | None:
        """Look at an Event payload; remembers ``replay.end``. Returns the decoded head."""
        head = decode_event_head(payload)
        if head is not None and head.kind == REPLAY_END_KIND:
            self.replay_end = (int(head.data.get("last_seq", -1)),
                               int(head.data.get("last_t_ns", head.t_ns)))
        return head

    def done_with(self, seq: int) -> bool:
        """True when tick ``seq`` is the last one the replay announced."""
        return self.replay_end is not None and seq >= self.replay_end[0]

    def finish(self, t_ns: int | None = None, data: dict[str, Any] | None = None) -> None:
        """Publish ``service.end`` once."""
        if self.ended:
            return
        self.ended = True
        t = self.last_t_ns if t_ns is None else t_ns
        self.publish_event(END_KIND, f"{self.name} finished", t, "info",
                           {"processed": self.processed, "dropped": self.dropped,
                            **(data or {})})


# ---------------------------------------------------------------------------------------
# Startup barrier


def startup_barrier(bus: Bus, unit: str, names: Sequence[str], timeout_s: float,
                    abort: threading.Event | None = None) -> None:
    """Wait until the liveliness token of every named service is visible on ``bus``.

    Tokens are declared after a service's subscribers, so once this session sees a token,
    that service's subscribers are reachable from here: nothing published afterwards is
    lost. Raises :class:`StartupError` on timeout; returns early when ``abort`` is set (a
    stop request during start-up: the services then end at once, cleanly).
    """
    want = set(names)
    if not want:
        return
    sub: Subscription = bus.subscribe_liveliness(keys.health_all(unit))
    seen: set[str] = set()
    deadline = time.monotonic() + timeout_s
    try:
        while not want <= seen:
            if abort is not None and abort.is_set():
                return
            left = deadline - time.monotonic()
            if left <= 0:
                missing = ", ".join(sorted(want - seen))
                raise StartupError(f"services did not come up within {timeout_s:g} s: {missing}")
            r = sub.recv(min(left, 0.1))
            if r is None:
                continue
            name = keys.service_of_health(r.key)
            if name is None:
                continue
            if r.kind == "put":
                seen.add(name)
            else:
                seen.discard(name)
    finally:
        sub.close()


# ---------------------------------------------------------------------------------------
# Signals


@contextlib.contextmanager
def stop_on_signals(on_signal: Callable[[int], None]) -> Iterator[None]:
    """Route SIGINT and SIGTERM to ``on_signal(count)`` while inside (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    count = [0]

    def handler(signum: int, frame: FrameType | None) -> None:
        count[0] += 1
        on_signal(count[0])

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class Pulse:
    """A helper thread that speaks for services held in a put by backpressure.

    A reliable publisher waits while a subscriber's queue is full; the waiting service
    cannot heartbeat, and to a supervisor it would look hung. Every ``period_s`` the pulse
    looks at the bus (:meth:`Bus.blocked_put_s`): when a put has waited a full period, each
    running service whose own heartbeat is overdue sends a ``stalled`` one
    (:meth:`Service.stalled_heartbeat`). A service that is busy or hung outside a put gets
    none, so the supervisor's hang detection still sees it.
    """

    def __init__(self, bus: Bus, services: Sequence[Service], period_s: float) -> None:
        self._bus = bus
        self._services = tuple(services)
        self._period_s = period_s
        self._done = threading.Event()
        self.sent = 0  # stalled heartbeats sent
        self._thread = threading.Thread(target=self._run, name="pulse", daemon=True)

    def start(self) -> Pulse:
        self._thread.start()
        return self

    def check(self) -> None:
        """One look (the thread's body; tests call it directly)."""
        blocked = self._bus.blocked_put_s()
        if blocked < self._period_s:
            return
        for svc in self._services:
            if svc.status == "running" and svc.heartbeat_overdue():
                svc.stalled_heartbeat(blocked)
                self.sent += 1

    def _run(self) -> None:
        while not self._done.wait(self._period_s):
            self.check()

    def stop(self) -> None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(2.0)


class StopControl:
    """Stop requests shared by a runner and its services: first soft, then forced."""

    def __init__(self) -> None:
        self.soft = threading.Event()
        self.force = threading.Event()

    def signal(self, count: int) -> None:
        if count >= 2:
            self.force.set()
        self.soft.set()


# ---------------------------------------------------------------------------------------
# Threads runner


@dataclass
class ThreadsOutcome:
    results: list[dict[str, Any]]
    errors: dict[str, str] = field(default_factory=dict)  # service name -> error text
    wall_s: float = 0.0
    exceptions: dict[str, BaseException] = field(default_factory=dict)


def _failed(svc: Service, exc: Exception, stop: StopControl, errors: dict[str, str],
            exceptions: dict[str, BaseException]) -> None:
    if isinstance(exc, HrsgError):
        errors[svc.name] = str(exc)
    else:
        log.exception("service %s failed", svc.name)
        errors[svc.name] = f"{type(exc).__name__}: {exc}"
    svc.status = "error"
    exceptions[svc.name] = exc
    stop.soft.set()


def _stop_service(svc: Service, errors: dict[str, str]) -> None:
    try:
        svc.stop()
    except Exception as exc:
        log.exception("service %s failed to stop", svc.name)
        errors.setdefault(svc.name, f"stop: {type(exc).__name__}: {exc}")


def _pass_on_stop(services: Sequence[Service], stop: StopControl,
                  watch_parent: int | None) -> None:
    """A stop request reaches the services; a dead parent runner is one."""
    if stop.soft.is_set():
        for svc in services:
            svc.request_stop(force=stop.force.is_set())
    if watch_parent is not None and os.getppid() != watch_parent:
        stop.soft.set()  # our parent runner died: finish cleanly


def _service_loop(svc: Service, stop: StopControl, errors: dict[str, str],
                  exceptions: dict[str, BaseException], poll_s: float,
                  watch_parent: int | None) -> None:
    cpu0 = time.thread_time()
    try:
        while True:
            _pass_on_stop((svc,), stop, watch_parent)
            if not svc.poll(poll_s):
                break
            svc.maybe_heartbeat()
    except Exception as exc:
        _failed(svc, exc, stop, errors, exceptions)
    finally:
        _stop_service(svc, errors)
        svc.cpu_s = time.thread_time() - cpu0


SHARED_MAX_PENDING = 1024  # a service reading more samples ahead gets its own thread: what
#                            one pump publishes must fit the next one's queue (4,096)
MIN_SLEEP_S = 20e-6  # a polling loop with nothing to do: first sleep [s]
MAX_SLEEP_S = 1e-3  # and the longest, doubling (the shared thread, StreamService.poll) [s]


def flow_order(group: Sequence[Service]) -> list[Service]:
    """``group`` ordered so that each service comes after those it waits for (``upstream``).
    A cycle (the twin: plant -> estimator -> gains -> controller -> plant) is cut before
    the service with the fewest waits left, among those the most others wait for."""
    left = list(group)
    out: list[Service] = []
    while left:
        names = {s.name for s in left}
        waits = {s.name: s.upstream() & names - {s.name} for s in left}
        ready = [s for s in left if not waits[s.name]]
        if ready:
            nxt = ready[0]
        else:
            nxt = min(left, key=lambda s: (len(waits[s.name]),
                                           -sum(s.name in w for w in waits.values())))
        out.append(nxt)
        left.remove(nxt)
    return out


def _shared_loop(group: Sequence[Service], stop: StopControl, errors: dict[str, str],
                 exceptions: dict[str, BaseException], watch_parent: int | None) -> None:
    """Drive several services from one thread: each round pumps each once, in the order
    given (the order data flow through them), and sleeps adaptively only when none had
    work. A tick then goes through every one of them in one round, with no thread switch
    and no wake-up: with one interpreter lock, threads of a lock-step chain spend most of
    their time handing it over. Each service's own errors, end and CPU time stay its own."""
    alive = list(group)
    clock = group[0].clock
    delay = MIN_SLEEP_S
    thread_time = time.thread_time
    try:
        while alive:
            _pass_on_stop(alive, stop, watch_parent)
            worked = False
            c0 = thread_time()  # one reading per service a round: each ends the last's
            for svc in tuple(alive):
                running = False
                try:
                    running, w = svc.pump_once()
                    worked = worked or w
                    if running:
                        svc.maybe_heartbeat()
                except Exception as exc:
                    _failed(svc, exc, stop, errors, exceptions)
                if not running:
                    alive.remove(svc)
                    _stop_service(svc, errors)
                c1 = thread_time()
                svc.cpu_s += c1 - c0
                c0 = c1
            if worked:
                delay = MIN_SLEEP_S
            elif alive:
                clock.sleep(delay)
                delay = min(2 * delay, MAX_SLEEP_S)
    finally:
        for svc in alive:
            _stop_service(svc, errors)


class _PeerWatch:
    """Which services elsewhere (other processes) have ended or gone, seen from this bus.

    Publishing returns once a message is queued in the session, not once the other side
    has it, and closing a session drops what is still queued. So a process whose services
    have finished keeps its session open until every service in other processes has
    published ``service.end`` (it has processed everything) or its token has gone (the
    recorder, which ends last, or a crashed service).
    """

    def __init__(self, bus: Bus, unit: str, others: set[str]) -> None:
        self.others = others
        self.ended: set[str] = set()
        self.gone: set[str] = set()
        self._alive: set[str] = set()
        self._events = bus.subscribe(keys.event(unit), capacity=65536) if others else None
        self._live = bus.subscribe_liveliness(keys.health_all(unit)) if others else None

    def update(self) -> None:
        if self._events is not None:
            while (r := self._events.try_recv()) is not None:
                head = decode_event_head(r.payload)
                if head is not None and head.kind == END_KIND:
                    self.ended.add(head.source)
        if self._live is not None:
            while (r := self._live.try_recv()) is not None:
                name = keys.service_of_health(r.key)
                if name is None:
                    continue
                if r.kind == "put":
                    self._alive.add(name)
                    self.gone.discard(name)
                elif name in self._alive:
                    self.gone.add(name)

    @property
    def settled(self) -> bool:
        return self.others <= (self.ended | self.gone)

    def close(self) -> None:
        for sub in (self._events, self._live):
            if sub is not None:
                sub.close()


def run_in_threads(
    bus: Bus, services: Sequence[Service], *, barrier: Sequence[str] | None = None,
    stop: StopControl | None = None, startup_timeout_s: float = 30.0, poll_s: float = 0.05,
    watch_parent: int | None = None, linger_timeout_s: float = 60.0,
    linger_remote_s: float = 1.0, share_thread: bool = True, pulse: bool = False,
) -> ThreadsOutcome:
    """Run services on one bus, in threads; return when all have finished.

    Services that can (``shares_thread``: the stream services) share one thread, driven
    round by round in the order given (:func:`_shared_loop`), unless ``share_thread`` is
    False; every other service (replay, recorder, ...) has a thread of its own, since it
    may block: a replay on a full queue, a recorder waiting for the others.

    ``barrier``: service names to wait for before any service is polled (default: the
    services given). ``stop``: set ``stop.soft`` (e.g. from a signal handler) to end the
    run cleanly, ``stop.force`` to end it now. ``watch_parent``: a pid; if our parent
    changes (it died) the run is stopped cleanly. Services of the barrier that are not
    run here are elsewhere: once ours have finished we wait (up to ``linger_timeout_s``)
    until those have ended or gone, so nothing we queued is dropped with our session; with
    no such services but remote sessions connected, we wait ``linger_remote_s`` for them.
    ``pulse``: run a :class:`Pulse`, so that services held in a put by backpressure still
    heartbeat (``stalled``); a supervised child does.
    """
    stop = stop or StopControl()
    t0 = time.monotonic()
    started: list[Service] = []
    errors: dict[str, str] = {}
    exceptions: dict[str, BaseException] = {}
    names = [s.name for s in services] if barrier is None else list(barrier)
    unit = services[0].unit if services else "u1"
    peers = _PeerWatch(bus, unit, set(names) - {s.name for s in services})
    try:
        for svc in services:
            svc.start()
            started.append(svc)
        log.info("started %s; waiting for %s", ", ".join(s.name for s in services),
                 ", ".join(names))
        startup_barrier(bus, unit, names, startup_timeout_s, abort=stop.soft)
        log.info("all up after %.2f s", time.monotonic() - t0)
    except BaseException:
        for svc in started:
            with contextlib.suppress(Exception):
                svc.stop()
        peers.close()
        raise
    shared = flow_order([s for s in services if share_thread and s.shares_thread
                         and getattr(s, "max_pending", 0) <= SHARED_MAX_PENDING])
    threads = [threading.Thread(target=_service_loop, name=f"svc-{s.name}",
                                args=(s, stop, errors, exceptions, poll_s, watch_parent),
                                daemon=True)
               for s in services if s not in shared]
    if shared:
        threads.append(threading.Thread(
            target=_shared_loop, name="svc-" + "+".join(s.name for s in shared),
            args=(shared, stop, errors, exceptions, watch_parent), daemon=True))
    for t in threads:
        t.start()
    beat = Pulse(bus, services, services[0].cfg.heartbeat_period_s).start() \
        if pulse and services else None
    while any(t.is_alive() for t in threads):
        for t in threads:
            t.join(0.05)
        peers.update()
        if stop.soft.is_set():
            for s in services:
                s.request_stop(force=stop.force.is_set())
    if beat is not None:
        beat.stop()
    log.info("%s finished after %.2f s", ", ".join(s.name for s in services),
             time.monotonic() - t0)
    _linger(bus, peers, stop, linger_timeout_s, linger_remote_s)
    return ThreadsOutcome([s.result() for s in services], errors, time.monotonic() - t0,
                          exceptions)


def _linger(bus: Bus, peers: _PeerWatch, stop: StopControl, timeout_s: float,
            remote_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    try:
        if peers.others:
            peers.update()
            while not peers.settled and time.monotonic() < deadline \
                    and not stop.force.is_set():
                time.sleep(0.02)
                peers.update()
            if not peers.settled:
                log.warning("closing with %s still running",
                            ", ".join(sorted(peers.others - peers.ended - peers.gone)))
        else:
            remote = getattr(bus, "remote_sessions", None)
            if remote is not None and remote() > 0 and not stop.force.is_set():
                time.sleep(remote_s)  # let what we queued reach remote subscribers
    finally:
        peers.close()


# ---------------------------------------------------------------------------------------
# Process runner


@dataclass
class ProcessesOutcome:
    results: list[dict[str, Any]]
    errors: dict[str, str]
    returncodes: dict[str, int]
    wall_s: float
    error_types: dict[str, str] = field(default_factory=dict)  # name -> exception class


def child_command(name: str, spec: Path, result: Path, quiet: bool, verbose: int) -> list[str]:
    """``hrsg serve NAME --spec RUN.json --result OUT.json``, through the serve module's own
    entry point (it skips importing every other command)."""
    cmd = [sys.executable, "-m", "hrsg.commands.serve"]
    if quiet:
        cmd.append("-q")
    cmd += ["-v"] * verbose
    return [*cmd, name, "--spec", str(spec), "--result", str(result)]


PROCESSES_BLOCK_CLOSE_S = 120.0  # run_in_processes: Zenoh's wait_before_close [s]


def run_in_processes(
    cfg: RunConfig, *, stop: StopControl | None = None, quiet: bool = False, verbose: int = 0,
    timeout_s: float | None = None,
) -> ProcessesOutcome:
    """Run each service of ``cfg.services`` as its own ``hrsg serve NAME`` process.

    The parent holds a Zenoh *router* session on a free loopback port (plus the user's
    ``--listen`` endpoints, so an outside client sees every stream); each child opens a peer
    session connected to it. Children wait for each other's tokens (startup barrier)
    before the replay starts. A stop request is forwarded as SIGTERM (the children are in
    their own process group, so a terminal Ctrl-C reaches them once, through us); a child
    that fails stops the others cleanly.
    """
    stop = stop or StopControl()
    t0 = time.monotonic()
    hub_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    z = cfg.zenoh
    # A batch run: a link blocked by a slow child must hold its producers back, not close
    # (Zenoh's 5 s default closed links of a 24 h run, and what was queued on them was lost)
    block_s = z.block_close_s if z.block_close_s is not None else PROCESSES_BLOCK_CLOSE_S
    hub_opts = ZenohOptions(config_file=z.config_file, connect=z.connect, mode="router",
                            listen=(hub_ep, *(z.listen or ())), block_close_s=block_s)
    hub = ZenohBus.open(hub_opts)
    child_cfg = replace(cfg, processes=True,
                        zenoh=ZenohOptions(mode="peer", connect=(hub_ep,),
                                           listen=("tcp/127.0.0.1:0",), block_close_s=block_s))
    procs: dict[str, subprocess.Popen[bytes]] = {}
    results: list[dict[str, Any]] = []
    errors: dict[str, str] = {}
    codes: dict[str, int] = {}
    types: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="hrsg-run-") as tmp:
        spec = Path(tmp) / "run.json"
        spec.write_bytes(to_json(child_cfg))
        try:
            for name in cfg.services:
                procs[name] = subprocess.Popen(
                    child_command(name, spec, Path(tmp) / f"{name}.result.json", quiet,
                                  verbose),
                    start_new_session=True,
                )
            log.info("spawned %s", ", ".join(procs))
            codes = _supervise(procs, stop, timeout_s)
            log.info("children exited after %.2f s: %s", time.monotonic() - t0, codes)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()
            hub.close()
        for name in cfg.services:
            path = Path(tmp) / f"{name}.result.json"
            if path.exists():
                data = json.loads(path.read_bytes())
                results.append(data.get("result", {"name": name}))
                if data.get("error"):
                    errors[name] = data["error"]
                    types[name] = data.get("error_type") or ""
            else:
                results.append({"name": name, "status": "error"})
                errors.setdefault(name, f"exited with status {codes.get(name)}")
    return ProcessesOutcome(results, errors, codes, time.monotonic() - t0, types)


def _supervise(procs: dict[str, subprocess.Popen[bytes]], stop: StopControl,
               timeout_s: float | None) -> dict[str, int]:
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    forwarded = 0  # SIGTERMs sent to the children
    codes: dict[str, int] = {}
    while len(codes) < len(procs):
        for name, p in procs.items():
            if name not in codes and p.poll() is not None:
                codes[name] = p.returncode
                if p.returncode != 0:
                    stop.soft.set()  # one failed: the others finish cleanly
        want = 2 if stop.force.is_set() else (1 if stop.soft.is_set() else 0)
        if deadline is not None and time.monotonic() > deadline:
            want = 2
        while forwarded < want:
            forwarded += 1
            for name, p in procs.items():
                if name not in codes and p.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        p.send_signal(signal.SIGTERM)
        time.sleep(0.02)
    return codes
