"""Replay service: a historian file (or an MCAP recorded by hrsg) becomes live streams.

Per tick, in time order: the tick's raw rows on ``hrsg/<unit>/raw`` (RawPoint, each used
input row once, ``seq`` contiguous over the run), then its sample on ``hrsg/<unit>/sample``
(PlantSample, ``seq`` contiguous from 0, ``t_ns`` strictly increasing), then any event the
tick closes (a gap, a stale run). Pacing with an injected clock (:class:`PlayerClock`):

    due_steady(t) = anchor_steady + (t - anchor_t) / speed      (--speed; 1 = real time)

``--afap`` publishes as fast as the subscribers take it (BLOCK congestion control).
``--start``/``--end`` cut a window (ISO time or offset from the file start); ``--loop``
starts over at the end with every ``t_ns`` shifted by the played span, so ``t_ns`` keeps
increasing and ``seq`` keeps counting. The queryable ``hrsg/<unit>/replay/control`` takes
JSON ``{"op": "pause" | "resume" | "step" (n) | "seek" (t) | "rate" (speed | afap) |
"status"}`` (or the same as selector parameters) and answers JSON.

In twin mode (``--mode twin``) the ticks go to ``hrsg/<unit>/disturbance`` instead, and the
plant service (:mod:`services.stages.plant`) publishes ``sample`` in lock-step with the controller.
The replay then stays at most ``twin_ahead`` ticks ahead of the plant's samples (half the
plant's read-ahead, ``[services.plant] max_pending_ticks``), so the plant never stops
reading disturbances: a full queue would hold up the receiving thread of its link, and
the command it waits for may come over that same link (a deadlock across processes).

Events (``hrsg/<unit>/event``, source ``replay``): ``replay.start``, ``replay.pass`` (a new
loop pass or a backwards seek), ``replay.gap`` (tick spacing above 1.5 periods),
``replay.stale`` (a signal stale for a run of ticks, one event per run), ``replay.rejected``
(the reader's rejected-row counts, one summary), ``replay.end``; at most
``max_events_per_pass`` gap/stale events per pass, then one ``replay.events_capped``.
Their contents depend only on the input and the configuration, never on the speed.
"""

from __future__ import annotations

import json
import math
from array import array
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from pipeline.errors import InputError, UsageError
from pipeline.historian.types import Q_STALE
from pipeline.messages import PlantSample, RawPoint, encode
from pipeline.signals import QUALITIES
from services.runtime.config import ReplayOptions, RunConfig, TimeSpec, format_t_ns, parse_time_spec
from services.runtime.source import SampleSource, resumed
from services.stages.progress import ReplayProgress
from services.storage.passes import Pass, Tick
from services.storage.sources import OpenedSource, TickSource, open_source
from services.transport import keys
from services.transport.bus import Bus, PendingQuery, Publisher, QueryInbox, Subscription
from services.transport.clock import Clock, PlayerClock

TICKS_PER_POLL = 2048  # ticks published per poll() at most (then heartbeat, control)
POLL_SLICE_S = 0.05  # longest sleep inside one poll() [s]
TWIN_WAIT_S = 2e-3  # twin: sleep while waiting for the plant to catch up (it is up to
#                    twin_ahead ticks behind: a few ms more do not stall it, and fewer
#                    wake-ups leave the interpreter lock to the stream services) [s]
CONTROL_EVERY_AFAP = 64  # check the control queryable every N ticks when not pacing


_QNAMES = np.array(QUALITIES, dtype=object)  # Q_* code -> quality name


class _SeqHead(msgspec.Struct, forbid_unknown_fields=False):
    seq: int = -1


_seq_head = msgspec.json.Decoder(_SeqHead)


def _percentile(values: array[float], q: float) -> float | None:
    if not len(values):
        return None
    return float(np.percentile(np.frombuffer(values, dtype=np.float64), q))


