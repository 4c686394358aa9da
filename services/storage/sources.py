"""What the replay plays: tick sources over historian files or recorded MCAP files.

A tick source has the historian reader's interface (docs/internals.md): ``signals``,
``iter_batches(max_ticks) -> Iterator[TickBatch]`` and, after iteration, ``accounting``.
:func:`open_source` picks the reader by content: an MCAP recorded by this project
(:class:`McapTickSource`: its ``sample`` stream, and its ``raw`` rows), or any historian
format through ``pipeline.historian.open_historian``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import msgspec
import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.historian.types import Accounting, RawBatch, TagMap, TickBatch
from pipeline.messages import PlantSample, RawPoint
from pipeline.signals import QUALITIES
from services.runtime.config import ReplayOptions, parse_time_spec
from services.storage.mcap_store import is_mcap, iter_messages, quick_summary
from services.transport import keys


class TickSource(Protocol):
    @property
    def signals(self) -> tuple[str, ...]: ...
    def iter_batches(self, max_ticks: int = 4096) -> Iterator[TickBatch]: ...


@dataclass(frozen=True)
class OpenedSource:
    """A source factory (each call starts a new pass) and what is known up front."""

    open: Callable[[], TickSource]
    kind: str  # "historian" | "mcap"
    tagmap: TagMap | None  # None for MCAP inputs
    timezone: str = "UTC"  # plant zone for ISO times without an offset
    end_ns: int | None = None  # last tick time when known before reading [UTC ns]
    start_ns: int | None = None
    hints: dict[str, int] = field(default_factory=dict)  # "ticks": total, once the reader knows
    dispose: Callable[[], None] = lambda: None  # release a pre-opened reader never used
    period_s: float | None = None  # tick period of the stream [s] (tag map; MCAP: spacing)
    warnings: Callable[[], list[str]] = lambda: []  # the input's timing warnings (the
    # historian reader's first pass: which signals a service needs would be stale, with the
    # tag-map fix), known before the first tick

    def close(self) -> None:
        self.dispose()


def _q_codes() -> dict[str, int]:
    return {q: i for i, q in enumerate(QUALITIES)}


class McapTickSource:
    """The ``sample`` stream (and ``raw`` rows) of an MCAP recorded by this project.

    Samples are grouped into TickBatches of ``max_ticks``; each batch's ``raw`` holds the raw
    rows recorded since the previous batch's last tick (the recorder keeps the replay's
    order: a tick's raw rows come before its sample). Signals are the union of the sample
    values' keys in the order first seen.
    """

    def __init__(self, path: str, unit: str) -> None:
        self.path = path
        self.unit = unit
        self.sample_topic = keys.sample(unit)
        self.raw_topic = keys.raw(unit)
        self._signals: tuple[str, ...] | None = None
        self.accounting = Accounting(file=path)
        self.tags: dict[str, str] = {}  # signal -> plant tag, from the recorded raw rows

    @property
    def signals(self) -> tuple[str, ...]:
        if self._signals is None:
            sigs: dict[str, None] = {}
            for m in iter_messages(self.path, [self.sample_topic]):
                for s in _sample_decoder.decode(m.payload).values:
                    sigs.setdefault(s, None)
                break
            self._signals = tuple(sigs)
        return self._signals

    def iter_batches(self, max_ticks: int = 4096) -> Iterator[TickBatch]:
        qcode = _q_codes()
        sig_index: dict[str, int] = {s: i for i, s in enumerate(self.signals)}
        ticks: list[PlantSample] = []
        raws: list[RawPoint] = []
        acc = self.accounting
        for m in iter_messages(self.path, [self.sample_topic, self.raw_topic]):
            try:
                if m.topic == self.sample_topic:
                    s = _sample_decoder.decode(m.payload)
                    for name in s.values:
                        if name not in sig_index:
                            sig_index[name] = len(sig_index)
                    ticks.append(s)
                else:
                    raws.append(_raw_decoder.decode(m.payload))
                    acc.rows_read += 1
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                raise InputError(f"bad {m.topic} message at t_ns {m.log_time_ns}: {exc}",
                                 file=self.path) from None
            if len(ticks) >= max_ticks:
                yield self._batch(ticks, raws, sig_index, qcode)
                ticks, raws = [], []
        if ticks:
            yield self._batch(ticks, raws, sig_index, qcode)
        acc.rows_used = acc.rows_read

    def _batch(self, ticks: list[PlantSample], raws: list[RawPoint], sig_index: dict[str, int],
               qcode: dict[str, int]) -> TickBatch:
        self._signals = tuple(sig_index)
        k = len(sig_index)
        n = len(ticks)
        values = np.full((n, k), np.nan)
        quality = np.full((n, k), qcode["bad"], dtype=np.int8)
        t = np.empty(n, dtype=np.int64)
        for i, s in enumerate(ticks):
            t[i] = s.t_ns
            for name, v in s.values.items():
                j = sig_index[name]
                if v is not None:
                    values[i, j] = v
                quality[i, j] = qcode.get(s.quality.get(name, "bad"), qcode["bad"])
        acc = self.accounting
        acc.ticks += n
        if acc.start_ns is None:
            acc.start_ns = int(t[0])
        acc.end_ns = int(t[-1])
        raw = RawBatch(
            t_ns=np.array([r.t_ns for r in raws], dtype=np.int64),
            signal=np.array([self._raw_signal(r, sig_index) for r in raws], dtype=np.int16),
            value=np.array([np.nan if r.value is None else r.value for r in raws]),
            raw_value=np.array([np.nan if r.raw_value is None else r.raw_value for r in raws]),
            status=[r.status for r in raws],
            line=np.array([r.line for r in raws], dtype=np.int64),
            text=[r.text for r in raws],
        )
        for r in raws:
            self.tags.setdefault(r.signal, r.tag)
        return TickBatch(signals=self._signals, t_ns=t, values=values, quality=quality, raw=raw)


    def _raw_signal(self, r: RawPoint, sig_index: dict[str, int]) -> int:
        j = sig_index.get(r.signal)
        if j is None:
            raise InputError(f"raw row of signal {r.signal!r} (t_ns {r.t_ns}) that no sample "
                             "carries", file=self.path)
        return j


_sample_decoder = msgspec.json.Decoder(PlantSample)
_raw_decoder = msgspec.json.Decoder(RawPoint)


def _historian_api() -> tuple[Callable[..., Any], Callable[..., TagMap], Callable[..., TagMap]]:
    """``open_historian``, ``load_tagmap``, ``default_tagmap_for`` from pipeline.historian."""
    try:
        hist = importlib.import_module("pipeline.historian")
        open_historian = hist.open_historian
    except (ImportError, AttributeError):
        raise InputError("the historian reader (pipeline.historian.open_historian) is not "
                         "available in this build; replay an MCAP recording instead") from None
    tm = importlib.import_module("pipeline.historian.tagmap")
    load = getattr(hist, "load_tagmap", tm.load_tagmap)
    default = getattr(hist, "default_tagmap_for", tm.default_tagmap_for)
    return open_historian, load, default


def historian_available() -> bool:
    try:
        _historian_api()
    except InputError:
        return False
    return True


def open_source(file: str, tags: str | None, unit: str) -> OpenedSource:
    """Open what ``hrsg replay FILE [--tags MAP]`` names; InputError when it cannot be read."""
    p = Path(file)
    if not p.exists():
        raise FileNotFoundError(2, "no such file", file)
    if p.is_dir():
        raise IsADirectoryError(21, "is a directory", file)
    if is_mcap(p):
        # The summary only: CRCs are checked as the replay reads each chunk.
        qs = quick_summary(p)
        if not qs.topics.get(keys.sample(unit)):
            found = [t for t, n in qs.topics.items() if keys.stream_name(t) == "sample" and n]
            hint = f" (found {', '.join(found)}: use --unit)" if found else ""
            raise InputError(f"no {keys.sample(unit)} messages to replay{hint}", file=file)
        n = qs.topics.get(keys.sample(unit), 0)
        period = None
        if n > 1 and qs.end_ns > qs.start_ns:  # the recorded samples' mean spacing
            mean = (qs.end_ns - qs.start_ns) / (n - 1) / 1e9
            whole = round(mean)  # raw rows a little outside the ticks: snap to whole seconds
            period = float(whole) if whole >= 1 and abs(mean - whole) < 0.05 * mean else \
                round(mean, 3) or None
        return OpenedSource(lambda: McapTickSource(file, unit), "mcap", None,
                            start_ns=qs.start_ns, end_ns=qs.end_ns, period_s=period)
    open_historian, load_tagmap, default_tagmap_for = _historian_api()
    tagmap = load_tagmap(tags) if tags else default_tagmap_for(file)
    hints: dict[str, int] = {}

    def progress(phase: str, done: int, total: int) -> None:
        if phase == "resample" and total:
            hints["ticks"] = int(total)  # ticks of the whole file: the progress bar's total

    def reader() -> TickSource:
        try:
            src: TickSource = open_historian(file, tagmap, progress=progress)
        except TypeError:  # a reader without the progress hook
            src = open_historian(file, tagmap)
        return src

    # Fail early (bad format, unmapped tags) before any service starts.
    opened = [reader()]
    first = opened[0]

    def warnings() -> list[str]:
        fn = getattr(first, "timing_warnings", None)
        return list(fn()) if fn is not None else []

    def factory() -> TickSource:
        return opened.pop() if opened else reader()

    def dispose() -> None:
        while opened:
            close = getattr(opened.pop(), "close", None)
            if close is not None:
                close()

    return OpenedSource(factory, "historian", tagmap, tagmap.source.timezone,
                        hints=hints, dispose=dispose, warnings=warnings,
                        period_s=tagmap.source.period_s)


# ---------------------------------------------------------------------------------------
# The first hours of an input, as arrays


@dataclass
class Window:
    """The first hours of a replay input as arrays: signals (k,), t_ns (n,), values (n, k)
    [canonical units, NaN = null], quality (n, k) Q_* codes, the tag map's deadbands."""

    signals: tuple[str, ...]
    t_ns: NDArray[np.int64]
    values: NDArray[np.float64]
    quality: NDArray[np.int8]
    deadbands: dict[str, float] = field(default_factory=dict)
    valve_full_scale: float | None = None  # u_cmd at full travel, from the tag map [kg/s]
    unit_model: str | None = None  # the tag map's [unit] model (a model file)


