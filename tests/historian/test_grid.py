"""The tick grid never drifts, and ``rows_used`` means "reached the tick stream".

Property test over arbitrary gap layouts, periods, limits and batch sizes (an analog signal
and a step signal, which does not hold across the analog one's gaps: an outage): every tick is a
whole multiple of ``period_s`` in UTC, the grid is contiguous, the batches do not change the
result, a used row at a whole tick makes that tick non-stale, and the rows counted as used
(and published on ``raw``) are exactly the rows the documented rules take a tick's value or
state from (checked against a tick-by-tick statement of those rules, one tick at a time over
the whole grid), every other row counted ``no_tick``.
"""

from __future__ import annotations

import math
import tempfile
from datetime import timedelta
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.historian import Q_BAD, Q_STALE, open_historian
from pipeline.historian.types import Q_GOOD

from .helpers import T0, collect, ns, tagmap
from .test_resample import reference

S = 1_000_000_000
MS = 1_000_000
TAGS = {"T_sh_out": "TT", "u_cmd": "UU"}


def _ts(ms: int) -> str:
    """ISO-8601 UTC text of T0 + ms milliseconds."""
    whole, frac = divmod(ms, 1000)
    return (T0 + timedelta(seconds=whole)).strftime("%Y-%m-%dT%H:%M:%S") + f".{frac:03d}Z"


# One signal's records: gaps in ms between distinct times (some on whole seconds, some not,
# some far apart), values, and a few bad states.
gaps = st.one_of(st.integers(1, 2_500), st.sampled_from([1_000, 2_000, 5_000, 30_000]),
                 st.integers(10_000, 400_000))
record = st.tuples(gaps, st.integers(-50, 50), st.sampled_from(["Good"] * 6 + ["Bad"]))
layout = st.lists(record, min_size=1, max_size=25)


def _times(recs: list[tuple[int, int, str]], offset: int) -> list[int]:
    return list(np.cumsum([offset] + [g for g, _, _ in recs[1:]]).tolist()) if recs else []


