"""``make demo``: the main job on the bundled recording, as a new user would run it.

1. ``hrsg inspect`` the bundled demo export (a leaking spray valve and a +25 MW GT ramp at
   6 MW/min, about 2 h, PI-style long CSV with its tag map);
2. ``hrsg replay --afap --record runs/demo.mcap``: the whole pipeline over Zenoh, every
   stream recorded;
3. ``hrsg verify`` the recording (CRCs and audit manifest);
4. ``hrsg analyze``: KPIs, ``runs/demo-kpis.json`` and the report ``runs/demo-report.html``;
5. the same disturbances in closed loop on the digital twin (``--mode twin``), once with the
   plant's fixed-gain cascade PI (``--controller baseline``) and once with the PINN-adapted
   PI + feedforward with leak compensation (``--controller proposed``);
6. ``hrsg compare`` of the two: ``runs/demo-compare.html``.

Each step is the ``hrsg`` command itself (:func:`hrsg.cli.main`); the demo stops at the first
step that fails, with that step's exit status.
"""

from __future__ import annotations

import sys
from pathlib import Path

from hrsg.cli import main as hrsg

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "recordings" / "demo" / "demo-leak-ramp6.csv"
RUNS = Path("runs")


def steps() -> list[tuple[str, list[str]]]:
    run = RUNS / "demo.mcap"
    return [
        ("inspect the bundled historian export", ["inspect", str(DEMO)]),
        ("replay it through the pipeline, recording every stream",
         ["replay", str(DEMO), "--afap", "--record", str(run)]),
        ("verify the recording", ["verify", str(run)]),
        ("post-event analysis",
         ["analyze", str(run), "--report", str(RUNS / "demo-report.html"),
          "--json", str(RUNS / "demo-kpis.json")]),
        ("closed loop on the twin with the plant's present controller",
         ["replay", str(DEMO), "--mode", "twin", "--controller", "baseline", "--afap",
          "--record", str(RUNS / "demo-twin-baseline.mcap")]),
        ("closed loop on the twin with the proposed controller",
         ["replay", str(DEMO), "--mode", "twin", "--controller", "proposed", "--afap",
          "--record", str(RUNS / "demo-twin-proposed.mcap")]),
        ("compare the two",
         ["compare", str(RUNS / "demo-twin-baseline.mcap"),
          str(RUNS / "demo-twin-proposed.mcap"), "--report", str(RUNS / "demo-compare.html")]),
    ]


def main() -> int:
    RUNS.mkdir(exist_ok=True)
    for i, (what, argv) in enumerate(steps(), 1):
        print(f"\n== demo step {i}: {what}\n$ hrsg {' '.join(argv)}", flush=True)
        rc = hrsg(argv)
        if rc != 0:
            print(f"demo: step {i} failed with exit status {rc}", file=sys.stderr)
            return rc
    print(f"\ndemo done. In {RUNS}/: demo.mcap (shadow-mode recording), demo-report.html "
          f"(its analysis), demo-kpis.json, demo-twin-baseline.mcap and demo-twin-proposed.mcap "
          f"(closed loop on the twin), demo-compare.html (baseline vs proposed).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