def read_window(replay: ReplayOptions, unit: str, hours: float) -> Window:
    """The first ``hours`` of the replay input from ``--start`` (through the replay's own
    tick sources: historian files and hrsg MCAP recordings alike): what the run's model is
    identified from (services.stages.model)."""
    opened = open_source(replay.file, replay.tags, unit)
    tm: TagMap | None = opened.tagmap
    deadbands = {} if tm is None else {s: float(m.deadband) for s, m in tm.signals.items()
                                       if m.deadband is not None}
    full_scale, unit_model = valve_prior(tm)
    src = opened.open()
    t_l: list[NDArray[np.int64]] = []
    v_l: list[NDArray[np.float64]] = []
    q_l: list[NDArray[np.int8]] = []
    sig: tuple[str, ...] = ()
    lo: int | None = None
    hi: int | None = None
    try:
        for b in src.iter_batches(max_ticks=4096):
            if not len(b.t_ns):
                continue
            if lo is None:
                lo = int(b.t_ns[0])
                if replay.start:
                    lo = parse_time_spec(replay.start, opened.timezone).resolve(lo)
                hi = lo + round(hours * 3600e9)
            assert hi is not None
            if sig and b.signals != sig:  # an MCAP input may grow signals: align columns
                b_vals, b_q = align_columns(b.signals, b.values, b.quality, sig)
            else:
                sig = b.signals
                b_vals, b_q = b.values, b.quality
            a = int(np.searchsorted(b.t_ns, lo, side="left"))
            z = int(np.searchsorted(b.t_ns, hi, side="right"))
            if z > a:
                t_l.append(b.t_ns[a:z])
                v_l.append(b_vals[a:z])
                q_l.append(b_q[a:z])
            if z < len(b.t_ns):
                break
    finally:
        close = getattr(src, "close", None)
        if close is not None:
            close()
        opened.close()
    if not t_l:
        return Window(sig, np.zeros(0, np.int64), np.zeros((0, len(sig))),
                      np.zeros((0, len(sig)), np.int8), deadbands, full_scale, unit_model)
    return Window(sig, np.concatenate(t_l), np.concatenate(v_l), np.concatenate(q_l),
                  deadbands, full_scale, unit_model)


def valve_prior(tm: TagMap | None) -> tuple[float | None, str | None]:
    """From a tag map: the demand at full travel (``full_scale_kg_s`` of a u_cmd in %) and
    the unit's model file (``[unit] model``)."""
    if tm is None:
        return None, None
    m = tm.signals.get("u_cmd")
    fs = m.full_scale_kg_s if m is not None and m.full_scale_kg_s is not None else None
    return fs, tm.unit_model


def align_columns(signals: tuple[str, ...], values: NDArray[np.float64],
                  quality: NDArray[np.int8], want: tuple[str, ...]
                  ) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    """Columns of ``signals`` rearranged as ``want`` (a missing one NaN, its quality bad)."""
    if signals == want:
        return values, quality
    col = {s: i for i, s in enumerate(signals)}
    v = np.full((len(values), len(want)), np.nan)
    q = np.full((len(values), len(want)), QUALITIES.index("bad"), dtype=np.int8)
    for j, s in enumerate(want):
        if s in col:
            v[:, j] = values[:, col[s]]
            q[:, j] = quality[:, col[s]]
    return v, q
