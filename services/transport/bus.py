"""The bus port every service talks to, and an in-memory implementation for tests.

The port (``Bus`` and friends, docs/internals.md) is what a service sees; ``ZenohBus``
(:mod:`services.transport.zenoh_bus`) and :class:`InMemoryBus` implement it with the same semantics:

- publishers are reliable and block when a subscriber's bounded queue is full
  (backpressure, never loss);
- subscribers are pulled (``try_recv``/``recv``) from the service's own thread;
- key expressions match with Zenoh's rules (``*``, ``**``;
  :func:`services.transport.keys.intersects`);
- queryables answer ``get`` with one reply per query (JSON by convention);
- liveliness tokens are seen by liveliness subscribers as ``put`` (alive, including those
  alive at subscription time) and ``delete`` (gone).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from services.transport import keys


class Received(NamedTuple):
    """One sample taken from a subscription (a NamedTuple: cheap to make per message)."""

    key: str  # concrete key it was published on
    payload: bytes  # bytes as published
    kind: str = "put"  # "put" or "delete" (liveliness: alive / gone)


@dataclass(frozen=True, slots=True)
class Reply:
    """One reply to a ``get``."""

    key: str
    payload: bytes
    ok: bool  # False for an error reply


class Publisher(Protocol):
    key: str

    def put(self, payload: bytes) -> None: ...
    def close(self) -> None: ...


class Subscription(Protocol):
    def try_recv(self) -> Received | None: ...
    def recv(self, timeout_s: float | None = None) -> Received | None: ...
    # Up to max_n samples already received, as (key, payload), without waiting: a data
    # subscription's drain (its samples are puts), one call per batch.
    def drain(self, max_n: int) -> list[tuple[str, bytes]]: ...
    def close(self) -> None: ...


class PendingQuery(Protocol):
    key: str  # key expression of the query (selector without parameters)
    parameters: dict[str, str]  # selector parameters, ``a=1;b=2``
    payload: bytes | None  # query payload, if any

    def reply(self, payload: bytes) -> None: ...  # answer and finish the query
    def reply_err(self, payload: bytes) -> None: ...


class QueryInbox(Protocol):
    def try_recv(self) -> PendingQuery | None: ...
    def close(self) -> None: ...


class Token(Protocol):
    def close(self) -> None: ...


class Bus(Protocol):
    """The port: what a service may do on the bus."""

    def publisher(self, key: str) -> Publisher: ...
    def health_publisher(self, key: str, local: bool = True) -> Publisher:
        """A publisher that never blocks: a message for a subscriber whose queue is full is
        dropped for that subscriber (Zenoh: ``CongestionControl.DROP``, a higher priority).
        For health data sent while the service's own publishers wait on backpressure.
        ``local=False``: not for this session's own subscribers (Zenoh delivers to those
        in the caller's thread and waits on a full one whatever the congestion control:
        the recorder, which subscribes to everything, would wait on itself)."""
        ...
    def blocked_put_s(self) -> float:
        """How long the oldest ``put`` still in progress on this bus has waited [s]; 0.0
        when none is (a put waits while a subscriber's queue is full: backpressure)."""
        ...
    def subscribe(self, key_expr: str, capacity: int = 4096) -> Subscription: ...
    def queryable(self, key: str) -> QueryInbox: ...
    def get(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0
    ) -> list[Reply]: ...
    def declare_token(self, key: str) -> Token: ...
    def subscribe_liveliness(self, key_expr: str) -> Subscription: ...
    def close(self) -> None: ...


def blocked_for(pubs: list[Any]) -> float:
    """Longest wait of a put in progress among ``pubs`` (each with ``put_since``, the
    monotonic start of its put or 0.0) [s]; 0.0 when none is in a put."""
    starts: list[float] = [p.put_since for p in pubs if p.put_since > 0.0]
    return max(0.0, time.monotonic() - min(starts)) if starts else 0.0


def split_selector(selector: str) -> tuple[str, dict[str, str]]:
    """``key?a=1;b=2`` -> (``key``, {a: 1, b: 2}); Zenoh separates parameters with ``;``."""
    key, _, params = selector.partition("?")
    out: dict[str, str] = {}
    for part in params.replace("&", ";").split(";"):
        if part:
            k, _, v = part.partition("=")
            out[k] = v
    return key, out


def poll_wait(
    try_once: Callable[[], Received | None], timeout_s: float | None,
    min_sleep_s: float = 20e-6, max_sleep_s: float = 1e-3,
) -> Received | None:
    """Wait for ``try_once()`` to give something, sleeping adaptively between tries.

    Sleeps start at ``min_sleep_s`` and double up to ``max_sleep_s``: a busy stream is picked
    up within microseconds, an idle one costs about 1,000 wake-ups a second. None on timeout;
    ``timeout_s=None`` waits forever.
    """
    got = try_once()
    if got is not None or timeout_s == 0:
        return got
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    delay = min_sleep_s
    while True:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            time.sleep(min(delay, left))
        else:
            time.sleep(delay)
        got = try_once()
        if got is not None:
            return got
        delay = min(delay * 2.0, max_sleep_s)


# ---------------------------------------------------------------------------------------
# In-memory bus


class _MemSubscription:
    def __init__(self, bus: InMemoryBus, key_expr: str, capacity: int) -> None:
        self.key_expr = key_expr
        self._bus = bus
        self._q: queue.Queue[Received] = queue.Queue(maxsize=max(1, capacity))
        self.closed = False

    def _push(self, item: Received, droppable: bool = False) -> None:
        # Blocks while full: the publisher waits for this subscriber (backpressure).
        if droppable:
            with contextlib.suppress(queue.Full):
                self._q.put_nowait(item)
            return
        while not self.closed:
            try:
                self._q.put(item, timeout=0.05)
                return
            except queue.Full:
                continue

    def try_recv(self) -> Received | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None

    def recv(self, timeout_s: float | None = None) -> Received | None:
        try:
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self, max_n: int) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        while len(out) < max_n:
            try:
                r = self._q.get_nowait()
            except queue.Empty:
                break
            out.append((r.key, r.payload))
        return out

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._bus._remove_sub(self)


