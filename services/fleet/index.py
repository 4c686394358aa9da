"""The file index of a fleet run: each historian file's digest and tick range.

Before it can split a unit into periods the driver must know which file covers which time:
each file is read once through the replay's tick source (first and last tick, tick count)
and hashed (SHA-256, part of every task key). The index is cached in
``DIR/index.json`` by path, size and modification time, so a rerun reads only the files
that are new or changed. Indexing runs on the engine like the tasks (one call per file).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

from pipeline.errors import HrsgError
from pipeline.fleet.tasks import FileInfo

INDEX = "index.json"


def sha256_of(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def index_file(path: str, tags: str | None, unit: str) -> FileInfo:
    """Read ``path`` once: its tick range and digest; a one-line error when unreadable."""
    from services.storage.sources import open_source

    st = os.stat(path)
    digest = sha256_of(path)
    first = last = None
    ticks = 0
    try:
        opened = open_source(path, tags, unit)
        src = opened.open()
        try:
            for b in src.iter_batches(max_ticks=65536):
                if len(b.t_ns):
                    if first is None:
                        first = int(b.t_ns[0])
                    last = int(b.t_ns[-1])
                    ticks += len(b.t_ns)
        finally:
            close = getattr(src, "close", None)
            if close is not None:
                close()
            opened.close()
    except HrsgError as exc:
        return FileInfo(path, digest, st.st_size, st.st_mtime_ns, None, None, 0, str(exc))
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        return FileInfo(path, digest, st.st_size, st.st_mtime_ns, None, None, 0,
                        f"{exc.filename}: {exc.strerror or exc}")
    err = None if ticks else f"{path}: no tick in the file"
    return FileInfo(path, digest, st.st_size, st.st_mtime_ns, first, last, ticks, err)


def load_index(root: Path) -> dict[str, FileInfo]:
    """The cached index (path -> FileInfo); empty when absent or unreadable."""
    p = root / INDEX
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        return {k: FileInfo(**v) for k, v in data.get("files", {}).items()}
    except (OSError, ValueError, TypeError):
        return {}


def save_index(root: Path, files: dict[str, FileInfo]) -> None:
    p = root / INDEX
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps({"format": "hrsg-fleet-index/1",
                               "files": {k: asdict(v) for k, v in sorted(files.items())}},
                              indent=1, sort_keys=True) + "\n", encoding="utf-8")
    tmp.replace(p)


def still_valid(info: FileInfo, tags_key: Any = None) -> bool:
    """The cached entry describes the file as it is now (size and mtime unchanged)."""
    try:
        st = os.stat(info.path)
    except OSError:
        return False
    return st.st_size == info.size and st.st_mtime_ns == info.mtime_ns
