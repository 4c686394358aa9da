"""The recorder's ring mode: ``[services.recorder] mode = "ring"``.

```toml
[services.recorder]
mode = "ring"
snapshot_on = ["leak.confirmed", "leak.meter_fault"]   # Event kinds that trigger
before = "10m"                                         # plant time kept before a trigger
after = "30m"                                          # recorded after the last trigger
```

Nothing is written until a trigger: the recorder keeps the last ``before`` of every stream
in memory (:mod:`pipeline.ring`), and each snapshot becomes one complete MCAP,
``OUT-0000.mcap``, ``OUT-0001.mcap``, ... (``OUT`` = ``[record] out``), each with the run's
``hrsg.run`` metadata and attachments, a metadata record ``hrsg.snapshot`` (trigger kind
and time, window) and its manifest. :class:`RingSink` stands where the recorder's
:class:`services.storage.mcap_store.Recording` stands (``write``, ``flush``, ``close``,
``files``, ``totals``), so the recorder's loop is unchanged; the options are the
recorder's (``services.stages.recorder.RecorderOptions``), checked before the run starts.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import msgspec

from pipeline import ring
from services.runtime.config import format_t_ns
from services.storage.mcap_store import Recording, RecordingHeader, TopicStats, split_name
from services.transport import keys


class _Kind(msgspec.Struct, forbid_unknown_fields=False):
    kind: str = ""


_kind = msgspec.json.Decoder(_Kind)
CLOCK_STREAMS = frozenset({"sample", "disturbance"})  # their t_ns is the ring's plant clock


class RingSink:
    """Ring buffer in front of one :class:`Recording` per snapshot."""

    def __init__(self, out: str, header: RecordingHeader, cfg: ring.RingConfig,
                 paced: frozenset[str] = frozenset(), **recording_opts: Any) -> None:
        self.out = out
        self.paced = paced  # streams of one message per tick (the topology's watched ones)
        self.header = header
        self.cfg = cfg
        self.opts = recording_opts
        self.state = ring.init()
        self.files: list[str] = []
        self.totals: dict[str, TopicStats] = {}
        self.snapshots: list[dict[str, Any]] = []  # per snapshot: file, trigger(s), window
        self._open: dict[int, Recording] = {}  # snapshot id -> its file

    def write(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        stream = keys.stream_name(topic)
        trig = None
        if stream == "event":
            try:
                k = _kind.decode(payload).kind
            except (msgspec.DecodeError, msgspec.ValidationError):
                k = ""
            trig = k if k in self.cfg.triggers else None
        # every stamp may be plant time: a heartbeat's is its service's last tick (or the
        # wall clock before one, which the ring files at its clock)
        msg = ring.Msg(topic, payload, log_time_ns, True, trig, stream in CLOCK_STREAMS,
                       stream in self.paced)
        _, actions = ring.step(self.cfg, self.state, msg)
        if actions:
            self._apply(actions)

    def write_many(self, items: list[tuple[str, bytes, int]]) -> None:
        """:meth:`write` for each ``(topic, payload, log_time_ns)`` in order."""
        for topic, payload, t in items:
            self.write(topic, payload, t)

    def _apply(self, actions: list[ring.Action]) -> None:
        for a in actions:
            if isinstance(a, ring.Write):
                self._open[a.snapshot].write(a.msg.key, a.msg.payload, a.log_time_ns)
            elif isinstance(a, ring.Open):
                path = split_name(self.out, a.snapshot)
                meta = dict(self.header.metadata)
                meta.update({"snapshot_index": str(a.snapshot), "snapshot_trigger": a.trigger,
                             "snapshot_trigger_t_ns": str(a.trigger_t_ns),
                             "snapshot_start_ns": str(a.start_ns),
                             "snapshot_end_ns": str(a.end_ns)})
                self._open[a.snapshot] = Recording(path, replace(self.header, metadata=meta),
                                                   **self.opts)
                self.files.append(path)
                self.snapshots.append({"file": path, "triggers": [[a.trigger, a.trigger_t_ns]],
                                       "start_ns": a.start_ns, "end_ns": a.end_ns,
                                       "start": format_t_ns(a.start_ns),
                                       "end": format_t_ns(a.end_ns)})
            elif isinstance(a, ring.Extend):
                snap = self.snapshots[a.snapshot]
                snap["triggers"].append([a.trigger, a.trigger_t_ns])
                snap["end_ns"], snap["end"] = a.end_ns, format_t_ns(a.end_ns)
            elif isinstance(a, ring.Close):
                self._close_open(a.snapshot)

    def _close_open(self, sid: int) -> None:
        rec = self._open.pop(sid, None)
        if rec is None:
            return
        snap = self.snapshots[sid]
        rec.sink.add_metadata("hrsg.snapshot", {
            "trigger": snap["triggers"][0][0], "triggers": msgspec.json.encode(
                snap["triggers"]).decode(), "start_ns": str(snap["start_ns"]),
            "end_ns": str(snap["end_ns"])})
        rec.close()
        for topic, st in rec.totals.items():
            tot = self.totals.setdefault(topic, TopicStats(schema=st.schema))
            if tot.count == 0:
                tot.first_t_ns = st.first_t_ns
            tot.count += st.count
            tot.last_t_ns = st.last_t_ns

    def flush(self) -> None:
        for rec in self._open.values():
            rec.flush()

    def close(self) -> None:
        _, actions = ring.finish(self.state)
        self._apply(actions)
        for sid in list(self._open):
            self._close_open(sid)

    def result(self) -> dict[str, Any]:
        """The recorder's result in ring mode: the snapshots (file, triggers, window,
        ``complete_start``), every trigger seen, the ring's peak size [messages], messages
        that came too late for their snapshot (``late``, ``short_snapshots``), and how far
        behind the samples the streams came (``max_lag_s``, plant time) against the
        allowance (``grace_s``)."""
        st = self.state
        for sid, snap in enumerate(self.snapshots):
            snap["complete_start"] = sid not in st.short
        return {"mode": "ring", "snapshots": self.snapshots,
                "triggers": [list(t) for t in st.triggers],
                "ring_peak_messages": st.peak_len, "late": st.late,
                "short_snapshots": list(st.short), "max_lag_s": st.max_lag_ns / 1e9,
                "grace_s": self.cfg.grace_ns / 1e9, "slack_s": self.cfg.slack_ns / 1e9}