class _MemPublisher:
    def __init__(self, bus: InMemoryBus, key: str, droppable: bool = False) -> None:
        if "*" in key:
            raise ValueError(f"cannot publish on a wildcard key expression: {key}")
        self.key = key
        self._bus = bus
        self._droppable = droppable
        self.put_since = 0.0  # monotonic start of the put in progress; 0.0: none

    def put(self, payload: bytes) -> None:
        self.put_since = time.monotonic()
        try:
            self._bus._deliver(self.key, bytes(payload), self._droppable)
        finally:
            self.put_since = 0.0

    def close(self) -> None:
        pass


@dataclass
class _MemQuery:
    key: str
    parameters: dict[str, str]
    payload: bytes | None
    replier_key: str
    _done: threading.Event = field(default_factory=threading.Event)
    _reply: Reply | None = None

    def reply(self, payload: bytes) -> None:
        if not self._done.is_set():
            self._reply = Reply(self.replier_key, bytes(payload), True)
            self._done.set()

    def reply_err(self, payload: bytes) -> None:
        if not self._done.is_set():
            self._reply = Reply(self.replier_key, bytes(payload), False)
            self._done.set()


class _MemQueryable:
    def __init__(self, bus: InMemoryBus, key: str) -> None:
        self.key = key
        self._bus = bus
        self._q: queue.Queue[_MemQuery] = queue.Queue()
        self.closed = False

    def try_recv(self) -> _MemQuery | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._bus._remove_queryable(self)


class _MemToken:
    def __init__(self, bus: InMemoryBus, key: str) -> None:
        self.key = key
        self._bus = bus
        self.closed = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._bus._remove_token(self)


