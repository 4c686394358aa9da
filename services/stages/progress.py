"""Replay progress bar on stderr (rich): simulated time, real-time factor, ETA.

Refreshed by the replay's own thread at most ``refresh_hz`` times a second (no rich refresh
thread competing for the GIL). Disabled with ``-q``; nothing is drawn when disabled.
"""

from __future__ import annotations

import time

from rich.console import Console
from rich.progress import (
    BarColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from services.runtime.config import format_t_ns


class ReplayProgress:
    def __init__(self, enabled: bool, refresh_hz: float = 5.0,
                 console: Console | None = None) -> None:
        self.enabled = enabled
        self._console = console  # None: stderr
        self._period_s = 1.0 / refresh_hz
        self._next = 0.0
        self._progress: Progress | None = None
        self._task: TaskID | None = None
        self._first_ns = 0
        self._wall0 = 0.0

    def start(self, first_t_ns: int, end_t_ns: int | None) -> None:
        if not self.enabled or self._progress is not None:
            return
        self._first_ns = first_t_ns
        self._wall0 = time.monotonic()
        total = None if end_t_ns is None else max(1.0, (end_t_ns - first_t_ns) / 1e9)
        self._progress = Progress(
            TextColumn("replay"), BarColumn(), TextColumn("{task.fields[sim]}"),
            TextColumn("{task.fields[rate]}"), TextColumn("elapsed"), TimeElapsedColumn(),
            TextColumn("ETA"), TimeRemainingColumn(),
            console=self._console or Console(stderr=True), auto_refresh=False,
            transient=False,
        )
        self._progress.start()
        self._task = self._progress.add_task("replay", total=total,
                                             sim=format_t_ns(first_t_ns), rate="")

    def update(self, t_ns: int, force: bool = False) -> None:
        if self._progress is None or self._task is None:
            return
        now = time.monotonic()
        if not force and now < self._next:
            return
        self._next = now + self._period_s
        sim_s = (t_ns - self._first_ns) / 1e9
        wall = max(1e-9, now - self._wall0)
        self._progress.update(self._task, completed=sim_s, sim=format_t_ns(t_ns),
                              rate=f"{sim_s / wall:,.0f}x real time")
        self._progress.refresh()

    def close(self, t_ns: int | None = None) -> None:
        if self._progress is not None:
            if t_ns is not None:
                self.update(t_ns, force=True)
            self._progress.stop()
            self._progress = None
