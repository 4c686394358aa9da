"""Historian-export writer: a simulated run as a PI/AVEVA export, its tag map and its truth.

``write_export(result, FILE, fmt)`` writes three files:

* ``FILE``: the export. Per tag (``tags.TAGS``: KKS names, export units), exception
  reporting and swinging-door compression (``compress``: compression max time 60 s),
  digital-state text for bad values, plant-local timestamps (Europe/Berlin, with its DST
  changes: the autumn hour appears twice) in ``%d-%b-%Y %H:%M:%S``. Rows in time order.
  Formats:

  - ``long`` (default): CSV ``Tag,Timestamp,Value,Status``; Value a number or a digital
    state (``I/O Timeout``...), Status ``Good`` or ``Bad``;
  - ``wide``: CSV ``Timestamp,<tag>,<tag> Status,...`` (status columns optional), one row
    per timestamp at which any tag has an archived event, empty cells where a tag has none;
  - ``parquet``: the long layout as Parquet: ``Tag``, ``Value`` (the CSV's text: a number
    or a digital state, as PI's mixed value column), ``Status`` strings, and ``Timestamp``
    typed timestamp[ns] with the plant zone (an instant: no DST ambiguity).

* ``FILE.tags.toml``: the tag map (DESIGN section 6; ``max_gap_s = 90`` > compression max
  time, so the reader tells a real gap from compression).
* ``FILE.truth.csv``: ``t_ns`` and ``spec.TRUTH_COLUMNS`` every tick (or every
  ``truth_every`` ticks), those of ``spec.OPTIONAL_TRUTH_COLUMNS`` the run has (a meter
  offset), plus ``sensor_fault``: the historian faults active at that tick.

Same result, same arguments: byte-identical files.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.scenarios.catalog import PLANT_ZONE
from pipeline.scenarios.compress import Deadband, compress
from pipeline.scenarios.spec import OPTIONAL_TRUTH_COLUMNS, TRUTH_COLUMNS, SimResult
from pipeline.scenarios.tags import DIGITAL_STATES, TAGS, TagSpec

FORMATS = ("long", "wide", "parquet")
ARCHIVES = ("compressed", "exception", "sampled")


@dataclass(frozen=True)
class Archive:
    """How the historian stored each tag (``hrsg simulate --period --archive --heartbeat``).

    ``compressed`` (default): exception reporting and swinging-door compression with the
    tags' deadbands, at most ``heartbeat_s`` between archived points (PI's ExcMax/CompMax).
    ``exception``: exception reporting only (no compression), with the tags' exception
    deviations and a heartbeat of ``heartbeat_s``: a steady setpoint appears once per
    heartbeat. ``sampled``: every tag every ``period_s`` (a DCS export at a fixed interval).
    ``period_s`` > the simulation's tick first keeps only the samples at whole multiples of
    it (snapshots, UTC), whatever the mode.
    """

    mode: str = "compressed"  # compressed | exception | sampled
    period_s: float = 0.0  # export sampling interval [s]; 0 = the simulation's own tick
    heartbeat_s: float = 60.0  # longest time between archived points of a tag [s]

    def __post_init__(self) -> None:
        if self.mode not in ARCHIVES:
            raise InputError(f"unknown archive {self.mode!r}; valid: {', '.join(ARCHIVES)}")
        if self.period_s < 0 or not self.heartbeat_s > 0:
            raise InputError("the export period must be >= 0 and the heartbeat > 0 s")

    def sample_period_s(self, tick_s: float) -> float:
        """The export's sampling interval: ``period_s``, at least the simulation's tick."""
        return max(self.period_s, tick_s)

    def deadband(self, tag: TagSpec) -> Deadband:
        """The tag's archive settings under this mode (``sampled``: unused)."""
        db = tag.deadband
        hb = self.heartbeat_s
        if self.mode == "exception":
            return Deadband(exc_dev=db.exc_dev, comp_dev=0.0, exc_max_s=hb, comp_max_s=hb,
                            step=db.step)
        return Deadband(exc_dev=db.exc_dev, comp_dev=db.comp_dev, exc_max_s=hb,
                        comp_max_s=hb, step=db.step)

    def tag_map_limits(self, tick_s: float) -> tuple[float, float]:
        """(period_s, max_gap_s) of the tag map written with the export."""
        p = self.sample_period_s(tick_s)
        if self.mode == "sampled":
            return p, 3.0 * p
        return p, max(MAX_GAP_S, 1.5 * self.heartbeat_s, 3.0 * p)
TIMESTAMP_FORMAT = "%d-%b-%Y %H:%M:%S"
MAX_GAP_S = 90.0  # tag map: longest hole the reader interpolates across [s]
_CHUNK_ROWS = 65536  # rows formatted per write
_MONTHS = ("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec")


