"""Who is alive, who has ended, who has gone: the one tracker of the end-of-stream protocol.

Every service declares a liveliness token ``hrsg/<unit>/health/<name>`` once its
subscribers are up, publishes ``Event(kind="service.end")`` once it has handled its last
tick, and a source publishes ``Event(kind="replay.end", data={"last_seq", "last_t_ns",
...})`` after its last tick. :class:`Liveness` turns the tokens and those two events into
three sets per unit, on the injected clock:

- ``alive``: token up now (``seen``: up at some time);
- ``ended``: published ``service.end``; an Event, so it is ordered with the data that
  service sent from the same session: once it is here, everything sent before it is in
  the subscribers' queues;
- ``gone``: token lost and not back. A token's loss may overtake data still in flight (seen
  across processes), so users give it a grace period (:meth:`lost`, :meth:`gone_for`)
  before they take the service for finished.

The stream services, the recorder, the supervisor, the runners' startup barrier and their
linger at the end all read it. A caller that already reads the event stream (the recorder
records it) hands events in with :meth:`note_event` instead of a second subscription.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgspec

from services.transport import keys
from services.transport.bus import Bus, Subscription
from services.transport.clock import Clock

END_KIND = "service.end"  # Event.kind a service publishes once it has processed the last tick
REPLAY_END_KIND = "replay.end"  # Event.kind a source publishes after its last tick


class EventHead(msgspec.Struct, forbid_unknown_fields=False):
    """The fields of an Event the protocol reads (the rest is not decoded)."""

    kind: str = ""
    source: str = ""
    t_ns: int = 0
    data: dict[str, Any] = msgspec.field(default_factory=dict)


_event_head = msgspec.json.Decoder(EventHead)


def decode_event_head(payload: bytes) -> EventHead | None:
    """Kind, source, t_ns and data of an Event payload; None if it is not one."""
    try:
        return _event_head.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None


@dataclass(frozen=True)
class StreamEnd:
    """A source's ``replay.end``: where the stream ended."""

    source: str  # the service that published it (replay, tail, ...)
    last_seq: int  # seq of its last sample (-1: none)
    last_t_ns: int  # t_ns of its last sample [UTC ns]
    interrupted: bool  # ended by a stop request, not by the end of its input

    @classmethod
    def of(cls, head: EventHead) -> StreamEnd:
        d = head.data
        return cls(head.source, int(d.get("last_seq", -1)), int(d.get("last_t_ns", head.t_ns)),
                   bool(d.get("interrupted", False)))


class Liveness:
    """alive / ended / gone per service of one unit (module docstring).

    ``events=False``: no event subscription of its own; the caller hands events in
    (:meth:`note_event`). :meth:`update` drains what has arrived (events first, then
    tokens) and returns the transitions, in arrival order, as ``(name, what)`` with
    ``what`` one of ``alive``, ``gone``, ``ended``.
    """

    def __init__(self, bus: Bus, unit: str, clock: Clock, *, events: bool = True,
                 event_capacity: int = 65536) -> None:
        self.clock = clock
        self.alive: set[str] = set()  # token up now
        self.seen: set[str] = set()  # token up at some time
        self.ended: set[str] = set()  # published service.end
        self.gone: set[str] = set()  # token lost and not back
        self.stream_end: StreamEnd | None = None  # the last replay.end seen
        self.ends: list[StreamEnd] = []  # every replay.end seen, in arrival order
        self._gone_at: dict[str, int] = {}  # when the loss was seen [clock ns]
        self._live: Subscription | None = bus.subscribe_liveliness(keys.health_all(unit))
        self._events: Subscription | None = (
            bus.subscribe(keys.event(unit), capacity=event_capacity) if events else None)
        self._changes: list[tuple[str, str]] = []

    # --- feeding ----------------------------------------------------------------------
    def note_event(self, payload: bytes) -> EventHead | None:
        """Take one Event payload (``service.end``, ``replay.end``); its head, or None."""
        head = decode_event_head(payload)
        if head is None:
            return None
        if head.kind == END_KIND and head.source:
            if head.source not in self.ended:
                self.ended.add(head.source)
                self._changes.append((head.source, "ended"))
        elif head.kind == REPLAY_END_KIND:
            self.stream_end = StreamEnd.of(head)
            self.ends.append(self.stream_end)
        return head

    def update(self) -> list[tuple[str, str]]:
        """Drain events, then tokens; the transitions seen (class docstring)."""
        if self._events is not None:
            while (e := self._events.try_recv()) is not None:
                self.note_event(e.payload)
        if self._live is not None:
            now = self.clock.monotonic_ns()
            while (r := self._live.try_recv()) is not None:
                name = keys.service_of_health(r.key)
                if name is None:
                    continue
                if r.kind == "put":
                    self.seen.add(name)
                    self.gone.discard(name)
                    self._gone_at.pop(name, None)
                    if name not in self.alive:
                        self.alive.add(name)
                        self._changes.append((name, "alive"))
                elif name in self.alive:
                    self.alive.discard(name)
                    self.gone.add(name)
                    self._gone_at.setdefault(name, now)
                    self._changes.append((name, "gone"))
        out, self._changes = self._changes, []
        return out

    # --- reading ----------------------------------------------------------------------
    def gone_since(self, name: str) -> int | None:
        """When ``name``'s token was seen to go [clock ns]; None when it is not gone."""
        return self._gone_at.get(name) if name in self.gone else None

    def gone_for(self, name: str, seconds: float) -> bool:
        """``name``'s token went at least ``seconds`` ago and has not come back."""
        at = self.gone_since(name)
        return at is not None and self.clock.monotonic_ns() - at >= seconds * 1e9

    def lost(self, grace_s: float = 0.0) -> set[str]:
        """Services gone for at least ``grace_s`` without ``service.end`` (crashed)."""
        return {n for n in self.gone - self.ended if self.gone_for(n, grace_s)}

    def finished(self, grace_s: float = 0.0) -> set[str]:
        """Ended, or lost (:meth:`lost`): nothing more will come from them."""
        return self.ended | self.lost(grace_s)

    def settled(self, names: set[str] | frozenset[str], grace_s: float = 0.0) -> bool:
        """Every one of ``names`` has finished (:meth:`finished`)."""
        return names <= self.finished(grace_s)

    def close(self) -> None:
        for sub in (self._live, self._events):
            if sub is not None:
                sub.close()
        self._live = self._events = None
