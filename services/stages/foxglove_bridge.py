"""Foxglove bridge: every stream of a unit, live, on a Foxglove WebSocket (foxglove-sdk 0.30).

``hrsg replay ... --foxglove [HOST:]PORT`` and ``[services.foxglove] listen = "HOST:PORT"``
under ``hrsg up`` run this service. It subscribes to ``hrsg/<unit>/**`` and logs every
message it is allowed to show on a Foxglove channel:

- one channel per key (topic = the key, as in the MCAP), message encoding ``json``, schema
  the JSON Schema the recorder registers (same name, encoding ``jsonschema``, same bytes);
  a key without a known schema gets a schemaless JSON channel. Payloads go out byte for
  byte as they crossed the bus; ``log_time`` follows the recorder's rule (``t_ns``; a
  heartbeat without one the wall clock; unreadable: the previous one), so the bundled
  layout (timestamps = receive time) plots a live session as it plots the MCAP file;
- the channels of the run's streams are declared when the server starts, so a client that
  connects before the data subscribes to everything from the first message on;
- latched values: the last message of each slow stream (``latched_streams``: gains) and
  the last setup event of each kind and source (``latched_events``: model, replay start,
  ...) are sent to a client when it subscribes (to that client only), so one that joins
  late sees the run's model and gains at once;
- an allow-list (``topics``: stream names or key expressions; empty = every stream);
- per client, a bounded backlog (``backlog`` messages, the SDK's ``message_backlog_size``):
  when a client does not keep up, the SDK drops its oldest queued data for that client.
  Logging never waits for a client, so a slow or stuck client never slows the pipeline
  (benchmarks/foxglove_bridge.py). The SDK does not count its drops; it says when a
  client's outbox is full (at most every 30 s) and when clients come and go: the bridge
  turns that into Events ``foxglove.lagging`` (with how often it was reported) and
  ``foxglove.client`` (connected, disconnected), and counts them in its result;
- for a file replay, Foxglove's playback controls (the ``playbackControl`` capability,
  the file's time range): play, pause, seek and speed map onto the replay's control
  queryable ``hrsg/<unit>/replay/control`` (resume, pause, seek ``t_ns``, rate); the
  replay's state (playing, paused, ended; time; speed) is broadcast back. A backwards seek
  makes the replay shift its time forward (``t_ns`` keeps increasing on the bus); the
  bridge maps each pass back to file time (from the ``replay.pass`` events), so
  Foxglove's timeline stays within the file's range. Live sessions advertise the
  ``time`` capability instead (the newest sample time, at most every ``state_period_s``).

The bridge ends like a recorder: once every other service of the run has ended (or
vanished), after a short drain (``drain_s``) so the clients' queues empty; a live session
runs until stopped.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Any, cast

import msgspec

import schemas
from pipeline.errors import UsageError
from services.runtime.config import RunConfig, format_t_ns, parse_time_spec
from services.runtime.liveness import REPLAY_END_KIND, EventHead, Liveness
from services.runtime.loader import Options, options
from services.runtime.service import Service
from services.runtime.topology import ALL_STREAMS, topology_of
from services.transport import keys
from services.transport.bus import Bus, Subscription
from services.transport.clock import Clock

log = logging.getLogger(__name__)

NAME = "foxglove"
DRAIN_PER_POLL = 4096  # messages handled per poll() at most
STATUS_EVERY_S = 1.0  # query the replay's control status this often (pause, end) [s]
SDK_LOGGER = "foxglove"  # the SDK's Rust log records arrive under this logger name
DEFAULT_LATCHED_EVENTS = ("replay.start", "model.ready", "model.warmup", "leak.setup",
                          "tail.start")
PASS_KIND = "replay.pass"  # a source's new pass (loop, backwards seek): data.shift_ns


class FoxgloveOptions(Options, frozen=True):
    """``[services.foxglove]`` (site TOML) or ``hrsg replay --foxglove [HOST:]PORT``."""

    listen: str | None = None  # "[HOST:]PORT": sets host and port (what --foxglove gives)
    host: str = "127.0.0.1"  # interface to listen on ("0.0.0.0": every interface)
    port: int = 8765  # TCP port; 0 = any free port (the result says which)
    topics: tuple[str, ...] = ()  # allow-list: stream names ("sample") or key expressions
    #                               ("hrsg/u1/health/*"); empty = every stream of the unit
    latched_streams: tuple[str, ...] = ("gains",)  # slow streams: last value to late joiners
    latched_events: tuple[str, ...] = DEFAULT_LATCHED_EVENTS  # event kinds latched per source
    backlog: int = 8192  # per-client queue of the SDK [messages]; oldest dropped when full
    #                      (about 3 s of every stream of a 300x replay, over 10 min live)
    playback: bool = True  # file replays: offer play/pause/seek/speed from Foxglove
    state_period_s: float = 0.25  # playback state / time broadcast period (wall clock) [s]
    drain_s: float = 0.5  # after the run ended: let the clients' queues empty [s]
    name: str = "hrsg"  # server name shown by Foxglove

    def __post_init__(self) -> None:
        where = f"[services.{NAME}]"
        if self.listen is not None:
            try:
                parse_listen(self.listen)
            except UsageError:
                raise ValueError(f"{where} listen: {self.listen!r} is not [HOST:]PORT (e.g. "
                                 "8765 or 127.0.0.1:8765)") from None
        if not 0 <= self.port <= 65535:
            raise ValueError(f"{where} port: {self.port} is not a TCP port (0 to 65535)")
        if self.backlog < 1:
            raise ValueError(f"{where} backlog: must be >= 1 (messages per client)")
        if not self.state_period_s > 0:
            raise ValueError(f"{where} state_period_s: must be > 0")
        if not self.drain_s >= 0:
            raise ValueError(f"{where} drain_s: must be >= 0")

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) to listen on: ``listen`` when given, else ``host`` and ``port``."""
        return parse_listen(self.listen) if self.listen is not None else (self.host,
                                                                           self.port)

    @classmethod
    def from_run(cls, cfg: RunConfig) -> FoxgloveOptions:
        return options(cfg, NAME, cls)


