"""Recorder service: every stream under ``hrsg/**``, as it crossed the bus, into MCAP.

- One channel per key expression (topic = the key), its JSON Schema registered
  (``jsonschema``; messages ``json``); a key with no known schema is recorded schemaless.
- Payload bytes are written as received, never re-encoded. An event received again byte
  for byte (the supervisor re-publishes, at least once, what it sent while it could not
  see the recorder) is recorded once and counted (``duplicate_events``).
- ``log_time = publish_time = t_ns`` of the message (event time). A Heartbeat whose
  ``t_ns`` is 0 (sent before its service saw any tick) gets the wall clock instead; a
  payload without a readable ``t_ns`` gets the last log time written (or the wall clock if
  none yet), so the file stays in arrival order.
- At the start of every file: a metadata record ``hrsg.run`` (run id, command line,
  resolved config, software version, input SHA-256, tag map) and the config and tag map as
  attachments. Chunks are closed at least every ``flush_period_s`` of wall time, so a
  SIGKILL loses at most about that much. Split by size or recorded duration on request.
- Finishes when every other service of the run has published ``service.end`` (or lost its
  liveliness token: :class:`~services.runtime.liveness.Liveness`, fed the events it
  records), or after a stop request once that is done or ``drain_timeout_s`` passed; then
  writes the summary and the audit manifest beside each file. A service whose token comes
  back (restarted under ``hrsg up``) is no longer counted as lost.
- ``[services.recorder] mode = "ring"`` (:class:`RecorderOptions`): nothing is written
  but snapshots around trigger events (``snapshot_on``), from ``before`` ahead of each to
  ``after`` past the last, one MCAP each (:mod:`services.storage.ring_store`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from typing import Any

import msgspec

from pipeline import __version__, ring
from pipeline.errors import UsageError
from services.runtime.config import RunConfig, parse_time_spec, run_period_s, to_dict
from services.runtime.liveness import Liveness
from services.runtime.loader import Options, options
from services.runtime.service import Service
from services.runtime.topology import topology_of
from services.storage.mcap_store import Recording, RecordingHeader
from services.storage.ring_store import RingSink
from services.transport import keys
from services.transport.bus import Bus, Subscription
from services.transport.clock import Clock

DRAIN_PER_POLL = 8192  # messages handled per poll() at most
TRICKLE = 2048  # a poll that took fewer messages than this drained a steady trickle: then
BATCH_WAIT_S = 10e-3  # wait this long before the next look, so messages are taken in
#                      batches: every wake-up takes the interpreter lock from the stream
#                      services (a 2 h twin: ~10,000 wake-ups a second otherwise) [s]
LOST_QUIET_S = 0.5  # after a service vanished without service.end: wait for stragglers [s]


class _Stamp(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0


_stamp = msgspec.json.Decoder(_Stamp)

RING_GRACE_S = 600.0  # ring mode: a paced stream further behind the samples than this [s] ...
RING_GRACE_TICKS = 8192  # ... or this many ticks, whichever is longer, is taken for stopped:
#                          far beyond the lag of a joined service at full speed (its
#                          4,096-sample queue and 1,024 read ahead)
RING_SLACK_S = 60.0  # ring mode: a message may be stamped this far ahead of its stream [s]
RING_SLACK_TICKS = 4  # ... or this many ticks (raw rows come before their tick's sample)


class RecorderOptions(Options, frozen=True):
    """``[services.recorder]``: how the recorder writes (``[record]`` says where)."""

    mode: str = "file"  # file: every stream into [record] out; ring: snapshots only
    snapshot_on: tuple[str, ...] = ("leak.confirmed",)  # ring: Event kinds that trigger
    before: str | float = "10m"  # ring: plant time kept ahead of a trigger (90s, 10m, 1h;
    #                              a number: seconds)
    after: str | float = "30m"  # ring: plant time recorded past the last trigger (likewise)

    def __post_init__(self) -> None:
        where = "[services.recorder]"
        if self.mode not in ("file", "ring"):
            raise ValueError(f"{where} mode: expected file or ring, not {self.mode!r}")
        if not self.snapshot_on or not all(self.snapshot_on):
            raise ValueError(f"{where} snapshot_on: name at least one event kind")
        for name in ("before", "after"):
            if _duration_ns(getattr(self, name)) is None:
                raise ValueError(f"{where} {name}: {getattr(self, name)!r} is not a "
                                 "duration (90s, 10m, 1h)")

    def ring_config(self, period_s: float) -> ring.RingConfig | None:
        """The ring's configuration for a run ticking every ``period_s``; None unless
        ``mode = "ring"``."""
        if self.mode != "ring":
            return None
        before, after = _duration_ns(self.before), _duration_ns(self.after)
        assert before is not None and after is not None  # checked in __post_init__
        grace_s = max(RING_GRACE_S, RING_GRACE_TICKS * period_s)
        slack_s = max(RING_SLACK_S, RING_SLACK_TICKS * period_s)
        return ring.RingConfig(before_ns=before, after_ns=after,
                               triggers=frozenset(self.snapshot_on),
                               grace_ns=round(grace_s * 1e9), slack_ns=round(slack_s * 1e9))


def _duration_ns(text: str | float) -> int | None:
    """``"10m"`` (or ``"+10m"``, ``"600"`` seconds) -> ns; None when it is not a duration."""
    s = str(text).strip()
    try:
        spec = parse_time_spec(s if s.startswith("+") else f"+{s}")
    except ValueError:
        return None
    if spec.offset_ns is None or spec.offset_ns < 0:
        return None
    return spec.offset_ns


def run_metadata(cfg: RunConfig) -> dict[str, str]:
    """The ``hrsg.run`` metadata record (all values strings, as MCAP requires)."""
    return {
        "run_id": cfg.run_id,
        "command_line": json.dumps(list(cfg.command_line)),
        "config": json.dumps(to_dict(cfg), sort_keys=True),
        "software": f"hrsg {__version__}",
        "input_file": "" if cfg.replay is None else cfg.replay.file,
        "input_sha256": cfg.input_sha256 or "",
        "tag_map": cfg.tagmap_text or "",
        "tag_map_path": cfg.tagmap_path or "",
        "unit": cfg.unit,
        "services": ",".join(cfg.services),
    }


class RecorderService(Service):
    name = "recorder"
    consumes_own_output = True  # it subscribes to its own heartbeats

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        if cfg.record is None:
            raise UsageError("the recorder needs [record] options (an output file)")
        self.opts = cfg.record
        self.mode = options(cfg, self.name, RecorderOptions)  # [services.recorder]
        self.expected = set(cfg.services) - {self.name}  # every other service of the run
        self.liveness: Liveness | None = None  # fed the events it records (setup)
        self._recording: Recording | RingSink | None = None
        self._sub: Subscription | None = None
        self._kinds: dict[str, int] = {}  # key -> 0 plain, 1 event, 2 health
        self._last_log_ns = 0
        self._flush_period_ns = round(self.opts.flush_period_s * 1e9)
        self._next_flush_ns = 0
        self._drain_deadline_ns: int | None = None
        self._quiet_until_ns: int | None = None
        self.unparsed = 0  # payloads without a readable t_ns (recorded anyway)
        self.duplicate_events = 0  # events received again byte for byte (not recorded twice)
        self._events_seen: set[bytes] = set()  # every event payload recorded so far
        self._finished_mono_ns: int | None = None

    def setup(self) -> None:
        cfg = self.cfg
        attachments: list[tuple[str, str, bytes]] = [
            ("config.json", "application/json",
             json.dumps(to_dict(cfg), indent=2, sort_keys=True).encode())]
        if cfg.tagmap_text:
            attachments.append(("tags.toml", "application/toml", cfg.tagmap_text.encode()))
        header = RecordingHeader(run_metadata(cfg), tuple(attachments), self.clock.wall_ns())
        o = self.opts
        ring_cfg = self.mode.ring_config(run_period_s(cfg))
        if ring_cfg is not None:  # the paced streams this run's services will publish
            topo = topology_of(cfg)
            ran = set(cfg.services)
            ring_cfg = replace(ring_cfg, expected=frozenset(
                keys.stream(self.unit, st.name) for st in topo.streams
                if st.watched and topo.producers(st.name) & ran))
        if ring_cfg is None:
            self._recording = Recording(
                o.out, header, split_size_mb=o.split_size_mb,
                split_duration_s=o.split_duration_s, chunk_size_bytes=o.chunk_size_bytes,
                compression=o.compression, manifest=o.manifest, run_id=cfg.run_id)
        else:  # one Recording per snapshot (no size or duration splits)
            paced = frozenset(st.name for st in topology_of(cfg).streams if st.watched)
            self._recording = RingSink(
                o.out, header, ring_cfg, paced, chunk_size_bytes=o.chunk_size_bytes,
                compression=o.compression, manifest=o.manifest, run_id=cfg.run_id)
        self._next_flush_ns = self.clock.monotonic_ns() + self._flush_period_ns
        self.liveness = Liveness(self.bus, self.unit, self.clock, events=False)
        self._sub = self.bus.subscribe(keys.ALL, capacity=8192)

    # --- the loop -------------------------------------------------------------------
    def poll(self, timeout_s: float) -> bool:
        sub = self._sub
        assert sub is not None and self._recording is not None
        assert self.liveness is not None
        self.liveness.update()
        r = sub.recv(min(timeout_s, 0.05))
        if r is not None:
            batch = [(r.key, r.payload)]
            batch += sub.drain(DRAIN_PER_POLL - 1)
            self._record(batch)
            if len(batch) < TRICKLE:
                self.clock.sleep(BATCH_WAIT_S)
        self._maybe_flush()
        return not self._should_finish()

    def _record(self, batch: list[tuple[str, bytes]]) -> None:
        """Record a batch of received ``(key, payload)``: each message's log time is its
        ``t_ns`` (else the last one, or the wall clock for a health message without one),
        events once, and one write of the batch. The hot loop: one Python frame for all
        of it, locals only."""
        assert self._recording is not None
        decode = _stamp.decode
        kinds = self._kinds
        last = self._last_log_ns
        items: list[tuple[str, bytes, int]] = []
        add = items.append
        top = 0
        for key, payload in batch:
            kind = kinds.get(key)
            if kind is None:
                kind = self._kind_of(key)
            if kind == 1 and self._seen_before(payload):
                continue
            try:
                t = decode(payload).t_ns
            except (msgspec.DecodeError, msgspec.ValidationError):
                t = -1
                self.unparsed += 1
            if t <= 0:
                t = self.clock.wall_ns() if (kind == 2 and t == 0) or last == 0 else last
            add((key, payload, t))
            last = t
            if kind == 1:
                self._on_event(payload)
            elif kind == 0 and t > top:
                top = t
        self._recording.write_many(items)
        self._last_log_ns = last
        self.processed += len(items)
        if top > self.last_t_ns:
            self.last_t_ns = top

    def _seen_before(self, payload: bytes) -> bool:
        """An event payload already recorded: a publisher sent it again (the supervisor
        re-publishes what it sent while it could not see the recorder; at least once).
        Events carry their source's ``seq`` and ``t_ns``, so equal bytes are one event."""
        if payload in self._events_seen:
            self.duplicate_events += 1
            return True
        self._events_seen.add(payload)
        return False

    def _kind_of(self, key: str) -> int:
        stream = keys.stream_name(key)
        kind = self._kinds[key] = 1 if stream == "event" else 2 if stream == "health" else 0
        return kind

    def _on_event(self, payload: bytes) -> None:
        assert self.liveness is not None
        self.liveness.note_event(payload)  # service.end of the others

    @property
    def ended_services(self) -> set[str]:
        """Services that published ``service.end``."""
        return set() if self.liveness is None else self.liveness.ended

    @property
    def lost_services(self) -> set[str]:
        """Expected services whose token went without ``service.end`` and has not come
        back (restarted under ``hrsg up``)."""
        return set() if self.liveness is None else self.liveness.lost() & self.expected

    def _maybe_flush(self) -> None:
        now = self.clock.monotonic_ns()
        if now >= self._next_flush_ns:
            self._next_flush_ns = now + self._flush_period_ns
            assert self._recording is not None
            self._recording.flush()

    def _should_finish(self) -> bool:
        now = self.clock.monotonic_ns()
        if self.force_requested:
            return True
        if self.stop_requested and self._drain_deadline_ns is None:
            self._drain_deadline_ns = now + round(self.opts.drain_timeout_s * 1e9)
        if self._drain_deadline_ns is not None and now >= self._drain_deadline_ns:
            return True
        if not self.expected:
            return False  # recording a live system: until stopped
        live = self.liveness
        assert live is not None
        if not live.settled(self.expected):
            return False
        if self.lost_services:
            if self._quiet_until_ns is None:
                self._quiet_until_ns = now + round(LOST_QUIET_S * 1e9)
            return now >= self._quiet_until_ns
        return True

    def teardown(self) -> None:
        # Undeclare first, so our own last heartbeat cannot block on our own full queue.
        if self._sub is not None:
            sub = self._sub
            self._sub = None
            self._record(sub.drain(4 * DRAIN_PER_POLL))  # what already arrived is kept
            sub.close()
        if self.liveness is not None:
            self.liveness.close()
        if self._recording is not None:
            self._recording.close()
        self._finished_mono_ns = self.clock.monotonic_ns()

    def result(self) -> dict[str, Any]:
        r = super().result()
        rec = self._recording
        topics = {} if rec is None else {t: s.count for t, s in rec.totals.items()}
        r.update(files=[] if rec is None else list(rec.files), topics=topics,
                 ended=sorted(self.ended_services), lost=sorted(self.lost_services),
                 unparsed=self.unparsed, duplicate_events=self.duplicate_events,
                 finished_mono_ns=self._finished_mono_ns)
        if isinstance(rec, RingSink):
            r.update(rec.result())
        return r


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> RecorderService:
    """Factory of the stage (services.runtime.topology)."""
    return RecorderService(cfg, bus, clock)

