"""Loss on the watched streams, counted from their ``seq`` (pure: no bus, no clock).

The supervisor subscribes to the watched streams (the topology's, decoding only ``t_ns`` and
``seq``) and feeds every message to a :class:`LossCounter`: a jump is a gap, a ``seq`` that
starts again at a later ``t_ns`` a restarted publisher. :class:`RawCursor` says where a
restarted source's raw stream continues.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Loss:
    """Messages a stream lost, seen from one subscriber."""

    key: str
    kind: str  # "gap": seq jumped; "resumed": the publisher restarted at a later t_ns
    missing: int  # messages (ticks) lost; for "resumed" estimated from the sample period
    from_seq: int  # last seq seen before
    to_seq: int  # first seq seen after
    before_t_ns: int  # t_ns of the message before the loss
    after_t_ns: int  # t_ns of the message after it


@dataclass
class _StreamState:
    seq: int
    t_ns: int


class LossCounter:
    """Per-key ``seq`` continuity: :meth:`observe` returns a :class:`Loss` or None.

    ``period_ns`` (the sample period, learned from the ``sample`` stream as the smallest
    positive ``t_ns`` step) turns a publisher restart into ticks skipped:
    ``missing = round((t_after - t_before) / period) - 1``, at least 0.
    """

    def __init__(self) -> None:
        self.streams: dict[str, _StreamState] = {}
        self.period_ns: int | None = None
        self.messages = 0
        self.missing = 0  # total messages lost over every key
        self.losses = 0  # number of Loss records

    def observe(self, key: str, seq: int, t_ns: int, is_sample: bool = False) -> Loss | None:
        self.messages += 1
        st = self.streams.get(key)
        if st is None:
            self.streams[key] = _StreamState(seq, t_ns)
            return None
        if is_sample and t_ns > st.t_ns:
            dt = t_ns - st.t_ns
            if seq == st.seq + 1 and (self.period_ns is None or dt < self.period_ns):
                self.period_ns = dt
        loss: Loss | None = None
        if seq > st.seq + 1:
            loss = Loss(key, "gap", seq - st.seq - 1, st.seq, seq, st.t_ns, t_ns)
        elif seq <= st.seq and t_ns > st.t_ns:
            skipped = 0
            if self.period_ns:
                skipped = max(0, round((t_ns - st.t_ns) / self.period_ns) - 1)
            loss = Loss(key, "resumed", skipped, st.seq, seq, st.t_ns, t_ns)
        st.seq = seq
        st.t_ns = max(st.t_ns, t_ns)
        if loss is not None:
            self.losses += 1
            self.missing += loss.missing
        return loss


class RawCursor:
    """Where a restarted source's raw stream continues: :meth:`next_seq` is one past the
    last raw row at or before the last sample seen.

    The raw rows of tick k carry ``t_ns`` in ``(t_{k-1}, t_k]`` and are published before
    sample k (docs/internals.md, replay internals); rows of a tick whose sample was not
    seen may have come already (they are re-sent by the restarted source, with the same
    ``seq``). Arrival order between the two streams does not matter: a raw row later than
    the last sample waits (``ahead``, bounded) until a sample at or after it is seen.
    """

    def __init__(self, max_ahead: int = 65536) -> None:
        self.last_seq = -1  # seq of the last raw row at or before the last sample seen
        self.sample_t_ns: int | None = None  # t_ns of the last sample seen
        self._ahead: deque[tuple[int, int]] = deque(maxlen=max_ahead)  # (t_ns, seq)

    def raw(self, t_ns: int, seq: int) -> None:
        if self.sample_t_ns is not None and t_ns <= self.sample_t_ns:
            self.last_seq = max(self.last_seq, seq)
        else:
            self._ahead.append((t_ns, seq))

    def sample(self, t_ns: int) -> None:
        self.sample_t_ns = t_ns if self.sample_t_ns is None else max(self.sample_t_ns, t_ns)
        ahead = self._ahead
        while ahead and ahead[0][0] <= self.sample_t_ns:
            self.last_seq = max(self.last_seq, ahead.popleft()[1])

    def next_seq(self) -> int:
        return self.last_seq + 1


def loss_dict(loss: Loss) -> dict[str, Any]:
    """A :class:`Loss` as a JSON-able dict."""
    return {"key": loss.key, "kind": loss.kind, "missing": loss.missing,
            "from_seq": loss.from_seq, "to_seq": loss.to_seq,
            "before_t_ns": loss.before_t_ns, "after_t_ns": loss.after_t_ns}
