"""The bus port on Eclipse Zenoh (zenoh-python 1.x).

- Publishers are ``Reliability.RELIABLE`` with ``CongestionControl.BLOCK``: a replay as
  fast as possible waits for slow subscribers instead of losing messages. Health
  publishers (``health_publisher``) are the exception: ``DROP`` at a higher priority, so
  a service held in a put by backpressure can still say it is alive (``blocked_put_s``).
- Subscribers use ``FifoChannel`` handlers and are pulled from the service's own thread
  (``try_recv``; ``recv(timeout_s)`` is built on it with short adaptive sleeps, since the
  channel's blocking ``recv`` has no timeout). No user code runs on Zenoh's threads.
- Session defaults (DESIGN section 4): peer mode, multicast scouting off, listening on
  loopback on an ephemeral port; ``--zenoh-config``, ``--connect``, ``--listen`` and
  ``--mode`` override them.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from typing import Any

import zenoh

from pipeline.errors import InputError
from services.transport.bus import Received, Reply, blocked_for, poll_wait, split_selector
from services.transport.zenoh_options import (  # noqa: F401  (re-exported)
    DEFAULT_LISTEN,
    MODES,
    ZenohOptions,
    free_tcp_port,
)


def make_config(opts: ZenohOptions) -> zenoh.Config:
    """A ``zenoh.Config`` from options.

    Without a file: mode (default peer), multicast scouting off, listen on
    ``DEFAULT_LISTEN`` unless told otherwise (a client does not listen), connect as given.
    With a file: the file as written, then only the flags given on top of it.
    """
    if opts.mode is not None and opts.mode not in MODES:
        raise InputError(f"Zenoh mode must be one of {', '.join(MODES)}, not {opts.mode!r}")
    conf = _base_config(opts)
    if opts.block_close_s is not None:
        conf.insert_json5(BLOCK_CLOSE_KEY, json.dumps(round(opts.block_close_s * 1e6)))
    return conf


BLOCK_CLOSE_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"  # us


def _base_config(opts: ZenohOptions) -> zenoh.Config:
    if opts.config_file is not None:
        try:
            conf = zenoh.Config.from_file(opts.config_file)
        except zenoh.ZError as exc:
            raise InputError(f"invalid Zenoh configuration: {exc}",
                             file=opts.config_file) from None
        if opts.mode is not None:
            conf.insert_json5("mode", json.dumps(opts.mode))
        if opts.listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        return conf
    mode = opts.mode or "peer"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(opts.multicast_scouting))
    listen = opts.listen
    if listen is None:
        listen = () if mode == "client" else DEFAULT_LISTEN
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    return conf


_log_started = False


def _start_zenoh_log() -> None:
    """Zenoh's own log (links opened and closed, congestion) on stderr when ``RUST_LOG`` is
    set, e.g. ``RUST_LOG=zenoh=info hrsg replay ...``; once per process."""
    global _log_started
    if not _log_started and os.environ.get("RUST_LOG"):
        _log_started = True
        zenoh.init_log_from_env_or("error")


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a session; a bad endpoint or an unreachable router is an InputError."""
    _start_zenoh_log()
    conf = make_config(opts)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(list(opts.listen or ()) + list(opts.connect)) or "default endpoints"
        raise InputError(f"cannot open Zenoh session on {where}: {exc}") from None


_PUT = zenoh.SampleKind.PUT
_monotonic = time.monotonic


def _received(sample: Any) -> Received:
    return Received(str(sample.key_expr), sample.payload.to_bytes(),
                    "put" if sample.kind == _PUT else "delete")


class ZenohPublisher:
    def __init__(self, session: zenoh.Session, key: str, health: bool = False,
                 local: bool = True) -> None:
        self.key = key
        self.put_since = 0.0  # monotonic start of the put in progress; 0.0: none
        self.closed = False
        # Health data (``health``) never waits: on a full link it is dropped for that link
        # only, and its higher priority gets it past the data queued on the others.
        self._pub: Any = session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=(zenoh.CongestionControl.DROP if health
                                else zenoh.CongestionControl.BLOCK),
            priority=zenoh.Priority.INTERACTIVE_HIGH if health else zenoh.Priority.DATA,
            reliability=zenoh.Reliability.RELIABLE,
            allowed_destination=zenoh.Locality.ANY if local else zenoh.Locality.REMOTE,
        )

    def put(self, payload: bytes) -> None:
        # The start is kept so that a helper thread can tell a put held by backpressure
        # (Zenoh releases the interpreter lock while it waits) from a hung service.
        self.put_since = _monotonic()
        try:
            self._pub.put(payload)
        finally:
            self.put_since = 0.0

    def close(self) -> None:
        self.closed = True
        with contextlib.suppress(zenoh.ZError):  # session already closed
            self._pub.undeclare()


