"""Synthetic tick sources for service tests (until/besides the historian reader).

Built like the reader's output (docs/internals.md): TickBatches of consecutive ticks whose
``raw`` holds the used input rows with ``t_prev < t <= t_last``, time-ordered. Rows are
exception-reported: each signal reports when it has moved by more than its deadband, so
the raw stream is sparse like a real historian export.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from pipeline.historian.types import (
    Q_GOOD,
    Q_STALE,
    Accounting,
    RawBatch,
    SignalMap,
    SourceOptions,
    TagMap,
    TickBatch,
)
from services.storage.sources import OpenedSource

T0_NS = 1_714_521_600_000_000_000  # 2024-05-01T00:00:00Z
SIGNALS = ("T_sh_out", "T_dsh_out", "m_steam", "u_cmd", "m_spray", "T_gt")
TAGS = {s: f"10TAG{i:02d}" for i, s in enumerate(SIGNALS)}


@dataclass
class SynthSpec:
    ticks: int = 600  # number of ticks
    period_s: float = 1.0
    t0_ns: int = T0_NS
    raw_per_tick: float = 1.0  # mean raw rows per tick (exception reporting)
    stale: tuple[tuple[int, int, int], ...] = ()  # (signal index, first tick, last tick)
    gaps: tuple[tuple[int, int], ...] = ()  # (first missing tick, count): ticks omitted
    rejected: dict[str, int] = field(default_factory=dict)  # reader rejections to report
    seed: int = 1


def _arrays(spec: SynthSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, RawBatch]:
    rng = np.random.default_rng(spec.seed)
    n, k = spec.ticks, len(SIGNALS)
    period_ns = round(spec.period_s * 1e9)
    t = spec.t0_ns + np.arange(n, dtype=np.int64) * period_ns
    keep = np.ones(n, dtype=bool)
    for first, count in spec.gaps:
        keep[first:first + count] = False
    base = np.array([515.0, 420.0, 65.0, 2.0, 2.1, 560.0])
    values = base + np.cumsum(rng.normal(0, 0.2, (n, k)), axis=0)
    quality = np.full((n, k), Q_GOOD, dtype=np.int8)
    for j, a, b in spec.stale:
        quality[a:b + 1, j] = Q_STALE
        values[a:b + 1, j] = np.nan
    # Raw rows: Poisson count per tick, a random signal each, stamped inside (t-period, t].
    counts = rng.poisson(spec.raw_per_tick, n)
    counts[~keep] = 0
    idx = np.repeat(np.arange(n), counts)
    offs = rng.integers(0, period_ns, len(idx))
    raw_t = t[idx] - offs
    order = np.argsort(raw_t, kind="stable")
    raw_t = raw_t[order]
    sig = rng.integers(0, k, len(idx)).astype(np.int16)[order]
    val = values[idx[order], sig]
    raw = RawBatch(t_ns=raw_t, signal=sig, value=val, raw_value=val.copy(),
                   status=["Good"] * len(raw_t), line=np.arange(2, 2 + len(raw_t)))
    return t[keep], values[keep], quality[keep], raw


class SynthReader:
    """Reader-like: ``signals``, ``iter_batches(max_ticks)``, ``accounting``."""

    def __init__(self, spec: SynthSpec) -> None:
        self.spec = spec
        self.signals = SIGNALS
        self.accounting = Accounting(file="synth.csv")
        self.t, self.values, self.quality, self.raw = _arrays(spec)

    def iter_batches(self, max_ticks: int = 4096) -> Iterator[TickBatch]:
        t, raw = self.t, self.raw
        acc = self.accounting
        prev_t = None
        for a in range(0, len(t), max_ticks):
            b = min(len(t), a + max_ticks)
            lo = 0 if prev_t is None else int(np.searchsorted(raw.t_ns, prev_t, side="right"))
            hi = int(np.searchsorted(raw.t_ns, t[b - 1], side="right"))
            sl = slice(lo, hi)
            rb = RawBatch(t_ns=raw.t_ns[sl], signal=raw.signal[sl], value=raw.value[sl],
                          raw_value=raw.raw_value[sl], status=raw.status[lo:hi],
                          line=raw.line[sl])
            prev_t = int(t[b - 1])
            yield TickBatch(signals=SIGNALS, t_ns=t[a:b], values=self.values[a:b],
                            quality=self.quality[a:b], raw=rb, first_seq=a)
        acc.ticks = len(t)
        acc.rows_used = int(np.count_nonzero(raw.t_ns <= t[-1])) if len(t) else 0
        acc.rows_rejected = dict(self.spec.rejected)
        acc.rows_read = acc.rows_used + sum(self.spec.rejected.values())


def tagmap(period_s: float = 1.0) -> TagMap:
    return TagMap(source=SourceOptions(period_s=period_s),
                  signals={s: SignalMap(signal=s, tag=TAGS[s], unit="degC") for s in SIGNALS},
                  text="# synthetic tag map\n")


def source(spec: SynthSpec) -> OpenedSource:
    """An OpenedSource over the synthetic reader (each open() is a new pass)."""
    end = spec.t0_ns + (spec.ticks - 1) * round(spec.period_s * 1e9)
    return OpenedSource(lambda: SynthReader(spec), "test", tagmap(spec.period_s),
                        end_ns=end, start_ns=spec.t0_ns)