def parse_listen(text: str) -> tuple[str, int]:
    """``"8765"`` -> (127.0.0.1, 8765); ``"0.0.0.0:8765"`` -> (0.0.0.0, 8765)."""
    s = str(text).strip()
    host, sep, port = s.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", s
    host = host.strip("[]") or "127.0.0.1"
    if not re.fullmatch(r"\d{1,5}", port) or int(port) > 65535:
        raise UsageError(f"{text!r}: expected [HOST:]PORT, e.g. 8765 or 127.0.0.1:8765")
    return host, int(port)


# ---------------------------------------------------------------------------------------
# Pure parts: time map, latch store, allow-list


class PassMap:
    """Published time -> file time across replay passes.

    Pass ``p`` starts at published time ``T_p`` with shift ``s_p`` (``replay.pass`` events:
    the event's ``t_ns`` and ``data.shift_ns``); a message at published ``t`` belongs to the
    last pass with ``T_p <= t`` (published time only increases), so its file time is
    ``t - s_p``. Pass 0 has shift 0.
    """

    def __init__(self) -> None:
        self._starts: list[int] = []
        self._shifts: list[int] = []

    def add(self, start_t_ns: int, shift_ns: int) -> None:
        if self._starts and start_t_ns < self._starts[-1]:
            return  # out of order: ignore (published time only increases)
        self._starts.append(start_t_ns)
        self._shifts.append(shift_ns)

    def file_time(self, t_ns: int) -> int:
        i = bisect_right(self._starts, t_ns) - 1
        return t_ns - (self._shifts[i] if i >= 0 else 0)


