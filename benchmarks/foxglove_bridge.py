"""A stuck Foxglove client must not slow the pipeline: the same replay (as fast as possible,
replay -> recorder, with the Foxglove bridge) with no client, with a client that reads
everything, and with a client that stops reading after 5 messages (its socket fills, then
the SDK's per-client queue, then its oldest data is dropped). Prints the real-time factor
of each, their ratios, and what the bridge reported (lagging events) and what the stuck
client missed when it read again (gaps in the sample seq).

    .venv/bin/python benchmarks/foxglove_bridge.py [--hours 6] [--runs 2]

Needs the test client: ``make foxglove-client``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from dataclasses import replace  # noqa: E402

from benchmarks import runs  # noqa: E402
from services.runtime.config import RunConfig  # noqa: E402
from services.runtime.pipeline_run import run_replay  # noqa: E402
from services.storage.mcap_store import iter_messages  # noqa: E402
from services.transport.zenoh_bus import free_tcp_port  # noqa: E402
from tests.services.export import write_export  # noqa: E402

CLIENT = REPO / "tests" / "foxglove" / "client.mjs"

# the replay recorded, with the bridge: no models, so the bridge's cost is not hidden
DECLARED: dict[str, tuple[str, ...]] = {"bridge": (*runs.RECORD_ONLY, "foxglove")}


def bridge_config(csv: Path, out: Path, port: int) -> RunConfig:
    """The replay (as fast as possible) -> recorder + the Foxglove bridge on ``port``."""
    cfg = runs.run_config(csv, DECLARED["bridge"], out=out)
    return replace(cfg, services_cfg={"foxglove": {"listen": f"127.0.0.1:{port}",
                                                   "playback": False}})


def declared_runs(csv: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {"bridge": bridge_config(csv, Path("bridge.mcap"), 8765)}


def run(csv: Path, out: Path, client: str | None) -> dict[str, object]:
    port = free_tcp_port()
    cfg = bridge_config(csv, out, port)
    proc = None
    log = out.with_suffix(".client.jsonl")
    if client is not None:
        extra = {"reader": [], "stuck": ["--stall-after", "5", "--resume-after", "3"]}[client]
        proc = subprocess.Popen(["node", str(CLIENT), "--url", f"ws://127.0.0.1:{port}",
                                 "--out", str(log), "--retry-s", "60", "--max-s", "120",
                                 "--idle-exit", "3", *extra], cwd=CLIENT.parent)
        # the replay starts once the bridge is up; the client connects within ~0.2 s, so
        # start paused would be fairer, but afap runs are long enough for it not to matter
    t = time.perf_counter()
    s = run_replay(cfg, quiet=True)
    wall = time.perf_counter() - t
    fox = next(r for r in s.results if r["name"] == "foxglove")
    lagging = [json.loads(m.payload) for m in iter_messages(out)
               if m.topic == "hrsg/u1/event" and b"foxglove.lagging" in m.payload]
    gaps = None
    got = 0
    if proc is not None:
        proc.wait(timeout=180)
        lines = [json.loads(x) for x in log.read_text().splitlines()]
        seqs = [json.loads(e["data"])["seq"] for e in lines
                if e["ev"] == "message" and e["topic"] == "hrsg/u1/sample"]
        got = len(seqs)
        gaps = sum(b - a - 1 for a, b in itertools.pairwise(seqs) if b > a + 1)
    return {"rtf": s.realtime_factor, "stream_s": s.stream_wall_s, "wall_s": wall,
            "forwarded": fox["forwarded"], "lagging_events": len(lagging),
            "client_samples": got, "client_missed_samples": gaps, "ticks": s.ticks}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=6.0)
    ap.add_argument("--runs", type=int, default=2)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        exp = write_export(Path(d) / "u1.csv", hours=a.hours, seed=5)
        res: dict[str, list[dict[str, object]]] = {"none": [], "reader": [], "stuck": []}
        for i in range(a.runs):  # interleaved, so a busy spell hits every case alike
            for case in res:
                res[case].append(run(exp.csv, Path(d) / f"{case}{i}.mcap",
                                     None if case == "none" else case))
        med = {c: statistics.median(float(r["rtf"]) for r in rs) for c, rs in res.items()}
        print(f"{a.hours:g} h replay (afap), replay -> recorder + foxglove bridge, "
              f"{res['none'][0]['ticks']:,} ticks, {a.runs} runs each")
        for c, rs in res.items():
            each = ", ".join(f"{float(str(r['rtf'])):,.0f}" for r in rs)
            print(f"  client {c:<7} real-time factor median {med[c]:>9,.0f}x  "
                  f"(runs {each}); "
                  f"bridge forwarded {rs[0]['forwarded']:,}; lagging events "
                  f"{[r['lagging_events'] for r in rs]}; client got "
                  f"{[r['client_samples'] for r in rs]} samples, missed "
                  f"{[r['client_missed_samples'] for r in rs]}")
        print(f"  ratio stuck/none {med['stuck'] / med['none']:.2f}, "
              f"reader/none {med['reader'] / med['none']:.2f}")


if __name__ == "__main__":
    main()
