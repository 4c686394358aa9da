"""Circular recording with triggered snapshots: the bookkeeping, pure.

The ring holds the last ``before_ns`` of plant time of every stream. A trigger (an Event of
a chosen kind, e.g. ``leak.confirmed``) at plant time ``T`` opens a snapshot over

    [T - before_ns, T + after_ns]

(``T`` = the trigger event's own ``t_ns``) which receives what the ring holds from
``T - before_ns`` on, then every message until plant time passes ``T + after_ns``; then it
closes. A trigger whose window overlaps an open snapshot extends it to ``T + after_ns``
(one file per run of overlapping windows). Between snapshots nothing is kept beyond the
ring, so memory is bounded by the messages of ``before_ns`` and the shell writes nothing
but snapshots.

Plant time is the newest ``t_ns`` of the messages that carry plant time (everything but
health, whose stamps may be wall clock): each message is filed at the plant time in force
when it arrived, so a heartbeat goes with its neighbours.

Step convention: ``state, actions = step(cfg, state, msg)``; actions are :class:`Open`,
:class:`Write` and :class:`Close`, applied by the shell in order.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass(frozen=True)
class RingConfig:
    before_ns: int  # plant time kept before a trigger [ns]
    after_ns: int  # plant time recorded after the (last) trigger [ns]
    triggers: frozenset[str]  # Event kinds that open (or extend) a snapshot
    grace_ns: int = 600 * 10**9  # keep a snapshot open this long past its end, and the
    #                              ring this much longer than before_ns, for streams and
    #                              triggers that arrive behind the samples [ns]


@dataclass(frozen=True, slots=True)
class Msg:
    key: str  # topic
    payload: bytes
    log_time_ns: int  # as the recorder stamps it [UTC ns]
    plant: bool  # carries plant time (not health)
    trigger: str | None = None  # the Event kind when it is one of cfg.triggers
    clock: bool = False  # a sample: its t_ns advances the plant clock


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


@dataclass(frozen=True, slots=True)
class Close:
    snapshot: int
    end_ns: int


Action = Open | Extend | Write | Close


@dataclass
class RingState:
    """The ring (messages with the plant time they are filed at) and the open snapshots.
    Updated in place and returned (one state per recorder)."""

    ring: deque[tuple[int, Msg]] = field(default_factory=deque)
    now_ns: int | None = None  # plant time: newest t_ns of a plant message
    open: dict[int, tuple[int, int]] = field(default_factory=dict)  # id -> (start, end)
    next_id: int = 0
    peak_len: int = 0  # most messages the ring held (memory check)
    triggers: list[tuple[str, int]] = field(default_factory=list)  # every trigger seen


def init() -> RingState:
    return RingState()


def step(cfg: RingConfig, state: RingState, msg: Msg) -> tuple[RingState, list[Action]]:
    """File one message; return what the shell must do.

    A plant message is filed at its own time (``log_time`` = ``t_ns``), so the streams
    that lag the samples (estimate, leak, ...) land in the same window as their tick; a
    health message at the plant time in force. A snapshot closes once plant time is
    ``grace_ns`` past its end (the lagging streams have caught up by then)."""
    out: list[Action] = []
    if (msg.clock or state.now_ns is None) and msg.plant and (
            state.now_ns is None or msg.log_time_ns > state.now_ns):
        state.now_ns = msg.log_time_ns
    now = state.now_ns if state.now_ns is not None else msg.log_time_ns
    # never filed far ahead of the clock (raw rows precede their tick's sample): a stamp
    # from elsewhere (a wall clock) would pin the ring's front and stop its eviction
    own = msg.log_time_ns
    filed = own if msg.plant and own <= now + cfg.grace_ns else now
    for sid, (_, end) in list(state.open.items()):
        if now > end + cfg.grace_ns:
            out.append(Close(sid, end))
            del state.open[sid]
    if msg.trigger is not None:
        t = msg.log_time_ns  # the trigger's own event time (t_ns), not its arrival
        state.triggers.append((msg.trigger, t))
        start, end = t - cfg.before_ns, t + cfg.after_ns
        hit = next((sid for sid, (s0, e0) in state.open.items() if start <= e0), None)
        if hit is not None:
            s0, e0 = state.open[hit]
            state.open[hit] = (s0, max(e0, end))
            out.append(Extend(hit, msg.trigger, t, state.open[hit][1]))
        else:
            sid = state.next_id
            state.next_id += 1
            state.open[sid] = (start, end)
            out.append(Open(sid, msg.trigger, t, start, end))
            out.extend(Write(sid, m) for ft, m in state.ring if start <= ft <= end)
    for sid, (s0, e0) in state.open.items():
        if s0 <= filed <= e0:
            out.append(Write(sid, msg))
    ring = state.ring
    ring.append((filed, msg))
    lo = now - cfg.before_ns - cfg.grace_ns
    while ring and ring[0][0] < lo:
        ring.popleft()
    if len(ring) > state.peak_len:
        state.peak_len = len(ring)
    return state, out


def finish(state: RingState) -> tuple[RingState, list[Action]]:
    """End of the run: close the open snapshot where it stands."""
    out: list[Action] = []
    for sid, (_, end) in sorted(state.open.items()):
        out.append(Close(sid, end))
    state.open.clear()
    state.ring.clear()
    return state, out