@settings(max_examples=120, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(a=layout, b=layout, off_a=st.integers(0, 5_000), off_b=st.integers(0, 5_000),
       period_s=st.sampled_from([1.0, 2.0, 5.0, 10.0, 30.0, 60.0]),
       max_gap_s=st.sampled_from([3.0, 30.0, 90.0, 600.0]),
       hold_max_s=st.sampled_from([20.0, 28_800.0]),
       max_ticks=st.sampled_from([1, 3, 16, 4096]), wide=st.booleans())
def test_grid_never_drifts_and_used_rows_reach_ticks(
        a: list[tuple[int, int, str]], b: list[tuple[int, int, str]], off_a: int, off_b: int,
        period_s: float, max_gap_s: float, hold_max_s: float, max_ticks: int,
        wide: bool) -> None:
    series = {"T_sh_out": (_times(a, off_a), a), "u_cmd": (_times(b, off_b), b)}
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.csv"
        if wide:  # one line per instant; a value of a signal without a record there is empty
            cells: dict[int, dict[str, str]] = {}
            for name, (t, recs) in series.items():
                for tm, (_, v, st_) in zip(t, recs, strict=True):
                    cells.setdefault(tm, {})[name] = "I/O Timeout" if st_ == "Bad" else str(v)
            body = [f"{_ts(tm)},{c.get('T_sh_out', '')},{c.get('u_cmd', '')}"
                    for tm, c in sorted(cells.items())]
            p.write_text("Timestamp,TT,UU\n" + "\n".join(body) + "\n")
        else:
            body = []
            for name, (t, recs) in series.items():
                for tm, (_, v, st_) in zip(t, recs, strict=True):
                    val = "I/O Timeout" if st_ == "Bad" else str(v)
                    body.append(f"{TAGS[name]},{_ts(tm)},{val},{st_}")
            p.write_text("Tag,Timestamp,Value,Status\n" + "\n".join(body) + "\n")
        tm_ = tagmap({"T_sh_out": {"tag": "TT", "unit": "degC"},
                      "u_cmd": {"tag": "UU", "unit": "kg/s"}},
                     period_s=period_s, max_gap_s=max_gap_s, hold_max_s=hold_max_s,
                     format="wide" if wide else "long")
        results = []
        for mt in (max_ticks, 1 << 20):
            with open_historian(p, tm_) as r:
                got = collect(r.iter_batches(max_ticks=mt))
                results.append((got, r.accounting, r.signals))
    (got, acc, signals), (whole, _, _) = results
    P = round(period_s * S)
    t_ns = got["t_ns"]
    # 1. every tick on the grid, contiguous; the batches change nothing
    assert (t_ns % P == 0).all()
    assert (np.diff(t_ns) == P).all()
    assert np.array_equal(t_ns, whole["t_ns"])
    assert np.array_equal(got["values"], whole["values"], equal_nan=True)
    assert np.array_equal(got["quality"], whole["quality"])
    # 2. accounting balances; what is used is what went out on raw
    assert acc.balanced
    assert acc.values_used == len(got["raw_t"])
    # 3. the rows used are exactly those the rules take a tick from (over the whole grid)
    t0 = ns(T0)
    outage: set[int] = set()  # ticks where the analog signal is stale: a collector outage
    for name, (t_ms, recs) in series.items():  # T_sh_out (analog) first, then u_cmd
        j = signals.index(name)
        rec_t = [t0 + x * MS for x in t_ms]
        v = [math.nan if s_ == "Bad" else float(val) for _, val, s_ in recs]
        q = [Q_BAD if s_ == "Bad" else Q_GOOD for _, _, s_ in recs]
        hold = name == "u_cmd"
        G = round((hold_max_s if hold else max_gap_s) * S)
        taken: set[int] = set()
        for tick in t_ns.tolist():
            _, rq, took = reference(rec_t, v, q, tick, hold, G, True)
            if not hold and rq in (Q_STALE, Q_BAD):
                outage.add(tick)
            if hold and tick in outage and rq != Q_BAD and took and \
                    rec_t[min(took)] != tick:  # a hold (not an exact hit) inside an outage
                took = set()
            taken |= took
        used_t = sorted(got["raw_t"][got["raw_signal"] == j].tolist())
        assert used_t == sorted(rec_t[i] for i in taken), name
        assert acc.signals[name].used == len(taken)
        assert acc.signals[name].rejected.get("no_tick", 0) == len(rec_t) - len(taken)
        # 4. a used row at a whole tick makes that tick non-stale
        for i in taken:
            if rec_t[i] % P == 0:
                k = int(np.searchsorted(t_ns, rec_t[i]))
                assert t_ns[k] == rec_t[i] and got["quality"][k, j] != Q_STALE


def test_batch_boundary_in_a_long_gap_keeps_the_grid(tmp_path: Path) -> None:
    """The case of issue 14: 1 s data at 0-4089 s and 9000-11999 s; the 8,192 s batch
    boundary lies in the gap. Every tick on the grid, every row used and on a good tick."""
    secs = list(range(0, 4090)) + list(range(9000, 12000))
    p = tmp_path / "w.csv"
    p.write_text("Timestamp,TT\n" + "".join(f"{_ts(s * 1000)},{500 + s % 7}\n" for s in secs))
    tm_ = tagmap({"T_sh_out": {"tag": "TT", "unit": "degC"}}, period_s=1.0, max_gap_s=30.0,
                 format="wide")
    with open_historian(p, tm_) as r:
        got = collect(r.iter_batches(max_ticks=4096))
        acc = r.accounting
    assert (got["t_ns"] % S == 0).all() and len(got["t_ns"]) == 12000
    q = got["quality"][:, 0]
    assert acc.rows_used == len(secs) == int((q == Q_GOOD).sum()) and acc.balanced
    assert (q[4090:9000] == Q_STALE).all()
