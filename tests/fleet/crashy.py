"""Worker functions for the engine tests (imported by spawned pool workers)."""

from __future__ import annotations

import os
from pathlib import Path


def die_once(marker: str, value: int) -> int:
    """Kill this worker process the first time (no exception: the process is gone), then
    return ``value``."""
    p = Path(marker)
    if not p.exists():
        p.write_text("died\n")
        os._exit(3)
    return value


def always_raises(value: int) -> int:
    raise RuntimeError(f"task {value} cannot work\nsecond line")
