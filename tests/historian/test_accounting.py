"""Row-level rules: duplicates, NaN/inf, digital states, statuses, stuck values, gaps, blank
and malformed lines; every row accounted for."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.historian import Q_BAD, Q_GOOD, Q_QUESTIONABLE, Q_STALE, Q_SUBSTITUTED, open_historian

from .helpers import collect, tagmap, write_long

TM = {"T_sh_out": {"tag": "TT", "unit": "degC"}, "u_cmd": {"tag": "UU", "unit": "kg/s"}}


def ts(sec: int) -> str:
    return f"2024-03-01 00:{sec // 60:02d}:{sec % 60:02d}"


def read(path: Path, **source: object) -> tuple[dict, object, tuple[str, ...]]:
    tm = tagmap(TM, **({"period_s": 1.0, "max_gap_s": 10.0} | source))
    with open_historian(path, tm) as r:
        got = collect(r.iter_batches(max_ticks=16))
        return got, r.accounting, r.signals


def test_duplicates_last_wins(tmp_path: Path) -> None:
    rows = [("TT", ts(0), 500, "Good"), ("TT", ts(5), 505, "Good"), ("TT", ts(5), 999, "Good"),
            ("UU", ts(0), 1, "Good"), ("TT", ts(10), 510, "Good"), ("UU", ts(10), 2, "Good")]
    got, acc, sig = read(write_long(tmp_path / "d.csv", rows))
    j = sig.index("T_sh_out")
    assert acc.rows_rejected == {"duplicate": 1}
    assert acc.examples["duplicate"] == [3]  # the earlier row (line 3) lost
    assert acc.rows_used == 5 and acc.balanced
    assert got["values"][5, j] == 999.0  # the later row won
    assert got["values"][2, j] == pytest.approx(500 + (999 - 500) * 2 / 5)


def test_wide_duplicate_lines_later_line_wins(tmp_path: Path) -> None:
    p = tmp_path / "w.csv"
    p.write_text("Time,TT,UU\n"
                 f"{ts(0)},500,1\n{ts(1)},501,\n{ts(1)},511,2\n{ts(2)},502,3\n")
    got, acc, sig = read(p)
    assert acc.rows_rejected == {"duplicate": 1} and acc.examples["duplicate"] == [3]
    assert acc.values_read == 8 and acc.values_used == 6
    assert acc.values_rejected == {"duplicate": 1, "empty_value": 1}
    assert got["values"][1, sig.index("T_sh_out")] == 511.0
    assert acc.balanced


def test_nan_inf_empty_rejected(tmp_path: Path) -> None:
    rows = [("TT", ts(0), 500, "Good"), ("TT", ts(1), "NaN", "Good"), ("TT", ts(2), "inf", "Good"),
            ("TT", ts(3), "-Infinity", "Good"), ("TT", ts(4), "", "Good"),
            ("TT", ts(5), 505, "Good"), ("UU", ts(0), 0, "Good")]
    got, acc, sig = read(write_long(tmp_path / "n.csv", rows))
    assert acc.rows_rejected == {"non_finite": 3, "empty_value": 1}
    assert acc.signals["T_sh_out"].rejected == {"non_finite": 3, "empty_value": 1}
    # the rejected rows do not break interpolation between the good ones
    np.testing.assert_allclose(got["values"][:6, sig.index("T_sh_out")], 500 + np.arange(6))
    assert acc.balanced


def test_digital_state_bad_until_next_good(tmp_path: Path) -> None:
    rows = [("TT", ts(0), 500, "Good"), ("TT", ts(2), "I/O Timeout", ""),
            ("TT", ts(6), 506, "Good"), ("TT", ts(8), "Pump Sulking", ""),
            ("TT", ts(9), 509, "Good"), ("UU", ts(0), 0, "Good")]
    got, acc, sig = read(write_long(tmp_path / "ds.csv", rows), max_gap_s=3.0)
    j = sig.index("T_sh_out")
    q = got["quality"][:, j].tolist()
    # 0 good, 1 held toward the digital state (within the deadband of 500), 2-5 bad, 6 good
    assert q[:7] == [Q_GOOD, Q_GOOD, Q_BAD, Q_BAD, Q_BAD, Q_BAD, Q_GOOD]
    assert got["values"][1, j] == 500.0 and np.isnan(got["values"][2:6, j]).all()
    assert acc.notes["digital_state"] == 2 and acc.notes["unknown_digital_state"] == 1
    assert acc.rows_used == 6 and not acc.rows_rejected
    raw = got["batches"][0].raw
    k = [i for i in range(len(raw)) if raw.text and raw.text[i] == "I/O Timeout"]
    assert k and np.isnan(raw.value[k[0]]) and raw.status[k[0]] == "I/O Timeout"
    assert raw.quality is not None and raw.quality[k[0]] == Q_BAD


@pytest.mark.parametrize(("status", "quality"), [
    ("Good", Q_GOOD), ("Substituted", Q_SUBSTITUTED), ("Questionable", Q_QUESTIONABLE),
    ("Bad", Q_BAD), ("192", Q_GOOD), ("64", Q_QUESTIONABLE), ("0x18", Q_BAD),
    ("Good, Annotated", Q_GOOD), ("Questionable|Substituted", Q_QUESTIONABLE),
    ("Strange", Q_QUESTIONABLE)])
def test_status_text_mapping(tmp_path: Path, status: str, quality: int) -> None:
    delim = ";" if "," in status else ","
    rows = [("TT", ts(0), 500, status), ("UU", ts(0), 1, "Good")]
    path = write_long(tmp_path / "s.csv", rows, delimiter=delim)
    got, acc, sig = read(path)
    assert got["quality"][0, sig.index("T_sh_out")] == quality
    assert acc.notes.get("unknown_status", 0) == (1 if status == "Strange" else 0)


def test_gap_longer_than_max_gap_is_stale(tmp_path: Path) -> None:
    rows = [("TT", ts(0), 500, "Good"), ("TT", ts(4), 504, "Good"), ("TT", ts(30), 530, "Good"),
            ("UU", ts(0), 1, "Good"), ("UU", ts(30), 2, "Good")]
    got, _, sig = read(write_long(tmp_path / "g.csv", rows))
    j = sig.index("T_sh_out")
    u = sig.index("u_cmd")
    assert (got["quality"][5:30, j] == Q_STALE).all() and np.isnan(got["values"][5:30, j]).all()
    assert got["values"][30, j] == 530.0
    # nothing at all was recorded from 4 s to 30 s (every analog signal stale across a gap:
    # a collector outage), so the step signal does not hold across it either
    assert (got["quality"][1:5, u] == Q_GOOD).all()
    assert (got["quality"][5:30, u] == Q_STALE).all()


def test_step_signal_holds_across_its_own_quiet_stretch(tmp_path: Path) -> None:
    # u_cmd archived at 0 s and 30 s only, T_sh_out every second: no outage, u_cmd held
    rows = [("TT", ts(s), 500 + s, "Good") for s in range(31)] + [
        ("UU", ts(0), 1, "Good"), ("UU", ts(30), 2, "Good")]
    got, _, sig = read(write_long(tmp_path / "q.csv", rows))
    u = sig.index("u_cmd")
    assert (got["quality"][:31, u] == Q_GOOD).all()
    assert (got["values"][:30, u] == 1).all() and got["values"][30, u] == 2


def test_step_signal_holds_to_its_limit_and_to_the_end(tmp_path: Path) -> None:
    rows = [("TT", ts(s), 500 + s, "Good") for s in range(0, 60)] + [
        ("UU", ts(0), 1, "Good"), ("UU", ts(5), 2, "Good")]
    got, acc, sig = read(write_long(tmp_path / "h.csv", rows), hold_max_s=40.0)
    u = sig.index("u_cmd")
    q, v = got["quality"][:, u], got["values"][:, u]
    assert len(q) == 60  # the grid ends with the last record of any signal
    assert (v[5:46] == 2).all() and (q[5:46] == Q_GOOD).all()  # held 40 s after its record
    assert (q[46:] == Q_STALE).all() and np.isnan(v[46:]).all()  # then stale
    assert acc.balanced and acc.rows_used == 62


def test_per_signal_max_gap_overrides_the_source(tmp_path: Path) -> None:
    rows = [("TT", ts(0), 500, "Good"), ("TT", ts(30), 530, "Good"),
            ("UU", ts(0), 1, "Good"), ("UU", ts(30), 2, "Good")]
    path = write_long(tmp_path / "o.csv", rows)
    tm = tagmap({"T_sh_out": {"tag": "TT", "unit": "degC", "max_gap_s": 60.0},
                 "u_cmd": {"tag": "UU", "unit": "kg/s", "max_gap_s": 5.0}},
                period_s=1.0, max_gap_s=10.0)
    with open_historian(path, tm) as r:
        got = collect(r.iter_batches(max_ticks=16))
        sig = r.signals
    j, u = sig.index("T_sh_out"), sig.index("u_cmd")
    np.testing.assert_allclose(got["values"][:31, j], 500 + np.arange(31))  # 30 s <= 60 s
    assert (got["quality"][1:6, u] == Q_GOOD).all() and (got["quality"][6:30, u] == Q_STALE).all()


def test_stuck_analog_flagged_not_commands(tmp_path: Path) -> None:
    rows = []
    for s in range(0, 60):
        rows.append(("TT", ts(s), 500.0, "Good"))  # frozen transmitter
        rows.append(("UU", ts(s), 1.5, "Good"))  # a command held: normal
    got, acc, sig = read(write_long(tmp_path / "st.csv", rows), stuck_after_s=20.0)
    j = sig.index("T_sh_out")
    q = got["quality"][:, j]
    assert (q[:21] == Q_GOOD).all() and (q[21:] == Q_QUESTIONABLE).all()
    assert acc.signals["T_sh_out"].stuck == 39 and acc.notes["stuck"] == 39
    assert acc.signals["u_cmd"].stuck == 0
    assert (got["quality"][:, sig.index("u_cmd")] == Q_GOOD).all()


def test_malformed_blank_truncated_unmapped(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    p.write_text("Tag,Timestamp,Value,Status\n"
                 f"TT,{ts(0)},500,Good\n"
                 "\n"
                 f"TT,{ts(1)},501,Good,extra\n"
                 f"XX,{ts(1)},7,Good\n"
                 f"UU,{ts(0)},1,Good\n"
                 f"TT,{ts(2)},not-a-time\n"
                 f"TT,yesterday,502,Good\n"
                 ",,,\n"
                 f"TT,{ts(3)},503,Good\n"
                 f"TT,{ts(4)},50")  # cut off mid-row: no newline, fields missing
    got, acc, _ = read(p)
    assert acc.rows_read == 10
    assert acc.rows_rejected == {"blank_row": 2, "wrong_field_count": 2, "unmapped_tag": 1,
                                 "bad_timestamp": 1, "truncated_last_line": 1}
    assert acc.examples["truncated_last_line"] == [11]
    assert acc.examples["wrong_field_count"] == [4, 7]
    assert acc.examples["blank_row"] == [3, 9]
    assert acc.unmapped_tags == {"XX": 1}
    assert acc.rows_used == 3 and acc.balanced
    assert sorted(got["raw_line"].tolist()) == [2, 6, 10]


@pytest.mark.parametrize("max_ticks", [1, 3, 4096])
def test_spikes_flagged_steps_not(tmp_path: Path, max_ticks: int) -> None:
    vals = [500.0] * 30
    vals[10] = 530.0  # an isolated spike
    vals[20:] = [520.0] * 10  # a step: stays up
    rows = [("TT", ts(s), v, "Good") for s, v in enumerate(vals)] + \
        [("UU", ts(s), 1.0 + s, "Good") for s in range(30)]
    path = write_long(tmp_path / "sp.csv", rows)
    tm = tagmap({"T_sh_out": {"tag": "TT", "unit": "degC", "spike_limit": 10.0},
                 "u_cmd": {"tag": "UU", "unit": "kg/s"}}, period_s=1.0, max_gap_s=10.0)
    with open_historian(path, tm) as r:
        got = collect(r.iter_batches(max_ticks=max_ticks))
        acc, sig = r.accounting, r.signals
    q = got["quality"][:, sig.index("T_sh_out")]
    assert q[10] == Q_QUESTIONABLE and (np.delete(q, 10) == Q_GOOD).all()
    assert acc.signals["T_sh_out"].spikes == 1 and acc.notes["spike"] == 1
    assert acc.balanced and acc.ticks == 30
    np.testing.assert_array_equal(got["values"][:, sig.index("T_sh_out")], vals)
