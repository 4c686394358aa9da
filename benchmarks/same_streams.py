"""Do two checkouts record the same streams? The demo's replays, message for message.

    .venv/bin/python benchmarks/same_streams.py --repo OTHER_CHECKOUT [--case NAME ...]

Runs the demo's three replays (``make demo``: the shadow-mode replay of the bundled
recording, and the 2 h closed-loop twin with the baseline and with the proposed
controller), as ``python -m hrsg.cli -q replay ...`` from this checkout and from each
``--repo``, interleaved case by case, and compares the recordings' ordered digests per
publisher stream (:func:`services.storage.mcap_store.stream_digests`: every topic in
recorded order, the event topic per source; health excluded, it holds wall time). Prints
one line per case and stream that differs, the whole command's wall time of each run as a
ratio to this checkout's, and exits 1 when anything differs. A checkout's own
``.venv/bin/python`` runs its commands when it has one.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import runs  # noqa: E402
from services.storage.mcap_store import stream_digests  # noqa: E402

DEMO = ROOT / "recordings" / "demo" / "demo-leak-ramp6.csv"
CASES: dict[str, list[str]] = {
    "shadow": [],
    "twin-baseline": ["--mode", "twin", "--controller", "baseline"],
    "twin-proposed": ["--mode", "twin", "--controller", "proposed"],
}


DECLARED: dict[str, tuple[str, ...]] = {
    "shadow": runs.FULL, "twin-baseline": runs.TWIN, "twin-proposed": runs.TWIN}


def declared_runs(file: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {case: argv(ROOT, case, file, Path("x.mcap")) for case in CASES}


def python_of(repo: Path) -> str:
    own = repo / ".venv" / "bin" / "python"
    return str(own) if own.exists() else sys.executable


def argv(repo: Path, case: str, file: Path, out: Path) -> list[str]:
    """The case's command from ``repo`` (``--services`` when its replay takes it; an older
    checkout runs every service it has)."""
    return runs.replay_argv(file, DECLARED[case], *CASES[case], "--afap", "--record", str(out),
                            python=python_of(repo), repo=repo)


def record(repo: Path, case: str, file: Path, out: Path) -> float:
    """Run one case from ``repo``; its wall time [s]."""
    cmd = argv(repo, case, file, out)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{repo}: {' '.join(cmd[2:])} failed ({p.returncode}): "
                         f"{p.stderr.strip()[-2000:]}")
    return wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repo", type=Path, action="append", required=True,
                    help="another checkout to compare with (repeatable)")
    ap.add_argument("--case", action="append", choices=sorted(CASES),
                    help="cases to run (default: all three)")
    ap.add_argument("--file", type=Path, default=DEMO)
    a = ap.parse_args()
    repos = [ROOT, *(r.resolve() for r in a.repo)]
    cases = a.case or list(CASES)
    differ = 0
    with tempfile.TemporaryDirectory(prefix="hrsg-same-") as tmp:
        for case in cases:
            digests: list[dict[str, str]] = []
            walls: list[float] = []
            for j, repo in enumerate(repos):
                out = Path(tmp) / f"{case}-{j}.mcap"
                walls.append(record(repo, case, a.file.resolve(), out))
                digests.append(stream_digests(out))
            ref = digests[0]
            for repo, d, w in zip(repos[1:], digests[1:], walls[1:], strict=True):
                bad = sorted(k for k in set(ref) | set(d) if ref.get(k) != d.get(k))
                differ += len(bad)
                state = "same" if not bad else f"{len(bad)} streams differ"
                print(f"{case:14s} {len(ref):3d} streams: {state} as {repo.name} "
                      f"(wall {walls[0]:.2f} s here, {w:.2f} s there: ratio "
                      f"{walls[0] / w:.2f})")
                for k in bad:
                    print(f"    {k}: {ref.get(k, '-')[:16]} here, {d.get(k, '-')[:16]} there")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
