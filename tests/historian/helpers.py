"""Helpers for the historian tests: write exports and tag maps from plain Python data."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.historian import TagMap, TickBatch, parse_tagmap

T0 = datetime(2024, 3, 1, tzinfo=UTC)


def iso(t: datetime) -> str:
    """Naive ISO text of an aware time (its wall clock), the way most exports write it."""
    return t.replace(tzinfo=None).isoformat(sep=" ")


def ns(t: datetime) -> int:
    """UTC ns of an aware datetime."""
    delta = t - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def tagmap(signals: dict[str, dict[str, Any]], **source: Any) -> TagMap:
    """A tag map from dicts: ``tagmap({"T_sh_out": {"tag": "A", "unit": "degC"}}, period_s=1)``."""
    lines = ["[source]"]
    for k, v in source.items():
        lines.append(f"{k} = {_toml(v)}")
    for name, keys in signals.items():
        lines.append(f"[signals.{name}]")
        lines += [f"{k} = {_toml(v)}" for k, v in keys.items()]
    return parse_tagmap("\n".join(lines) + "\n", path="test.tags.toml")


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\t", "\\t") + '"'
    return repr(v)


def write_long(path: Path, rows: Iterable[Sequence[Any]], header: Sequence[str] = (
        "Tag", "Timestamp", "Value", "Status"), delimiter: str = ",",
        newline: str = "\n", encoding: str = "utf-8") -> Path:
    text = delimiter.join(header) + newline
    text += "".join(delimiter.join(str(x) for x in r) + newline for r in rows)
    path.write_bytes(text.encode(encoding))
    return path


def collect(batches: Iterable[TickBatch]) -> dict[str, Any]:
    """Concatenate batches: ticks, values, quality, and the raw rows."""
    bs = list(batches)
    out: dict[str, Any] = {"batches": bs}
    out["t_ns"] = np.concatenate([b.t_ns for b in bs]) if bs else np.zeros(0, np.int64)
    out["values"] = np.concatenate([b.values for b in bs]) if bs else np.zeros((0, 0))
    out["quality"] = np.concatenate([b.quality for b in bs]) if bs else np.zeros((0, 0), np.int8)
    out["raw_t"] = np.concatenate([b.raw.t_ns for b in bs]) if bs else np.zeros(0, np.int64)
    out["raw_line"] = np.concatenate([b.raw.line for b in bs]) if bs else np.zeros(0, np.int64)
    out["raw_value"] = np.concatenate([b.raw.value for b in bs]) if bs else np.zeros(0)
    out["raw_signal"] = np.concatenate([b.raw.signal for b in bs]) if bs else np.zeros(0, np.int16)
    return out


def seconds(n: float) -> timedelta:
    return timedelta(seconds=n)