@dataclass
class LatchStore:
    """The last message of each latched stream key, and the last event of each latched
    (source, kind); what a client that subscribes late is sent first (oldest first)."""

    streams: frozenset[str]  # stream names (``gains``)
    event_kinds: frozenset[str]  # event kinds (``model.ready``)
    by_key: dict[str, tuple[bytes, int]] = field(default_factory=dict)  # key -> (payload, t)
    events: dict[tuple[str, str], tuple[bytes, int, int]] = field(default_factory=dict)
    _order: int = 0

    def offer(self, key: str, stream: str | None, payload: bytes, log_time_ns: int,
              event: tuple[str, str] | None = None) -> None:
        """Remember a message if it is latched. ``event``: (source, kind) of an Event."""
        if stream in self.streams:
            self.by_key[key] = (payload, log_time_ns)
        elif event is not None and event[1] in self.event_kinds:
            self._order += 1
            self.events[event] = (payload, log_time_ns, self._order)

    def for_key(self, key: str, event_key: str) -> list[tuple[bytes, int]]:
        """What to send a new subscriber of ``key`` (``event_key``: the unit's event key)."""
        if key == event_key:
            return [(p, t) for p, t, _ in sorted(self.events.values(), key=lambda x: x[2])]
        hit = self.by_key.get(key)
        return [] if hit is None else [hit]


def allowed(key: str, topics: tuple[str, ...]) -> bool:
    """The allow-list: empty = everything; else a stream name or a key expression."""
    if not topics:
        return True
    stream = keys.stream_name(key)
    for t in topics:
        if "/" in t:
            if keys.intersects(t, key):
                return True
        elif t == stream:
            return True
    return False


