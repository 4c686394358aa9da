"""MCAP truncated or corrupted at many offsets: the readers (services.storage.mcap_store,
services.storage.runlog, `hrsg verify`, `hrsg analyze`) never crash: a clear InputError (exit 2,
one line, no traceback), and salvage reads what is readable before the damage."""

from __future__ import annotations

import contextlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
from services.runtime.pipeline_run import run_replay
from services.storage.mcap_store import iter_messages, manifest_path, verify
from services.storage.runlog import read_run
from tests.reliability.helpers import REPO
from tests.services.export import write_export

pytestmark = pytest.mark.zenoh


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rec")
    # 6 min of every stream in small chunks (about 200): damage lands in chunks, their
    # indexes, the summary and the footer alike, and each of the 120 damaged copies is
    # read five ways quickly.
    ex = write_export(d / "unit1.csv", hours=0.1, seed=51)
    out = d / "run.mcap"
    cfg = RunConfig(replay=ReplayOptions(file=str(ex.csv), afap=True, progress=False),
                    record=RecordOptions(out=str(out), chunk_size_bytes=4 << 10))
    run_replay(cfg, quiet=True)
    assert verify(out).ok
    return out


def _damaged(src: bytes, tmp: Path, offset: int, kind: str) -> Path:
    p = tmp / f"{kind}-{offset}.mcap"
    if kind == "truncated":
        p.write_bytes(src[:offset])
    else:
        b = bytearray(src)
        for j in range(offset, min(offset + 8, len(b))):
            b[j] ^= 0xA5
        p.write_bytes(bytes(b))
    return p


def test_readers_never_crash_and_salvage_what_is_readable(recording: Path,
                                                          tmp_path: Path) -> None:
    src = recording.read_bytes()
    whole = sum(1 for _ in iter_messages(recording))
    offsets = np.unique(np.linspace(0, len(src) - 1, 60).astype(int)).tolist()
    salvaged_by_cut: list[int] = []
    for kind in ("truncated", "flipped"):
        for off in offsets:
            p = _damaged(src, tmp_path, off, kind)
            try:
                n = sum(1 for _ in iter_messages(p))
                assert n <= whole
            except InputError as exc:
                assert str(exc)  # a message that says what is wrong
            part = sum(1 for _ in iter_messages(p, partial_ok=True))
            assert part <= whole
            # a report, never an exception; with the run's manifest beside it every damage
            # shows (CRCs and structure, else the SHA-256 of the summary section's bytes)
            manifest_path(p).write_bytes(manifest_path(recording).read_bytes())
            rep = verify(p)
            assert not rep.ok and rep.problems, (kind, off)
            with contextlib.suppress(InputError):
                read_run(p)
            try:
                run = read_run(p, salvage=True)
            except InputError as exc:  # too short to be an MCAP at all
                assert off < 64 or "MCAP" in str(exc) or "empty" in str(exc), exc
                p.unlink()
                manifest_path(p).unlink()
                continue
            n_sal = sum(len(t) for t in run.tables.values())
            if kind == "truncated":
                salvaged_by_cut.append(n_sal)
            p.unlink()
            manifest_path(p).unlink()
    # a longer prefix never salvages less
    assert salvaged_by_cut == sorted(salvaged_by_cut)
    assert salvaged_by_cut[-1] > 0


@pytest.mark.parametrize("frac", [0.2, 0.55, 0.9])
def test_cli_gives_one_line_and_exit_2(recording: Path, tmp_path: Path, frac: float) -> None:
    src = recording.read_bytes()
    p = _damaged(src, tmp_path, int(len(src) * frac), "truncated")
    for cmd in (["verify", str(p)], ["analyze", str(p)]):
        r = subprocess.run([sys.executable, "-m", "hrsg.cli", *cmd], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (cmd, r.stderr)
        assert "Traceback" not in r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert lines and lines[-1].startswith(f"hrsg {cmd[0]}: error:"), r.stderr
