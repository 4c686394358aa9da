"""The live tail resampler per tick: its scalar fast path against its numpy path.

What one OPC UA source (or the CSV tail) does every tick: 12 signals, one in-order record
per signal per tick, ``ready()`` after every push (the source publishes as soon as a tick
is determined). The same stream goes through ``TailResampler(fast=True)`` and
``TailResampler(fast=False)`` (the numpy path, the reference), interleaved in rounds; the
two must publish the same ticks (checked here, and on random streams by
``tests/historian/test_follow_fast.py``). Prints microseconds per tick of each and the ratio.

    .venv/bin/python benchmarks/tail_resampler.py [--ticks 2000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from pipeline.historian.follow import TailResampler, TickOut  # noqa: E402
from pipeline.historian.spill import RECORD  # noqa: E402
from pipeline.historian.types import Q_BAD, Q_GOOD  # noqa: E402
from pipeline.signals import SIGNALS  # noqa: E402

P = 1_000_000_000
T0 = 1_766_000_000 * P


def stream(ticks: int, k: int, seed: int = 1) -> list[tuple[int, np.ndarray]]:
    """(signal, one RECORD row) in arrival order: each tick's 12 values, a value jittered
    a few ms off the whole second, now and then a bad one."""
    rng = np.random.default_rng(seed)
    out = []
    line = 0
    for n in range(ticks):
        for s in range(k):
            r = np.zeros(1, dtype=RECORD)
            v = float(np.round(rng.normal(100.0 + s, 1.0), 1))
            bad = rng.random() < 0.01
            r["t"] = T0 + n * P + int(rng.integers(0, 5_000_000))
            r["line"], r["value"], r["raw"] = line, (np.nan if bad else v), v
            r["qual"] = Q_BAD if bad else Q_GOOD
            out.append((s, r))
            line += 1
    return out


def run(fast: bool, recs: list[tuple[int, np.ndarray]], signals: tuple[str, ...]
        ) -> tuple[float, list[TickOut]]:
    rs = TailResampler(signals, P, [5 * P] * len(signals), 60 * P, fast=fast)
    outs = []
    t = time.perf_counter()
    for s, r in recs:
        rs.push(s, r)
        o = rs.ready(int(r["t"][0]))
        if o is not None:
            outs.append(o)
    return time.perf_counter() - t, outs


def same(a: list[TickOut], b: list[TickOut]) -> bool:
    return len(a) == len(b) and all(
        np.array_equal(x.t_ns, y.t_ns) and np.array_equal(x.values, y.values, equal_nan=True)
        and np.array_equal(x.quality, y.quality) and x.raw_end == y.raw_end
        and np.array_equal(x.raw["t"], y.raw["t"]) and np.array_equal(x.raw_signal, y.raw_signal)
        for x, y in zip(a, b, strict=True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    signals = tuple(SIGNALS)[:12]
    recs = stream(a.ticks, len(signals))
    t_fast, t_np = [], []
    for _ in range(a.rounds):  # interleaved: a load change hits both
        for fast, acc in ((True, t_fast), (False, t_np)):
            dt, outs = run(fast, recs, signals)
            acc.append(dt)
            if fast:
                outs_fast = outs
            else:
                outs_np = outs
        if not same(outs_fast, outs_np):
            print("the fast path published other ticks than the numpy path")
            return 1
    n = sum(len(o.t_ns) for o in outs_fast)
    f, p = min(t_fast) / n * 1e6, min(t_np) / n * 1e6
    print(f"tail resampler, {len(signals)} signals, {n} ticks, one record per signal per "
          f"tick, ready() after each push (best of {a.rounds}):")
    print(f"  fast path {f:.0f} us per tick; numpy path {p:.0f} us per tick; "
          f"numpy / fast {p / f:.1f}x; the same ticks: yes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