class ReplayService(SampleSource):
    """Publishes ``raw`` and ``sample`` from a tick source, paced by the injected clock."""

    name = "replay"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock,
                 source: OpenedSource | None = None,
                 progress: ReplayProgress | None = None) -> None:
        super().__init__(cfg, bus, clock)
        if cfg.replay is None:
            raise UsageError("the replay service needs [replay] options (a file to play)")
        self.opts: ReplayOptions = resumed(cfg.replay, cfg.resume, self.name)
        if not self.opts.afap and not self.opts.speed > 0:
            raise UsageError(f"--speed must be > 0, not {self.opts.speed}")
        self.source = source or open_source(self.opts.file, self.opts.tags, cfg.unit)
        self.input_rows: dict[str, Any] = {}  # the first pass's row accounting (result())
        tz = self.source.timezone
        self._start_spec: TimeSpec | None = (
            None if self.opts.start is None else parse_time_spec(self.opts.start, tz))
        self._end_spec: TimeSpec | None = (
            None if self.opts.end is None else parse_time_spec(self.opts.end, tz))
        tagmap = self.source.tagmap
        self._tag_of: dict[str, str] = (
            {} if tagmap is None else {s: m.tag for s, m in tagmap.signals.items()})
        self._period_ns: int | None = (
            None if tagmap is None else round(tagmap.source.period_s * 1e9))
        self.progress = progress or ReplayProgress(self.opts.progress)
        self._afap = self.opts.afap
        self._pc = PlayerClock(clock, 1.0 if self.opts.afap else self.opts.speed)
        self._paused = False
        self._steps = 0  # ticks to publish while paused (step)
        if self.opts.paused:
            self._paused = True
            self._pc.pause()
        self._pending: Tick | None = None
        self._pass: Pass | None = None
        self._pass_no = 0
        self._anchored = False
        self._finished = False
        self._window: tuple[int | None, int | None] = (None, None)  # file-time window
        self._window_first_file_t: int | None = None  # first played tick (file time)
        # seq numbering: from ReplayOptions.first_seq / first_raw_seq (0 for a fresh run;
        # a restarted replay continues the stream's numbering, services/supervisor.py)
        self._seq0 = self.opts.first_seq
        self._raw_seq0 = self.opts.first_raw_seq
        self._seq = self._seq0  # next sample seq
        self._raw_seq = self._raw_seq0  # next raw seq
        self._last_t_ns: int | None = None  # last published sample t_ns
        self._first_t_ns: int | None = None
        self._prev_file_t: int | None = None
        # The last sample's quality map, reused while the names are the same (most ticks)
        self._qdict: dict[str, str] = {}
        self._qnames: list[str] | None = None
        self._qsignals: tuple[str, ...] | None = None
        self._events_this_pass = 0
        self._capped = False
        self._stale_since: dict[str, tuple[int, int]] = {}  # signal -> (first t, ticks)
        self._stale_last: dict[str, int] = {}
        self._rejected_reported = False
        self.lateness_s: array[float] = array("d")  # paced ticks: published - due [s]
        self._wall0_ns: int | None = None
        self._wall1_ns: int | None = None
        self._raw_pub: Publisher | None = None
        self._sample_pub: Publisher | None = None
        self._control: QueryInbox | None = None
        self._plant_sub: Subscription | None = None  # twin: the plant's samples
        self._plant_seq = -1  # twin: seq of the last plant sample seen
        self.twin_ahead = 128  # twin: ticks ahead of the plant's samples, at most
        if cfg.mode == "twin":
            from services.stages.plant import PlantOptions

            self.twin_ahead = max(1, PlantOptions.from_run(cfg).max_pending_ticks // 2)

    # --- lifecycle ------------------------------------------------------------------
    def setup(self) -> None:
        self._raw_pub = self.bus.publisher(keys.raw(self.unit))
        # Twin mode: the ticks are the plant's disturbances; the plant service publishes
        # the samples (services/plant.py).
        self._sample_pub = self.bus.publisher(
            keys.disturbance(self.unit) if self.cfg.mode == "twin" else keys.sample(self.unit))
        self._control = self.bus.queryable(keys.replay_control(self.unit))
        if self.cfg.mode == "twin":
            self._plant_sub = self.bus.subscribe(keys.sample(self.unit), capacity=65536)

    def teardown(self) -> None:
        self.progress.close(self._last_t_ns)
        if self._pass is not None:
            self._pass.close()
        for p in (self._raw_pub, self._sample_pub):
            if p is not None:
                p.close()
        if self._control is not None:
            self._control.close()
        if self._plant_sub is not None:
            self._plant_sub.close()

    def result(self) -> dict[str, Any]:
        r = super().result()
        wall_s = 0.0
        if self._wall0_ns is not None:
            end = self._wall1_ns if self._wall1_ns is not None else self.clock.monotonic_ns()
            wall_s = (end - self._wall0_ns) / 1e9
        sim_s = 0.0
        if self._first_t_ns is not None and self._last_t_ns is not None:
            sim_s = (self._last_t_ns - self._first_t_ns) / 1e9 + (self._period_ns or 0) / 1e9
        late_ms = array("d", (x * 1e3 for x in self.lateness_s))
        r.update(self.input_rows)
        r.update(ticks=self._ticks(), raw_rows=self._raw_rows(), passes=self._pass_no + 1,
                 first_seq=self._seq0, first_raw_seq=self._raw_seq0,
                 first_t_ns=self._first_t_ns, last_t_ns=self._last_t_ns,
                 publish_wall_s=wall_s, sim_s=sim_s, published=self._published(),
                 jitter_p50_ms=_percentile(late_ms, 50), jitter_p99_ms=_percentile(late_ms, 99),
                 jitter_max_ms=max(late_ms) if late_ms else None,
                 paced_ticks=len(late_ms), publish_start_mono_ns=self._wall0_ns,
                 publish_end_mono_ns=self._wall1_ns)
        return r

    # --- the loop -------------------------------------------------------------------
    def poll(self, timeout_s: float) -> bool:
        if self._finished:
            return False
        clock = self.clock
        budget_end = clock.monotonic_ns() + round(min(timeout_s, POLL_SLICE_S) * 1e9)
        for n in range(TICKS_PER_POLL):
            if not self._afap or n % CONTROL_EVERY_AFAP == 0:
                self._serve_control()
            if self.stop_requested:
                self._end(interrupted=True)
                return False
            if self._paused and self._steps == 0:
                left = (budget_end - clock.monotonic_ns()) / 1e9
                if left <= 0:
                    return True
                clock.sleep(min(left, 0.01))
                continue
            tick = self._pending
            if tick is None:
                tick = self._next_tick()
                if tick is None:
                    self._end(interrupted=False)
                    return False
            if self._plant_sub is not None and not self._plant_caught_up():
                self._pending = tick  # twin: wait for the plant (module docstring)
                left = (budget_end - clock.monotonic_ns()) / 1e9
                if left <= 0:
                    return True
                clock.sleep(min(left, TWIN_WAIT_S))
                continue
            stepping = self._steps > 0
            if not self._afap and not stepping and self._anchored:
                wait = self._pc.wait_s(tick.t_ns)
                if wait > 0:
                    left = (budget_end - clock.monotonic_ns()) / 1e9
                    if wait > left:
                        self._pending = tick
                        clock.sleep(max(0.0, left))
                        return True
                    clock.sleep(wait)
                self.lateness_s.append(
                    (clock.monotonic_ns() - self._pc.steady_ns(tick.t_ns)) / 1e9)
            self._pending = None
            self._publish(tick)
            if stepping:
                self._steps -= 1
                self._pc.jump(tick.t_ns)
        return True

    def _plant_caught_up(self) -> bool:
        """Twin: the plant's samples are at most ``twin_ahead`` ticks behind."""
        assert self._plant_sub is not None
        while (r := self._plant_sub.try_recv()) is not None:
            try:
                seq = _seq_head.decode(r.payload).seq
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue  # the plant's own problem: its consumers count and report it
            self._plant_seq = max(self._plant_seq, seq)
        return self._seq - self._plant_seq <= self.twin_ahead

    def _next_tick(self) -> Tick | None:
        while True:
            p = self._pass
            if p is None:
                p = self._pass = self._new_pass(shift_ns=0)
            tick = p.next()
            if tick is not None:
                return tick
            # End of a pass.
            self._report_rejected(p)
            p.close()
            self._check_window_not_empty(p)
            if not (self.opts.loop and p.published and self._last_t_ns is not None
                    and self._window_first_file_t is not None):
                return None
            shift = self._last_t_ns + self._period() - self._window_first_file_t
            self._pass = self._new_pass(shift_ns=shift)
            self._pass_no += 1
            self._events_this_pass = 0
            self._capped = False
            self._prev_file_t = None
            self.publish_event("replay.pass", f"replay pass {self._pass_no + 1} "
                               f"(t_ns shifted by {shift / 1e9:.0f} s)", self._last_t_ns
                               + self._period(), "info",
                               {"pass": self._pass_no, "shift_ns": shift})

    def _check_window_not_empty(self, p: Pass) -> None:
        """A --start/--end window that holds no tick of the file is a usage error (exit 2,
        with the file's span), not an empty run."""
        if (p.published or self._pass_no or self._window_first_file_t is not None
                or (self._start_spec is None and self._end_spec is None)
                or p.first_file_t_ns is None):
            return
        if self.resume is not None:  # restarted after the file's last tick: nothing is left
            self._last_t_ns = self.resume.after_t_ns  # the stream ends where it stood
            return
        last = p.last_file_t_ns if p.last_file_t_ns is not None else p.first_file_t_ns
        lo, hi = self._window
        want = " to ".join(x for x in (
            f"--start {self.opts.start}" if self.opts.start is not None else "",
            f"--end {self.opts.end}" if self.opts.end is not None else "") if x)
        raise UsageError(
            f"{self.opts.file}: {want} holds no tick: the file spans "
            f"{format_t_ns(p.first_file_t_ns)} to {format_t_ns(last)}"
            + (f" (window {'-' if lo is None else format_t_ns(lo)} to "
               f"{'-' if hi is None else format_t_ns(hi)})"))

    def _new_pass(self, shift_ns: int, lo_ns: int | None = None) -> Pass:
        src = self.source.open()
        p = Pass(src, shift_ns, self.opts.batch_ticks, None, None)
        first = p.peek_first()
        if first is None:
            return p
        lo, hi = self._window
        if self._window_first_file_t is None:  # first pass: resolve --start/--end
            lo = None if self._start_spec is None else self._start_spec.resolve(first)
            hi = None if self._end_spec is None else self._end_spec.resolve(first)
            if lo is not None and hi is not None and hi < lo:
                raise UsageError(f"--end ({self.opts.end}) is before --start ({self.opts.start})")
            self._window = (lo, hi)
        p.lo_ns = lo if lo_ns is None else lo_ns
        p.hi_ns = hi
        return p

    def _period(self) -> int:
        return self._period_ns or 1_000_000_000

    # --- publishing -----------------------------------------------------------------
    def _publish(self, tick: Tick) -> None:
        assert self._pass is not None and self._sample_pub is not None
        p = self._pass
        t = tick.t_ns
        if self._first_t_ns is None:
            self._begin(tick)
        if self._period_ns is None and self._prev_file_t is not None:
            self._period_ns = tick.file_t_ns - self._prev_file_t
        if self.opts.raw and tick.raw_hi > tick.raw_lo and self._raw_pub is not None:
            put = self._raw_pub.put
            shift = p.shift_ns
            tag_of = self._tag_of or getattr(p.source, "tags", None) or {}
            seq = self._raw_seq
            for t_row, sig, value, raw_value, status, line, text in (
                    p.raw_rows[tick.raw_lo:tick.raw_hi]):
                # RawPoint's fields in order: t_ns, tag, signal, value, status, seq, line,
                # raw_value, text (positional: the cheaper call, once per raw row).
                put(encode(RawPoint(t_row + shift, tag_of.get(sig, sig), sig, value, status,
                                    seq, line, raw_value, text)))
                seq += 1
            self._raw_seq = seq
        qd = self._qdict
        if tick.qnames != self._qnames or tick.signals is not self._qsignals:
            qd = self._qdict = dict(zip(tick.signals, tick.qnames, strict=True))
            self._qnames, self._qsignals = tick.qnames, tick.signals
        self._sample_pub.put(encode(PlantSample(
            t_ns=t, seq=self._seq, values=dict(zip(tick.signals, tick.values, strict=True)),
            quality=qd)))  # type: ignore[arg-type]
        self._seq += 1
        self.processed = self._ticks()
        self.last_t_ns = t
        self._last_t_ns = t
        p.published += 1
        self._track_gaps(tick)
        self._prev_file_t = tick.file_t_ns
        self.progress.update(t)

    def _begin(self, tick: Tick) -> None:
        """First tick of the run: anchor the clock, announce the start."""
        self._first_t_ns = tick.t_ns
        self._window_first_file_t = tick.file_t_ns
        self._wall0_ns = self.clock.monotonic_ns()
        if not self._anchored:
            self._pc.start(tick.t_ns)
            self._anchored = True
        end_ns = self.source.end_ns
        if end_ns is None and "ticks" in self.source.hints:
            end_ns = tick.t_ns + (self.source.hints["ticks"] - 1) * self._period()
        if self._window[1] is not None:
            end_ns = self._window[1]
        self.progress.start(tick.t_ns, None if self.opts.loop else end_ns)
        lo, hi = self._window
        self.publish_event(
            "replay.start", f"replay of {Path(self.opts.file).name} from "
            f"{format_t_ns(tick.t_ns)}", tick.t_ns, "info",
            {"file": Path(self.opts.file).name, "kind": self.source.kind,
             "signals": list(tick.signals), "first_t_ns": tick.t_ns,
             "window": [lo, hi], "loop": self.opts.loop})
        for text in self.source.warnings():  # recorded, as hrsg replay printed them
            self.publish_event("input.timing", text, tick.t_ns, "warning",
                               {"file": Path(self.opts.file).name})

    def _track_gaps(self, tick: Tick) -> None:
        """Gap and stale-run events, one per run, emitted when the run ends."""
        t = tick.t_ns
        prev = self._prev_file_t
        if prev is not None and tick.file_t_ns - prev > 1.5 * self._period():
            missing = round((tick.file_t_ns - prev) / self._period()) - 1
            self._limited_event(
                "replay.gap", f"no ticks for {(tick.file_t_ns - prev) / 1e9:.0f} s "
                f"before {format_t_ns(t)}", t, "warning",
                {"from_t_ns": t - (tick.file_t_ns - prev), "to_t_ns": t,
                 "missing_ticks": missing})
        quals = tick.quality
        if Q_STALE in quals or self._stale_since:
            ended: list[str] = []
            for j, q in enumerate(quals):
                sig = tick.signals[j]
                if q == Q_STALE:
                    if sig in self._stale_since:
                        first, n = self._stale_since[sig]
                        self._stale_since[sig] = (first, n + 1)
                    else:
                        self._stale_since[sig] = (t, 1)
                    self._stale_last[sig] = t
                elif sig in self._stale_since:
                    ended.append(sig)
            if ended:
                self._stale_events(ended, t)

    def _stale_events(self, sigs: list[str], t_now: int) -> None:
        """One event per stale run; signals stale over the same ticks share one event."""
        runs: dict[tuple[int, int, int], list[str]] = {}
        for sig in sigs:
            first, n = self._stale_since.pop(sig)
            last = self._stale_last.pop(sig, first)
            runs.setdefault((first, last, n), []).append(sig)
        for (first, last, n), names in runs.items():
            self._limited_event(
                "replay.stale", f"{', '.join(names)} stale for {n} ticks from "
                f"{format_t_ns(first)}", t_now, "warning",
                {"signals": names, "from_t_ns": first, "to_t_ns": last, "ticks": n})

    def _limited_event(self, kind: str, text: str, t_ns: int, severity: Any,
                       data: dict[str, Any]) -> None:
        if self._events_this_pass < self.opts.max_events_per_pass:
            self._events_this_pass += 1
            self.publish_event(kind, text, t_ns, severity, data)
        elif not self._capped:
            self._capped = True
            self.publish_event("replay.events_capped",
                               f"more than {self.opts.max_events_per_pass} gap/stale events "
                               "in this pass; the rest are not reported", t_ns, "info",
                               {"limit": self.opts.max_events_per_pass})

    def _report_rejected(self, p: Pass) -> None:
        if self._rejected_reported:
            return
        self._rejected_reported = True
        acc = getattr(p.source, "accounting", None)
        rejected = dict(getattr(acc, "rows_rejected", {}) or {})
        if acc is not None:
            self.input_rows = {"rows_read": int(acc.rows_read), "rows_used": int(acc.rows_used),
                               "rows_rejected": dict(sorted(rejected.items()))}
        if not rejected or acc is None:
            return
        total = sum(rejected.values())
        t = self._last_t_ns if self._last_t_ns is not None else 0
        self.publish_event(
            "replay.rejected", f"{total} input rows rejected: " + ", ".join(
                f"{k} {v}" for k, v in sorted(rejected.items())), t, "warning",
            {"rows_read": acc.rows_read, "rows_used": acc.rows_used,
             "rejected": dict(sorted(rejected.items()))})

    def _end(self, interrupted: bool) -> None:
        if self._finished:
            return
        self._finished = True
        self._wall1_ns = self.clock.monotonic_ns()
        if self._pass is not None and not interrupted:
            self._report_rejected(self._pass)
        t = self._last_t_ns if self._last_t_ns is not None else 0
        if self._stale_since:
            self._stale_events(sorted(self._stale_since), t)
        data: dict[str, Any] = {"last_seq": self._seq - 1, "last_t_ns": t,
                                "ticks": self._ticks(), "raw_rows": self._raw_rows(),
                                "passes": self._pass_no + 1, "interrupted": interrupted}
        if self._seq0 or self._raw_seq0:  # a resumed stream: where this replay took over
            data.update(first_seq=self._seq0, first_raw_seq=self._raw_seq0)
        self.progress.close(self._last_t_ns)
        self.end_stream(t, f"replay ended after {self._ticks()} ticks"
                        + (" (interrupted)" if interrupted else ""), data,
                        {"ticks": self._ticks(), "raw_rows": self._raw_rows()})

    def _published(self) -> dict[str, int]:
        """Messages published per stream (the summary's counts when nothing records)."""
        out: dict[str, int] = {}
        if self._raw_rows():
            out["raw"] = self._raw_rows()
        if self._ticks():
            out["disturbance" if self.cfg.mode == "twin" else "sample"] = self._ticks()
        return out

    def _ticks(self) -> int:
        """Samples this replay published (seq runs from first_seq)."""
        return self._seq - self._seq0

    def _raw_rows(self) -> int:
        """Raw rows this replay published (seq runs from first_raw_seq)."""
        return self._raw_seq - self._raw_seq0

    # --- control --------------------------------------------------------------------
    def _serve_control(self) -> None:
        inbox = self._control
        if inbox is None:
            return
        q = inbox.try_recv()
        while q is not None:
            self._answer(q)
            q = inbox.try_recv()

    def _answer(self, q: PendingQuery) -> None:
        req: dict[str, Any] = dict(q.parameters)
        if q.payload:
            try:
                body = json.loads(q.payload)
            except (json.JSONDecodeError, UnicodeDecodeError):
                q.reply_err(json.dumps({"ok": False, "error": "payload is not JSON"}).encode())
                return
            if not isinstance(body, dict):
                q.reply_err(json.dumps({"ok": False, "error": "payload must be an object"})
                            .encode())
                return
            req.update(body)
        try:
            self._apply(req)
        except (ValueError, TypeError, KeyError, InputError) as exc:
            q.reply_err(json.dumps({"ok": False, "error": str(exc)}).encode())
            return
        q.reply(json.dumps(self.control_status()).encode())

    def control_status(self) -> dict[str, Any]:
        return {"ok": True, "paused": self._paused, "afap": self._afap,
                "speed": None if self._afap else self._pc.rate, "next_seq": self._seq,
                "t_ns": self._last_t_ns, "pass": self._pass_no, "finished": self._finished}

    def _apply(self, req: dict[str, Any]) -> None:
        op = str(req.get("op", "status"))
        if op == "status":
            return
        if op == "pause":
            self._paused = True
            self._pc.pause()
        elif op == "resume":
            self._paused = False
            self._steps = 0
            if self._last_t_ns is not None:
                self._pc.jump(self._last_t_ns)
            self._pc.resume()
        elif op == "step":
            n = int(req.get("n", 1))
            if n < 1:
                raise ValueError("step n must be >= 1")
            if not self._paused:
                self._paused = True
                self._pc.pause()
            self._steps += n
        elif op == "rate":
            if str(req.get("afap", "")).lower() in ("1", "true"):
                self._afap = True
            else:
                speed = float(req["speed"])
                if not (speed > 0 and math.isfinite(speed)):
                    raise ValueError("speed must be a positive number")
                self._pc.set_rate(speed)
                if self._afap and self._last_t_ns is not None:
                    self._pc.jump(self._last_t_ns)
                self._afap = False
        elif op == "seek":  # t: ISO time or offset; t_ns: file time [UTC ns] (Foxglove)
            self._seek(None if "t_ns" in req else str(req["t"]),
                       int(req["t_ns"]) if "t_ns" in req else None)
        else:
            raise ValueError(f"unknown op {op!r}: pause, resume, step, seek, rate, status")

    def _seek(self, text: str | None, t_ns: int | None = None) -> None:
        p = self._pass
        if p is None and not self._finished:  # paused before the first tick: open the pass
            p = self._pass = self._new_pass(shift_ns=0)
        first = None if p is None else p.first_file_t_ns
        if p is None or first is None:
            raise ValueError("nothing to seek in yet")
        target = (t_ns if t_ns is not None
                  else parse_time_spec(str(text), self.source.timezone).resolve(first))
        lo, hi = self._window
        if lo is not None and target < lo:
            target = lo
        if hi is not None and target > hi:
            raise ValueError(f"seek target {format_t_ns(target)} is after the end")
        current = self._pending.file_t_ns if self._pending else self._prev_file_t
        if current is None or target >= current:
            p.lo_ns = target if p.lo_ns is None else max(p.lo_ns, target)
            if self._pending is not None and self._pending.file_t_ns < target:
                self._pending = None
            self._pc.jump(target + p.shift_ns)
            return
        # Backwards: a new pass from the target, shifted so t_ns keeps increasing.
        assert self._last_t_ns is not None
        shift = self._last_t_ns + self._period() - target
        self._report_rejected(p)
        p.close()
        self._pass = self._new_pass(shift_ns=shift, lo_ns=target)
        self._pass_no += 1
        self._events_this_pass = 0
        self._capped = False
        self._pending = None
        self._prev_file_t = None
        self._pc.jump(target + shift)
        self.publish_event("replay.pass", f"seek back to {format_t_ns(target)}: pass "
                           f"{self._pass_no + 1}", target + shift, "info",
                           {"pass": self._pass_no, "shift_ns": shift, "seek_to": target})


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> ReplayService:
    """Factory of the stage (services.runtime.topology)."""
    return ReplayService(cfg, bus, clock)


SourceFactory = Callable[[], TickSource]
