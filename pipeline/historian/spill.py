"""Spill store: one stream of records per signal in a temporary binary file, as sorted runs.

Why: a long export is often grouped tag by tag (PI exports one tag's whole period, then the
next), so rows of one instant can be hundreds of megabytes apart. The first pass appends
each chunk's records of a signal to that signal's file (numpy structured records, 40 bytes
each). A chunk's records are sorted by time before they are written; when they start no
earlier than the last record written, they extend the current *run*, else they open a new
one. A time-ordered file, or one grouped by tag, makes one run per signal; a shuffled file
makes at most one run per chunk.

The second pass reads every run forward through a small buffer (:class:`RunMerger`) and
merges them by ``(t_ns, line)``: ``take_before(b)`` returns, in order, every record with
``t < b``. Memory is the buffers plus the records of one time window, whatever the file's
length. The files are unnamed temporary files (removed by the OS even after a crash).
"""

from __future__ import annotations

import tempfile
from typing import IO

import numpy as np
from numpy.typing import NDArray

# One raw record of one signal. ``sid`` indexes the reader's (status, text) table; ``nval``
# is how many values of its input line became records (1 in a long file; wide: the line's
# usable cells, so the line can be told apart as used once any of them reaches a tick).
# ``nval`` sits in what was alignment padding: a record is still 40 bytes.
RECORD = np.dtype(
    [("t", "<i8"), ("line", "<i8"), ("value", "<f8"), ("raw", "<f8"), ("sid", "<i4"),
     ("qual", "i1"), ("nval", "u1")],
    align=True,
)
# One data line of a wide file (its timestamp), for row-level duplicate resolution.
ROW = np.dtype([("t", "<i8"), ("line", "<i8")])


class SpillStream:
    """Records of one stream, appended in file order, kept as sorted runs on disk."""

    def __init__(self, dtype: np.dtype[np.void]) -> None:
        self.dtype = dtype
        self._f: IO[bytes] = tempfile.TemporaryFile(prefix="hrsg-spill-")  # noqa: SIM115
        self.runs: list[list[int]] = []  # [start, end) record indices, each sorted by (t, line)
        self.count = 0
        self.out_of_order = 0  # records earlier than a record before them in file order
        self.t_min: int | None = None
        self.t_max: int | None = None
        self._max_t: int | None = None  # running max of t in file order
        self._last_written: int | None = None  # t of the last record of the last run

    def append(self, recs: NDArray[np.void]) -> None:
        """Append records given in file order (``line`` increasing)."""
        n = len(recs)
        if n == 0:
            return
        t = recs["t"]
        prev = self._max_t if self._max_t is not None else int(t[0])
        run_max = np.maximum.accumulate(np.concatenate([[prev], t]))[:-1]
        self.out_of_order += int(np.count_nonzero(t < run_max))
        tmax, tmin = int(t.max()), int(t.min())
        self._max_t = tmax if self._max_t is None else max(self._max_t, tmax)
        self.t_min = tmin if self.t_min is None else min(self.t_min, tmin)
        self.t_max = tmax if self.t_max is None else max(self.t_max, tmax)
        if n > 1 and bool(np.any(t[1:] < t[:-1])):
            recs = recs[np.argsort(t, kind="stable")]  # stable: file order within equal t
        first = int(recs["t"][0])
        if self._last_written is not None and first >= self._last_written:
            self.runs[-1][1] += n
        else:
            self.runs.append([self.count, self.count + n])
        self._last_written = int(recs["t"][-1])
        self._f.write(recs.tobytes())
        self.count += n

    def finish(self) -> None:
        self._f.flush()

    def read(self, start: int, count: int) -> NDArray[np.void]:
        self._f.seek(start * self.dtype.itemsize)
        data = self._f.read(count * self.dtype.itemsize)
        return np.frombuffer(data, dtype=self.dtype).copy()

    def merger(self, block_records: int = 16384) -> RunMerger:
        return RunMerger(self, block_records)

    def close(self) -> None:
        self._f.close()


class RunMerger:
    """Reads the runs of a :class:`SpillStream` forward and merges them by (t, line)."""

    def __init__(self, stream: SpillStream, block_records: int) -> None:
        self._s = stream
        self._block = max(block_records, 64)
        self._cursor = [r[0] for r in stream.runs]
        self._end = [r[1] for r in stream.runs]
        self._buf: list[NDArray[np.void]] = [np.zeros(0, dtype=stream.dtype) for _ in stream.runs]

    @property
    def exhausted(self) -> bool:
        return all(c >= e for c, e in zip(self._cursor, self._end, strict=True)) and all(
            len(b) == 0 for b in self._buf)

    def take_before(self, b: int) -> NDArray[np.void]:
        """Every not yet taken record with ``t < b``, sorted by (t, line)."""
        parts: list[NDArray[np.void]] = []
        for r in range(len(self._buf)):
            buf = self._buf[r]
            while (len(buf) == 0 or int(buf["t"][-1]) < b) and self._cursor[r] < self._end[r]:
                k = min(self._block, self._end[r] - self._cursor[r])
                more = self._s.read(self._cursor[r], k)
                self._cursor[r] += k
                buf = more if len(buf) == 0 else np.concatenate([buf, more])
            cut = int(np.searchsorted(buf["t"], b, side="left"))
            if cut:
                parts.append(buf[:cut])
            self._buf[r] = buf[cut:]
        if not parts:
            return np.zeros(0, dtype=self._s.dtype)
        if len(parts) == 1:
            return parts[0]
        out = np.concatenate(parts)
        return out[np.lexsort((out["line"], out["t"]))]
