"""The threads runner: the services of a run in one process, on one bus.

:func:`run_in_threads` starts every service (subscribers, then the token), waits at the
:func:`startup_barrier` until every service of the run is up, then drives them: the stream
services (``shares_thread``) round by round from one thread in flow order
(:func:`_shared_loop`), every other service (replay, recorder: they may block) from a
thread of its own. :class:`Pulse` heartbeats for services held in a put by backpressure.
``hrsg replay`` runs the whole pipeline this way; ``hrsg serve NAME`` one service.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pipeline.errors import HrsgError
from services.runtime.liveness import Liveness
from services.runtime.service import MAX_SLEEP_S, MIN_SLEEP_S, Service, StartupError
from services.runtime.stop import StopControl
from services.runtime.topology import flow_order
from services.transport.bus import Bus
from services.transport.clock import Clock, WallClock

log = logging.getLogger(__name__)


def startup_barrier(bus: Bus, unit: str, names: Sequence[str], timeout_s: float,
                    clock: Clock | None = None, abort: threading.Event | None = None) -> None:
    """Wait until the liveliness token of every named service is visible on ``bus``.

    Tokens are declared after a service's subscribers, so once this session sees a token,
    that service's subscribers are reachable from here: nothing published afterwards is
    lost. Raises :class:`StartupError` on timeout (on ``clock``); returns early when
    ``abort`` is set (a stop request during start-up: the services then end at once,
    cleanly).
    """
    want = set(names)
    if not want:
        return
    clock = clock or WallClock()
    live = Liveness(bus, unit, clock, events=False)
    deadline = clock.monotonic_ns() + round(timeout_s * 1e9)
    delay = 1e-3
    try:
        while True:
            live.update()
            if want <= live.alive:
                return
            if abort is not None and abort.is_set():
                return
            if clock.monotonic_ns() >= deadline:
                missing = ", ".join(sorted(want - live.alive))
                raise StartupError(f"services did not come up within {timeout_s:g} s: {missing}")
            clock.sleep(delay)
            delay = min(2 * delay, 0.05)
    finally:
        live.close()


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
    clock: Clock = services[0].clock if services else WallClock()
    t0 = clock.monotonic_ns()
    started: list[Service] = []
    errors: dict[str, str] = {}
    exceptions: dict[str, BaseException] = {}
    names = [s.name for s in services] if barrier is None else list(barrier)
    unit = services[0].unit if services else "u1"
    others = set(names) - {s.name for s in services}
    # services elsewhere (other processes): we linger until they have ended or gone
    peers = Liveness(bus, unit, clock) if others else None
    try:
        for svc in services:
            svc.start()
            started.append(svc)
        log.info("started %s; waiting for %s", ", ".join(s.name for s in services),
                 ", ".join(names))
        startup_barrier(bus, unit, names, startup_timeout_s, clock, abort=stop.soft)
        log.info("all up after %.2f s", (clock.monotonic_ns() - t0) / 1e9)
    except BaseException:
        for svc in started:
            with contextlib.suppress(Exception):
                svc.stop()
        if peers is not None:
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
        if peers is not None:
            peers.update()
        if stop.soft.is_set():
            for s in services:
                s.request_stop(force=stop.force.is_set())
    if beat is not None:
        beat.stop()
    log.info("%s finished after %.2f s", ", ".join(s.name for s in services),
             (clock.monotonic_ns() - t0) / 1e9)
    _linger(bus, clock, peers, others, stop, linger_timeout_s, linger_remote_s)
    return ThreadsOutcome([s.result() for s in services], errors,
                          (clock.monotonic_ns() - t0) / 1e9, exceptions)


def _linger(bus: Bus, clock: Clock, peers: Liveness | None, others: set[str],
            stop: StopControl, timeout_s: float, remote_s: float) -> None:
    """Keep the session open until the services elsewhere have ended or gone (a put
    returns once queued, and closing a session drops what is still queued); with no
    such services but remote sessions connected, ``remote_s`` for them."""
    deadline = clock.monotonic_ns() + round(timeout_s * 1e9)
    try:
        if peers is not None:
            peers.update()
            while not peers.settled(others) and clock.monotonic_ns() < deadline \
                    and not stop.force.is_set():
                clock.sleep(0.02)
                peers.update()
            if not peers.settled(others):
                log.warning("closing with %s still running",
                            ", ".join(sorted(others - peers.finished())))
        else:
            remote = getattr(bus, "remote_sessions", None)
            if remote is not None and remote() > 0 and not stop.force.is_set():
                clock.sleep(remote_s)  # let what we queued reach remote subscribers
    finally:
        if peers is not None:
            peers.close()
