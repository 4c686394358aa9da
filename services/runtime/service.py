"""The base of every service: lifecycle, counters, heartbeat, events, end of stream.

A service (docs/internals.md, "Write a new service") is built as ``build(cfg, bus,
clock)``, then driven by a runner (:mod:`services.runtime.threads`,
:mod:`services.runtime.processes`):

    svc.start()                 # declare subscribers and publishers, then the liveliness token
    startup_barrier(...)        # wait until every service of the run has its token up
    while svc.poll(timeout_s):  # handle what has arrived; False when finished
        svc.maybe_heartbeat()
    svc.stop()                  # flush, undeclare

End of a finite stream (:mod:`services.runtime.liveness`): the source publishes
``Event(kind="replay.end", data={"last_seq", "last_t_ns"})``; each service, once it has
processed that tick, calls :meth:`Service.finish` (``Event(kind="service.end")``); the
recorder finishes when every other service of the run has ended (or its token has gone:
it crashed). A stop request (Ctrl-C, SIGTERM) makes the source end early with
``interrupted=true``; the same protocol then closes the run, so the MCAP is complete. A
second request forces every service to stop at once.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import os
import queue
import threading
from typing import Any

from pipeline.errors import HrsgError
from pipeline.messages import Event, Heartbeat, Severity, encode
from services.runtime.config import RunConfig
from services.runtime.liveness import (
    END_KIND,
    REPLAY_END_KIND,
    EventHead,
    decode_event_head,
)
from services.transport import keys
from services.transport.bus import Bus, Publisher, Token
from services.transport.clock import Clock

log = logging.getLogger(__name__)

REJECTED_KIND = "message.rejected"
REJECT_EVENTS_IN_FULL = 10  # first rejections reported one by one, then every 1000th
MIN_SLEEP_S = 20e-6  # a polling loop with nothing to do: first sleep [s]
MAX_SLEEP_S = 1e-3  # and the longest, doubling (the shared thread, StreamService.poll) [s]


def worth_reporting(n: int, in_full: int, every: int) -> bool:
    """Rate limit for the n-th (from 1) occurrence of a repeated condition: the first
    ``in_full`` are reported one by one, then every ``every``-th, so a flood of bad input
    cannot flood the event stream (every occurrence is still counted by the caller)."""
    return n <= in_full or n % every == 0


class StartupError(HrsgError):
    """Services of a run did not come up (startup barrier timed out)."""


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
    def note_event(self, payload: bytes) -> EventHead | None:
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
