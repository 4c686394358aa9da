"""Timestamps against Python's datetime/zoneinfo: ISO-8601, strptime, zones, daylight saving."""

from __future__ import annotations

import zoneinfo
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.historian import open_historian
from pipeline.historian.tagmap import zone_for
from pipeline.historian.timestamps import KIND_BAD, KIND_UTC, KIND_WALL, Localizer, parse_text

from .helpers import collect, ns, tagmap, write_long

EPOCH = datetime(1970, 1, 1)
walls = st.datetimes(min_value=datetime(1990, 1, 1), max_value=datetime(2037, 12, 31))


def wall_ns(dt: datetime) -> int:
    d = dt - EPOCH
    return (d.days * 86_400 + d.seconds) * 1_000_000_000 + d.microseconds * 1000


@settings(max_examples=200, deadline=None)
@given(dt=walls, style=st.sampled_from(["space", "T", "frac", "Z", "offset", "offset_compact"]),
       off_min=st.integers(-14 * 60, 14 * 60))
def test_iso_like_python(dt: datetime, style: str, off_min: int) -> None:
    dt = dt.replace(microsecond=dt.microsecond if style == "frac" else 0)
    if style in ("Z", "offset", "offset_compact"):
        tz = UTC if style == "Z" else __import__("datetime").timezone(timedelta(minutes=off_min))
        aware = dt.replace(tzinfo=tz)
        text = aware.isoformat()
        if style == "Z":
            text = text.replace("+00:00", "Z")
        if style == "offset_compact":
            text = text[:-3] + text[-2:]
        expected, kind = ns(aware.astimezone(UTC)), KIND_UTC
    else:
        text = dt.isoformat(sep=" " if style == "space" else "T")
        expected, kind = wall_ns(dt), KIND_WALL
    got, k = parse_text(pa.array([text, "not a time"]), None)
    assert k.tolist() == [kind, KIND_BAD]
    assert int(got[0]) == expected


def test_iso_mixed_chunk_and_garbage() -> None:
    texts = ["2024-03-01 00:00:00", "2024-03-01T00:00:01Z", "2024-02-30 00:00:00", "", "x",
             " 2024-03-01 00:00:02 ", '"2024-03-01 00:00:03"', "2024-03-01 00:00:04 +01:00"]
    got, k = parse_text(pa.array(texts), None)
    assert k.tolist() == [KIND_WALL, KIND_UTC, KIND_BAD, KIND_BAD, KIND_BAD, KIND_WALL, KIND_WALL,
                          KIND_UTC]
    base = wall_ns(datetime(2024, 3, 1))
    assert got[0] == base and got[1] == base + 1_000_000_000
    assert got[5] == base + 2_000_000_000 and got[6] == base + 3_000_000_000
    assert got[7] == base + 4_000_000_000 - 3_600_000_000_000


@settings(max_examples=100, deadline=None)
@given(dt=walls, fmt=st.sampled_from(["%d-%b-%Y %H:%M:%S", "%m/%d/%Y %I:%M:%S %p",
                                      "%d.%m.%Y %H:%M:%S", "%Y%m%d %H%M%S",
                                      "%d-%b-%Y %H:%M:%S.%f", "%Y-%m-%d %H:%M:%S,%f"]))
def test_strptime_like_python(dt: datetime, fmt: str) -> None:
    if "%f" not in fmt:
        dt = dt.replace(microsecond=0)
    text = dt.strftime(fmt)
    got, k = parse_text(pa.array([text, "garbage"]), fmt)
    assert k.tolist() == [KIND_WALL, KIND_BAD]
    assert int(got[0]) == wall_ns(datetime.strptime(text, fmt))


ZONES = ["America/New_York", "Europe/Berlin", "Asia/Tehran", "Australia/Lord_Howe",
         "Asia/Shanghai", "America/Santiago", "UTC"]


@settings(max_examples=300, deadline=None)
@given(dt=walls.map(lambda d: d.replace(microsecond=0)), zone=st.sampled_from(ZONES))
def test_localize_like_zoneinfo(dt: datetime, zone: str) -> None:
    z = zoneinfo.ZoneInfo(zone)
    first = dt.replace(tzinfo=z, fold=0)
    second = dt.replace(tzinfo=z, fold=1)
    exists = first.astimezone(UTC).astimezone(z).replace(tzinfo=None) == dt
    ambiguous = exists and first.utcoffset() != second.utcoffset()
    loc = Localizer(zone_for(zone)).localize(np.array([wall_ns(dt)]), np.zeros(1, np.int64))
    assert bool(loc.ok[0]) == exists
    if exists:
        assert bool(loc.ambiguous[0]) == ambiguous
        # first pass through a repeated hour = daylight time = fold 0
        assert int(loc.utc_ns[0]) == ns(first.astimezone(UTC))


