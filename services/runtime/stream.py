"""Stream services: the deterministic ``t_ns`` join and the loop every stream service shares.

* :class:`TickJoin`: joins the sample stream with the secondary streams a service waits for
  (``gains``, ``estimate``, ``leak``: any stream of the topology); a tick is handed out
  once every stream has delivered it, a later tick or its end, so the result depends only
  on the streams' contents, never on timing, speed or process layout.
* :class:`StreamService`: the end-of-stream watch (:class:`~services.runtime.liveness.
  Liveness`), the adaptive poll loop (:func:`poll_loop`) and the end of the run, for the
  controller, gains and plant services.
* :class:`JoinedService`: a StreamService that subscribes to the samples and its
  secondary streams, joins them with a TickJoin and calls ``on_tick`` per joined tick;
  bad messages are counted, reported (``message.rejected``) and skipped, sample ``seq``
  gaps reported (``input.gap``), a run that ends short reported (``service.incomplete``).
* Options shared by the joined services: :func:`resolve_leak_source`, :func:`leak_of`.
"""

from __future__ import annotations

import abc
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import msgspec

from pipeline.errors import ConfigError
from pipeline.messages import PlantSample
from services.runtime.config import RunConfig
from services.runtime.liveness import Liveness
from services.runtime.service import MAX_SLEEP_S, MIN_SLEEP_S, Service, worth_reporting
from services.runtime.topology import Topology, topology_of
from services.transport import keys
from services.transport.bus import Bus, Received, Subscription
from services.transport.clock import Clock

LEAK_SOURCES = ("auto", "estimate", "leak", "none")
POLL_SLICE_S = 0.05  # longest time inside one poll() [s]
INCOMPLETE_KIND = "service.incomplete"  # Event.kind: finished without the last ticks
INPUT_GAP_KIND = "input.gap"  # Event.kind: a joined service missed samples (seq gap)
INPUT_GAP_EVENTS_IN_FULL = 10  # gaps reported one by one, then every 100th

_sample_dec = msgspec.json.Decoder(PlantSample)


# ---------------------------------------------------------------------------------------
# Options


def resolve_leak_source(cfg: RunConfig, source: str) -> str:
    """Which stream gives the leak estimate: ``estimate`` (the estimator's ``leak_kg_s``),
    ``leak`` (the detector's), or ``none`` (no estimate: 0 kg/s). ``auto``: the estimator
    when it takes part in the run (``cfg.services``), else the detector, else none."""
    if source not in LEAK_SOURCES:
        raise ConfigError(f"leak_source must be one of {', '.join(LEAK_SOURCES)}, "
                          f"not {source!r}")
    if source != "auto":
        return source
    if "estimator" in cfg.services:
        return "estimate"
    if "leakage" in cfg.services:
        return "leak"
    return "none"


def leak_of(source: str, got: Mapping[str, Any]) -> float | None:
    """The leak estimate [kg/s] of one joined tick: None when its stream missed the tick."""
    if source == "none":
        return 0.0
    msg = got.get(source)
    return None if msg is None else float(msg.leak_kg_s)


# ---------------------------------------------------------------------------------------
# The join