@dataclass(frozen=True)
class ExportSummary:
    """What was written."""

    path: Path  # the export
    tags_path: Path  # its tag map
    truth_path: Path  # its truth file
    format: str  # long | wide | parquet
    rows: int  # archived events (long/parquet rows; wide: non-empty cells)
    rows_by_tag: dict[str, int]  # tag -> archived events
    bad_rows: int  # events with a digital state
    ticks: int  # simulated ticks


@dataclass
class HistorianView:
    """The measurements as the historian received them, faults applied.

    values: canonical signal -> (n,) canonical units, NaN where bad;
    state: signal -> (n,) int8, 0 good, k >= 1: DIGITAL_STATES[k - 1];
    present: (n,) bool, False inside a collector gap (no rows for any tag);
    labels: (n,) fault label per tick ("" when none).
    """

    values: dict[str, NDArray[np.float64]]
    state: dict[str, NDArray[np.int8]]
    present: NDArray[np.bool_]
    labels: list[str]


def historian_view(result: SimResult) -> HistorianView:
    """Apply the scenario's sensor faults (``spec.faults``) to the measured signals."""
    n = result.n
    dt = result.spec.period_s
    values = {s.signal: result.measured[s.signal].copy() for s in TAGS}
    state = {s.signal: np.zeros(n, dtype=np.int8) for s in TAGS}
    present = np.ones(n, dtype=bool)
    labels: dict[int, list[str]] = {}  # tick -> fault labels (faults are sparse)
    for f in result.spec.faults:
        i0 = min(max(round(f.start_s / dt), 0), n)
        i1 = min(max(i0 + round(f.duration_s / dt), i0 + 1), n)
        if i0 >= n:
            continue
        sigs = f.signals
        if f.kind == "gap":
            present[i0:i1] = False
            label = "gap"
        elif f.kind == "bad":
            code = DIGITAL_STATES.index(f.text) + 1 if f.text in DIGITAL_STATES else 1
            for s in sigs:
                values[s][i0:i1] = np.nan
                state[s][i0:i1] = code
            label = f"bad:{'+'.join(sigs)}"
        elif f.kind == "frozen":
            for s in sigs:
                values[s][i0:i1] = values[s][i0]
            label = f"frozen:{'+'.join(sigs)}"
        else:  # spike
            i1 = i0 + 1
            for s in sigs:
                values[s][i0] += f.magnitude
            label = f"spike:{'+'.join(sigs)}"
        for k in range(i0, i1):
            labels.setdefault(k, []).append(label)
    text = [""] * n
    for k, x in labels.items():
        text[k] = ";".join(x)
    return HistorianView(values, state, present, text)


@dataclass
class _Events:
    tick: NDArray[np.int64]  # tick index of each archived event
    text: list[str]  # Value column text (number or digital state)
    value: NDArray[np.float64]  # export-unit value, NaN when bad
    bad: NDArray[np.bool_]


def _tag_events(view: HistorianView, spec: TagSpec, period_s: float,
                archive: Archive | None = None, t_ns: NDArray[np.int64] | None = None
                ) -> _Events:
    """Archived events of one tag: export units, rounded, archived as ``archive`` says
    (default: exception + compression, 60 s heartbeat)."""
    archive = archive or Archive()
    present = view.present
    P = archive.sample_period_s(period_s)
    if period_s < P and t_ns is not None:  # snapshots at whole multiples of the period
        present = present & (t_ns % round(P * 1e9) == 0)
    ticks = np.flatnonzero(present)
    x = view.values[spec.signal][ticks] * spec.factor
    x = np.round(x, spec.decimals) + 0.0  # + 0.0: no "-0.00"
    if archive.mode == "sampled":
        keep = np.arange(len(ticks))
    else:
        keep = compress(ticks * period_s, x, archive.deadband(spec))
    tk = ticks[keep]
    xv = x[keep]
    codes = view.state[spec.signal][tk]
    bad = np.isnan(xv)
    d = spec.decimals
    text = [
        DIGITAL_STATES[max(int(c), 1) - 1] if b else f"{v:.{d}f}"
        for v, b, c in zip(xv.tolist(), bad.tolist(), codes.tolist(), strict=True)
    ]
    return _Events(tk.astype(np.int64), text, xv, bad)


