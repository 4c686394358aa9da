"""Tag maps: TOML text -> :class:`~pipeline.historian.types.TagMap` (DESIGN section 6).

```toml
[source]
format = "long"                 # long | wide | parquet | mcap; detected when omitted
timezone = "Asia/Tehran"        # IANA zone, or a fixed offset "UTC+03:30"; default UTC
timestamp_format = "%d-%b-%Y %H:%M:%S"   # strptime; ISO-8601 when omitted
period_s = 1.0                  # resampling tick [s]
max_gap_s = 30.0                # no interpolation across longer gaps [s]
stuck_after_s = 600.0           # analog value unchanged this long -> questionable [s]; 0 = off
delimiter = ";"                 # , ; tab |; detected when omitted
decimal = ","                   # . or ,; detected when omitted
timestamp_column = "Time"       # detected when omitted
hold_max_s = 28800.0            # step signals (u_cmd, T_sp) hold their last record this long [s]
header_line = 6                 # CSV: 1-based line of the header (detected when omitted:
                                # preamble lines before it are skipped)

[signals.T_sh_out]
tag = "10HAH50CT001"
unit = "degC"
scale = 1.0                     # value = converted * scale + offset
offset = 0.0
status_column = "10HAH50CT001 Status"   # wide files: this tag's status column
optional = false                # true: tag absent from the data -> signal dropped, warning
deadband = 0.1                  # exception deadband (information only)
spike_limit = 15.0              # isolated jump-and-return larger than this -> questionable
full_scale_kg_s = 10.0          # unit "%" only: kg/s at 100 %
max_gap_s = 600.0               # this signal's own limit [s] (analog: longest gap interpolated
                                # across; step: longest hold); default from [source]

[signals.T_sp]
value = 540.0                   # a fixed value instead of a tag (a setpoint the DCS never
unit = "degC"                   # archives): every tick carries it, quality "substituted"

[unit]
model = "unit1.model.toml"      # the unit's reference model (hrsg fit on healthy data),
                                # relative to this file: a replay then learns nothing from
                                # the file it replays, so a fault in it stays visible
```

Every mistake (TOML syntax, unknown key, unknown unit or signal, a unit that does not fit
the signal, a bad zone or format) raises :class:`~pipeline.errors.ConfigError` naming the
file, the line where it can be found, and the key.
"""

from __future__ import annotations

import math
import re
import tomllib
import zoneinfo
from datetime import UTC, datetime, timedelta, timezone, tzinfo
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError, InputError
from pipeline.historian.types import SignalMap, SourceOptions, TagMap
from pipeline.historian.units import affine_for, known_units, lookup
from pipeline.opcua import config as opcua_config
from pipeline.signals import SIGNALS

FORMATS = ("long", "wide", "parquet", "mcap", "opcua")
DELIMITERS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "|": "|"}
_SOURCE_KEYS = {
    "format", "timezone", "timestamp_format", "period_s", "max_gap_s", "delimiter",
    "timestamp_column", "stuck_after_s", "decimal", "hold_max_s", "header_line",
}
_SIGNAL_KEYS = {
    "tag", "unit", "scale", "offset", "full_scale_kg_s", "status_column", "deadband", "optional",
    "spike_limit", "max_gap_s", "value",
}
_FIXED_OFFSET = re.compile(r"^(?:UTC|GMT)?\s*([+-])(\d{1,2})(?::?(\d{2}))?$", re.IGNORECASE)


def _key_line(text: str, table: str | None, key: str | None) -> int | None:
    """Best-effort 1-based line of ``key`` inside ``[table]`` (or of the table header)."""
    current: str | None = None
    header_line: int | None = None
    for i, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        m = re.match(r"^\[\s*([^\]]+?)\s*\]", line)
        if m:
            current = m.group(1).replace('"', "").replace(" ", "")
            if current == table and key is None:
                return i
            if current == table:
                header_line = i
            continue
        if key is not None and current == table and re.match(rf"^\"?{re.escape(key)}\"?\s*=", line):
            return i
    return header_line


def key_line(tagmap_text: str | None, table: str | None, key: str | None = None) -> int | None:
    """1-based line of ``key`` in ``[table]`` of a tag map's text, else of the table's header
    (None when neither is there): where a warning's fix goes."""
    if not tagmap_text:
        return None
    return _key_line(tagmap_text, table, key)


