"""The pure OPC UA parts: StatusCode mapping, value conversion, outage book, history paging,
the simulated DCS's table. Against the OPC UA specification's bit layout, the unit table and
properties that must hold."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.historian.types import (
    Q_BAD,
    Q_GOOD,
    Q_QUESTIONABLE,
    Q_STALE,
    Q_SUBSTITUTED,
    SignalMap,
)
from pipeline.opcua import status as sc
from pipeline.opcua.outage import HistoryPages, OutageBook, history_window, keep_history
from pipeline.opcua.records import Conversion, make_records

SEC = 1_000_000_000


def test_status_codes_map_by_severity_and_subcode() -> None:
    from asyncua.ua import StatusCodes  # the trusted table of codes

    assert sc.quality_of_status(StatusCodes.Good) == Q_GOOD
    assert sc.quality_of_status(StatusCodes.GoodClamped) == Q_GOOD
    assert sc.quality_of_status(StatusCodes.GoodLocalOverride) == Q_SUBSTITUTED
    assert sc.quality_of_status(StatusCodes.UncertainSubstituteValue) == Q_SUBSTITUTED
    for name in ("Uncertain", "UncertainLastUsableValue", "UncertainSensorNotAccurate",
                 "UncertainInitialValue", "UncertainEngineeringUnitsExceeded"):
        assert sc.quality_of_status(getattr(StatusCodes, name)) == Q_QUESTIONABLE, name
    for name in ("Bad", "BadTimeout", "BadSensorFailure", "BadNoCommunication",
                 "BadOutOfService", "BadDeviceFailure", "BadWaitingForInitialData"):
        assert sc.quality_of_status(getattr(StatusCodes, name)) == Q_BAD, name
    # the low bits (limits, overflow, info type) do not change the quality
    assert sc.quality_of_status(StatusCodes.GoodLocalOverride | 0x0400 | 0x3) == Q_SUBSTITUTED
    assert sc.quality_of_status(0xC0000000) == Q_BAD  # reserved severity: bad
    assert StatusCodes.BadTimeout == sc.BAD_TIMEOUT
    assert StatusCodes.UncertainLastUsableValue == sc.UNCERTAIN_LAST_USABLE_VALUE


def test_records_convert_units_and_mark_non_numbers_bad() -> None:
    sm = SignalMap("m_spray", "10LAE50CF001", "t/h")
    t = [SEC, 2 * SEC, 3 * SEC, 4 * SEC, 5 * SEC]
    recs, nn = make_records(t, [3.6, "I/O fault", None, True, 7.2],
                            [0, 0, int(sc.BAD_TIMEOUT), 0, int(sc.GOOD_LOCAL_OVERRIDE)],
                            [0, 1, 2, 0, 3], 10, Conversion.of(sm))
    assert nn == 1  # the string; a Bad value without a number is normal
    np.testing.assert_allclose(recs["value"][[0, 3, 4]], [1.0, 1.0 / 3.6, 2.0])  # t/h -> kg/s
    assert np.isnan(recs["value"][[1, 2]]).all()
    assert recs["qual"].tolist() == [Q_GOOD, Q_BAD, Q_BAD, Q_GOOD, Q_SUBSTITUTED]
    assert recs["line"].tolist() == [10, 11, 12, 13, 14]
    pct = SignalMap("u_cmd", "10LAE50AA001", "%", full_scale_kg_s=10.0, scale=2.0, offset=1.0)
    r2, _ = make_records([SEC], [50.0], [0], [0], 1, Conversion.of(pct))
    assert r2["value"][0] == (50.0 * 10.0 / 100.0) * 2.0 + 1.0


def test_outage_filter_skips_only_all_stale_ticks_inside_closed_outages() -> None:
    book = OutageBook(SEC)
    book.begin(10 * SEC, "lost")
    assert book.begin(11 * SEC, "again") is book.outages[0]  # one open at a time
    t = np.arange(5, 25, dtype=np.int64) * SEC
    q = np.zeros((len(t), 3), dtype=np.int8)
    q[(t > 10 * SEC) & (t < 20 * SEC)] = Q_STALE
    q[t == 15 * SEC, 1] = Q_GOOD  # one tick with a value inside: published
    assert book.filter(t, q).all()  # still open: nothing is known to be missing
    book.end(20 * SEC, "off", 0, 3.0)
    keep = book.filter(t, q)
    skipped = t[~keep] // SEC
    assert skipped.tolist() == [11, 12, 13, 14, 16, 17, 18, 19]
    assert book.missing_ticks == 8 and book.outages[0].missing_ticks == 8
    q2 = np.full((3, 3), Q_STALE, dtype=np.int8)  # stale outside any outage: published
    assert book.filter(np.array([1, 2, 30], dtype=np.int64) * SEC, q2).all()


@given(st.lists(st.integers(0, 10_000), min_size=0, max_size=300, unique=True),
       st.integers(1, 50), st.booleans())
@settings(max_examples=60, deadline=None)
def test_history_paging_reads_every_value_once(stamps: list[int], page: int,
                                               continuation: bool) -> None:
    """A server answering pages of ``page`` values (with continuation points, or none, as
    asyncua's memory history does): the pager ends, and every value of the window is read
    exactly once."""
    t_all = np.array(sorted(stamps), dtype=np.int64) * 1000  # us resolution, in ns
    start, end = 1000, 9_000_000
    pager = HistoryPages(start, end, page)
    got: list[int] = []
    cursor_cp = 0  # a server-side continuation: index of the next value
    for _ in range(10_000):
        if pager.done:
            break
        if continuation and cursor_cp:
            sel = t_all[cursor_cp:]
        else:
            sel = t_all[(t_all >= pager.cursor_ns) & (t_all <= end)]
            cursor_cp = int(np.searchsorted(t_all, pager.cursor_ns))
        pg = sel[:page]
        more = continuation and len(sel) > page
        cursor_cp = cursor_cp + len(pg) if more else 0
        got += pg[keep_history(pg, start, end)].tolist()
        pager.received(pg, more)
    assert pager.done
    want = t_all[(t_all > start) & (t_all < end)].tolist()
    assert sorted(set(got)) == want and len(got) == len(want)


def test_history_window_per_node() -> None:
    assert history_window(10, 20, 30) == (10, 20)
    assert history_window(10, None, 30) == (10, 30)  # no live value yet: the others' latest
    assert history_window(None, 20, 30) is None  # never had a value: nothing to fill
    assert history_window(25, 20, 30) is None


def test_dcs_table_applies_scenario_and_extra_faults() -> None:
    from pipeline.opcua.dcs import build_table, parse_fault
    from pipeline.scenarios import build_spec, run
    from pipeline.scenarios.tags import TAGS

    res = run(build_spec("sensor-faults", hours=0.05, seed=3))
    extra = (parse_fault("offset:m_spray:10:20:0.5"), parse_fault("bad:T_gt:40:5"),
             parse_fault("gap:all:60:10"), parse_fault("frozen:T_dsh_out:80:30"))
    tb = build_table(res, extra)
    j = {t.signal: i for i, t in enumerate(TAGS)}
    f = TAGS[j["m_spray"]].factor
    base = build_table(res)
    np.testing.assert_allclose(tb.values[10:30, j["m_spray"]] - base.values[10:30, j["m_spray"]],
                               0.5 * f)
    assert (tb.status[40:45, j["T_gt"]] == sc.BAD_TIMEOUT).all()
    assert np.isnan(tb.values[40:45, j["T_gt"]]).all()
    assert not tb.updates[60:70].any() and tb.updates[70]
    assert np.ptp(tb.values[80:110, j["T_dsh_out"]]) == 0.0
    # the scenario's own bad bursts carry Bad StatusCodes and no value
    bad = base.status != 0
    assert np.isnan(base.values[bad]).all()
    assert all(sc.is_bad(int(c)) for c in base.status[bad])
