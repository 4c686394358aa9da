"""Historian reader benchmark: rows/s to read and resample a long export, and peak memory.

Generates PI-style long exports itself (12 tags, 1 s base rate, exception reporting with a
deadband, local timestamps, rows grouped tag by tag as PI exports them, or time-ordered), for
24 h and for 2x and 4x that, then reads each in a fresh process through
``open_historian(...).iter_batches()`` (every tick resampled, every row accounted) and
prints rows/s and the process's peak resident memory. Memory independent of file length
shows as the same peak for 1x, 2x and 4x. Goal: >= 500,000 rows/s. Prints figures, asserts
nothing about time.

    .venv/bin/python benchmarks/historian.py                 # 24 h, 48 h, 96 h, grouped
    .venv/bin/python benchmarks/historian.py --hours 6 --multipliers 1 --order time
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
N_TAGS = 12
TAGMAP = """\
[source]
format = "long"
timezone = "Europe/Berlin"
period_s = 1.0
max_gap_s = 60.0
"""
SIGNALS = ["T_sh_out", "T_dsh_out", "T_dsh_in", "T_spray", "m_steam", "u_cmd", "m_spray",
           "T_gt", "P_gt", "T_sp", "m_fuel", "p_steam"]


def generate(path: Path, hours: float, order: str, seed: int = 1) -> int:
    """Write a long export; return its number of data rows."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pcsv

    rng = np.random.default_rng(seed)
    n = int(hours * 3600)
    t0 = np.datetime64("2024-03-04T00:00:00", "s")  # local wall time, winter: no DST change
    tags, secs, vals = [], [], []
    for k in range(N_TAGS):
        walk = 500.0 + np.cumsum(rng.normal(0.0, 0.05, n)) + rng.normal(0.0, 0.02, n)
        deadband = 0.02
        # exception reporting: keep a value when it moved more than the deadband since the
        # last kept one (vectorised approximation: quantise to the deadband, keep changes),
        # and at least once a minute (the historian's maximum time between values)
        q = np.round(walk / deadband)
        keep = np.concatenate([[True], q[1:] != q[:-1]]) | (np.arange(n) % 60 == 0)
        idx = np.flatnonzero(keep)
        tags.append(np.full(len(idx), k, dtype=np.int16))
        secs.append(idx)
        vals.append(np.round(walk[idx], 3))
    tag = np.concatenate(tags)
    sec = np.concatenate(secs)
    val = np.concatenate(vals)
    if order == "time":
        o = np.lexsort((tag, sec))
        tag, sec, val = tag[o], sec[o], val[o]
    names = np.array([f"10HAH{k:02d}CT001" for k in range(N_TAGS)])
    ts = pa.array((t0 + sec).astype("datetime64[s]"))
    table = pa.table({
        "Tag": pa.array(names[tag]),
        "Timestamp": pc.strftime(ts, format="%Y-%m-%d %H:%M:%S"),
        "Value": pa.array(val),
        "Status": pa.array(np.where(rng.random(len(val)) < 0.001, "Questionable", "Good")),
    })
    pcsv.write_csv(table, path, write_options=pcsv.WriteOptions(quoting_style="none"))
    tm = TAGMAP + "".join(f'[signals.{s}]\ntag = "{names[k]}"\nunit = "degC"\n'
                          for k, s in enumerate(SIGNALS[:N_TAGS]))
    # units are all degC/kg/s-like numbers here; what matters is the row volume
    tm = tm.replace('[signals.m_steam]\ntag = "10HAH04CT001"\nunit = "degC"',
                    '[signals.m_steam]\ntag = "10HAH04CT001"\nunit = "t/h"')
    for s, unit in (("u_cmd", "kg/s"), ("m_spray", "kg/s"), ("P_gt", "MW"), ("m_fuel", "kg/s"),
                    ("p_steam", "bar")):
        k = SIGNALS.index(s)
        tm = tm.replace(f'[signals.{s}]\ntag = "{names[k]}"\nunit = "degC"',
                        f'[signals.{s}]\ntag = "{names[k]}"\nunit = "{unit}"')
    Path(str(path) + ".tags.toml").write_text(tm)
    return len(val)


def _vm_hwm() -> int:
    """Peak RSS of this process image in bytes (``VmHWM``). Not ``ru_maxrss``: Linux carries
    the parent's high-water mark into a forked-and-exec'd child, which would make the child
    look as big as the parent that generated the file."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def child(path: str) -> None:
    """Read one file and print the figures as JSON (runs in a fresh process)."""
    import pandas  # noqa: F401 - pyarrow imports it on its first numpy conversion (~0.5 s,
    import psutil  # once per process): a start-up cost, kept out of the throughput figure

    from pipeline.historian import load_tagmap, open_historian

    tm = load_tagmap(path + ".tags.toml")
    rss0 = psutil.Process().memory_info().rss
    t0 = time.perf_counter()
    ticks = 0
    with open_historian(path, tm) as r:
        t_scan = None
        for b in r.iter_batches(max_ticks=4096):
            if t_scan is None:
                t_scan = time.perf_counter() - t0
            ticks += len(b)
        acc = r.accounting
    dt = time.perf_counter() - t0
    peak = _vm_hwm()
    print(json.dumps({"rows": acc.rows_read, "used": acc.rows_used, "balanced": acc.balanced,
                      "ticks": ticks, "seconds": dt, "scan_seconds": t_scan,
                      "rss_after_imports": rss0, "peak_rss": peak}))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--multipliers", default="1,2,4")
    ap.add_argument("--order", choices=("grouped", "time"), default="grouped",
                    help="rows grouped tag by tag (PI style) or time-ordered")
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child)
        return 0
    print(f"historian reader: long CSV, {N_TAGS} tags, 1 s base rate with exception reporting, "
          f"rows {args.order}; read + resample at 1 s (python {sys.version.split()[0]})")
    print(f"{'hours':>6} {'rows':>10} {'MB':>7} {'s':>7} {'rows/s':>10} {'scan s':>7} "
          f"{'peak RSS MB':>12} {'above imports MB':>17}")
    figures: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory(prefix="hrsg-bench-") as d:
        for m in (float(x) for x in args.multipliers.split(",")):
            hours = args.hours * m
            path = Path(d) / f"long_{hours:g}h.csv"
            n = generate(path, hours, args.order)
            size = path.stat().st_size / 1e6
            out = subprocess.run([sys.executable, __file__, "--child", str(path)],
                                 capture_output=True, text=True, cwd=REPO, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            assert r["rows"] == n and r["balanced"], r  # correctness, not timing
            print(f"{hours:>6g} {n:>10,} {size:>7.1f} {r['seconds']:>7.2f} "
                  f"{n / r['seconds']:>10,.0f} {r['scan_seconds']:>7.2f} "
                  f"{r['peak_rss'] / 2**20:>12.1f} "
                  f"{(r['peak_rss'] - r['rss_after_imports']) / 2**20:>17.1f}")
            figures.append({"hours": hours, "rows": n, "rows_per_s": n / r["seconds"],
                            "peak_mb": r["peak_rss"] / 2**20})
            path.unlink()
    if args.json:
        args.json.write_text(json.dumps({"runs": figures}))
    print("goal: >= 500,000 rows/s; peak memory flat across lengths")
    return 0


if __name__ == "__main__":
    sys.exit(main())
