"""Arbitrary rows never crash the reader, and every row is accounted for."""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.historian import open_historian

from .helpers import collect, tagmap

TM = tagmap({"T_sh_out": {"tag": "TT", "unit": "degF"}, "u_cmd": {"tag": "UU", "unit": "%",
                                                                   "full_scale_kg_s": 10.0}},
            timezone="America/New_York", period_s=1.0, max_gap_s=5.0, stuck_after_s=3.0)

# Any printable text (control bytes in quantity make a file binary: tested elsewhere).
junk = st.text(alphabet=st.characters(blacklist_categories=("Cs", "Cc")), max_size=12)
times = st.builds(lambda d, s: f"2022-11-06 0{d}:{s // 60:02d}:{s % 60:02d}",
                  st.integers(0, 3), st.integers(0, 3599))  # across the fall-back hour
values = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.integers(-10**6, 10**6).map(str),
                   st.sampled_from(["", "I/O Timeout", "Bad Input", "Shutdown", "nan", "-inf",
                                    " 12.5 ", '"7"', "1,5", "1e999"]), junk)
statuses = st.one_of(st.sampled_from(["Good", "Bad", "Questionable", "Substituted", "", "192",
                                      "0", "Good, Annotated"]), junk)
tags = st.one_of(st.sampled_from(["TT", "UU", "tt", " UU ", "XX"]), junk)


def long_row() -> st.SearchStrategy[str]:
    good = st.tuples(tags, times, values, statuses).map(lambda r: ",".join(r))
    wild = st.lists(junk, min_size=0, max_size=6).map(lambda f: ",".join(f))
    return st.one_of(good, good, good, wild, st.just(""))


def wide_row() -> st.SearchStrategy[str]:
    good = st.tuples(times, values, values).map(lambda r: ",".join(r))
    wild = st.lists(junk, min_size=0, max_size=5).map(lambda f: ",".join(f))
    return st.one_of(good, good, good, wild, st.just(""))


def check(header: str, rows: list[str], anchor: list[str], newline: str, end: bool,
          block: int) -> None:
    body = anchor + rows
    text = header + newline + newline.join(body) + (newline if end else "")
    lines = re.split(r"\r\n|\n", text)
    if lines[-1] == "":  # text after the last newline is a line only when not empty
        lines.pop()
    n_lines = len(lines) - 1  # minus the header
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.csv"
        p.write_bytes(text.encode("utf-8"))
        with open_historian(p, TM, block_bytes=block) as r:
            got = collect(r.iter_batches(max_ticks=64))
            acc = r.accounting
    assert acc.rows_read == n_lines
    assert acc.rows_read == acc.rows_used + sum(acc.rows_rejected.values())
    assert acc.values_read == acc.values_used + sum(acc.values_rejected.values())
    assert acc.balanced
    assert len(got["raw_t"]) == acc.values_used  # every used value published once
    assert (np.diff(got["raw_t"]) >= 0).all()
    assert (np.diff(got["t_ns"]) > 0).all()
    assert acc.ticks == len(got["t_ns"])


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.lists(long_row(), max_size=40), newline=st.sampled_from(["\n", "\r\n"]),
       end=st.booleans(), block=st.sampled_from([64, 300, 1 << 20]))
def test_long_rows_never_crash_and_balance(rows: list[str], newline: str, end: bool,
                                           block: int) -> None:
    anchor = ["TT,2022-11-06 00:00:00,900,Good", "UU,2022-11-06 00:00:00,50,Good"]
    check("Tag,Timestamp,Value,Status", rows, anchor, newline, end, block)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.lists(wide_row(), max_size=40), newline=st.sampled_from(["\n", "\r\n"]),
       end=st.booleans(), block=st.sampled_from([64, 300, 1 << 20]))
def test_wide_rows_never_crash_and_balance(rows: list[str], newline: str, end: bool,
                                           block: int) -> None:
    check("Timestamp,TT,UU", rows, ["2022-11-06 00:00:00,900,50"], newline, end, block)