class TickJoin:
    """Deterministic join of a primary stream (samples, in order) with secondary streams.

    ``push_primary(t, item)`` and ``push(stream, t, item)`` in arrival order (each stream's
    ``t_ns`` strictly increasing); :meth:`pop` returns the oldest primary tick once every
    secondary stream has, for its ``t_ns``, either

    - delivered a message with that ``t_ns`` (joined),
    - delivered a message with a later ``t_ns`` (its producer skipped the tick: None), or
    - ended (:meth:`end`: its producer finished or vanished: None from then on).

    Secondary messages older than the tick being joined belong to no primary tick: they are
    returned as orphans. The result depends only on the streams' contents, never on the
    interleaving of their arrival.
    """

    def __init__(self, streams: Sequence[str]) -> None:
        self.streams = tuple(streams)
        self._prim: deque[tuple[int, Any]] = deque()
        self._q: dict[str, deque[tuple[int, Any]]] = {s: deque() for s in self.streams}
        self._ended: set[str] = set()

    @property
    def pending(self) -> int:
        """Primary ticks waiting."""
        return len(self._prim)

    def push_primary(self, t_ns: int, item: Any) -> None:
        self._prim.append((t_ns, item))

    def push(self, stream: str, t_ns: int, item: Any) -> None:
        self._q[stream].append((t_ns, item))

    def head_ready(self) -> bool:
        """The oldest primary tick can be popped (False: none, or it waits for a stream)."""
        if not self._prim:
            return False
        t = self._prim[0][0]
        return all(s in self._ended or (q and q[-1][0] >= t) for s, q in self._q.items())

    def end(self, stream: str) -> None:
        """No more messages will come on ``stream``."""
        if stream in self._q:
            self._ended.add(stream)

    def ended(self, stream: str) -> bool:
        return stream in self._ended

    def pop(self) -> tuple[int, Any, dict[str, Any], list[tuple[str, int, Any]]] | None:
        """``(t_ns, primary, {stream: message or None}, orphans)`` or None (still waiting)."""
        if not self._prim:
            return None
        t, item = self._prim[0]
        for s in self.streams:  # ready? (look only)
            q = self._q[s]
            if not (s in self._ended or (q and q[-1][0] >= t)):
                return None
        got: dict[str, Any] = {}
        orphans: list[tuple[str, int, Any]] = []
        for s in self.streams:
            q = self._q[s]
            while q and q[0][0] < t:
                ts, m = q.popleft()
                orphans.append((s, ts, m))
            got[s] = q.popleft()[1] if q and q[0][0] == t else None
        self._prim.popleft()
        return t, item, got, orphans


# ---------------------------------------------------------------------------------------
# The shared service loop