class ZenohSubscription:
    def __init__(self, sub: Any) -> None:
        self._sub = sub

    def try_recv(self) -> Received | None:
        s = self._sub.try_recv()
        return None if s is None else _received(s)

    def recv(self, timeout_s: float | None = None) -> Received | None:
        return poll_wait(self.try_recv, timeout_s)

    def drain(self, max_n: int) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        add = out.append
        take = self._sub.try_recv
        for _ in range(max_n):
            s = take()
            if s is None:
                break
            add((str(s.key_expr), s.payload.to_bytes()))
        return out

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


class ZenohQuery:
    def __init__(self, query: Any) -> None:
        self._query = query
        self.key = str(query.key_expr)
        self.parameters = split_selector("?" + str(query.parameters))[1]
        payload = query.payload
        self.payload = None if payload is None else payload.to_bytes()

    def reply(self, payload: bytes) -> None:
        try:
            self._query.reply(self._query.key_expr, payload,
                              encoding=zenoh.Encoding.APPLICATION_JSON)
        finally:
            self._query.drop()

    def reply_err(self, payload: bytes) -> None:
        try:
            self._query.reply_err(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        finally:
            self._query.drop()


class ZenohQueryInbox:
    def __init__(self, queryable: Any) -> None:
        self._q = queryable

    def try_recv(self) -> ZenohQuery | None:
        q = self._q.try_recv()
        return None if q is None else ZenohQuery(q)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._q.undeclare()


class ZenohToken:
    def __init__(self, token: Any) -> None:
        self._token = token

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._token.undeclare()


class ZenohBus:
    """The bus port on a Zenoh session (shared by every service of one process)."""

    def __init__(self, session: zenoh.Session, owns_session: bool = True) -> None:
        self.session: Any = session
        self._owns = owns_session
        self._pubs: list[ZenohPublisher] = []  # blocking ones, for blocked_put_s

    @classmethod
    def open(cls, opts: ZenohOptions) -> ZenohBus:
        return cls(open_session(opts))

    def publisher(self, key: str) -> ZenohPublisher:
        pub = ZenohPublisher(self.session, key)
        self._pubs = [p for p in self._pubs if not p.closed] + [pub]
        return pub

    def health_publisher(self, key: str, local: bool = True) -> ZenohPublisher:
        return ZenohPublisher(self.session, key, health=True, local=local)

    def blocked_put_s(self) -> float:
        return blocked_for(self._pubs)

    def subscribe(self, key_expr: str, capacity: int = 4096) -> ZenohSubscription:
        sub = self.session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
        return ZenohSubscription(sub)

    def queryable(self, key: str) -> ZenohQueryInbox:
        q = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(256), complete=True)
        return ZenohQueryInbox(q)

    def get(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0
    ) -> list[Reply]:
        replies = self.session.get(selector, payload=payload, timeout=timeout_s)
        out: list[Reply] = []
        for r in replies:
            if r.ok is not None:
                out.append(Reply(str(r.ok.key_expr), r.ok.payload.to_bytes(), True))
            elif r.err is not None:
                out.append(Reply(selector, r.err.payload.to_bytes(), False))
        return out

    def declare_token(self, key: str) -> ZenohToken:
        return ZenohToken(self.session.liveliness().declare_token(key))

    def subscribe_liveliness(self, key_expr: str) -> ZenohSubscription:
        sub = self.session.liveliness().declare_subscriber(
            key_expr, zenoh.handlers.FifoChannel(1024), history=True
        )
        return ZenohSubscription(sub)

    def remote_sessions(self) -> int:
        """Peers and routers this session is connected to now."""
        info = self.session.info
        return len(info.peers_zid()) + len(info.routers_zid())

    def close(self) -> None:
        if self._owns and not self.session.is_closed():
            self.session.close()
