"""Value and status cells of a historian chunk: pyarrow arrays -> numpy, vectorised.

A value cell is one of: a finite number (``V_NUMBER``), text that is not a number (a
digital state, ``V_TEXT``: value null, quality bad), empty (``V_EMPTY``) or a non-finite
number (``NaN``, ``inf``: ``V_NONFINITE``). Numbers may carry surrounding spaces or quotes;
a decimal comma is accepted when the tag map (or detection) says so.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from pipeline.historian.status import is_digital_state, status_quality
from pipeline.historian.types import Q_GOOD

V_NUMBER, V_TEXT, V_EMPTY, V_NONFINITE = 0, 1, 2, 3
NUMBER_RE = r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$"
NANINF_RE = r"^[+-]?(nan|inf|infinity)$"
STRIP = " \t\r\"'"


def text_no_nulls(arr: Any) -> Any:
    """A text array with nulls as empty strings (a no-op without nulls)."""
    return arr if arr.null_count == 0 else arr.fill_null("")


def is_empty(arr: Any) -> NDArray[np.bool_]:
    """Empty strings of a text array without nulls."""
    lengths: NDArray[np.int64] = np.asarray(pc.utf8_length(arr), dtype=np.int64)
    empty: NDArray[np.bool_] = lengths == 0
    return empty


def take(arr: Any, idx: NDArray[np.int64]) -> Any:
    """``arr[idx]`` for a pyarrow array and numpy indices (no ``pa.array``: it imports pandas)."""
    ind = np.ascontiguousarray(idx, dtype=np.int64)
    indices = pa.Array.from_buffers(pa.int64(), len(ind), [None, pa.py_buffer(ind)])
    return pc.take(arr, indices)


@dataclass
class Values:
    raw: NDArray[np.float64]  # (n,) number as exported; NaN unless kind == V_NUMBER
    kind: NDArray[np.int8]  # (n,) V_*
    texts: dict[int, str]  # row -> text, for kind == V_TEXT rows only


def _py_floats(texts: list[Any]) -> NDArray[np.float64]:
    out = np.full(len(texts), np.nan)
    for i, t in enumerate(texts):
        with contextlib.suppress(TypeError, ValueError, OverflowError):
            out[i] = float(t)
    return out


def _as_text(arr: Any) -> Any:
    t = arr.type
    if pa.types.is_dictionary(t):
        arr = arr.cast(t.value_type)
        t = arr.type
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return arr
    return pc.cast(arr, pa.string())


def parse_values(arr: Any, decimal: str = ".") -> Values:
    """Classify and convert one column of value cells (pyarrow array of any type)."""
    n = len(arr)
    t = arr.type
    if pa.types.is_dictionary(t):
        arr = arr.cast(t.value_type)
        t = arr.type
    if pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t) \
            or pa.types.is_decimal(t):
        raw = pc.cast(arr, pa.float64()).to_numpy(zero_copy_only=False).astype(np.float64)
        kind = np.where(np.isfinite(raw), V_NUMBER, V_NONFINITE).astype(np.int8)
        kind[np.asarray(arr.is_null(), dtype=bool)] = V_EMPTY
        raw = np.where(kind == V_NUMBER, raw, np.nan)
        return Values(raw, kind, {})
    s = text_no_nulls(_as_text(arr))
    if decimal == ".":
        try:  # fast path: every cell a plain number
            raw = np.asarray(pc.cast(s, pa.float64()), dtype=np.float64)
            fin = np.isfinite(raw)
            return Values(np.where(fin, raw, np.nan),
                          np.where(fin, V_NUMBER, V_NONFINITE).astype(np.int8), {})
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            pass
    s = pc.utf8_trim(s, characters=STRIP)
    if decimal == ",":
        s = pc.replace_substring(s, pattern=",", replacement=".")
    num = np.asarray(pc.match_substring_regex(s, pattern=NUMBER_RE), dtype=bool)
    naninf = np.asarray(pc.match_substring_regex(s, pattern=NANINF_RE, ignore_case=True),
                        dtype=bool)
    empty = is_empty(s)
    raw = np.full(n, np.nan)
    idx = np.flatnonzero(num | naninf)
    if len(idx):
        sub = take(s, idx)
        try:
            vals = np.asarray(pc.cast(sub, pa.float64()), dtype=np.float64)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            vals = _py_floats(sub.to_pylist())
        raw[idx] = vals
    fin = np.isfinite(raw)
    kind = np.full(n, V_TEXT, dtype=np.int8)
    kind[empty] = V_EMPTY
    kind[(num | naninf) & ~fin] = V_NONFINITE
    kind[fin] = V_NUMBER
    raw[~fin] = np.nan
    text_rows = np.flatnonzero(kind == V_TEXT)
    texts: dict[int, str] = {}
    if len(text_rows):
        for i, txt in zip(text_rows.tolist(), take(s, text_rows).to_pylist(),
                          strict=True):
            texts[i] = str(txt)
    return Values(raw, kind, texts)


@dataclass
class Statuses:
    quality: NDArray[np.int8]  # (n,) Q_* from the status text
    text: list[str]  # distinct status texts as exported
    index: NDArray[np.int32]  # (n,) index into text
    known: NDArray[np.bool_]  # (n,) False where the text matched no known status


def parse_statuses(arr: Any | None, n: int) -> Statuses:
    """Map a status/quality column (or None: all good) to quality codes."""
    if arr is None:
        return Statuses(np.full(n, Q_GOOD, dtype=np.int8), [""], np.zeros(n, dtype=np.int32),
                        np.ones(n, dtype=bool))
    s = pc.utf8_trim(text_no_nulls(_as_text(arr)), characters=STRIP)
    enc = pc.dictionary_encode(s)
    texts = [str(x) for x in enc.dictionary.to_pylist()]
    index = np.asarray(enc.indices, dtype=np.int32)
    codes = np.empty(len(texts), dtype=np.int8)
    known = np.empty(len(texts), dtype=bool)
    for i, txt in enumerate(texts):
        q, k = status_quality(txt)
        codes[i] = q
        known[i] = k
    if not texts:
        return Statuses(np.full(n, Q_GOOD, dtype=np.int8), [""], np.zeros(n, dtype=np.int32),
                        np.ones(n, dtype=bool))
    return Statuses(codes[index], texts, index, known[index])


def known_state(text: str) -> bool:
    """True for a PI system digital state (others are still read as bad, but counted)."""
    return is_digital_state(text)