def local_timestamps(t_ns: NDArray[np.int64], zone: str = PLANT_ZONE) -> list[str]:
    """Plant-local wall-clock strings (TIMESTAMP_FORMAT, English month names whatever the
    locale) for UTC ``t_ns`` (whole seconds)."""
    tz = ZoneInfo(zone)
    t_s = (np.asarray(t_ns, dtype=np.int64) // 1_000_000_000).tolist()
    out: list[str] = []
    off_cache: dict[int, int] = {}
    day_cache: dict[int, str] = {}
    for s in t_s:
        hour = s // 3600
        off = off_cache.get(hour)
        if off is None:
            d = _dt.datetime.fromtimestamp(hour * 3600, tz)
            delta = d.utcoffset()
            off = int(delta.total_seconds()) if delta is not None else 0
            off_cache[hour] = off
        loc = s + off
        day, sec = divmod(loc, 86400)
        ds = day_cache.get(day)
        if ds is None:
            date = _dt.date(1970, 1, 1) + _dt.timedelta(days=day)
            ds = f"{date.day:02d}-{_MONTHS[date.month - 1]}-{date.year:04d}"
            day_cache[day] = ds
        hh, rem = divmod(sec, 3600)
        mm, ss = divmod(rem, 60)
        out.append(f"{ds} {hh:02d}:{mm:02d}:{ss:02d}")
    return out


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def tagmap_text(
    result: SimResult, fmt: str, command: str | None = None, status_columns: bool = True,
    archive: Archive | None = None,
) -> str:
    """The tag map (TOML, DESIGN section 6) of an export of ``result`` in ``fmt``."""
    spec = result.spec
    archive = archive or Archive()
    period, max_gap = archive.tag_map_limits(spec.period_s)
    how = {"compressed": f"Exception reporting + swinging-door compression (max "
                         f"{archive.heartbeat_s:g} s between archived points);",
           "exception": f"Exception reporting only, heartbeat {archive.heartbeat_s:g} s (a "
                        f"steady tag appears once per heartbeat);",
           "sampled": f"Every tag sampled every {period:g} s (no deadband);"}[archive.mode]
    lines = [
        f"# Tag map of a simulated historian export: scenario {spec.name}, seed {spec.seed}, "
        f"{spec.hours:g} h.",
        f"# {spec.description}",
    ]
    if spec.notes:
        lines.append("# Seeded choices: " + ", ".join(
            f"{k} = {v:.4g}" for k, v in sorted(spec.notes.items())))
    if command:
        lines.append(f"# Made by: {command}")
    lines += [
        f"# {how}",
        "# deadband = worst-case archive reconstruction error, canonical units.",
        "",
        "[source]",
        f"format = {_toml_str(fmt)}",
        f"timezone = {_toml_str(PLANT_ZONE)}",
    ]
    if fmt != "parquet":
        lines.append(f"timestamp_format = {_toml_str(TIMESTAMP_FORMAT)}")
        lines.append('delimiter = ","')
    lines += [
        f"period_s = {period:.1f}",
        f"max_gap_s = {max_gap:.1f}",
    ]
    if fmt != "parquet":
        lines.append('timestamp_column = "Timestamp"')
    for t in TAGS:
        lines += ["", f"[signals.{t.signal}]  # {t.description}", f"tag = {_toml_str(t.tag)}",
                  f"unit = {_toml_str(t.unit)}"]
        if t.full_scale_kg_s is not None:
            lines.append(f"full_scale_kg_s = {t.full_scale_kg_s:.1f}")
        if fmt == "wide" and status_columns:
            lines.append(f"status_column = {_toml_str(t.tag + ' Status')}")
        if archive.mode != "sampled":
            lines.append(f"deadband = {t.deadband_canonical(archive.deadband(t)):.4g}")
    return "\n".join(lines) + "\n"


def write_truth(path: Path, result: SimResult, view: HistorianView, every: int = 1) -> None:
    """FILE.truth.csv: ``t_ns``, TRUTH_COLUMNS (4 decimals, shortest form), the optional
    columns the result has (OPTIONAL_TRUTH_COLUMNS), ``sensor_fault``."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    sel = slice(None, None, every)
    cols: dict[str, object] = {"t_ns": pa.array(result.t_ns[sel], type=pa.int64())}
    for c in (*TRUTH_COLUMNS, *(c for c in OPTIONAL_TRUTH_COLUMNS if c in result.truth)):
        cols[c] = pa.array(np.round(result.truth[c][sel], 4) + 0.0, type=pa.float64())
    cols["sensor_fault"] = pa.array(view.labels[sel], type=pa.string())
    with open(path, "wb") as fh:
        fh.write((",".join(cols) + "\n").encode())
        pacsv.write_csv(pa.table(cols), fh,
                        pacsv.WriteOptions(include_header=False, quoting_style="none"))


def write_export(
    result: SimResult,
    out: Path,
    fmt: str = "long",
    *,
    command: str | None = None,
    truth_every: int = 1,
    status_columns: bool = True,
    archive: Archive | None = None,
) -> ExportSummary:
    """Write FILE (``out``), FILE.tags.toml and FILE.truth.csv (module docstring).

    ``status_columns`` (wide only): write a ``<tag> Status`` column beside each tag; without
    them a bad value is known by its digital-state text alone.
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
    if truth_every < 1:
        raise InputError(f"truth_every must be >= 1, got {truth_every}")
    out = Path(out)
    view = historian_view(result)
    per_tag = [_tag_events(view, t, result.spec.period_s, archive, result.t_ns) for t in TAGS]
    counts = {t.tag: len(e.tick) for t, e in zip(TAGS, per_tag, strict=True)}
    bad_rows = int(sum(int(e.bad.sum()) for e in per_tag))
    # All events in time order, tags in table order within a tick.
    tick = np.concatenate([e.tick for e in per_tag])
    tag_i = np.concatenate([np.full(len(e.tick), i, dtype=np.int64) for i, e in enumerate(per_tag)])
    order = np.lexsort((tag_i, tick))
    texts = [s for e in per_tag for s in e.text]
    bads = np.concatenate([e.bad for e in per_tag])
    uniq, inverse = np.unique(tick, return_inverse=True)
    stamps = local_timestamps(result.t_ns[uniq])
    if fmt == "long":
        names = [t.tag for t in TAGS]
        status = ("Good", "Bad")
        with open(out, "w", encoding="utf-8", newline="") as fh:
            fh.write("Tag,Timestamp,Value,Status\n")
            for a in range(0, len(order), _CHUNK_ROWS):
                o = order[a:a + _CHUNK_ROWS]
                fh.write("".join(
                    f"{names[ti]},{stamps[iv]},{texts[j]},{status[bd]}\n"
                    for j, ti, iv, bd in zip(o.tolist(), tag_i[o].tolist(),
                                             inverse[o].tolist(), bads[o].tolist(), strict=True)
                ))
    elif fmt == "wide":
        k = len(TAGS)
        header = ["Timestamp"] + [c for t in TAGS for c in (t.tag, f"{t.tag} Status")]
        keep_col = [True, status_columns] * k
        by_row = np.argsort(inverse, kind="stable").tolist()  # events grouped by timestamp
        inv, ti, bd = inverse.tolist(), tag_i.tolist(), bads.tolist()
        with open(out, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(h for h, keep in zip(header, [True, *keep_col], strict=True)
                              if keep) + "\n")
            lines: list[str] = []
            p = 0
            for r, stamp in enumerate(stamps):
                row = [""] * (2 * k)
                while p < len(by_row) and inv[by_row[p]] == r:
                    j = by_row[p]
                    row[2 * ti[j]] = texts[j]
                    row[2 * ti[j] + 1] = "Bad" if bd[j] else "Good"
                    p += 1
                if not status_columns:
                    row = [c for c, keep in zip(row, keep_col, strict=True) if keep]
                lines.append(stamp + "," + ",".join(row) + "\n")
                if len(lines) >= _CHUNK_ROWS:
                    fh.write("".join(lines))
                    lines.clear()
            fh.write("".join(lines))
    else:
        _write_parquet(out, result, order, tag_i, tick, bads, texts)
    tags_path = Path(str(out) + ".tags.toml")
    tags_path.write_text(tagmap_text(result, fmt, command, status_columns, archive),
                         encoding="utf-8", newline="")
    truth_path = Path(str(out) + ".truth.csv")
    write_truth(truth_path, result, view, truth_every)
    return ExportSummary(
        path=out, tags_path=tags_path, truth_path=truth_path, format=fmt,
        rows=len(tick), rows_by_tag=counts, bad_rows=bad_rows, ticks=result.n,
    )


def _write_parquet(
    out: Path,
    result: SimResult,
    order: NDArray[np.int64],
    tag_i: NDArray[np.int64],
    tick: NDArray[np.int64],
    bads: NDArray[np.bool_],
    texts: list[str],
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    o = order
    names = [t.tag for t in TAGS]
    table = pa.table(
        {
            "Tag": pa.array([names[i] for i in tag_i[o].tolist()], type=pa.string()),
            "Timestamp": pa.array(result.t_ns[tick[o]], type=pa.timestamp("ns", tz=PLANT_ZONE)),
            "Value": pa.array([texts[j] for j in o.tolist()], type=pa.string()),
            "Status": pa.array(["Bad" if b else "Good" for b in bads[o].tolist()]),
        }
    )
    pq.write_table(table, out, compression="zstd")
