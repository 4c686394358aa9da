"""Circular recording with triggered snapshots: the bookkeeping, pure.

A trigger (an Event of a chosen kind, e.g. ``leak.confirmed``) at plant time ``T`` (the
event's own ``t_ns``) opens a snapshot over

    [T - before_ns, T + after_ns]

which receives what the ring holds from ``T - before_ns`` on, then every message filed
inside it. A trigger whose window overlaps an open snapshot extends it to ``T + after_ns``
(one file per run of overlapping windows). Between snapshots nothing is kept beyond the
ring and the shell writes nothing but snapshots.

Time. The plant clock ``now`` is the newest ``t_ns`` of the clock stream (the samples).
Every message is filed at its own time (the recorder's ``log_time``: its ``t_ns``), so
the streams that lag the samples (estimate, leak, ...) land in the same window as their
tick, and a heartbeat with the tick its service had reached. A stamp more than
``slack_ns`` ahead of the clock (a wall clock, for a heartbeat sent before any tick) or
not plant time at all (``plant`` false) is filed at ``now``, and written with that time,
so every message of a snapshot lies inside its window. What arrives before the first
sample waits (at most ``PRE_CLOCK_MAX`` messages) and is filed when the clock starts.

Streams lag the samples: at full speed a joined service may be thousands of ticks behind
the replay. Paced streams (one message per tick: sample, estimate, leak, gains, command)
say how far each has come (``fronts``); the slowest of them that is not more than
``grace_ns`` behind the clock (a stream further behind is taken for stopped) is
``slowest``. Whoever publishes a trigger for ``T`` has come to about ``T`` and is not
behind the slowest stream, so the ring keeps everything filed from ``slowest - before_ns
- slack_ns`` on: memory is bounded by the messages of ``before_ns`` plus the streams'
actual lag (at most ``grace_ns``), whatever the run's length. A snapshot closes once
``slowest`` has passed its end: every paced stream has delivered its window (what a
service publishes for a tick comes before its paced output of later ticks).

What arrives too late for its window is counted, never silently lost: ``late`` (filed
inside a snapshot already closed), ``short`` (snapshots whose start the ring had already
evicted); ``max_lag_ns`` says how far behind the clock the streams actually came.

Step convention: ``state, actions = step(cfg, state, msg)``; actions are :class:`Open`,
:class:`Extend`, :class:`Write` and :class:`Close`, applied by the shell in order.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

PRE_CLOCK_MAX = 4096  # messages held before the first sample at most (oldest dropped)


@dataclass(frozen=True)
class RingConfig:
    before_ns: int  # plant time kept before a trigger [ns]
    after_ns: int  # plant time recorded after the (last) trigger [ns]
    triggers: frozenset[str]  # Event kinds that open (or extend) a snapshot
    grace_ns: int = 600 * 10**9  # a paced stream further than this behind the clock is
    #                              taken for stopped: it holds neither the ring nor a
    #                              snapshot open [ns]
    slack_ns: int = 60 * 10**9  # how far ahead of its stream's position a message may be
    #                             stamped (raw rows before their tick's sample, an event
    #                             before its service's paced message) [ns]
    expected: frozenset[str] = frozenset()  # paced keys the run will publish: one that has
    #                                         not published yet holds the ring at the clock's
    #                                         start (within grace_ns), as if it were there

    def __post_init__(self) -> None:
        if min(self.before_ns, self.after_ns, self.grace_ns, self.slack_ns) < 0:
            raise ValueError("before_ns, after_ns, grace_ns and slack_ns must be >= 0")
        if not self.triggers:
            raise ValueError("triggers must name at least one event kind")


@dataclass(frozen=True, slots=True)
class Msg:
    key: str  # topic
    payload: bytes
    log_time_ns: int  # as the recorder stamps it [UTC ns]
    plant: bool  # its stamp is plant time (or may be: one far ahead is taken for a wall
    #              clock); False: never (filed at the clock)
    trigger: str | None = None  # the Event kind when it is one of cfg.triggers
    clock: bool = False  # a sample: its t_ns advances the plant clock
    paced: bool = False  # one message per tick (sample, estimate, leak, ...): its t_ns
    #                      says how far its stream has come


@dataclass(frozen=True, slots=True)
class Open:
    snapshot: int  # 0, 1, 2, ...
    trigger: str
    trigger_t_ns: int
    start_ns: int  # window start [UTC ns]
    end_ns: int  # window end (may grow: see Extend) [UTC ns]


@dataclass(frozen=True, slots=True)
class Extend:
    snapshot: int
    trigger: str
    trigger_t_ns: int
    end_ns: int


@dataclass(frozen=True, slots=True)
class Write:
    snapshot: int
    msg: Msg
    log_time_ns: int  # the time it is filed at: its own t_ns, or the clock's (a stamp
    #                   from elsewhere), so every message of a snapshot lies in its window


@dataclass(frozen=True, slots=True)
class Close:
    snapshot: int
    end_ns: int


Action = Open | Extend | Write | Close


@dataclass
class RingState:
    """The ring (messages with the plant time they are filed at, in arrival order) and the
    open snapshots. Updated in place and returned (one state per recorder)."""

    ring: deque[tuple[int, Msg]] = field(default_factory=deque)
    now_ns: int | None = None  # plant clock: newest t_ns of the clock stream [ns]
    start_ns: int | None = None  # the clock's first t_ns [ns]
    pre_clock: deque[Msg] = field(default_factory=lambda: deque(maxlen=PRE_CLOCK_MAX))
    fronts: dict[str, int] = field(default_factory=dict)  # paced key -> newest t_ns [ns]
    open: dict[int, tuple[int, int]] = field(default_factory=dict)  # id -> (start, end)
    next_id: int = 0
    peak_len: int = 0  # most messages the ring held (memory check)
    triggers: list[tuple[str, int]] = field(default_factory=list)  # every trigger seen
    closed: list[tuple[int, int]] = field(default_factory=list)  # windows of closed snapshots
    evicted_hi_ns: int | None = None  # newest filed time evicted from the ring so far [ns]
    late: int = 0  # messages filed inside a snapshot that had already closed (lost to it)
    short: list[int] = field(default_factory=list)  # snapshots whose start was evicted
    max_lag_ns: int = 0  # furthest a paced stream's t_ns lay behind the clock [ns]


def init() -> RingState:
    return RingState()


def step(cfg: RingConfig, state: RingState, msg: Msg) -> tuple[RingState, list[Action]]:
    """File one message; return what the shell must do (module docstring)."""
    if state.now_ns is None:
        if not (msg.clock and msg.plant):
            state.pre_clock.append(msg)  # filed when the clock starts
            return state, []
        out: list[Action] = []
        state.now_ns = state.start_ns = msg.log_time_ns
        while state.pre_clock:
            _file(cfg, state, state.pre_clock.popleft(), out)
        _file(cfg, state, msg, out)
        return state, out
    out = []
    _file(cfg, state, msg, out)
    return state, out


def _file(cfg: RingConfig, state: RingState, msg: Msg, out: list[Action]) -> None:
    now = state.now_ns
    assert now is not None
    own = msg.log_time_ns
    if msg.clock and msg.plant and own > now:
        now = state.now_ns = own
    filed = own if msg.plant and own <= now + cfg.slack_ns else now
    if msg.paced and now - own > state.max_lag_ns:
        state.max_lag_ns = now - own
    fronts = state.fronts
    if msg.paced and msg.plant and own > fronts.get(msg.key, own - 1):
        fronts[msg.key] = own
    slowest = _slowest(cfg, fronts, now, state.start_ns)
    _close_passed(state, slowest, out)
    if state.closed and _inside(filed, state.closed[-4:]) and not _inside(
            filed, state.open.values()):
        state.late += 1
    if msg.trigger is not None:
        _trigger(cfg, state, msg, out)
    for sid, (s0, e0) in state.open.items():
        if s0 <= filed <= e0:
            out.append(Write(sid, msg, filed))
    ring = state.ring
    ring.append((filed, msg))
    _evict(state, slowest - cfg.before_ns - cfg.slack_ns)
    if len(ring) > state.peak_len:
        state.peak_len = len(ring)


def _slowest(cfg: RingConfig, fronts: dict[str, int], now: int, start: int | None) -> int:
    """The slowest paced stream not taken for stopped (``grace_ns``); ``now`` if none. An
    expected stream that has not published yet stands at the clock's start: a service
    whose first output comes late (start-up, a fast replay) keeps the first minutes."""
    lo = now
    for t in fronts.values():
        if now - cfg.grace_ns <= t < lo:
            lo = t
    if start is not None and now - cfg.grace_ns <= start < lo \
            and any(k not in fronts for k in cfg.expected):
        lo = start
    return lo


def _close_passed(state: RingState, slowest: int, out: list[Action]) -> None:
    for sid, (start, end) in list(state.open.items()):
        if slowest > end:
            out.append(Close(sid, end))
            del state.open[sid]
            state.closed.append((start, end))


def _trigger(cfg: RingConfig, state: RingState, msg: Msg, out: list[Action]) -> None:
    assert msg.trigger is not None
    t = msg.log_time_ns  # the trigger's own event time (t_ns), not its arrival
    state.triggers.append((msg.trigger, t))
    start, end = t - cfg.before_ns, t + cfg.after_ns
    hit = next((sid for sid, (s0, e0) in state.open.items() if start <= e0), None)
    if hit is not None:
        s0, e0 = state.open[hit]
        state.open[hit] = (s0, max(e0, end))
        out.append(Extend(hit, msg.trigger, t, state.open[hit][1]))
        return
    sid = state.next_id
    state.next_id += 1
    state.open[sid] = (start, end)
    if state.evicted_hi_ns is not None and state.evicted_hi_ns >= start:
        state.short.append(sid)  # the trigger came later than the ring allows
    out.append(Open(sid, msg.trigger, t, start, end))
    out.extend(Write(sid, m, ft) for ft, m in state.ring if start <= ft <= end)


def _evict(state: RingState, lo: int) -> None:
    """Drop what is filed before ``lo`` from the front (arrival order: an entry behind a
    newer one goes once the newer one has gone)."""
    ring = state.ring
    while ring and ring[0][0] < lo:
        ft, _ = ring.popleft()
        if state.evicted_hi_ns is None or ft > state.evicted_hi_ns:
            state.evicted_hi_ns = ft


def _inside(t: int, windows: Iterable[tuple[int, int]]) -> bool:
    return any(s0 <= t <= e0 for s0, e0 in windows)


def finish(state: RingState) -> tuple[RingState, list[Action]]:
    """End of the run: close the open snapshots where they stand."""
    out: list[Action] = []
    for sid, (start, end) in sorted(state.open.items()):
        out.append(Close(sid, end))
        state.closed.append((start, end))
    state.open.clear()
    state.ring.clear()
    state.pre_clock.clear()
    return state, out