class _Stamp(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0


_stamp = msgspec.json.Decoder(_Stamp)


# ---------------------------------------------------------------------------------------
# The SDK's own reports (client lifecycle, full outboxes)


_REGISTERED = re.compile(r"Registered client (\S+)")
_UNREGISTERED = re.compile(r"Unregistered client (\S+)")
_FULL = re.compile(r"outbox for client (\S+) full")


class _SdkReports(logging.Handler):
    """Collects the SDK's log records about clients (thread-safe queue)."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.q: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        for kind, rx in (("connected", _REGISTERED), ("disconnected", _UNREGISTERED),
                         ("lagging", _FULL)):
            m = rx.search(msg)
            if m:
                self.q.put((kind, m.group(1)))
                return


_reports_lock = threading.Lock()
_reports: _SdkReports | None = None


def _sdk_reports() -> _SdkReports:
    """One handler per process on the SDK's logger (its logging is process-wide)."""
    global _reports
    with _reports_lock:
        if _reports is None:
            import foxglove

            _reports = _SdkReports()
            lg = logging.getLogger(SDK_LOGGER)
            lg.addHandler(_reports)
            lg.setLevel(logging.INFO)
            lg.propagate = False  # the SDK's INFO lines are ours to report, not to print
            foxglove._foxglove_py.enable_logging(logging.INFO)  # no basicConfig side effect
        return _reports


# ---------------------------------------------------------------------------------------
# Time range of a file replay (Foxglove's timeline)


def replay_span(cfg: RunConfig) -> tuple[int, int] | None:
    """First and last tick (file time, UTC ns) the run's replay will play, within its
    ``--start``/``--end`` window; None without a replay. Opens the input through the
    replay's own tick sources (:func:`services.storage.sources.open_source`): a historian
    file's tick grid is known once the reader starts its second pass (one tick read); an
    MCAP's from its manifest, or from its sample topic."""
    if cfg.replay is None:
        return None
    from services.storage.sources import open_source

    r = cfg.replay
    opened = open_source(r.file, r.tags, cfg.unit)
    first: int | None
    last: int | None
    try:
        if opened.kind == "mcap":
            first, last = _mcap_sample_span(r.file, keys.sample(cfg.unit))
        else:
            src = opened.open()
            gen = iter(src.iter_batches(max_ticks=1))
            try:
                next(gen, None)
                acc = getattr(src, "accounting", None)
                first = getattr(acc, "first_tick_ns", None)
                last = getattr(acc, "last_tick_ns", None)
            finally:
                getattr(gen, "close", lambda: None)()
                close = getattr(src, "close", None)
                if close is not None:
                    close()
    finally:
        opened.close()
    if first is None or last is None:
        return None
    tz = opened.timezone
    lo = first if r.start is None else max(first, parse_time_spec(r.start, tz).resolve(first))
    hi = last if r.end is None else min(last, parse_time_spec(r.end, tz).resolve(first))
    return (lo, max(lo, hi))


def _mcap_sample_span(path: str, topic: str) -> tuple[int | None, int | None]:
    from services.storage.mcap_store import iter_messages, manifest_path

    mp = manifest_path(path)
    if mp.exists():
        try:
            st = json.loads(mp.read_text()).get("topics", {}).get(topic)
            if st and st.get("first_t_ns") is not None:
                return int(st["first_t_ns"]), int(st["last_t_ns"])
        except (json.JSONDecodeError, ValueError, TypeError):
            pass
    first = last = None
    for m in iter_messages(path, topics=[topic], partial_ok=True):
        t = _stamp.decode(m.payload).t_ns
        first = t if first is None else first
        last = t
    return first, last


# ---------------------------------------------------------------------------------------
# The service


class FoxgloveBridge(Service):
    """Serves the unit's streams to Foxglove (module docstring)."""

    name = NAME
    consumes_own_output = True  # subscribes to hrsg/<unit>/**, its own events included

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = FoxgloveOptions.from_run(cfg)
        self.host, self.port = self.opts.address  # port: the one bound once set up
        topo = topology_of(cfg)
        # What it waits for: every service of the run that ends with the stream, i.e. all
        # but those that read every stream (the recorder, this bridge: they end after).
        self.expected = {n for n in cfg.services if n != self.name
                         and ALL_STREAMS not in topo.stage(n).inputs}
        self.sources = topo.sources()  # whose replay.pass events shift the time map
        self.liveness: Liveness | None = None  # fed the events it forwards (setup)
        self.event_key = keys.event(self.unit)
        self.sample_key = keys.sample(self.unit)
        self.latch = LatchStore(frozenset(self.opts.latched_streams),
                                frozenset(self.opts.latched_events))
        self._latch_lock = threading.Lock()
        self._controls: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.passes = PassMap()
        self._ctx: Any = None
        self._server: Any = None
        self._channels: dict[str, Any] = {}  # key -> foxglove Channel, or None (not allowed)
        self._sub: Subscription | None = None
        self._last_log_ns = 0
        self._last_file_t_ns: int | None = None
        self._span: tuple[int, int] | None = None
        self.playback = False
        self._replay_status: dict[str, Any] = {}
        self._next_state_ns = 0
        self._next_status_ns = 0
        self._state_sent: tuple[Any, ...] | None = None
        self._drain_until_ns: int | None = None
        self.forwarded = 0  # messages logged to the SDK, health excluded
        self.health_forwarded = 0
        self.latched_sent = 0  # latched messages sent to late subscribers
        self.clients_seen: set[str] = set()
        self.lagging_reports: dict[str, int] = {}  # client address -> outbox-full reports
        self.controls_applied = 0
        self.control_errors = 0
        self._reports: _SdkReports | None = None

    # --- lifecycle ------------------------------------------------------------------
    def setup(self) -> None:
        import foxglove
        from foxglove.websocket import Capability

        self._reports = _sdk_reports()
        if self.opts.playback and self.cfg.replay is not None and not self.cfg.replay.loop:
            self._span = replay_span(self.cfg)
            self.playback = self._span is not None
        self._ctx = foxglove.Context()
        caps = [] if self.playback else [Capability.Time]
        try:
            self._server = foxglove.start_server(
                name=self.opts.name, host=self.host, port=self.port,
                capabilities=caps, server_listener=cast(Any, _Listener(self)),
                context=self._ctx,
                playback_time_range=self._span if self.playback else None,
                message_backlog_size=self.opts.backlog)
        except Exception as exc:  # the SDK raises its own error types (port in use, ...)
            raise UsageError(
                f"foxglove: cannot listen on {self.host}:{self.port}: {exc} "
                "(choose another port with --foxglove [HOST:]PORT or [services.foxglove] "
                "listen)") from None
        self.port = int(self._server.port)
        log.info("foxglove: serving ws://%s:%s%s", self.host, self.port,
                 " (playback controls)" if self.playback else "")
        for key in self._declared_keys():
            self._channel(key)
        self.liveness = Liveness(self.bus, self.unit, self.clock, events=False)
        self._sub = self.bus.subscribe(keys.unit_all(self.unit), capacity=8192)

    def _declared_keys(self) -> list[str]:
        """The run's streams (what its services declare they publish, in the topology's
        stream order, and events), then each service's health: declared at start so an
        early client subscribes to them all. Leaves out what the replay's options say it
        will not publish: ``raw`` without raw rows, ``disturbance`` outside twin mode."""
        topo = topology_of(self.cfg)
        made = {o for n in self.cfg.services for o in topo.stage(n).outputs}
        r = self.cfg.replay
        if r is not None and not r.raw:
            made.discard("raw")
        if self.cfg.mode != "twin":
            made.discard("disturbance")
        names = [st.name for st in topo.streams if st.name in made or st.name == "event"]
        return ([keys.stream(self.unit, n) for n in names]
                + [keys.health(self.unit, s) for s in self.cfg.services])

    def _channel(self, key: str) -> Any:
        if key in self._channels:
            return self._channels[key]
        ch = None
        if allowed(key, self.opts.topics):
            from foxglove import Channel, Schema

            name = keys.schema_name(key)
            schema = None
            if name is not None and name in schemas.names():
                schema = Schema(name=name, encoding="jsonschema", data=schemas.load_bytes(name))
            ch = Channel(key, schema=schema, message_encoding="json", context=self._ctx)
        self._channels[key] = ch
        return ch

    def teardown(self) -> None:
        if self._sub is not None:
            self._sub.close()
        if self.liveness is not None:
            self.liveness.close()
        if self._server is not None:
            self._server.stop()
            self._server = None
        self._report_sdk()

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(port=self.port, playback=self.playback, span=self._span,
                 forwarded=self.forwarded, health_forwarded=self.health_forwarded,
                 latched_sent=self.latched_sent, clients=sorted(self.clients_seen),
                 lagging_reports=dict(self.lagging_reports),
                 controls_applied=self.controls_applied, control_errors=self.control_errors,
                 ended=sorted(self.ended_services), lost=sorted(self.lost_services))
        return r

    # --- the loop -------------------------------------------------------------------
    def poll(self, timeout_s: float) -> bool:
        sub = self._sub
        assert sub is not None
        assert self.liveness is not None
        self.liveness.update()
        r = sub.recv(min(timeout_s, 0.02))
        n = 0
        while r is not None:
            self._forward(r.key, r.payload)
            n += 1
            if n >= DRAIN_PER_POLL:
                break
            r = sub.try_recv()
        self._apply_controls()
        self._broadcast_state()
        self._report_sdk()
        return not self._should_finish()

    def _forward(self, key: str, payload: bytes) -> None:
        stream = keys.stream_name(key)
        try:
            t = _stamp.decode(payload).t_ns
        except (msgspec.DecodeError, msgspec.ValidationError):
            t = -1
        if t <= 0:  # the recorder's rule (services/stages/recorder.py)
            t = (self.clock.wall_ns() if (stream == "health" and t == 0)
                 or self._last_log_ns == 0 else self._last_log_ns)
        self._last_log_ns = t
        event = None
        if stream == "event":
            ev = self._on_event(payload)
            if ev is not None:
                event = (ev.source, ev.kind)
        elif stream == "sample" and t > self.last_t_ns:
            self.last_t_ns = t
        log_t = self.passes.file_time(t) if self.playback and stream != "health" else t
        if stream == "sample":
            self._last_file_t_ns = log_t
        ch = self._channels.get(key)
        if ch is None and key not in self._channels:
            ch = self._channel(key)
        with self._latch_lock:  # remembered and logged as one step (on_subscribe)
            self.latch.offer(key, stream, payload, log_t, event)
            if ch is None:
                return
            ch.base.log(payload, log_t)  # never waits: the SDK queues per client, lossy
        if stream == "health":
            self.health_forwarded += 1
        else:
            self.forwarded += 1
            self.processed = self.forwarded

    def _on_event(self, payload: bytes) -> EventHead | None:
        """An event on its way to the clients: the end protocol (``service.end``,
        ``replay.end``) and the sources' passes (the time map)."""
        assert self.liveness is not None
        head = self.liveness.note_event(payload)
        if head is None:
            return None
        if head.kind == PASS_KIND and head.source in self.sources:
            self.passes.add(head.t_ns, int(head.data.get("shift_ns", 0)))
        elif head.kind == REPLAY_END_KIND:
            self.note_event(payload)  # Service.replay_end: the playback state "ended"
        return head

    @property
    def ended_services(self) -> set[str]:
        """Services that published ``service.end``."""
        return set() if self.liveness is None else self.liveness.ended & self.expected

    @property
    def lost_services(self) -> set[str]:
        """Expected services whose token went without ``service.end`` (and is not back)."""
        return set() if self.liveness is None else self.liveness.lost() & self.expected

    def _should_finish(self) -> bool:
        if self.force_requested:
            self._finish()
            return True
        now = self.clock.monotonic_ns()
        if self._drain_until_ns is not None:
            if now >= self._drain_until_ns:
                self._finish()
                return True
            return False
        live = self.liveness
        done = bool(self.expected) and live is not None and live.settled(self.expected)
        if done or self.stop_requested:
            self._drain_until_ns = now + round(self.opts.drain_s * 1e9)
            self._broadcast_state(force=True)
        return False

    def _finish(self) -> bool:
        self.finish(self.last_t_ns, {"forwarded": self.forwarded,
                                     "latched_sent": self.latched_sent})
        return True

    # --- late joiners -----------------------------------------------------------------
    def on_subscribe(self, client_id: int, topic: str) -> None:
        """From the SDK's thread, once the client's subscription is in place: send it the
        latched values of ``topic`` now, to that client only. Under the latch lock, which
        :meth:`_forward` holds from remembering a message to logging it: the latched copy
        is the newest message logged, so it never comes after a newer one; a live message
        that raced the subscription may come twice (live, then latched), never older."""
        ch = self._channels.get(topic)
        if ch is None:
            return
        with self._latch_lock:
            items = self.latch.for_key(topic, self.event_key)
            for payload, t in items:
                # The SDK gives each client a sink of its own whose id equals the client's
                # id (foxglove-sdk 0.30: ClientId::next and SinkId::next both advance once
                # per connection, and this process opens no other sink); tests/foxglove
                # checks that no other client receives these.
                ch.base.log(payload, t, client_id)
            self.latched_sent += len(items)

    # --- playback control ---------------------------------------------------------------
    def on_control(self, req: Any) -> Any:
        """From the SDK's thread: queue a PlaybackControlRequest for the loop and answer
        with the state it asks for (the SDK requires an answer; the loop broadcasts the
        replay's own state once it has applied the request)."""
        from foxglove.websocket import PlaybackCommand, PlaybackState, PlaybackStatus

        self._controls.put(req)
        status = (PlaybackStatus.Paused if req.playback_command == PlaybackCommand.Pause
                  else PlaybackStatus.Playing)
        t = req.seek_time if req.seek_time is not None else (self._last_file_t_ns or (
            self._span[0] if self._span else 0))
        return PlaybackState(status=status, current_time=int(t),
                             playback_speed=float(req.playback_speed),
                             did_seek=req.seek_time is not None, request_id=req.request_id)

    def _replay_query(self, body: dict[str, Any]) -> dict[str, Any] | None:
        replies = self.bus.get(keys.replay_control(self.unit), json.dumps(body).encode(),
                               timeout_s=2.0)
        for rep in replies:
            try:
                data = json.loads(rep.payload)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if rep.ok and isinstance(data, dict):
                self._replay_status = data
                return data
            self.control_errors += 1
            log.warning("foxglove: replay control %s refused: %s", body, data)
            return None
        return None

    def _apply_controls(self) -> None:
        from foxglove.websocket import PlaybackCommand

        while True:
            try:
                req = self._controls.get_nowait()
            except queue.Empty:
                return
            seek = req.seek_time
            if seek is not None:
                self._replay_query({"op": "seek", "t_ns": int(seek)})
            speed = float(req.playback_speed)
            if speed > 0 and self._replay_status.get("speed") != speed:
                self._replay_query({"op": "rate", "speed": speed})
            op = "pause" if req.playback_command == PlaybackCommand.Pause else "resume"
            self._replay_query({"op": op})
            self.controls_applied += 1
            self._send_state(req.request_id, did_seek=seek is not None,
                             at=None if seek is None else int(seek))

    def _state_tuple(self) -> tuple[Any, int, float]:
        from foxglove.websocket import PlaybackStatus

        st = self._replay_status
        if st.get("finished") or self.replay_end is not None:
            status = PlaybackStatus.Ended
        elif st.get("paused"):
            status = PlaybackStatus.Paused
        else:
            status = PlaybackStatus.Playing
        t = self._last_file_t_ns if self._last_file_t_ns is not None else (
            self._span[0] if self._span else 0)
        speed = float(st.get("speed") or 1.0)
        return status, int(t), speed

    def _send_state(self, request_id: str | None, did_seek: bool = False,
                    at: int | None = None) -> None:
        from foxglove.websocket import PlaybackState

        if self._server is None:
            return
        status, t, speed = self._state_tuple()
        self._server.broadcast_playback_state(PlaybackState(
            status=status, current_time=t if at is None else at, playback_speed=speed,
            did_seek=did_seek, request_id=request_id))
        self._state_sent = (status, speed)

    def _broadcast_state(self, force: bool = False) -> None:
        if self._server is None:
            return
        now = self.clock.monotonic_ns()
        if not force and now < self._next_state_ns:
            return
        self._next_state_ns = now + round(self.opts.state_period_s * 1e9)
        if not self.playback:
            if self.last_t_ns:
                self._server.broadcast_time(self.last_t_ns)
            return
        if force or now >= self._next_status_ns:
            self._next_status_ns = now + round(STATUS_EVERY_S * 1e9)
            if not self._replay_status.get("finished") and self.replay_end is None:
                self._replay_query({"op": "status"})
        self._send_state(None)

    # --- the SDK's reports ----------------------------------------------------------------
    def _report_sdk(self) -> None:
        rep = self._reports
        if rep is None:
            return
        while True:
            try:
                kind, addr = rep.q.get_nowait()
            except queue.Empty:
                return
            t = self.last_t_ns
            if kind == "lagging":
                n = self.lagging_reports[addr] = self.lagging_reports.get(addr, 0) + 1
                self.dropped += 1
                self.publish_event(
                    "foxglove.lagging", f"foxglove client {addr} does not keep up: its queue "
                    f"of {self.opts.backlog} messages is full, its oldest data is dropped "
                    f"(reported {n} time(s); the SDK reports at most every 30 s)", t,
                    "warning", {"client": addr, "reports": n, "backlog": self.opts.backlog})
            else:
                self.clients_seen.add(addr)
                self.publish_event(
                    "foxglove.client", f"foxglove client {addr} {kind} (at plant time "
                    f"{format_t_ns(t) if t else '-'})", t, "info",
                    {"client": addr, "state": kind})


class _Listener:
    """foxglove.websocket.ServerListener: hands requests to the bridge's loop."""

    def __init__(self, bridge: FoxgloveBridge) -> None:
        self.bridge = bridge

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.bridge.on_subscribe(int(client.id), str(channel.topic))

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None

    def on_playback_control_request(self, request: Any) -> Any:
        return self.bridge.on_control(request)


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> FoxgloveBridge:
    """Factory of the stage (services.runtime.topology)."""
    return FoxgloveBridge(cfg, bus, clock)