def test_fall_back_resolved_by_file_order_per_stream() -> None:
    z = zoneinfo.ZoneInfo("America/New_York")
    # 00:30 .. 01:50 twice (EDT then EST), then 02:10, for two streams interleaved by stream.
    seq = [datetime(2022, 11, 6, 0, 30)] + [datetime(2022, 11, 6, 1, m) for m in (0, 20, 40)] \
        + [datetime(2022, 11, 6, 1, m) for m in (0, 20, 40)] + [datetime(2022, 11, 6, 2, 10)]
    truth = [seq[0].replace(tzinfo=z)] + [d.replace(tzinfo=z, fold=0) for d in seq[1:4]] + \
        [d.replace(tzinfo=z, fold=1) for d in seq[4:7]] + [seq[7].replace(tzinfo=z)]
    loc = Localizer(z)
    for key in (0, 1):  # the second stream starts again from the first pass
        for start, stop in ((0, 5), (5, len(seq))):  # the state carries across chunks
            chunk = seq[start:stop]
            out = loc.localize(np.array([wall_ns(d) for d in chunk]),
                               np.full(len(chunk), key, np.int64))
            want = [ns(t.astimezone(UTC)) for t in truth[start:start + len(chunk)]]
            assert out.utc_ns.tolist() == want
    out = loc.localize(np.array([wall_ns(seq[2])]), np.array([7]))
    assert out.ambiguous.tolist() == [True] and out.second.tolist() == [False]


def test_dst_through_the_reader(tmp_path: Path) -> None:
    """A long export in New York time, grouped by tag, across both 2022 changes."""
    z = zoneinfo.ZoneInfo("America/New_York")
    rows = []
    hour = [datetime(2022, 11, 6, 1, m) for m in range(0, 60, 15)]
    fall = [datetime(2022, 11, 6, 0, 59), *hour, *hour, datetime(2022, 11, 6, 2, 0)]
    for tag in ("A", "B"):
        for i, d in enumerate(fall):
            rows.append((tag, d.isoformat(sep=" "), 500 + i, "Good"))
    spring = [datetime(2022, 3, 13, 1, 59), datetime(2022, 3, 13, 2, 30),
              datetime(2022, 3, 13, 3, 0)]
    for d in spring:
        rows.append(("A", d.isoformat(sep=" "), 1.0, "Good"))
    path = write_long(tmp_path / "ny.csv", rows)
    tm = tagmap({"T_sh_out": {"tag": "A", "unit": "degC"},
                 "T_dsh_out": {"tag": "B", "unit": "degC"}},
                timezone="America/New_York", period_s=60.0, max_gap_s=7200.0)
    with open_historian(path, tm) as r:
        got = collect(r.iter_batches())
        acc = r.accounting
    assert acc.balanced
    assert acc.rows_rejected == {"nonexistent_local_time": 1}
    assert acc.examples["nonexistent_local_time"] == [len(fall) * 2 + 3]
    assert acc.notes["dst_ambiguous"] == 2 * 8 and acc.notes["dst_second_pass"] == 2 * 4
    # every used row lands at the UTC instant zoneinfo gives for its pass
    truth = [fall[0].replace(tzinfo=z)] + [d.replace(tzinfo=z, fold=0) for d in fall[1:5]] + \
        [d.replace(tzinfo=z, fold=1) for d in fall[5:9]] + [fall[9].replace(tzinfo=z)]
    sig_a = got["raw_signal"] == r.signals.index("T_sh_out")
    t_a = sorted(int(t) for t in got["raw_t"][sig_a])
    want = sorted([ns(t.astimezone(UTC)) for t in truth] +
                  [ns(spring[0].replace(tzinfo=z).astimezone(UTC)),
                   ns(spring[2].replace(tzinfo=z).astimezone(UTC))])
    assert t_a == want
    # no duplicates: the repeated hour did not collapse onto itself
    assert "duplicate" not in acc.rows_rejected


def test_offset_in_text_wins_over_zone(tmp_path: Path) -> None:
    path = write_long(tmp_path / "o.csv", [("A", "2024-03-01T00:00:00+05:00", 1.0, "Good"),
                                          ("A", "2024-03-01 00:00:00", 2.0, "Good")])
    tm = tagmap({"T_sh_out": {"tag": "A", "unit": "degC"}}, timezone="Asia/Shanghai")
    with open_historian(path, tm) as r:
        got = collect(r.iter_batches())
    assert sorted(got["raw_t"].tolist()) == [
        ns(datetime(2024, 2, 29, 16, tzinfo=UTC)), ns(datetime(2024, 2, 29, 19, tzinfo=UTC))]


def test_unparseable_everywhere_is_fatal_with_hint(tmp_path: Path) -> None:
    from pipeline.errors import InputError

    path = write_long(tmp_path / "f.csv", [("A", "01-Mar-2024 00:00:00", 1.0, "Good")] * 3)
    tm = tagmap({"T_sh_out": {"tag": "A", "unit": "degC"}})
    with pytest.raises(InputError, match=r"f.csv:2: no timestamp could be read as ISO-8601 "
                                         r"\(set \[source\] timestamp_format\)"):
        open_historian(path, tm).scan()
    tm2 = tagmap({"T_sh_out": {"tag": "A", "unit": "degC"}},
                 timestamp_format="%d-%b-%Y %H:%M:%S")
    with open_historian(path, tm2) as r:
        list(r.iter_batches())
        assert r.accounting.rows_rejected == {"duplicate": 2}