class StreamService(Service, abc.ABC):
    """Base of the controller, gains and plant services: the end-of-stream watch, the
    adaptive poll loop and the end of the run.

    Subclasses implement :meth:`setup_io`, :meth:`close_io` and :meth:`pump` (take what has
    arrived, handle it, return True if there was work) and set ``done_seq`` to the seq of
    the last tick handled. The service finishes (``service.end``) once the last tick the
    source announced has been handled; after a stop request, once the source has announced
    its end or has gone (crashed), or there is no source in the run, or ``stop_wait_s``
    has passed.
    """

    shares_thread = True  # pump_once() says whether there was work (services.runtime)
    stop_wait_s = 10.0  # after a stop request, finish at the latest this much later [s]
    gone_grace_s = 2.0  # a producer whose token went without service.end (it crashed):
    #                     its stream counts as ended this long afterwards [s]
    gone_quiet_s = 60.0  # the source's token has been gone this long (longer than a
    #                      supervisor's longest restart backoff, 30 s) without its replay.end
    #                      reaching here, and nothing has come for end_quiet_s: finish [s]
    end_quiet_s = 10.0  # the source has ended and nothing has arrived for this long: the
    #                     ticks still awaited were lost on the way; finish, saying so [s]

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.topology: Topology = topology_of(cfg)
        self.sources = self.topology.sources() & set(cfg.services)  # the run's sources
        self.done_seq = -1  # seq of the last tick handled
        self.liveness: Liveness | None = None  # the end-of-stream watch (setup)
        self._stop_seen_ns: int | None = None
        self._last_work_ns: int | None = None  # when pump() last had work (clock ns)
        self._next_between_ns = 0  # pump_once: next between_polls() (clock ns)
        self._last_seq = -1  # seq of the last sample-stream tick accepted (take_sample)
        self._last_t: int | None = None  # its t_ns

    @property
    def gone(self) -> set[str]:
        """Services whose token went away and has not come back."""
        return set() if self.liveness is None else self.liveness.gone

    @property
    def ended_services(self) -> set[str]:
        """Services that published ``service.end``."""
        return set() if self.liveness is None else self.liveness.ended

    def take_sample(self, r: Received) -> PlantSample | None:
        """A message of a PlantSample stream (samples, or the twin's disturbances) decoded
        and checked to come after the last one taken (seq and t_ns); None when it is
        rejected (``message.rejected``). The caller accepts it by setting ``_last_seq`` and
        ``_last_t``."""
        try:
            smp = _sample_dec.decode(r.payload)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            self.reject(r.key, f"not a PlantSample: {exc}")
            return None
        if smp.seq <= self._last_seq or (self._last_t is not None and smp.t_ns <= self._last_t):
            self.reject(r.key, f"out of order: seq {smp.seq}, t_ns {smp.t_ns} after seq "
                        f"{self._last_seq}, t_ns {self._last_t}", smp.t_ns)
            return None
        return smp

    def setup(self) -> None:
        self.setup_io()
        self.liveness = Liveness(self.bus, self.unit, self.clock)

    def setup_io(self) -> None:
        """Declare publishers and data subscribers (subclasses)."""

    def close_io(self) -> None:
        """Close what :meth:`setup_io` opened (subclasses)."""

    def teardown(self) -> None:
        if self.liveness is not None:
            self.liveness.close()
        self.close_io()

    @abc.abstractmethod
    def pump(self) -> bool:
        """Take what has arrived and handle it; True if there was any work (subclasses)."""

    def _source_done(self) -> bool:
        """A source of the run has ended here: its ``service.end`` arrived or its token is
        gone."""
        live = self.liveness
        return live is not None and any(s in live.ended or s in live.gone for s in self.sources)

    def _source_gone_for(self, seconds: float) -> bool:
        live = self.liveness
        return live is not None and any(live.gone_for(s, seconds) for s in self.sources)

    def _quiet_for(self, seconds: float) -> bool:
        last = self._last_work_ns
        return last is not None and self.clock.monotonic_ns() - last >= seconds * 1e9

    def watch(self) -> set[str]:
        """Drain events (``replay.end``, ``service.end``) and liveliness; returns the
        services that have ended: published ``service.end`` (ordered with their data, so
        everything they sent before it has arrived), or lost their token without it at
        least ``gone_grace_s`` ago (a crash; a token's loss may overtake data in flight,
        so it is not taken at once)."""
        live = self.liveness
        assert live is not None
        live.update()
        end = live.stream_end
        if end is not None:
            self.replay_end = (end.last_seq, end.last_t_ns)
        return live.finished(self.gone_grace_s)

    def poll(self, timeout_s: float) -> bool:
        self.between_polls()
        return poll_loop(self, timeout_s, self._pump_timed, self._finished)

    def between_polls(self) -> None:
        """Work done between poll slices, at most POLL_SLICE_S apart (subclasses: e.g.
        answer queries)."""

    def pump_once(self) -> tuple[bool, bool]:
        """One pump, no waiting, for a runner that drives several services from one thread
        (services.runtime.threads.run_in_threads): (still running, had work). Calls
        :meth:`between_polls` every POLL_SLICE_S."""
        now = self.clock.monotonic_ns()
        if now >= self._next_between_ns:
            self._next_between_ns = now + round(POLL_SLICE_S * 1e9)
            self.between_polls()
        worked = self._pump_timed()
        return not self._finished(), worked

    def _pump_timed(self) -> bool:
        worked = self.pump()
        if worked or self._last_work_ns is None:
            self._last_work_ns = self.clock.monotonic_ns()
        return worked

    def _finished(self) -> bool:
        if self.ended:
            return True
        if self.force_requested:
            self.finish()
            return True
        end = self.replay_end
        if end is not None and self.done_seq >= end[0]:
            self.finish()
            return True
        if (end is not None and self._source_done() and self._quiet_for(self.end_quiet_s)) \
                or (end is None and self._source_gone_for(self.gone_quiet_s)
                    and self._quiet_for(self.end_quiet_s)):
            # The source has ended, and what this service still waits for has not come:
            # lost on the way (a link closed under backpressure, a producer that died).
            # Waiting longer would hang the run; finish and say how far it got.
            # Without replay.end (lost with the link that carried it), the source's token
            # has gone: it has exited, and nothing it sent is still coming.
            if end is not None:
                missing: int | None = end[0] - self.done_seq
                text = (f"the replay ended at seq {end[0]} but the last tick handled here "
                        f"is seq {self.done_seq}: {missing} ticks never arrived")
            else:
                missing = None
                text = (f"the replay has gone without its end reaching here; the last tick "
                        f"handled here is seq {self.done_seq}")
            self.publish_event(
                INCOMPLETE_KIND, f"{self.name}: {text} (nothing for {self.end_quiet_s:g} s)",
                self.last_t_ns, "warning",
                {"last_seq": None if end is None else end[0], "done_seq": self.done_seq,
                 "missing": missing})
            self.finish(data={"incomplete": True, "never_arrived": missing})
            return True
        if self.stop_requested:
            now = self.clock.monotonic_ns()
            if self._stop_seen_ns is None:
                self._stop_seen_ns = now
            live = self.liveness
            if (end is not None or not self.sources
                    or (live is not None and bool(self.sources & live.gone))
                    or now - self._stop_seen_ns >= self.stop_wait_s * 1e9):
                self.finish()
                return True
        return False


