"""Wall time of the whole 2 h closed-loop twin command, over several runs (goal <= 10 s).

    .venv/bin/python benchmarks/twin_wall.py [--runs 8] [--file FILE] [--repo DIR ...]

Runs ``hrsg replay FILE --mode twin --controller proposed --afap --record OUT.mcap
--services replay,estimator,leakage,gains,controller,recorder,plant`` as a
subprocess (``python -m hrsg.cli``, as ``benchmarks/control_eval.py`` does) ``--runs``
times and prints the whole command's wall time (process start to exit: imports, model
identification, torch, the stream, the recording closed) and the stream time the command
reports: min, median, max, and how many runs were within the goal. One machine, one
session: the spread is the shared machine's.

``--repo DIR`` (repeatable) runs the same command from other checkouts too (e.g. a
``git worktree`` of an older commit), interleaved run by run so that both see the same
machine, and prints each one's median against the first.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import runs  # noqa: E402

DEMO = ROOT / "recordings" / "demo" / "demo-leak-ramp6.csv"
GOAL_S = 10.0


DECLARED: dict[str, tuple[str, ...]] = {"twin": runs.TWIN}


def declared_runs(file: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {"twin": twin_argv(file, Path("twin.mcap"), ROOT)}


def python_of(repo: Path) -> str:
    """A checkout's own ``.venv/bin/python`` when it has one, else this interpreter."""
    own = repo / ".venv" / "bin" / "python"
    return str(own) if repo != ROOT and own.exists() else sys.executable


def twin_argv(file: Path, out: Path, repo: Path) -> list[str]:
    """The command, with ``--services`` when ``repo``'s replay takes it (an older checkout
    runs every service it has, which is the twin's whole set)."""
    return runs.replay_argv(file, DECLARED["twin"], "--mode", "twin", "--controller",
                            "proposed", "--afap", "--record", str(out),
                            python=python_of(repo), repo=repo)


def timed_twin(repo: Path, file: Path, out: Path
               ) -> tuple[subprocess.CompletedProcess[str], float, float | None]:
    """``hrsg replay FILE --mode twin --controller proposed --afap --record OUT`` from the
    checkout ``repo``: (the finished process, its wall time [s], the stream time [s] its
    summary line reports). ``benchmarks/control_eval.py`` times the real path with it."""
    cmd = twin_argv(file, out, repo)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    m = re.search(r"of plant time in ([\d.]+) s", p.stdout)
    return p, wall, float(m.group(1)) if m else None


def one_run(repo: Path, file: Path, out: Path) -> tuple[float, float | None]:
    p, wall, stream = timed_twin(repo, file, out)
    if p.returncode != 0:
        raise SystemExit(f"{repo}: hrsg replay failed ({p.returncode}): {p.stderr.strip()}")
    return wall, stream


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--file", type=Path, default=DEMO)
    ap.add_argument("--repo", type=Path, action="append", default=[],
                    help="another checkout to time the same way (repeatable)")
    a = ap.parse_args()
    repos = [ROOT, *(r.resolve() for r in a.repo)]
    walls: dict[Path, list[float]] = {r: [] for r in repos}
    streams: dict[Path, list[float]] = {r: [] for r in repos}
    with tempfile.TemporaryDirectory(prefix="hrsg-twin-wall-") as tmp:
        for k in range(a.runs):
            for j, repo in enumerate(repos):
                w, s = one_run(repo, a.file.resolve(), Path(tmp) / f"twin-{j}.mcap")
                walls[repo].append(w)
                if s is not None:
                    streams[repo].append(s)
                print(f"run {k + 1}/{a.runs} {repo.name}: whole {w:.2f} s, stream "
                      f"{'?' if s is None else f'{s:.2f}'} s", flush=True)
    print(f"\n$ hrsg replay {a.file.name} --mode twin --controller proposed --afap --record "
          f"twin.mcap   ({a.runs} runs each)")
    print(f"{'checkout':28s}{'whole: min':>11s}{'median':>8s}{'max':>7s}{'<= 10 s':>9s}"
          f"{'stream: median':>16s}{'median / first':>16s}")
    base = statistics.median(walls[ROOT])
    for repo in repos:
        w = walls[repo]
        med = statistics.median(w)
        within = sum(x <= GOAL_S for x in w)
        sm = f"{statistics.median(streams[repo]):.2f}" if streams[repo] else "?"
        print(f"{str(repo)[-28:]:28s}{min(w):11.2f}{med:8.2f}{max(w):7.2f}"
              f"{f'{within}/{len(w)}':>9s}{sm:>16s}{med / base:16.2f}")
    ok = sum(x <= GOAL_S for x in walls[ROOT])
    print(f"goal whole command <= {GOAL_S:g} s: {ok} of {len(walls[ROOT])} runs "
          f"({'met in every run' if ok == len(walls[ROOT]) else 'not in every run'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