def _err(reason: str, path: str | None, text: str, table: str | None,
         key: str | None) -> ConfigError:
    where = ".".join(p for p in (table, key) if p)
    msg = f"{where}: {reason}" if where else reason
    return ConfigError(msg, file=path, line=_key_line(text, table, key))


def zone_for(name: str) -> tzinfo:
    """An IANA zone (``Asia/Tehran``) or a fixed offset (``UTC+03:30``, ``-05:00``)."""
    if name.strip().upper() in ("UTC", "Z", "GMT"):
        return UTC
    m = _FIXED_OFFSET.match(name.strip())
    if m:
        sign = -1 if m.group(1) == "-" else 1
        minutes = int(m.group(2)) * 60 + int(m.group(3) or 0)
        if minutes > 18 * 60:
            raise ValueError(f"offset {name!r} out of range")
        return timezone(sign * timedelta(minutes=minutes))
    try:
        return zoneinfo.ZoneInfo(name)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError) as exc:
        raise ValueError(f"unknown time zone {name!r}") from exc


def _number(v: Any, what: str, path: str | None, text: str, table: str, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise _err(f"{what} must be a finite number, got {v!r}", path, text, table, key)
    return float(v)


def _string(v: Any, path: str | None, text: str, table: str, key: str) -> str:
    if not isinstance(v, str) or not v.strip():
        raise _err(f"must be a non-empty string, got {v!r}", path, text, table, key)
    return v


def _parse_source(raw: Any, path: str | None, text: str) -> SourceOptions:
    if raw is None:
        return SourceOptions()
    if not isinstance(raw, dict):
        raise _err("must be a table", path, text, None, "source")
    t = "source"
    known = _SOURCE_KEYS | (opcua_config.SOURCE_KEYS if raw.get("format") == "opcua" else set())
    for k in raw:
        if k not in known:
            raise _err(f"unknown key (known: {', '.join(sorted(known))})", path, text, t, k)
    opts: dict[str, Any] = {}
    if "format" in raw:
        fmt = raw["format"]
        if fmt not in FORMATS:
            raise _err(f"must be one of {', '.join(FORMATS)}, got {fmt!r}", path, text, t, "format")
        opts["format"] = fmt
    if "timezone" in raw:
        tz = _string(raw["timezone"], path, text, t, "timezone")
        try:
            zone_for(tz)
        except ValueError as exc:
            raise _err(str(exc), path, text, t, "timezone") from None
        opts["timezone"] = tz
    if "timestamp_format" in raw:
        fmt = _string(raw["timestamp_format"], path, text, t, "timestamp_format")
        probe = datetime(2021, 11, 7, 13, 4, 5, 250000, tzinfo=UTC)
        try:
            ok = "%" in fmt and datetime.strptime(probe.strftime(fmt), fmt) is not None
        except ValueError:
            ok = False
        if not ok:
            raise _err(f"not a usable strptime format: {fmt!r}", path, text, t, "timestamp_format")
        opts["timestamp_format"] = fmt
    for k in ("period_s", "max_gap_s", "stuck_after_s", "hold_max_s"):
        if k in raw:
            v = _number(raw[k], "value", path, text, t, k)
            if (k == "period_s" and v <= 0) or v < 0:
                raise _err(f"must be {'> 0' if k == 'period_s' else '>= 0'}, got {v}", path,
                           text, t, k)
            opts[k] = v
    if "period_s" in opts and round(opts["period_s"] * 1e9) < 1000:
        raise _err("must be at least 1 microsecond", path, text, t, "period_s")
    if "delimiter" in raw:
        d = raw["delimiter"]
        if d not in DELIMITERS:
            raise _err("must be one of , ; tab |", path, text, t, "delimiter")
        opts["delimiter"] = DELIMITERS[d]
    if "decimal" in raw:
        if raw["decimal"] not in (".", ","):
            raise _err('must be "." or ","', path, text, t, "decimal")
        opts["decimal"] = raw["decimal"]
    if "timestamp_column" in raw:
        opts["timestamp_column"] = _string(raw["timestamp_column"], path, text, t,
                                           "timestamp_column")
    if "header_line" in raw:
        hl = raw["header_line"]
        if isinstance(hl, bool) or not isinstance(hl, int) or hl < 1:
            raise _err(f"must be a line number >= 1, got {hl!r}", path, text, t, "header_line")
        opts["header_line"] = hl
    if opts.get("format") == "opcua":  # the live OPC UA source (pipeline.opcua.config)
        opts["opcua"] = opcua_config.parse_source(
            raw, Path(path).parent if path else None,
            lambda reason, key: _err(reason, path, text, t, key))
    return SourceOptions(**opts)


def _parse_signal(name: str, raw: Any, path: str | None, text: str,
                  opcua: bool = False) -> SignalMap:
    t = f"signals.{name}"
    if name not in SIGNALS:
        raise _err(f"unknown canonical signal {name!r} (known: {', '.join(SIGNALS)})", path,
                   text, t, None)
    if not isinstance(raw, dict):
        raise _err("must be a table", path, text, "signals", name)
    known = _SIGNAL_KEYS | (opcua_config.SIGNAL_KEYS if opcua else set())
    for k in raw:
        if k not in known:
            raise _err(f"unknown key (known: {', '.join(sorted(known))})", path, text, t, k)
    fixed = "value" in raw
    if fixed and "tag" in raw:
        raise _err("give either a tag or a fixed value, not both", path, text, t, "value")
    node = None
    if opcua and fixed and "node" in raw:
        raise _err("give either a node or a fixed value, not both", path, text, t, "value")
    if opcua and not fixed:  # an OPC UA tag map names the node; the tag (raw stream) is its text
        if "node" not in raw:
            raise _err("missing key 'node' (a NodeId such as ns=2;s=TAG, or a browse path)",
                       path, text, t, None)
        try:
            node = opcua_config.parse_node(_string(raw["node"], path, text, t, "node")).text
        except ValueError as exc:
            raise _err(str(exc), path, text, t, "node") from None
        raw = {"tag": raw.get("tag", node), **raw}
    for k in ("unit",) if fixed else ("tag", "unit"):
        if k not in raw:
            raise _err(f"missing key {k!r}" + ("" if k != "tag" else
                       " (or a fixed value: value = ...)"), path, text, t, None)
    tag = "" if fixed else _string(raw["tag"], path, text, t, "tag")
    unit_text = _string(raw["unit"], path, text, t, "unit")
    unit = lookup(unit_text)
    if unit is None:
        raise _err(f"unknown unit {unit_text!r} (known: {', '.join(known_units())})", path,
                   text, t, "unit")
    canonical = SIGNALS[name].unit
    if unit.canonical != canonical:
        raise _err(f"unit {unit_text!r} does not convert to {canonical} ({name} is in "
                   f"{canonical})", path, text, t, "unit")
    fs: float | None = None
    if "full_scale_kg_s" in raw:
        fs = _number(raw["full_scale_kg_s"], "value", path, text, t, "full_scale_kg_s")
        if unit.name != "%":
            raise _err('only applies to unit "%"', path, text, t, "full_scale_kg_s")
        if fs <= 0:
            raise _err("must be > 0", path, text, t, "full_scale_kg_s")
    elif unit.name == "%":
        raise _err('unit "%" needs full_scale_kg_s (kg/s at 100 %)', path, text, t, "unit")
    scale = _number(raw.get("scale", 1.0), "value", path, text, t, "scale")
    if scale == 0:
        raise _err("must not be 0", path, text, t, "scale")
    offset = _number(raw.get("offset", 0.0), "value", path, text, t, "offset")
    deadband = None
    if "deadband" in raw:
        deadband = _number(raw["deadband"], "value", path, text, t, "deadband")
    spike_limit = None
    if "spike_limit" in raw:
        spike_limit = _number(raw["spike_limit"], "value", path, text, t, "spike_limit")
        if spike_limit <= 0:
            raise _err("must be > 0", path, text, t, "spike_limit")
    max_gap = None
    if "max_gap_s" in raw:
        max_gap = _number(raw["max_gap_s"], "value", path, text, t, "max_gap_s")
        if max_gap <= 0:
            raise _err("must be > 0", path, text, t, "max_gap_s")
    status_column = None
    if "status_column" in raw:
        status_column = _string(raw["status_column"], path, text, t, "status_column")
    optional = raw.get("optional", False)
    if not isinstance(optional, bool):
        raise _err("must be true or false", path, text, t, "optional")
    value = None
    if fixed:
        v = _number(raw["value"], "value", path, text, t, "value")
        a, b = affine_for(unit, scale=scale, offset=offset, full_scale_kg_s=fs)
        value = a * v + b
    return SignalMap(signal=name, tag=tag, unit=unit.name, scale=scale, offset=offset,
                     full_scale_kg_s=fs, status_column=status_column, deadband=deadband,
                     optional=optional, spike_limit=spike_limit, max_gap_s=max_gap,
                     value=value, node=node)


def parse_tagmap(text: str, path: str | None = None) -> TagMap:
    """Parse tag-map TOML text; ``path`` only names the file in error messages.

    Raises :class:`~pipeline.errors.ConfigError` (an ``InputError``) on any mistake.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise ConfigError(f"not valid TOML: {exc}", file=path,
                          line=int(m.group(1)) if m else None) from None
    for k in doc:
        if k not in ("source", "signals", "unit"):
            raise _err("unknown table (known: source, signals, unit)", path, text, None, k)
    source = _parse_source(doc.get("source"), path, text)
    unit_model = _parse_unit(doc.get("unit"), path, text)
    sigs_raw = doc.get("signals")
    if not isinstance(sigs_raw, dict) or not sigs_raw:
        raise ConfigError("the tag map maps no signals (no [signals.NAME] table)", file=path)
    opcua = source.format == "opcua"
    signals = {name: _parse_signal(name, raw, path, text, opcua)
               for name, raw in sigs_raw.items()}
    seen: dict[str, str] = {}
    for sm in signals.values():
        if sm.value is not None:
            continue
        if sm.tag in seen:
            raise _err(f"tag {sm.tag!r} is already mapped to {seen[sm.tag]} (one tag, one "
                       f"signal)", path, text, f"signals.{sm.signal}", "tag")
        seen[sm.tag] = sm.signal
    return TagMap(source=source, signals=signals, path=path, text=text, unit_model=unit_model)


def _parse_unit(raw: Any, path: str | None, text: str) -> str | None:
    """``[unit] model = "unit1.model.toml"``: the unit's reference model (relative paths
    against the tag map's folder)."""
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise _err("must be a table", path, text, None, "unit")
    for k in raw:
        if k not in ("model",):
            raise _err("unknown key (known: model)", path, text, "unit", k)
    if "model" not in raw:
        return None
    model = _string(raw["model"], path, text, "unit", "model")
    p = Path(model)
    if not p.is_absolute() and path is not None:
        p = Path(path).parent / p
    return str(p)


def load_tagmap(path: str | Path) -> TagMap:
    """Read and parse a tag-map file (UTF-8 TOML)."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ConfigError("not UTF-8 text", file=str(p)) from None
    return parse_tagmap(text, path=str(p))


def default_tagmap_path(data_path: str | Path) -> Path | None:
    """``FILE.tags.toml`` beside FILE (also ``STEM.tags.toml``); None when neither exists."""
    p = Path(data_path)
    for cand in (p.with_name(p.name + ".tags.toml"), p.with_suffix(".tags.toml")):
        if cand.is_file():
            return cand
    return None


def default_tagmap_for(data_path: str | Path) -> TagMap:
    """The tag map beside a historian file, for when no ``--tags`` is given.

    Raises InputError "no such file" when neither the file nor a tag map beside it exists
    (the file is what is missing, not the tag map), "is a directory" for a folder, and
    "no tag map" when the file exists without one. A tag map beside a file that does not
    exist yet is returned (a live export the tail waits for).
    """
    p = Path(data_path)
    if p.is_dir():
        raise InputError("is a directory", file=str(p))
    cand = default_tagmap_path(data_path)
    if cand is None:
        if not p.exists():
            raise InputError("no such file", file=str(p))
        raise InputError(f"no tag map: give --tags MAP.toml or put {p.name}.tags.toml beside it",
                         file=str(p))
    return load_tagmap(cand)


def tagmap_for(data_path: str | Path, tags: str | Path | None = None) -> TagMap:
    """The tag map for reading ``data_path`` now (``hrsg inspect FILE [--tags MAP]``): the
    file is checked first, so a missing FILE is reported as "FILE: no such file" (and a
    folder as "is a directory") whatever the tag map; then ``tags``, or the one beside it."""
    p = Path(data_path)
    if not p.exists():
        raise InputError("no such file", file=str(p))
    if p.is_dir():
        raise InputError("is a directory", file=str(p))
    return load_tagmap(tags) if tags else default_tagmap_for(p)