class JoinedService(StreamService):
    """A service driven by the sample stream joined with secondary streams by ``t_ns``.

    Subclasses set ``streams`` (in ``__init__``, before :meth:`start`), implement
    :meth:`setup_outputs` and :meth:`on_tick`. Each pump: events and liveliness (a
    producer's ``service.end`` or lost token ends its stream), every secondary message,
    samples up to ``max_pending`` ahead, then every tick the join releases, in order.
    """

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.streams: tuple[str, ...] = ()
        self.max_pending = 256
        self.join = TickJoin(())
        self.missing: dict[str, int] = {}  # ticks joined without a message, per stream
        self._sample_sub: Subscription | None = None
        self._subs: dict[str, Subscription] = {}
        self.input_missing = 0  # samples this service never got (seq gaps) [ticks]
        self.input_gaps = 0  # seq gaps seen on the sample stream
        self._last_sec_t: dict[str, int] = {}
        self._producers: dict[str, list[str]] = {}  # producing service -> its joined streams
        self._types: dict[str, type[Any]] = {}  # joined stream -> message type
        self.ticks_out = 0  # ticks this service published an output for
        self.held_ticks: dict[str, int] = {}  # of which frozen or held, by reason

    # --- lifecycle ------------------------------------------------------------------
    def setup_io(self) -> None:
        self.join = TickJoin(self.streams)
        self.missing = {s: 0 for s in self.streams}
        topo = self.topology
        self._producers = {}
        for s in self.streams:
            self._types[s] = topo.stream(s).message
            for name in topo.producers(s):
                self._producers.setdefault(name, []).append(s)
        self.setup_outputs()
        for s in self.streams:
            self._subs[s] = self.bus.subscribe(keys.stream(self.unit, s))
        self._sample_sub = self.bus.subscribe(keys.sample(self.unit))

    def upstream(self) -> set[str]:
        """The producers of the samples and of the streams it joins (the flow order)."""
        return self.topology.upstream(self.name, ("sample", *self.streams))

    def setup_outputs(self) -> None:
        """Declare publishers (subclasses)."""

    def close_outputs(self) -> None:
        """Close publishers (subclasses)."""

    def close_io(self) -> None:
        for sub in (self._sample_sub, *self._subs.values()):
            if sub is not None:
                sub.close()
        self.close_outputs()

    @abc.abstractmethod
    def on_tick(self, sample: PlantSample, got: dict[str, Any]) -> None:
        """Handle one joined tick (subclasses)."""

    def count_tick(self, held: str | None) -> None:
        """One output published; ``held``: why it was frozen or held (None: it did its job).
        The reason's detail after ":" or " (" is dropped, so the reasons stay few."""
        self.ticks_out += 1
        if held is not None:
            key = held.split(":")[0].split(" (")[0].strip() or held
            self.held_ticks[key] = self.held_ticks.get(key, 0) + 1

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(waits_for=list(self.streams), missing=dict(self.missing),
                 input_missing=self.input_missing, ticks=self.ticks_out,
                 held_ticks=dict(sorted(self.held_ticks.items(), key=lambda kv: -kv[1])),
                 role=self.held_role)
        return r

    # what a held tick means for this service, in the run's summary (subclasses)
    held_role = "held"

    def finish(self, t_ns: int | None = None, data: dict[str, Any] | None = None) -> None:
        super().finish(t_ns, {"input_missing": self.input_missing, "ticks": self.ticks_out,
                              "frozen_ticks": dict(sorted(self.held_ticks.items())),
                              **(data or {})})

    def input_gap(self, key: str, last_seq: int, seq: int, before_t_ns: int | None,
                  t_ns: int) -> None:
        """Samples ``last_seq+1 .. seq-1`` never reached this service (a lost link, a
        restarted replay that skipped): count them and report ``input.gap`` (the first
        INPUT_GAP_EVENTS_IN_FULL one by one, then every 100th), so the service's own output
        gap is accounted for by the service itself, whatever another session saw."""
        missing = seq - last_seq - 1
        self.input_missing += missing
        self.input_gaps += 1
        n = self.input_gaps
        if worth_reporting(n, INPUT_GAP_EVENTS_IN_FULL, 100):
            self.publish_event(
                INPUT_GAP_KIND, f"{self.name}: {missing} samples never arrived on {key} "
                f"(seq {last_seq} -> {seq})", t_ns, "warning",
                {"key": key, "missing": missing, "from_seq": last_seq, "to_seq": seq,
                 "before_t_ns": before_t_ns, "after_t_ns": t_ns,
                 "total_missing": self.input_missing})

    # --- the loop -------------------------------------------------------------------
    def pump(self) -> bool:
        """Take what has arrived and handle the ticks that are ready; True if any work."""
        worked = False
        assert self._sample_sub is not None
        ended = [s for n in self.watch() for s in self._producers.get(n, ())]
        for s, sub in self._subs.items():
            typ = self._types[s]
            while (r := sub.try_recv()) is not None:
                worked = True
                try:
                    m = msgspec.json.decode(r.payload, type=typ)
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    self.reject(r.key, f"not a {typ.__name__}: {exc}")
                    continue
                prev = self._last_sec_t.get(s)
                if prev is not None and m.t_ns <= prev:
                    self.reject(r.key, f"t_ns {m.t_ns} not after the previous {prev}", m.t_ns)
                    continue
                self._last_sec_t[s] = m.t_ns
                self.join.push(s, m.t_ns, m)
        for s in ended:  # after draining: what the producer sent before its end is in
            self.join.end(s)
        join = self.join
        while join.pending < self.max_pending or (self.streams and not join.head_ready()):
            # Read ahead at most max_pending ticks of work; but while the oldest tick waits
            # for another stream, keep reading: that stream may be queued behind samples on
            # the same link (one receiving thread per link, and it blocks on our full
            # queue), and we would wait for it for ever. It lags the samples by at most its
            # producer's own bounded queue, so this stays bounded.
            r = self._sample_sub.try_recv()
            if r is None:
                break
            worked = True
            if (smp := self.take_sample(r)) is None:
                continue
            if self._last_seq >= 0 and smp.seq > self._last_seq + 1:
                self.input_gap(r.key, self._last_seq, smp.seq, self._last_t, smp.t_ns)
            self._last_seq, self._last_t = smp.seq, smp.t_ns
            self.join.push_primary(smp.t_ns, smp)
        handled = 0
        while handled < self.max_pending and (j := self.join.pop()) is not None:
            # at most max_pending ticks a pump, however many the join holds: the loop
            # heartbeats between pumps (a supervisor takes 10 s of silence for a hang)
            handled += 1
            worked = True
            _, smp, got, orphans = j
            for s, ts, _ in orphans:
                self.reject(keys.stream(self.unit, s), f"no sample at t_ns {ts}", ts)
            self.handle(smp, got)
        return worked

    def handle(self, smp: PlantSample, got: dict[str, Any]) -> None:
        """One joined tick: the streams that missed it counted, :meth:`on_tick`, the
        counters. What :meth:`pump` does with each tick the join releases; a caller that
        joins the streams itself, in lock-step (``services.fleet.lockstep``: the services
        of a fleet task in one thread, no bus), calls it directly."""
        for s, m in got.items():
            if m is None:
                self.missing[s] += 1
        self.on_tick(smp, got)
        self.processed += 1
        self.last_t_ns = smp.t_ns
        self.done_seq = smp.seq


def poll_loop(svc: Service, timeout_s: float, pump: Any, finished: Any) -> bool:
    """``pump()`` until ``finished()`` (return False) or ``timeout_s`` (at most
    POLL_SLICE_S) has passed without work (return True); sleeps adaptively from MIN_SLEEP_S
    to MAX_SLEEP_S while nothing arrives, on the service's clock.

    Polling, not blocking on arrivals: a wake-up callback on Zenoh's receiving thread needs
    the interpreter lock, so it waits while the service computes and holds up the link
    (tried, one thread per service: the 2 h twin took 48 s against 34 s polling)."""
    clock = svc.clock
    end_ns = clock.monotonic_ns() + round(min(timeout_s, POLL_SLICE_S) * 1e9)
    delay = MIN_SLEEP_S
    while True:
        worked = pump()
        if finished():
            return False
        now = clock.monotonic_ns()
        if worked:
            delay = MIN_SLEEP_S
            if now >= end_ns:
                return True
            continue
        left = (end_ns - now) / 1e9
        if left <= 0:
            return True
        clock.sleep(min(delay, left))
        delay = min(2 * delay, MAX_SLEEP_S)
