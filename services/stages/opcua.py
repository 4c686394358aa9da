"""Live OPC UA source: a DCS's (or a historian's) OPC UA server becomes ``raw`` and
``sample`` streams, for shadow mode beside a running DCS (issue 17).

One module and one declaration (``Stage("opcua", ...)`` in
:mod:`services.runtime.topology`: a sample source). ``[services.opcua] tags =
"unit1-opcua.tags.toml"`` (relative to the site file) names an OPC UA tag map
(:mod:`pipeline.opcua.config`: endpoint, security, credentials, intervals, per-signal
``node``; ``[unit] model`` names the unit's reference model, which the estimator and the
detector then use: services.stages.model). The service subscribes to data changes of
every node (several subscriptions of at most ``max_items_per_subscription`` items), turns
each value into a record of the historian reader (:mod:`pipeline.opcua.records`: source
timestamp, unit, scale, offset, StatusCode -> quality) and resamples onto ticks with the
reader's own rules and code (:class:`pipeline.historian.follow.TailResampler`, the live
tail's, which calls :func:`pipeline.historian.resample.resample`; each signal's own limit
``TagMap.gap_s``, step signals not held across a collector outage): a tick is published
once every signal has a value at or after it, or cannot get one any more (stale after its
``max_gap_s``). Signals the tag map gives a fixed ``value`` are not subscribed: every tick
carries them, quality ``substituted``, as the reader does. It publishes ``raw`` (every
value received, in time order, before its tick) and ``sample`` (``source = "opcua"``)
like the replay and the tail, Events and Heartbeats as every service does, and
``replay.end`` when it stops (:meth:`SampleSource.end_stream`, the end-of-stream protocol
of every service, docs/internals.md).

Never a silent gap (:mod:`pipeline.opcua.outage`):

- the link is watched three ways: asyncua's probe of the server state (every second), the
  publish responses of every subscription (data or keep-alive, about once a second: none
  for ``keepalive_timeout_s`` is a loss, whatever the socket says: a blackholed link never
  closes), and the subscriptions' status changes. A loss is an ``opcua.outage`` event;
- on a loss the client is abandoned, never reused (a reconnect on a half-dead session is
  what hangs): a *fresh* client connects, after a backoff ``min(backoff_max_s,
  backoff_initial_s * 2**(n-1))``, with every request bounded by ``connect_timeout_s``;
  its subscriptions are created anew (a subscription that died with a restarted server is
  never waited for);
- on reconnection, where the server keeps history (the node's AccessLevel has HistoryRead),
  each node's hole is read with raw HistoryRead, paged, and fed to the resampler *before*
  the live values: the outage's ticks are published with data. Ticks still without any
  data are skipped and counted exactly (``missing_ticks`` of the ``opcua.restored`` event,
  of ``replay.end`` and ``service.end``); the sample ``seq`` jumps by as many, so every
  service downstream reports the same count in its ``input.gap``;
- a restart of the service itself (``RunConfig.resume``: the supervisor's last seen
  sample) is an outage from that tick: back-filled the same way; a value at or before it
  only anchors the next tick.

Start-up: bad configuration is a one-line error and exit status 2 (the tag map, checked
with the site file before anything starts; then, by :func:`preflight` in ``hrsg up`` and
by the service itself, a node that does not exist, a data type that is not a number, a
security policy the server does not offer, a rejected user or password, a certificate
either side does not trust, a missing certificate file). A server that does not answer is
not bad configuration: it is an outage from the start (reported, retried). While running,
a value that is not a number is a bad record (the tick's signal bad), counted and reported
(``opcua.not_a_number``); a value without a source timestamp takes the server timestamp,
said once per node (``opcua.server_timestamp``).

Ending: ``end`` (plant time: ISO or ``+OFFSET`` from the first tick) or
``stop_after_idle_s`` (connected, and no value that long, by the wall clock) end the
stream like a finite replay; otherwise it runs until stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, ClassVar

import msgspec
import numpy as np

from pipeline.errors import ConfigError, InputError
from pipeline.historian.follow import TailResampler
from pipeline.historian.tagmap import load_tagmap
from pipeline.historian.types import Q_BAD, Q_SUBSTITUTED, TagMap
from pipeline.messages import PlantSample, RawPoint, encode
from pipeline.opcua.config import OpcuaSourceOptions, parse_node
from pipeline.opcua.outage import HistoryPages, OutageBook, history_window, keep_history
from pipeline.opcua.records import Conversion, make_records
from pipeline.signals import QUALITIES, SIGNALS, Resample
from services.runtime.config import RunConfig, parse_time_spec
from services.runtime.loader import Options, options
from services.runtime.service import worth_reporting
from services.runtime.source import SampleSource
from services.transport import keys
from services.transport.bus import Bus, Publisher
from services.transport.clock import Clock
from services.transport.opcua import LoopThread, certificate_uri, quiet_asyncua, status_name

log = logging.getLogger(__name__)

NAME = "opcua"
_QNAMES = np.array(QUALITIES, dtype=object)
_NUMERIC_TYPES = frozenset({1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 26, 27, 28})  # ns=0 DataTypes
_TYPE_NAMES = {12: "String", 13: "DateTime", 15: "ByteString", 21: "LocalizedText",
               20: "QualifiedName", 17: "NodeId", 22: "Structure", 24: "BaseDataType"}
AUTH_CODES = ("BadUserAccessDenied", "BadIdentityTokenRejected", "BadIdentityTokenInvalid")
CERT_CODES = ("BadCertificateUntrusted", "BadSecurityChecksFailed", "BadCertificateInvalid",
              "BadCertificateUriInvalid", "BadCertificateTimeInvalid",
              "BadCertificateUseNotAllowed", "BadCertificateRevoked",
              "BadCertificateIssuerRevocationUnknown", "BadCertificateRevocationUnknown")
EVENTS_IN_FULL = 10  # repeated conditions: the first ones one by one, then every 1000th


class OpcuaOptions(Options, frozen=True):
    """``[services.opcua]`` of a site TOML (the connection itself is in the tag map)."""

    site_paths: ClassVar[tuple[str, ...]] = ("tags",)  # relative to the site file

    tags: str  # the OPC UA tag map (format = "opcua")
    raw: bool = True  # publish the raw stream (every value received)
    connect_timeout_s: float = 4.0  # a connection (socket to subscriptions) within this [s]
    keepalive_timeout_s: float = 5.0  # no publish response (data or keep-alive): lost [s]
    backoff_initial_s: float = 0.5  # first delay before a reconnection [s]
    backoff_max_s: float = 5.0  # longest delay between attempts [s]
    idle_grace_s: float = 10.0  # connected, no value this long: ticks go stale (wall) [s]
    watermark_lag_s: float = 0.0  # values may arrive this much out of time order [s, plant]
    backfill_wait_s: float = 2.0  # after reconnecting, wait this long for every node's first
    #                               live value before reading its history [s]
    end: str | None = None  # last tick: ISO time or +OFFSET from the first tick; None: none
    stop_after_idle_s: float | None = None  # connected, no value this long: end [s, wall]
    max_ticks_per_poll: int = 4096  # ticks published per poll() at most
    max_values_per_poll: int = 20000  # values taken from the link per poll() at most
    measure_latency: bool = False  # benchmarks: notification -> sample latency in result()

    def __post_init__(self) -> None:
        if min(self.connect_timeout_s, self.keepalive_timeout_s, self.backoff_max_s) <= 0 \
                or self.backoff_initial_s < 0 or self.backoff_initial_s > self.backoff_max_s:
            raise ValueError("timeouts > 0 and 0 <= backoff_initial_s <= backoff_max_s "
                             "required")
        if self.max_ticks_per_poll < 1 or self.max_values_per_poll < 1:
            raise ValueError("max_ticks_per_poll and max_values_per_poll must be >= 1")
        if self.end is not None:
            try:
                parse_time_spec(self.end)
            except (ValueError, ConfigError) as exc:
                raise ValueError(f"end: {exc}") from None

    def check(self, cfg: RunConfig) -> None:
        """With the site file, before anything starts: the tag map is an OPC UA one."""
        load_opcua_tagmap(self.tags)

    @classmethod
    def from_run(cls, cfg: RunConfig) -> OpcuaOptions:
        if "tags" not in cfg.services_cfg.get(NAME, {}):
            raise ConfigError('[services.opcua] needs tags = "MAP.toml" (an OPC UA tag map)',
                              file=cfg.config_file)
        return options(cfg, NAME, cls)


def tagmap(cfg: RunConfig) -> TagMap | None:
    """The OPC UA tag map of ``cfg``'s run (its ``period_s`` and ``[unit] model`` are the
    run's: services.runtime.topology.live_tagmap), or None when it cannot be read (the
    service reports that itself)."""
    t = cfg.services_cfg.get(NAME)
    if not isinstance(t, dict) or not t.get("tags"):
        return None
    try:
        return load_opcua_tagmap(str(t["tags"]))[0]
    except (OSError, ValueError):
        return None


def load_opcua_tagmap(path: str) -> tuple[TagMap, OpcuaSourceOptions]:
    tm = load_tagmap(path)
    if tm.source.format != "opcua" or tm.source.opcua is None:
        raise InputError('not an OPC UA tag map: [source] format = "opcua" with an endpoint '
                         "is needed", file=path)
    return tm, tm.source.opcua


def password_of(o: OpcuaSourceOptions, where: str) -> str | None:
    """The password from ``password_env`` or ``password_file`` (first line); None if none."""
    if o.password_env:
        pw = os.environ.get(o.password_env)
        if pw is None:
            raise InputError(f"[source] password_env: the environment variable "
                             f"{o.password_env} is not set", file=where)
        return pw
    if o.password_file:
        try:
            return Path(o.password_file).read_text(encoding="utf-8").splitlines()[0] \
                if Path(o.password_file).stat().st_size else ""
        except OSError as exc:
            raise InputError(f"[source] password_file: cannot read it ({exc.strerror})",
                             file=o.password_file) from None
    return None


# ---------------------------------------------------------------------------------------
# What the link hands to the service (thread-safe deque items)


@dataclass
class Values:
    """Values of one signal, in arrival order."""

    s: int  # signal index
    t_ns: list[int]
    values: list[object]
    status: list[int]
    history: bool = False  # read from history (a back-fill), not live


@dataclass
class Lost:
    reason: str


@dataclass
class Restored:
    first_live_t_ns: int | None  # earliest first live value over the nodes [UTC ns]
    history: str  # off | unavailable | read | failed | not_needed
    backfilled: int  # values read from history
    wall_s: float  # away for this long [s, wall]
    pages: int = 0  # HistoryRead requests


@dataclass
class Note:
    """An event for the service to publish."""

    kind: str
    text: str
    severity: str
    data: dict[str, Any] = field(default_factory=dict)


class Inbox(deque[Any]):
    """What the link hands to the service: a deque whose ``append`` also wakes the
    service (``ready``), so the service waits on it instead of polling."""

    def __init__(self) -> None:
        super().__init__()
        self.ready = threading.Event()

    def append(self, item: Any) -> None:
        super().append(item)
        self.ready.set()


class ConfigRefusedError(Exception):
    """The server refused our configuration: bad input, not an outage."""


# ---------------------------------------------------------------------------------------
# The link: asyncua client, subscriptions, reconnection, back-fill (runs in a LoopThread)


class _Handler:
    """Subscription callbacks of one client generation; values of an abandoned one dropped."""

    def __init__(self, link: OpcuaLink, gen: int) -> None:
        self.link = link
        self.gen = gen

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        if self.gen == self.link.gen:
            self.link._on_value(data.subscription_data.node, data.monitored_item.Value)

    def status_change_notification(self, status: Any) -> None:
        if self.gen == self.link.gen:
            self.link._lost_reason = f"subscription status {status_name(status.Status.value)}"
            if self.link._wake is not None:
                self.link._wake.set()


class OpcuaLink:
    """One OPC UA connection at a time, re-made on every loss (module docstring)."""

    def __init__(self, tagmap: TagMap, o: OpcuaSourceOptions, signals: tuple[str, ...],
                 opts: OpcuaOptions, out: deque[Any],
                 resume_t_ns: int | None = None) -> None:
        self.tagmap = tagmap
        self.o = o
        self.signals = signals
        self.opts = opts
        self.out = out
        self.where = tagmap.path or "the tag map"
        self.loop = LoopThread.shared()  # one loop for every OPC UA client of the process
        self.gen = 0  # client generation
        self.connected = False
        self.ever_connected = False
        self.fatal: InputError | None = None
        self.first_result: asyncio.Event | None = None
        self.last_t: list[int | None] = [None] * len(signals)  # latest source time per node
        if resume_t_ns is not None:
            self.last_t = [resume_t_ns] * len(signals)
        self.resume_t_ns = resume_t_ns
        self.history_ok: list[bool] = [False] * len(signals)
        self._buffer: list[Values] | None = None  # live values held during a back-fill
        self._first_live: list[int | None] = [None] * len(signals)
        self._node_index: dict[Any, int] = {}
        self._lost_reason: str | None = None
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self._subs: list[Any] = []
        self._nodes: list[Any] = []
        self._server_ts_noted: set[int] = set()
        self._abandoned: set[asyncio.Task[Any]] = set()
        self.stopping = False
        self._released = False
        self.check_only = False  # connect, check the nodes, disconnect (hrsg up's check)
        self.crashed: str | None = None  # the link's loop died (a bug): the service stops
        self.arrivals: dict[int, int] | None = None  # t_ns -> last arrival (benchmarks)
        self.connects = 0
        self.first_outcome: str | None = None  # connected | unreachable | fatal

    # --- thread side ------------------------------------------------------------------
    def start(self) -> None:
        quiet_asyncua()
        self.loop.submit(self._start_task())

    async def _start_task(self) -> None:
        self._wake = asyncio.Event()
        self._task = asyncio.create_task(self._run())
        self._task.add_done_callback(self._ended)

    def _ended(self, task: asyncio.Task[None]) -> None:
        """The link's loop must never end silently: a crash stops the service, said."""
        if task.cancelled() or self.stopping:
            return
        exc = task.exception()
        if exc is not None:
            log.error("opcua link crashed", exc_info=exc)
            self.crashed = f"{type(exc).__name__}: {exc}"

    def wait_first(self, timeout_s: float) -> str | None:
        """Wait until the first connection attempt has an outcome (or ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while self.first_outcome is None and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.first_outcome

    def stop(self, timeout_s: float = 4.0) -> None:
        """End the loop: the current session is closed (bounded), then the thread ends."""
        self.stopping = True

        async def _finish() -> None:
            if self._wake is not None:
                self._wake.set()
            if self._task is not None:
                with contextlib.suppress(Exception, asyncio.TimeoutError,
                                         asyncio.CancelledError):
                    await asyncio.wait_for(self._task, timeout_s - 1.0)
            if self._abandoned:
                with contextlib.suppress(Exception, asyncio.TimeoutError):
                    await asyncio.wait_for(asyncio.gather(*self._abandoned,
                                                          return_exceptions=True), 1.0)

        if self._released:
            return
        self._released = True
        if self.loop.started and not self.loop.loop.is_closed():
            with contextlib.suppress(Exception):
                self.loop.run(_finish(), timeout_s)
        LoopThread.release()

    # --- values -------------------------------------------------------------------------
    def _on_value(self, node: Any, dv: Any) -> None:
        s = self._node_index.get(node.nodeid)
        if s is None:
            return
        t = dv.SourceTimestamp
        if t is None:
            t = dv.ServerTimestamp
            if s not in self._server_ts_noted and t is not None:
                self._server_ts_noted.add(s)
                self.out.append(Note(
                    "opcua.server_timestamp",
                    f"opcua: {self.signals[s]} ({self._node_text(s)}) has no source "
                    "timestamps; using the server's", "warning",
                    {"signal": self.signals[s], "node": self._node_text(s)}))
        if t is None:
            self.out.append(Note("opcua.no_timestamp", f"opcua: a value of {self.signals[s]} "
                                 "without any timestamp was dropped", "warning",
                                 {"signal": self.signals[s]}))
            return
        t_ns = _ns(t)
        v = None if dv.Value is None else dv.Value.Value
        code = 0 if dv.StatusCode is None else int(dv.StatusCode.value)
        if self._first_live[s] is None:
            self._first_live[s] = t_ns
        if self.arrivals is not None:  # the latest notification of each tick (benchmark)
            self.arrivals[t_ns] = time.monotonic_ns()
        item = Values(s, [t_ns], [v], [code])
        if self._buffer is not None:
            self._buffer.append(item)
            return
        self._deliver(item)

    def _deliver(self, item: Values) -> None:
        last = self.last_t[item.s]
        mx = max(item.t_ns)
        self.last_t[item.s] = mx if last is None else max(last, mx)
        self.out.append(item)

    def _node_text(self, s: int) -> str:
        sm = self.tagmap.signals[self.signals[s]]
        return sm.node or sm.tag

    # --- the loop -----------------------------------------------------------------------
    async def _run(self) -> None:
        failures = 0
        lost_at: float | None = None
        reason = "no connection yet"
        if self.resume_t_ns is not None:
            lost_at = time.monotonic()
            self.out.append(Lost("the source was restarted"))
        while not self.stopping:
            self.gen += 1
            client = None
            try:
                client = await asyncio.wait_for(self._connect(self.gen),
                                                self.opts.connect_timeout_s * 3)
            except (ConfigRefusedError, InputError) as exc:
                self._abandon(client)
                err = InputError(str(exc), file=self.where)
                if not self.ever_connected:
                    log.info("opcua: refused at start-up: %s", err)
                    self.fatal = err
                    self.first_outcome = "fatal"
                    return
                failures += 1
                self.out.append(Note("opcua.rejected", f"opcua: the server rejected us: {exc}; "
                                     "retrying", "alarm", {"error": str(exc)}))
            except (TimeoutError, Exception) as exc:  # unreachable, hung, reset
                self._abandon(client)
                failures += 1
                why = _why(exc)
                log.info("opcua: connecting to %s failed (%d): %s", self.o.endpoint, failures,
                         why)
                if lost_at is None:
                    lost_at = time.monotonic()
                    self.out.append(Lost(f"cannot connect to {self.o.endpoint}: {why}"))
                if self.first_outcome is None:
                    self.first_outcome = "unreachable"
            else:
                failures = 0
                self.connects += 1
                self.ever_connected = True
                await self._resume_stream(client, lost_at)
                lost_at = None
                if self.first_outcome is None:
                    self.first_outcome = "connected"
                reason = await self._watch(client)
                self.connected = False
                self.gen += 1  # values of this client from now on are dropped
                if self.stopping:  # a clean goodbye: close the session (bounded)
                    log.info("opcua: link stopping after %s", reason)
                    with contextlib.suppress(Exception, asyncio.TimeoutError):
                        await asyncio.wait_for(client.disconnect(), 2.0)
                    return
                self._abandon(client)
                lost_at = time.monotonic()
                self.out.append(Lost(reason))
                continue  # reconnect at once: the server may be back already
            delay = min(self.opts.backoff_max_s,
                        self.opts.backoff_initial_s * 2 ** max(0, failures - 1))
            with contextlib.suppress(asyncio.TimeoutError):
                assert self._wake is not None
                await asyncio.wait_for(self._wake.wait(), delay)
            assert self._wake is not None
            self._wake.clear()

    def _abandon(self, client: Any) -> None:
        """Drop a client without waiting on it: its disconnect runs in the background,
        bounded, and whatever it still delivers belongs to an old generation."""
        if client is None:
            return

        async def _close() -> None:
            with contextlib.suppress(Exception, asyncio.TimeoutError):
                await asyncio.wait_for(client.disconnect(), 2.0)
            with contextlib.suppress(Exception):
                client.disconnect_socket()

        task = asyncio.ensure_future(_close())
        self._abandoned.add(task)
        task.add_done_callback(self._abandoned.discard)

    async def _connect(self, gen: int) -> Any:
        """A fresh client: endpoint check, security, session, nodes, subscriptions."""
        from asyncua import Client, ua

        o = self.o
        timeout = self.opts.connect_timeout_s
        # asyncua's own probe of the server state: every keepalive_timeout_s, answered within
        # as long (a probe of 1 s would take a busy host for a dead link)
        client = Client(o.endpoint, timeout=timeout,
                        watchdog_intervall=self.opts.keepalive_timeout_s)
        client.name = client.description = "hrsg opcua source"
        client.session_timeout = 60_000
        try:
            await self._security(client)
            if o.user:
                client.set_user(o.user)
                client.set_password(password_of(o, self.where) or "")
            lost = asyncio.Event()

            async def on_lost(exc: Exception) -> None:
                self._lost_reason = f"connection lost ({_why(exc)})"
                lost.set()
                if self._wake is not None:
                    self._wake.set()

            client.connection_lost_callback = on_lost
            try:
                await client.connect()
            except ua.UaStatusCodeError as exc:
                raise self._refused(exc) from None
            self._lost_reason = None
            nodes = await self._resolve(client)
            if self.check_only:
                self.first_outcome = "connected"
                self.stopping = True
                return client
            await self._subscribe(client, nodes, gen)
            return client
        except BaseException:
            self._abandon(client)
            raise

    async def _security(self, client: Any) -> None:
        from asyncua import ua
        from asyncua.crypto import security_policies
        from asyncua.crypto.truststore import TrustStore
        from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

        o = self.o
        sec = o.security
        if sec.policy == "None":
            return
        for what, path in (("certificate", o.certificate), ("private_key", o.private_key),
                           ("server_certificate", o.server_certificate)):
            if path is not None and not Path(path).is_file():
                raise ConfigRefusedError(f"[source] {what}: {path}: no such file")
        if o.trust_dir is not None and not Path(o.trust_dir).is_dir():
            raise ConfigRefusedError(f"[source] trust_dir: {o.trust_dir}: no such folder")
        policy = security_policies.SecurityPolicyBasic256Sha256
        mode = getattr(ua.MessageSecurityMode, sec.mode)
        endpoints = await client.connect_and_get_server_endpoints()
        offered = sorted({_sec_text(ep) for ep in endpoints})
        match = [ep for ep in endpoints if ep.SecurityMode == mode
                 and ep.SecurityPolicyUri == policy.URI]
        if not match:
            raise ConfigRefusedError(f"security {sec.text} is not offered by {o.endpoint} (it "
                                f"offers: {'; '.join(offered)})")
        assert o.certificate is not None and o.private_key is not None
        uri = certificate_uri(o.certificate)
        if uri:
            client.application_uri = uri  # must match our certificate's URI
        if o.trust_dir is not None:
            ts = TrustStore([Path(o.trust_dir)], [])
            await ts.load()
            client.certificate_validator = CertificateValidator(
                CertificateValidatorOptions.TRUSTED | CertificateValidatorOptions.TIME_RANGE
                | CertificateValidatorOptions.PEER_SERVER, ts)
        server_cert = o.server_certificate
        if server_cert is not None:
            from cryptography import x509
            from cryptography.hazmat.primitives.serialization import Encoding

            want = Path(server_cert).read_bytes()
            got = match[0].ServerCertificate or b""
            try:
                want_der = want if not want.lstrip().startswith(b"-----") else \
                    x509.load_pem_x509_certificate(want).public_bytes(Encoding.DER)
            except ValueError:
                raise ConfigRefusedError(f"[source] server_certificate: {server_cert}: not a "
                                    "certificate") from None
            if not got.startswith(want_der):
                raise ConfigRefusedError(f"the server's certificate is not {server_cert} (the one "
                                    "this tag map trusts): not connecting")
        try:
            await client.set_security(policy, o.certificate, o.private_key,
                                      server_certificate=server_cert, mode=mode)
        except (ValueError, TypeError, OSError) as exc:
            raise ConfigRefusedError(f"[source] certificate/private_key: cannot load them "
                                f"({exc})") from None

    def _refused(self, exc: Any) -> Exception:
        name = type(exc).__name__
        who = f"user {self.o.user!r}" if self.o.user else "anonymous login"
        if name in AUTH_CODES:
            return ConfigRefusedError(f"{self.o.endpoint} rejected {who}: wrong user name or "
                                 f"password, or no such account ({name})")
        if name in CERT_CODES:
            return ConfigRefusedError(
                f"certificate not trusted ({name}): put "
                f"{self.o.certificate or 'our certificate'} in the server's trust list, or "
                "the server's certificate in trust_dir")
        return exc if isinstance(exc, Exception) else RuntimeError(str(exc))

    async def _resolve(self, client: Any) -> list[Any]:
        """The node of every signal, checked: it exists, it is a number, we can read it."""
        from asyncua import ua

        nodes = []
        self._node_index = {}
        for s, sig in enumerate(self.signals):
            sm = self.tagmap.signals[sig]
            ref = parse_node(sm.node or sm.tag)
            where = f"signals.{sig}: node {ref.text}"
            try:
                node = await client.nodes.root.get_child(list(ref.browse_path)) \
                    if ref.is_path else client.get_node(ref.text)
                dtype = await client.read_attributes([node], ua.AttributeIds.DataType)
                access = await client.read_attributes([node], ua.AttributeIds.UserAccessLevel)
            except ua.UaStatusCodeError as exc:
                if type(exc).__name__ in ("BadNodeIdUnknown", "BadNoMatch",
                                          "BadBrowseNameInvalid", "BadNodeIdInvalid"):
                    raise ConfigRefusedError(f"{where} does not exist on {self.o.endpoint}") \
                        from None
                raise
            dv = dtype[0]
            if dv.StatusCode is not None and not dv.StatusCode.is_good():
                name = status_name(dv.StatusCode.value)
                if name in ("BadNodeIdUnknown", "BadAttributeIdInvalid"):
                    raise ConfigRefusedError(f"{where} does not exist on {self.o.endpoint} "
                                        "(or is not a variable)")
                raise ConfigRefusedError(f"{where}: cannot read its data type ({name})")
            dt = dv.Value.Value
            if not (dt.NamespaceIndex == 0 and dt.Identifier in _NUMERIC_TYPES):
                tname = _TYPE_NAMES.get(dt.Identifier, str(dt)) if dt.NamespaceIndex == 0 \
                    else str(dt)
                raise ConfigRefusedError(f"{where} has data type {tname}, not a number")
            acc = access[0].Value.Value if access[0].Value is not None else None
            if isinstance(acc, int) and not acc & 0x01:
                raise ConfigRefusedError(f"{where}: the account may not read it (UserAccessLevel "
                                    "has no CurrentRead)")
            self.history_ok[s] = isinstance(acc, int) and bool(acc & 0x04)
            nodes.append(node)
            self._node_index[node.nodeid] = s
        return nodes

    async def _subscribe(self, client: Any, nodes: list[Any], gen: int) -> None:
        from asyncua import ua

        o = self.o
        pub_ms = o.publishing_interval_ms
        keep = max(1, round(1000.0 / pub_ms))  # a keep-alive about once a second
        trig = ua.DataChangeTrigger.StatusValueTimestamp if o.trigger == \
            "status_value_timestamp" else ua.DataChangeTrigger.StatusValue
        flt = ua.DataChangeFilter(Trigger=trig)
        self._subs = []
        self._nodes = nodes
        self._buffer = []  # live values wait until any back-fill is done
        self._first_live = [None] * len(self.signals)
        step = o.max_items_per_subscription
        for i in range(0, len(nodes), step):
            params = ua.CreateSubscriptionParameters(
                RequestedPublishingInterval=pub_ms, RequestedLifetimeCount=keep * 30,
                RequestedMaxKeepAliveCount=keep, MaxNotificationsPerPublish=0,
                PublishingEnabled=True, Priority=0)
            sub = await client.create_subscription(params, _Handler(self, gen))
            mirs = []
            for s, node in enumerate(nodes[i:i + step], start=i):
                mp = ua.MonitoringParameters(ClientHandle=s + 1,  # unique in the subscription
                                             SamplingInterval=o.sampling_interval_ms,
                                             QueueSize=o.queue_size, DiscardOldest=True,
                                             Filter=flt)
                mirs.append(ua.MonitoredItemCreateRequest(
                    ItemToMonitor=ua.ReadValueId(NodeId=node.nodeid,
                                                 AttributeId=ua.AttributeIds.Value),
                    MonitoringMode=ua.MonitoringMode.Reporting, RequestedParameters=mp))
            handles = await sub.create_monitored_items(mirs)
            for h, node in zip(handles, nodes[i:i + step], strict=True):
                if isinstance(h, ua.StatusCode):
                    raise ConfigRefusedError(f"{node}: the server refused to monitor it "
                                             f"({status_name(h.value)})")
            self._subs.append(sub)
        self.connected = True

    async def _resume_stream(self, client: Any, lost_at: float | None) -> None:
        """After (re)connecting: back-fill the outage from history, then go live."""
        if lost_at is None:  # the first connection, no outage: live at once
            self._go_live()
            return
        deadline = time.monotonic() + self.opts.backfill_wait_s
        while time.monotonic() < deadline and any(f is None for f in self._first_live):
            await asyncio.sleep(0.02)
        firsts = [f for f in self._first_live if f is not None]
        fallback = max(firsts) if firsts else None
        history, backfilled, pages = "off", 0, 0
        if self.o.history == "auto":
            history = "unavailable" if not any(self.history_ok) else "read"
            for s in range(len(self.signals)):
                if not self.history_ok[s]:
                    continue
                win = history_window(self._anchor_start(s), self._first_live[s], fallback)
                if win is None:
                    continue
                try:
                    n, p = await self._backfill(client, s, win)
                except Exception as exc:
                    history = "failed"
                    self.out.append(Note("opcua.history_failed",
                                         f"opcua: HistoryRead of {self.signals[s]} failed "
                                         f"({_why(exc)}); its hole stays", "warning",
                                         {"signal": self.signals[s], "error": _why(exc)}))
                    continue
                backfilled += n
                pages += p
        first = min(firsts) if firsts else None
        self.out.append(Restored(first, history, backfilled, time.monotonic() - lost_at, pages))
        self._go_live()

    def _anchor_start(self, s: int) -> int | None:
        """Where node ``s``'s history read starts: its last value; after a restart of the
        service, the signal's limit before the resume point (an anchor to interpolate
        from: its ``gap_s``; a step signal at most ``[source] max_gap_s`` back, since its
        current value comes with the subscription anyway)."""
        last = self.last_t[s]
        if last is not None and self.resume_t_ns is not None and last == self.resume_t_ns:
            sig = self.signals[s]
            gap = self.tagmap.gap_s(sig)
            if SIGNALS[sig].resample == Resample.HOLD:
                gap = min(gap, self.tagmap.source.max_gap_s)
            return last - round(gap * 1e9)
        return last

    def _go_live(self) -> None:
        buf, self._buffer = self._buffer or [], None
        self.resume_t_ns = None
        for item in buf:
            self._deliver(item)

    async def _backfill(self, client: Any, s: int, win: tuple[int, int]) -> tuple[int, int]:
        """Raw HistoryRead of node ``s`` over ``win``, paged; values delivered in order."""
        from asyncua import ua

        node = self._nodes[s]
        start, end = win
        pager = HistoryPages(start, end, self.o.history_page_size)
        cp: bytes | None = None
        n = 0
        while not pager.done:
            details = ua.ReadRawModifiedDetails(
                IsReadModified=False, StartTime=_dt(pager.cursor_ns), EndTime=_dt(end),
                NumValuesPerNode=pager.page, ReturnBounds=False)
            res = await asyncio.wait_for(node.history_read(details, cp),
                                         self.opts.connect_timeout_s)
            if res.StatusCode is not None and not res.StatusCode.is_good():
                name = status_name(res.StatusCode.value)
                if name in ("BadHistoryOperationUnsupported", "BadHistoryOperationInvalid",
                            "BadNotReadable", "BadNoData"):
                    break
                raise RuntimeError(f"HistoryRead: {name}")
            dvs = list(res.HistoryData.DataValues or []) if res.HistoryData else []
            ts = np.array([_ns(d.SourceTimestamp or d.ServerTimestamp) for d in dvs
                           if (d.SourceTimestamp or d.ServerTimestamp) is not None],
                          dtype=np.int64)
            cp = res.ContinuationPoint or None
            pager.received(ts, cp is not None)
            keep = keep_history(ts, start, end) if len(ts) else np.zeros(0, dtype=bool)
            dvs = [d for d in dvs if (d.SourceTimestamp or d.ServerTimestamp) is not None]
            item = Values(s, [], [], [], history=True)
            for d, t, k in zip(dvs, ts.tolist(), keep.tolist(), strict=True):
                if not k or (item.t_ns and t <= item.t_ns[-1]):
                    continue
                item.t_ns.append(t)
                item.values.append(None if d.Value is None else d.Value.Value)
                item.status.append(0 if d.StatusCode is None else int(d.StatusCode.value))
            if item.t_ns:
                n += len(item.t_ns)
                self._deliver(item)
        return n, pager.requests

    async def _watch(self, client: Any) -> str:
        """Until the link is lost (or we stop): the reason it was lost."""
        assert self._wake is not None
        t_start = time.monotonic()
        while not self.stopping:
            if self._lost_reason is not None:
                return self._lost_reason
            now = time.monotonic()
            for sub in self._subs:
                last = sub.last_publish_at if sub.last_publish_at is not None else t_start
                if now - last > self.opts.keepalive_timeout_s:
                    return (f"no publish response (data or keep-alive) for "
                            f"{now - last:.1f} s: the link is dead or blackholed")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._wake.wait(), 0.25)
            self._wake.clear()
        return "stopping"


def _sec_text(ep: Any) -> str:
    pol = str(ep.SecurityPolicyUri).rsplit("#", 1)[-1]
    mode = getattr(ep.SecurityMode, "name", str(ep.SecurityMode)).rstrip("_")
    return "None" if pol == "None" else f"{pol},{mode}"


def _why(exc: BaseException) -> str:
    text = str(exc).strip()
    if isinstance(exc, asyncio.TimeoutError | TimeoutError) and not text:
        return "timed out"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def _ns(t: datetime) -> int:
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    d = t - _EPOCH
    return (d.days * 86400 + d.seconds) * 1_000_000_000 + d.microseconds * 1000


def _dt(t_ns: int) -> datetime:
    return _EPOCH + timedelta(microseconds=t_ns // 1000)


# ---------------------------------------------------------------------------------------
# The service


@dataclass
class OpcuaStats:
    ticks: int = 0  # samples published
    raw_rows: int = 0
    values: int = 0  # values received (live and history)
    history_values: int = 0
    late: int = 0  # values at or before a published tick: not used
    not_numbers: int = 0  # values that were not numbers (bad records)
    bad_values: int = 0  # values with a Bad StatusCode


class OpcuaSource(SampleSource):
    """Subscribes to ``[services.opcua]``'s tag map and publishes ``raw`` and ``sample``."""

    name = NAME

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock,
                 opts: OpcuaOptions | None = None) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = opts or OpcuaOptions.from_run(cfg)
        self.tagmap, self.conn = load_opcua_tagmap(self.opts.tags)
        src = self.tagmap.source
        self.period_ns = round(src.period_s * 1e9)
        fixed = self.tagmap.fixed
        # subscribed signals (a node each), in canonical order; fixed-value ones apart
        self.signals = subscribed(self.tagmap)
        self.fixed = {s: fixed[s] for s in SIGNALS if s in fixed}
        if not self.signals:
            raise InputError("the OPC UA tag map subscribes to no node (every signal has a "
                             "fixed value)", file=self.tagmap.path)
        self.conv = [Conversion.of(self.tagmap.signals[s]) for s in self.signals]
        self._tag_of = [self.tagmap.signals[s].tag for s in self.signals]
        self._resume_t: int | None = None
        self._seq = 0
        self._raw_seq = 0
        if self.resume is not None:  # restarted by the supervisor (RunConfig.resume)
            self._resume_t = self.resume.after_t_ns
            self._seq = self.resume.next_seq
            self._raw_seq = self.resume.next_raw_seq
        first_tick = None
        if self._resume_t is not None:
            first_tick = (self._resume_t // self.period_ns + 1) * self.period_ns
        self.resampler = TailResampler(self.signals, self.period_ns,
                                       [round(self.tagmap.gap_s(sig) * 1e9)
                                        for sig in self.signals],
                                       round(src.stuck_after_s * 1e9), first_tick)
        if self._resume_t is not None:
            self.resampler.published_upto = self._resume_t
        self.book = OutageBook(self.period_ns)
        self.stats = OpcuaStats()
        self._inbox = Inbox()
        self.link = OpcuaLink(self.tagmap, self.conn, self.signals, self.opts, self._inbox,
                              self._resume_t)
        self.latency_ns: list[int] = []  # notification -> sample, per tick (measure_latency)
        if self.opts.measure_latency:
            self.link.arrivals = {}
        self._status: list[tuple[str, str | None]] = []  # sid -> (status text, value text)
        self._sid: dict[tuple[int, str | None], int] = {}
        self._line = 1
        self._end_ns: int | None = None
        self._first_t_ns: int | None = None
        self._last_t_ns: int | None = None
        self._last_value_ns = clock.monotonic_ns()
        self._finished = False
        self._lost_at_ns: int | None = None
        self._sample_pub: Publisher | None = None
        self._raw_pub: Publisher | None = None
        self._counts: dict[str, int] = {}

    # --- lifecycle --------------------------------------------------------------------
    def setup(self) -> None:
        self._raw_pub = self.bus.publisher(keys.raw(self.unit)) if self.opts.raw else None
        self._sample_pub = self.bus.publisher(keys.sample(self.unit))
        self.link.start()
        outcome = self.link.wait_first(self.opts.connect_timeout_s * 3 + 2.0)
        if outcome == "fatal" and self.link.fatal is not None:
            self.link.stop()
            raise self.link.fatal
        self.publish_event("opcua.start", f"opcua: {self.conn.endpoint} ({self.conn.security.text}"
                           f", {len(self.signals)} nodes: {', '.join(self.signals)}); "
                           + ("connected" if outcome == "connected" else
                              "not reachable yet: retrying"),
                           self._resume_t or 0, "info" if outcome == "connected" else "warning",
                           {"endpoint": self.conn.endpoint, "security": self.conn.security.text,
                            "signals": list(self.signals), "fixed": list(self.fixed),
                            "connected": outcome == "connected",
                            "resume_t_ns": self._resume_t, "first_seq": self._seq,
                            "history_nodes": sum(self.link.history_ok)})
        self._last_value_ns = self.clock.monotonic_ns()  # idle counts from here

    def teardown(self) -> None:
        self.link.stop()
        for p in (self._raw_pub, self._sample_pub):
            if p is not None:
                p.close()

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(ticks=self.stats.ticks, raw_rows=self.stats.raw_rows, values=self.stats.values,
                 history_values=self.stats.history_values, late=self.stats.late,
                 not_numbers=self.stats.not_numbers, bad_values=self.stats.bad_values,
                 missing_ticks=self.book.missing_ticks, outages=self._outages(),
                 connects=self.link.connects, first_t_ns=self._first_t_ns,
                 last_t_ns=self._last_t_ns, next_seq=self._seq, signals=list(self.signals))
        if self.opts.measure_latency:
            r["latency_ns"] = list(self.latency_ns)
        return r

    def _outages(self) -> list[dict[str, Any]]:
        return [msgspec.to_builtins(o) for o in self.book.outages]

    # --- the loop -----------------------------------------------------------------------
    # One thread of its own (a runner may still drive pump_once): with 50 sources sharing
    # one thread on a loaded 2-core host, benchmarks/opcua.py --threads shared counted
    # values missing without any outage, not yet understood; a thread each lost none.
    shares_thread = False

    def poll(self, timeout_s: float) -> bool:
        running, worked = self.pump_once()
        if running and not worked:  # wait for the link (or the next check)
            self._inbox.ready.wait(min(timeout_s, 0.05))
        return running

    def pump_once(self) -> tuple[bool, bool]:
        """One pass without waiting: (still running, had work)."""
        if self._finished:
            return False, False
        if self.stop_requested:
            self._end(interrupted=True)
            return False, True
        if self.link.fatal is not None:
            raise self.link.fatal
        if self.link.crashed is not None:
            raise RuntimeError(f"opcua: the OPC UA link stopped: {self.link.crashed}")
        worked = self._drain()
        now = self.clock.monotonic_ns()
        if worked:
            self._last_value_ns = now
        idle_s = (now - self._last_value_ns) / 1e9
        live = self.link.connected and self.book.open is None
        final = False
        if self.opts.stop_after_idle_s is not None and live \
                and idle_s >= self.opts.stop_after_idle_s:
            final = True
        published = self._publish_ready(self._watermark(idle_s, live), final)
        if (final and not published) or self._past_end():
            self._end(interrupted=False)
            return False, True
        self.maybe_heartbeat()
        return True, worked or published

    def _past_end(self) -> bool:
        return self._end_ns is not None and self._last_t_ns is not None \
            and self._last_t_ns >= self._end_ns

    def _watermark(self, idle_s: float, live: bool) -> int:
        rs = self.resampler
        if rs.t_max is None:
            return np.iinfo(np.int64).min // 2
        w = rs.t_max - round(self.opts.watermark_lag_s * 1e9)
        if live and idle_s > self.opts.idle_grace_s:  # connected but nothing comes: stale
            w = max(w, rs.t_max + round((idle_s - self.opts.idle_grace_s) * 1e9))
        return int(w)

    def _drain(self) -> bool:
        n = 0
        worked = False
        box = self._inbox
        box.ready.clear()  # before draining: an item appended from now on wakes us again
        while box and n < self.opts.max_values_per_poll:
            item = box.popleft()
            worked = True
            if isinstance(item, Values):
                n += len(item.t_ns)
                self._take(item)
            elif isinstance(item, Lost):
                self._lost(item)
            elif isinstance(item, Restored):
                self._restored(item)
            elif isinstance(item, Note):
                self.publish_event(item.kind, item.text, self._last_t_ns or 0,
                                   item.severity, item.data)  # type: ignore[arg-type]
        return worked

    def _sid_of(self, code: int, text: str | None) -> int:
        key = (code, text)
        sid = self._sid.get(key)
        if sid is None:
            sid = len(self._status)
            self._sid[key] = sid
            self._status.append((status_name(code) if code else "Good", text))
        return sid

    def _take(self, item: Values) -> None:
        s = item.s
        texts = [None if v is None or isinstance(v, int | float) else str(v)[:40]
                 for v in item.values]
        sids = [self._sid_of(c, tx) for c, tx in zip(item.status, texts, strict=True)]
        recs, not_numbers = make_records(item.t_ns, item.values, item.status, sids,
                                         self._line, self.conv[s])
        self._line += len(recs)
        self.stats.values += len(recs)
        if item.history:
            self.stats.history_values += len(recs)
        self.stats.bad_values += int(np.count_nonzero(recs["qual"] == Q_BAD)) - not_numbers
        if not_numbers:
            self.stats.not_numbers += not_numbers
            self.dropped += not_numbers
            self._say("opcua.not_a_number", not_numbers,
                      f"opcua: {not_numbers} value(s) of {self.signals[s]} "
                      f"({self._tag_of[s]}) not a number (e.g. {texts[0]!r}); the tick's "
                      f"{self.signals[s]} is bad", {"signal": self.signals[s]},
                      int(recs["t"][-1]))
        if self._resume_t is not None:
            # after a restart: values up to the resume point only anchor the next tick (the
            # history read from before it; the current value a subscription starts with)
            old = recs["t"] <= self._resume_t
            if old.any():
                b = self.resampler.bufs[s]
                if len(b.recs) == 0:
                    b.recs = recs[old][-1:].copy()
                    b.raw_from = 1  # published before the restart
                    recs = recs[~old]
                elif item.history:
                    recs = recs[~old]
        late = self.resampler.push(s, recs)
        if late:
            self.stats.late += late
            self.dropped += late
            self._say("opcua.late", late, f"opcua: {late} value(s) of {self.signals[s]} at "
                      "or before the last published tick, not used",
                      {"signal": self.signals[s]}, self._last_t_ns or 0)

    def _say(self, kind: str, n: int, text: str, data: dict[str, Any], t_ns: int) -> None:
        c = self._counts.get(kind, 0) + n
        self._counts[kind] = c
        if worth_reporting(c, EVENTS_IN_FULL, 1000) or c // 1000 != (c - n) // 1000:
            self.publish_event(kind, text + f" ({c} so far)", t_ns, "warning",
                               {**data, "count": n, "total": c})

    def _lost(self, item: Lost) -> None:
        after = self.resampler.t_max if self._resume_t is None or \
            self.resampler.t_max is not None else self._resume_t
        was_open = self.book.open is not None
        o = self.book.begin(after, item.reason)
        if was_open:
            return
        self._lost_at_ns = self.clock.monotonic_ns()
        self.publish_event("opcua.outage", f"opcua: lost {self.conn.endpoint}: {item.reason}; "
                           "reconnecting (a fresh client)", after or 0, "alarm",
                           {"outage": o.index, "after_t_ns": after, "reason": item.reason,
                            "endpoint": self.conn.endpoint})

    def _restored(self, item: Restored) -> None:
        self._last_value_ns = self.clock.monotonic_ns()  # idle counts while live only
        if self.book.open is None:
            return
        until = item.first_live_t_ns if item.first_live_t_ns is not None else \
            (self.resampler.t_max or 0)
        o = self.book.end(until, item.history, item.backfilled, item.wall_s)
        self._pending_report = o.index
        self.publish_event(
            "opcua.restored", f"opcua: {self.conn.endpoint} back after {item.wall_s:.1f} s; "
            f"outage {o.index} spans plant time {_iso(o.after_t_ns)} to {_iso(o.until_t_ns)}; "
            f"history: {item.history} ({item.backfilled} values back-filled in {item.pages} "
            "requests)", until, "info",
            {"outage": o.index, "after_t_ns": o.after_t_ns, "until_t_ns": o.until_t_ns,
             "history": item.history, "backfilled": item.backfilled, "pages": item.pages,
             "wall_s": round(item.wall_s, 3)})

    _pending_report: int | None = None

    def _report_missing(self) -> None:
        """Once the ticks of a closed outage have been published: how many were missing."""
        i = self._pending_report
        if i is None or self._last_t_ns is None:
            return
        o = self.book.outages[i]
        if o.until_t_ns is None or self._last_t_ns < o.until_t_ns:
            return
        self._pending_report = None
        if o.after_t_ns is None:  # before the first value: no tick was due
            return
        self.publish_event(
            "opcua.gap", f"opcua: outage {o.index}: {o.missing_ticks} ticks without any data "
            f"(skipped; seq jumps by as many)"
            + (" -- history filled the rest" if o.backfilled else ""),
            o.until_t_ns, "warning" if o.missing_ticks else "info",
            {"outage": o.index, "missing_ticks": o.missing_ticks, "after_t_ns": o.after_t_ns,
             "until_t_ns": o.until_t_ns, "backfilled": o.backfilled,
             "total_missing": self.book.missing_ticks})

    def _publish_ready(self, watermark: int, final: bool) -> bool:
        rs = self.resampler
        assert self._sample_pub is not None
        if self.book.open is not None and not final:
            # ticks after the last value before the outage wait for it to close
            watermark = min(watermark, (self.book.open.after_t_ns or watermark))
        out = rs.ready(watermark, final=final, max_ticks=self.opts.max_ticks_per_poll)
        if out is None:
            return False
        if self._end_ns is None and self.opts.end is not None:
            spec = parse_time_spec(self.opts.end, self.tagmap.source.timezone)
            self._end_ns = spec.resolve(int(out.t_ns[0]))
        keep = self.book.filter(out.t_ns, out.quality)
        sig_names = self.signals
        vals = np.where(np.isnan(out.values), None, out.values).tolist()  # type: ignore[call-overload]
        qn = _QNAMES[out.quality].tolist()
        raw = out.raw
        r_t = raw["t"].tolist()
        r_v = np.where(np.isnan(raw["value"]), None, raw["value"]).tolist()  # type: ignore[call-overload]
        r_rv = np.where(np.isnan(raw["raw"]), None, raw["raw"]).tolist()  # type: ignore[call-overload]
        r_sid = raw["sid"].tolist()
        r_sig = out.raw_signal.tolist()
        j = 0
        pub_raw = self._raw_pub
        keep_l = keep.tolist()
        fixed_v, fixed_q = self.fixed, dict.fromkeys(self.fixed, QUALITIES[Q_SUBSTITUTED])
        for i, t in enumerate(out.t_ns.tolist()):
            if self._end_ns is not None and t > self._end_ns:
                break
            end = out.raw_end[i]
            while j < end:
                if pub_raw is not None:
                    s = r_sig[j]
                    status, text = self._status[r_sid[j]]
                    pub_raw.put(encode(RawPoint(
                        t_ns=r_t[j], tag=self._tag_of[s], signal=sig_names[s], value=r_v[j],
                        status=status, seq=self._raw_seq, line=0, raw_value=r_rv[j],
                        text=text)))
                    self._raw_seq += 1
                j += 1
            if keep_l[i]:
                values: dict[str, float | None] = dict(zip(sig_names, vals[i], strict=True))
                quality = dict(zip(sig_names, qn[i], strict=True))
                if fixed_v:  # the tag map's fixed values, as the reader gives them
                    values.update(fixed_v)
                    quality.update(fixed_q)
                self._sample_pub.put(encode(PlantSample(
                    t_ns=t, seq=self._seq, values=values, quality=quality, source=NAME)))
                arr = self.link.arrivals
                if arr is not None and (a := arr.pop(t, None)) is not None:
                    self.latency_ns.append(time.monotonic_ns() - a)
                self.stats.ticks += 1
                self.processed += 1
                if self._first_t_ns is None:
                    self._first_t_ns = t
            self._seq += 1  # the tick number: a skipped tick leaves a seq gap
            self.last_t_ns = t
            self._last_t_ns = t
        self.stats.raw_rows = self._raw_seq
        self._report_missing()
        return True

    def _end(self, interrupted: bool) -> None:
        if self._finished:
            return
        self._finished = True
        t = self._last_t_ns or 0
        data = {"last_seq": self._seq - 1, "last_t_ns": t, "ticks": self.stats.ticks,
                "raw_rows": self._raw_seq, "interrupted": interrupted,
                "missing_ticks": self.book.missing_ticks, "outages": len(self.book.outages),
                "late": self.stats.late, "not_numbers": self.stats.not_numbers,
                "source": NAME}
        self.end_stream(t, f"opcua ended after {self.stats.ticks} ticks, "
                        f"{len(self.book.outages)} outages, {self.book.missing_ticks} "
                        "missing ticks" + (" (interrupted)" if interrupted else ""), data,
                        {"ticks": self.stats.ticks, "raw_rows": self._raw_seq,
                         "missing_ticks": self.book.missing_ticks,
                         "outages": self._outages()})


def _iso(t_ns: int | None) -> str:
    if t_ns is None:
        return "(start)"
    return (_EPOCH + timedelta(microseconds=t_ns // 1000)).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> OpcuaSource:
    """Factory of the stage (services.runtime.topology)."""
    return OpcuaSource(cfg, bus, clock)


def subscribed(tm: TagMap) -> tuple[str, ...]:
    """The signals of an OPC UA tag map that have a node (the fixed-value ones have none)."""
    return tuple(s for s in SIGNALS if s in tm.signals and tm.signals[s].value is None)


def preflight(cfg: RunConfig, timeout_s: float = 15.0) -> None:
    """``hrsg up``'s check before it starts any child (the stage's ``preflight``): load the
    tag map and connect once (endpoint, security, login, nodes, data types), then
    disconnect. Raises InputError on bad configuration; a server that does not answer
    passes (the service retries)."""
    opts = OpcuaOptions.from_run(cfg)
    tm, conn = load_opcua_tagmap(opts.tags)
    quick = msgspec.structs.replace(opts, backoff_initial_s=0.1, backoff_max_s=0.1)
    link = OpcuaLink(tm, conn, subscribed(tm), quick, Inbox())
    link.check_only = True
    link.start()
    try:
        link.wait_first(timeout_s)
        if link.fatal is not None:
            raise link.fatal
    finally:
        link.stop()


__all__ = ["OpcuaLink", "OpcuaOptions", "OpcuaSource", "build", "preflight", "subscribed",
           "tagmap"]