class InMemoryBus:
    """The bus port in one process, with Zenoh's semantics, for unit tests of services.

    Thread-safe. ``put`` delivers to every matching subscription in the caller's thread and
    blocks while one of them is full, as a Zenoh ``FifoChannel`` with
    ``CongestionControl.BLOCK`` does. Like Zenoh, a service that publishes and consumes the
    same stream on one thread can deadlock on a full queue: run services in threads.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[_MemSubscription] = []
        self._live_subs: list[_MemSubscription] = []
        self._queryables: list[_MemQueryable] = []
        self._tokens: list[_MemToken] = []
        self._route: dict[str, tuple[_MemSubscription, ...]] = {}
        self._pubs: list[_MemPublisher] = []  # blocking ones, for blocked_put_s
        self.closed = False
        self.published = 0  # puts so far, for tests

    # --- pub/sub
    def publisher(self, key: str) -> _MemPublisher:
        pub = _MemPublisher(self, key)
        self._pubs.append(pub)
        return pub

    def health_publisher(self, key: str, local: bool = True) -> _MemPublisher:
        # One bus for every service here: all are "local"; dropping on a full queue is
        # already what keeps a service from waiting on itself.
        return _MemPublisher(self, key, droppable=True)

    def blocked_put_s(self) -> float:
        return blocked_for(self._pubs)

    def subscribe(self, key_expr: str, capacity: int = 4096) -> _MemSubscription:
        sub = _MemSubscription(self, key_expr, capacity)
        with self._lock:
            self._subs.append(sub)
            self._route.clear()
        return sub

    def _remove_sub(self, sub: _MemSubscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)
            if sub in self._live_subs:
                self._live_subs.remove(sub)
            self._route.clear()

    def _deliver(self, key: str, payload: bytes, droppable: bool = False) -> None:
        route = self._route.get(key)
        if route is None:
            with self._lock:
                route = tuple(s for s in self._subs if keys.intersects(s.key_expr, key))
                self._route[key] = route
        self.published += 1
        item = Received(key, payload, "put")
        for sub in route:  # outside the lock: a full subscriber blocks only this publisher
            sub._push(item, droppable)

    # --- queries
    def queryable(self, key: str) -> _MemQueryable:
        q = _MemQueryable(self, key)
        with self._lock:
            self._queryables.append(q)
        return q

    def _remove_queryable(self, q: _MemQueryable) -> None:
        with self._lock:
            if q in self._queryables:
                self._queryables.remove(q)

    def get(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0
    ) -> list[Reply]:
        key, params = split_selector(selector)
        with self._lock:
            targets = [q for q in self._queryables if keys.intersects(q.key, key)]
        queries = []
        for target in targets:
            query = _MemQuery(key, dict(params), payload, target.key)
            target._q.put(query)
            queries.append(query)
        deadline = time.monotonic() + timeout_s
        replies = []
        for query in queries:
            if query._done.wait(max(0.0, deadline - time.monotonic())) and query._reply:
                replies.append(query._reply)
        return replies

    # --- liveliness
    def declare_token(self, key: str) -> _MemToken:
        token = _MemToken(self, key)
        with self._lock:
            self._tokens.append(token)
            subs = [s for s in self._live_subs if keys.intersects(s.key_expr, key)]
        for s in subs:
            s._push(Received(key, b"", "put"))
        return token

    def _remove_token(self, token: _MemToken) -> None:
        with self._lock:
            if token not in self._tokens:
                return
            self._tokens.remove(token)
            still = any(t.key == token.key for t in self._tokens)
            subs = [s for s in self._live_subs if keys.intersects(s.key_expr, token.key)]
        if not still:
            for s in subs:
                s._push(Received(token.key, b"", "delete"))

    def subscribe_liveliness(self, key_expr: str) -> _MemSubscription:
        sub = _MemSubscription(self, key_expr, 1024)
        with self._lock:
            self._live_subs.append(sub)
            alive = sorted({t.key for t in self._tokens if keys.intersects(key_expr, t.key)})
        for k in alive:  # history: tokens alive now
            sub._push(Received(k, b"", "put"))
        return sub

    def alive(self, key_expr: str) -> list[str]:
        """Keys of the tokens alive now that match ``key_expr`` (for tests)."""
        with self._lock:
            return sorted({t.key for t in self._tokens if keys.intersects(key_expr, t.key)})

    def close(self) -> None:
        self.closed = True
        with self._lock:
            subs = self._subs + self._live_subs
        for s in subs:
            s.closed = True
