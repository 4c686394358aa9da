"""Does each speed trick of the shell still pay? Each measured with and without, one run.

    .venv/bin/python benchmarks/tricks.py [--reps 3]

1. the MCAP writer's fast path (``services.storage.mcap_store._FastAdd``, behind
   ``McapSink(fast=...)``): microseconds per recorded message, fast vs mcap's own
   ``Writer.add_message``, same bytes;
2. the identification beside the start-up (``services.runtime.startup.resolve_beside``):
   ``prepare_run_model`` on the bundled 2 h recording while torch is imported, in a forked
   worker vs one after the other in one process (``[services.model] worker = false``);
3. the start-up's objects frozen out of the cyclic collector
   (``services.runtime.startup.freeze_startup_objects``): one full collection after the
   twin's start-up imports, frozen vs not;
4. the command's exit without the interpreter's teardown (``hrsg.cli.exit_now``): a
   process that has imported torch and the pipeline, ``exit_now(0)`` vs a normal exit.

Prints each figure and the ratio without/with; 2-4 run in fresh interpreters.
"""

from __future__ import annotations

import argparse
import io
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
DEMO = ROOT / "recordings" / "demo" / "demo-leak-ramp6.csv"

from benchmarks import runs  # noqa: E402


def mcap_us_per_message(fast: bool, n: int = 100_000) -> float:
    from services.storage.mcap_store import McapSink

    payload = b'{"t_ns": 1714521600000000000, "seq": 1, "values": {' + b'"x": 517.25, ' * 20 \
        + b'"y": 1.0}}'
    sink = McapSink(io.BytesIO(), fast=fast)
    t0 = time.perf_counter()
    for k in range(n):
        sink.write("hrsg/u1/sample", payload, 1_714_521_600_000_000_000 + k * 1_000_000_000)
    sink.finish()
    return (time.perf_counter() - t0) / n * 1e6


DECLARED: dict[str, tuple[str, ...]] = {"start-up": runs.PIPELINE}  # a shadow run's


def declared_runs(file: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {"start-up": runs.run_config(file, DECLARED["start-up"], afap=False)}


_PREPARE = """
import sys, time
from benchmarks.tricks import declared_runs
from services.runtime.startup import StartUp
from services.stages.model import prepare_run_model, with_model_options
cfg = with_model_options(declared_runs(sys.argv[1])["start-up"],
                         worker=sys.argv[2] == "worker")
t0 = time.perf_counter()
prepare_run_model(cfg, startup=StartUp(meanwhile=lambda: __import__("pipeline.pinn.online")))
print(time.perf_counter() - t0)
"""

_GC = """
import gc, sys, time
import pipeline.pinn.online, services.stages.plant, services.stages.leakage  # the twin's
import services.stages.estimator, services.stages.controller, services.runtime.threads
from services.runtime.startup import freeze_startup_objects
gc.collect()
if sys.argv[1] == "frozen":
    freeze_startup_objects()
t0 = time.perf_counter()
gc.collect()
print((time.perf_counter() - t0) * 1e3, len(gc.get_objects()))
"""

_EXIT = """
import sys
import pipeline.pinn.online, services.stages.plant, services.stages.leakage
if sys.argv[1] == "exit_now":
    from hrsg.cli import exit_now
    exit_now(0)
"""


def _fresh(code: str, *args: str) -> tuple[float, str]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True,
                       text=True, check=True)
    return time.perf_counter() - t0, p.stdout.strip()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    r = a.reps
    rows: list[tuple[str, str, float, float, str]] = []

    fast = statistics.median(mcap_us_per_message(True) for _ in range(r))
    slow = statistics.median(mcap_us_per_message(False) for _ in range(r))
    rows.append(("MCAP fast writer", "us per message", fast, slow, "McapSink(fast=)"))

    beside, serial = [], []
    for _ in range(r):  # interleaved, so both see the same machine
        beside.append(float(_fresh(_PREPARE, str(DEMO), "worker")[1]))
        serial.append(float(_fresh(_PREPARE, str(DEMO), "here")[1]))
    rows.append(("identification beside torch", "s, model + torch import",
                 statistics.median(beside), statistics.median(serial), "resolve_beside"))

    frozen, thawed = [], []
    for _ in range(r):
        frozen.append(float(_fresh(_GC, "frozen")[1].split()[0]))
        thawed.append(float(_fresh(_GC, "thawed")[1].split()[0]))
    objects = _fresh(_GC, "thawed")[1].split()[1]
    rows.append(("start-up objects frozen", f"ms per full collection ({objects} objects)",
                 statistics.median(frozen), statistics.median(thawed),
                 "freeze_startup_objects"))

    quick, normal = [], []
    for _ in range(r):
        quick.append(_fresh(_EXIT, "exit_now")[0])
        normal.append(_fresh(_EXIT, "normal")[0])
    rows.append(("exit without teardown", "s, whole process (imports included)",
                 statistics.median(quick), statistics.median(normal), "hrsg.cli.exit_now"))

    print(f"{'trick':30s}{'with':>10s}{'without':>10s}{'ratio':>10s}  figure; function")
    for name, unit, w, wo, fn in rows:
        print(f"{name:30s}{w:10.3g}{wo:10.3g}{wo / max(w, 1e-9):10.3g}  {unit}; {fn}")
    print(f"(medians of {r}; ratio = without / with: above 1, the trick pays)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
