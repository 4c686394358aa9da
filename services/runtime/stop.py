"""Stop requests: first soft (finish cleanly), then forced; SIGINT and SIGTERM routed to them."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType


@contextlib.contextmanager
def stop_on_signals(on_signal: Callable[[int], None]) -> Iterator[None]:
    """Route SIGINT and SIGTERM to ``on_signal(count)`` while inside (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    count = [0]

    def handler(signum: int, frame: FrameType | None) -> None:
        count[0] += 1
        on_signal(count[0])

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class StopControl:
    """Stop requests shared by a runner and its services: first soft, then forced."""

    def __init__(self) -> None:
        self.soft = threading.Event()
        self.force = threading.Event()

    def signal(self, count: int) -> None:
        if count >= 2:
            self.force.set()
        self.soft.set()
