"""Every format, layout and encoding of the same data reads to the same ticks, and those ticks
are numpy's interpolation of the truth converted with the units' definitions."""

from __future__ import annotations

import gzip
import itertools
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.interpolate import interp1d

from pipeline.historian import open_historian
from pipeline.historian.types import Q_GOOD

from .helpers import collect, ns, tagmap

ZONE = "Europe/Berlin"  # UTC+1 in early March: no DST change in the data
OFFSET = timedelta(hours=1)
T0 = datetime(2024, 3, 1, 8, 0, tzinfo=UTC)
TAGS = {"T_sh_out": "10HAH50CT001", "m_steam": "10LBA10CF001", "u_cmd": "10LAE50AA001"}
UNITS = {"T_sh_out": "degF", "m_steam": "klb/h", "u_cmd": "%"}
FULL_SCALE = 8.0


def truth() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Exception-reported records per signal: (seconds from T0, canonical value)."""
    rng = np.random.default_rng(7)
    out = {}
    for name, lo, hi in (("T_sh_out", 505.0, 530.0), ("m_steam", 50.0, 70.0),
                         ("u_cmd", 0.0, 8.0)):
        t = np.unique(np.cumsum(rng.integers(1, 9, 400)))  # irregular, <= 8 s apart
        v = np.round(rng.uniform(lo, hi, len(t)), 3)
        out[name] = (t, v)
    return out


def exported(name: str, v: np.ndarray) -> np.ndarray:
    """Canonical -> exported units, from the definitions (inverse of the reader's map)."""
    if name == "T_sh_out":
        return v * 9.0 / 5.0 + 32.0  # degC -> degF
    if name == "m_steam":
        return v * 3600.0 / 453.59237  # kg/s -> klb/h
    return v / FULL_SCALE * 100.0  # kg/s -> % of full scale


def local_text(sec: int) -> str:
    return (T0 + OFFSET + timedelta(seconds=int(sec))).replace(tzinfo=None).isoformat(sep=" ")


def the_tagmap(**source: Any) -> Any:
    sig = {}
    for name, tag in TAGS.items():
        sig[name] = {"tag": tag, "unit": UNITS[name]}
        if name == "u_cmd":
            sig[name]["full_scale_kg_s"] = FULL_SCALE
    return tagmap(sig, timezone=ZONE, period_s=1.0, max_gap_s=10.0, **source)


def long_rows(tr: dict[str, Any], grouped: bool) -> list[tuple[str, str, str, str]]:
    rows = []
    for name, (t, v) in tr.items():
        for sec, x in zip(t, exported(name, v), strict=True):
            rows.append((int(sec), TAGS[name], f"{x:.9g}"))
    if not grouped:
        rows.sort(key=lambda r: (r[0], r[1]))
    return [(tag, local_text(sec), x, "Good") for sec, tag, x in rows]


def write_csv(path: Path, header: list[str], rows: list[tuple[str, ...]], delim: str = ",",
              newline: str = "\n", decimal_comma: bool = False) -> Path:
    def cell(x: str) -> str:
        return x.replace(".", ",") if decimal_comma and x[:1].isdigit() and ":" not in x else x

    lines = [delim.join(header)] + [delim.join(cell(x) for x in r) for r in rows]
    path.write_text(newline.join(lines) + newline, encoding="utf-8", newline="")
    return path


def wide_rows(tr: dict[str, Any]) -> tuple[list[str], list[tuple[str, ...]]]:
    secs = sorted(set().union(*[set(t.tolist()) for t, _ in tr.values()]))
    lookup = {name: dict(zip(t.tolist(), exported(name, v).tolist(), strict=True))
              for name, (t, v) in tr.items()}
    header = ["Timestamp"] + [TAGS[n] for n in tr]
    rows = []
    for s in secs:
        rows.append((local_text(s), *[f"{lookup[n][s]:.9g}" if s in lookup[n] else ""
                                      for n in tr]))
    return header, rows


def expected_ticks(tr: dict[str, Any], signals: tuple[str, ...], max_gap_s: float = 10.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    start = min(int(t[0]) for t, _ in tr.values())
    end = max(int(t[-1]) for t, _ in tr.values())
    ticks = np.arange(start, end + 1)
    vals = np.full((len(ticks), len(signals)), np.nan)
    for j, name in enumerate(signals):
        t, v = tr[name]
        inside = (ticks >= t[0]) & (ticks <= t[-1])
        if name == "u_cmd":  # a command: zero-order hold, to the end of the file (< 8 h)
            vals[inside, j] = interp1d(t, v, kind="previous")(ticks[inside])
            vals[ticks > t[-1], j] = v[-1]
        else:  # analog: linear, and its last record held max_gap_s at the end of the data
            vals[inside, j] = np.interp(ticks[inside], t, v)
            vals[(ticks > t[-1]) & (ticks - t[-1] <= max_gap_s), j] = v[-1]
    return ticks, vals


def check(path: Path, tm: Any, tr: dict[str, Any], **kw: Any) -> dict[str, Any]:
    with open_historian(path, tm, **kw) as r:
        got = collect(r.iter_batches(max_ticks=500))
        acc = r.accounting
        signals = r.signals
    assert acc.balanced, acc
    n_values = sum(len(t) for t, _ in tr.values())
    assert acc.values_used == n_values
    assert not acc.rows_rejected
    ticks, vals = expected_ticks(tr, signals)
    t0 = ns(T0)
    assert (got["t_ns"] == t0 + ticks * 1_000_000_000).all()
    np.testing.assert_allclose(got["values"], vals, rtol=1e-7, atol=1e-6)
    inside = ~np.isnan(vals)
    assert (got["quality"][inside] == Q_GOOD).all()
    assert acc.start_ns == t0 + int(ticks[0]) * 1_000_000_000
    return got


@pytest.fixture(scope="module")
def tr() -> dict[str, Any]:
    return truth()


@pytest.mark.parametrize("grouped", [False, True], ids=["time-ordered", "grouped-by-tag"])
@pytest.mark.parametrize(("delim", "decimal_comma", "newline"),
                         [(",", False, "\n"), (";", True, "\r\n"), ("\t", False, "\n"),
                          ("|", False, "\n")], ids=["comma", "semicolon-decimal-comma", "tab",
                                                    "pipe"])
def test_long_csv(tmp_path: Path, tr: dict[str, Any], grouped: bool, delim: str,
                  decimal_comma: bool, newline: str) -> None:
    path = write_csv(tmp_path / "long.csv", ["TagName", "TimeStamp", "Value", "Quality"],
                     long_rows(tr, grouped), delim, newline, decimal_comma)
    check(path, the_tagmap(), tr, block_bytes=4096)


def test_wide_csv(tmp_path: Path, tr: dict[str, Any]) -> None:
    header, rows = wide_rows(tr)
    path = write_csv(tmp_path / "wide.csv", header, rows)
    got = check(path, the_tagmap(), tr, block_bytes=2048)
    # raw rows of a wide file are its non-empty cells; line says which data line
    assert len(got["raw_line"]) == sum(len(t) for t, _ in tr.values())
    assert got["raw_line"].min() == 2 and got["raw_line"].max() == len(rows) + 1


def test_wide_csv_with_status_columns(tmp_path: Path, tr: dict[str, Any]) -> None:
    header, rows = wide_rows(tr)
    h2 = header[:1] + [x for tag in header[1:] for x in (tag, f"{tag} Status")]
    r2 = [tuple([r[0]] + [x for c in r[1:] for x in (c, "Good" if c else "")]) for r in rows]
    path = write_csv(tmp_path / "wide_status.csv", h2, r2)
    with open_historian(path, the_tagmap()) as r:
        assert set(r.layout.status_cols) == set(TAGS)
    check(path, the_tagmap(), tr)


def test_encodings_and_compression(tmp_path: Path, tr: dict[str, Any]) -> None:
    path = write_csv(tmp_path / "plain.csv", ["Tag", "Timestamp", "Value", "Status"],
                     long_rows(tr, False))
    text = path.read_text(encoding="utf-8")
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode())
    u16 = tmp_path / "u16.csv"
    u16.write_bytes(text.encode("utf-16"))
    gz = tmp_path / "plain.csv.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    for p in (bom, u16, gz):
        check(p, the_tagmap(), tr, block_bytes=4096)


def test_parquet_long_typed(tmp_path: Path, tr: dict[str, Any]) -> None:
    tags, times, values = [], [], []
    for name, (t, v) in tr.items():
        for sec, x in zip(t, exported(name, v), strict=True):
            tags.append(TAGS[name])
            times.append(T0 + timedelta(seconds=int(sec)))
            values.append(float(x))
    table = pa.table({"Tag": pa.array(tags).dictionary_encode(),
                      "Timestamp": pa.array(times, pa.timestamp("ms", tz="UTC")),
                      "Value": pa.array(values), "Status": pa.array(["Good"] * len(tags))})
    path = tmp_path / "long.parquet"
    pq.write_table(table, path, row_group_size=300)
    check(path, the_tagmap(), tr)


def test_parquet_wide_text_local_time(tmp_path: Path, tr: dict[str, Any]) -> None:
    header, rows = wide_rows(tr)
    cols = {h: [r[i] for r in rows] for i, h in enumerate(header)}
    data = {"Timestamp": pa.array([datetime.fromisoformat(x) for x in cols["Timestamp"]],
                                  pa.timestamp("us"))}
    for h in header[1:]:
        data[h] = pa.array([float(x) if x else None for x in cols[h]], pa.float64())
    path = tmp_path / "wide.parquet"
    pq.write_table(pa.table(data), path, row_group_size=200)
    check(path, the_tagmap(), tr)


def test_same_result_whatever_the_order_and_chunking(tmp_path: Path, tr: dict[str, Any]) -> None:
    """Grouped by tag, shuffled, tiny blocks, tiny batches: identical ticks and raw rows."""
    rows = long_rows(tr, grouped=False)
    base = write_csv(tmp_path / "a.csv", ["Tag", "Timestamp", "Value"],
                     [r[:3] for r in rows])
    rng = np.random.default_rng(3)
    shuffled = [rows[i][:3] for i in rng.permutation(len(rows))]
    shuf = write_csv(tmp_path / "b.csv", ["Tag", "Timestamp", "Value"], shuffled)
    results = []
    for path, block, max_ticks in ((base, 1 << 20, 4096), (shuf, 700, 7), (shuf, 1 << 20, 1)):
        with open_historian(path, the_tagmap(), block_bytes=block) as r:
            got = collect(r.iter_batches(max_ticks=max_ticks))
            acc = r.accounting
        assert acc.balanced and acc.rows_used == len(rows)
        results.append((got, acc))
        # raw contract: time-ordered; each batch's rows after the previous batch's last tick
        prev_last = None
        for b in got["batches"]:
            assert (np.diff(b.raw.t_ns) >= 0).all()
            if prev_last is not None and len(b.raw.t_ns):
                assert b.raw.t_ns.min() > prev_last
            if len(b.t_ns) and b is not got["batches"][-1] and len(b.raw.t_ns):
                assert b.raw.t_ns.max() <= b.t_ns[-1]
            if len(b.t_ns):
                prev_last = int(b.t_ns[-1])
        assert len(got["batches"][0].t_ns) <= max_ticks
    (g0, a0), *rest = results
    assert a0.notes.get("out_of_order", 0) == 0
    for g, a in rest:
        assert a.notes["out_of_order"] > 0
        np.testing.assert_array_equal(g["t_ns"], g0["t_ns"])
        np.testing.assert_array_equal(g["values"], g0["values"])
        np.testing.assert_array_equal(g["quality"], g0["quality"])
        np.testing.assert_array_equal(g["raw_t"], g0["raw_t"])
        np.testing.assert_array_equal(np.sort(g["raw_value"]), np.sort(g0["raw_value"]))


def test_progress_reports_both_passes(tmp_path: Path, tr: dict[str, Any]) -> None:
    path = write_csv(tmp_path / "p.csv", ["Tag", "Timestamp", "Value"],
                     [r[:3] for r in long_rows(tr, grouped=True)])
    calls: list[tuple[str, int, int]] = []
    with open_historian(path, the_tagmap(), block_bytes=2048,
                        progress=lambda ph, d, t: calls.append((ph, d, t))) as r:
        list(r.iter_batches(max_ticks=100))
        ticks = r.accounting.ticks
    scan = [c for c in calls if c[0] == "scan"]
    res = [c for c in calls if c[0] == "resample"]
    assert len(scan) > 3 and scan[-1][1] == scan[-1][2] == path.stat().st_size
    assert all(a[1] <= b[1] for a, b in itertools.pairwise(scan))
    assert res[-1][1] == res[-1][2] == ticks


def test_excel_sep_line(tmp_path: Path, tr: dict[str, Any]) -> None:
    rows = long_rows(tr, grouped=False)
    path = write_csv(tmp_path / "x.csv", ["Tag", "Timestamp", "Value", "Status"], rows, ";")
    path.write_text("sep=;\n" + path.read_text())
    got = check(path, the_tagmap(), tr)
    assert got["raw_line"].min() == 3  # line 1 sep=, line 2 the header
