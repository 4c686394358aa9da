"""``hrsg fleet run|report|query``: many units and months on a process pool or Ray."""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC
from pathlib import Path
from typing import Any

NAME = "fleet"
HELP = "many units and periods: fleet run (process pool or Ray), report, query (DuckDB)"
DESCRIPTION = (
    "Fan a fleet of units and months of historian data out as one task per unit-period "
    "(each runs the pipeline's cores in-process on its slice, with a warm-up, and writes "
    "its MCAP, report and one row of KPIs), on a local process pool or a Ray cluster; "
    "reruns skip what is done. The dataset DIR/fleet.parquet is queried with DuckDB "
    "(table fleet) and summarised in an HTML report. Fleet file: docs/fleet.md."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="fleet_command", metavar="SUBCOMMAND")
    sub.required = True
    r = sub.add_parser("run", help="run every unit-period of FLEET.toml not yet done",
                       description="Index the fleet's files, split each unit into periods "
                       "(with a warm-up), run the tasks not done yet on the engine, write "
                       "DIR/fleet.parquet and one summary line per unit.")
    r.add_argument("fleet", metavar="FLEET.toml")
    r.add_argument("--out", metavar="DIR", required=True, help="results folder")
    r.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: a process pool (default); ray: Ray Core tasks")
    r.add_argument("--address", metavar="ADDR",
                   help="with --engine ray: join this cluster (HOST:PORT or auto); default: "
                   "start a local one")
    r.add_argument("--jobs", metavar="N", type=int, default=None,
                   help="tasks at once (default: one per core; ray with --address: the "
                   "cluster's CPUs)")
    r.add_argument("--no-report", action="store_true",
                   help="do not write DIR/report.html at the end")
    rep = sub.add_parser("report", help="write the fleet's HTML report",
                         description="Units ranked by leak evidence, KPI distributions, "
                         "spray water and alarm minutes, every task with links to its "
                         "reports: one self-contained page.")
    rep.add_argument("dir", metavar="DIR")
    rep.add_argument("--out", metavar="report.html", help="default DIR/report.html")
    q = sub.add_parser("query", help="run SQL on the fleet dataset (DuckDB, table fleet)",
                       description="Run SQL with DIR/fleet.parquet as table fleet, e.g. "
                       "hrsg fleet query DIR \"SELECT unit, sum(leak_water_kg) FROM fleet "
                       "GROUP BY unit\"")
    q.add_argument("dir", metavar="DIR")
    q.add_argument("sql", metavar="SQL")
    q.add_argument("--format", choices=("table", "csv", "json"), default="table")


def run(args: argparse.Namespace) -> int:
    cmd = args.fleet_command
    if cmd == "run":
        return _run(args)
    if cmd == "report":
        path = write_report(args.dir, args.out)
        print(f"wrote {path}")
        return 0
    return _query(args)


def _run(args: argparse.Namespace) -> int:
    from pipeline.fleet.spec import load_fleet
    from services.fleet.driver import run_fleet
    from services.fleet.engines import make_engine

    spec = load_fleet(args.fleet)
    quiet = bool(getattr(args, "quiet", False))
    engine = make_engine(args.engine, args.jobs, spec.retries, args.address)
    try:
        res = run_fleet(spec, args.out, engine, quiet=quiet)
    finally:
        engine.close()
    for line in res.summary:
        print(line)
    rate = f", {res.run_s:.1f} s on {res.workers} worker(s)" if res.ran else ""
    print(f"fleet: {res.planned} task(s): {res.skipped} skipped (done before), {res.ran} run"
          f"{rate}; {res.failed} failed; dataset {Path(args.out) / 'fleet.parquet'}")
    if not args.no_report:
        write_report(args.out, None)
    return 1 if res.failed else 0  # 1: some task or file failed (each said why above)


def write_report(root: str, out: str | None) -> Path:
    """``hrsg fleet report DIR``: read the dataset, render the page, write it."""
    import pyarrow.parquet as pq

    from pipeline.fleet.report import render_fleet_report
    from pipeline.fleet.tasks import stamp
    from services.fleet.dataset import dataset_path

    path = dataset_path(root)
    table = pq.read_table(path)
    rows: list[dict[str, Any]] = []
    for r in table.to_pylist():
        for c in ("start", "end", "leak_first_confirmed"):
            v = r.get(c)
            r[c] = None if v is None else _ns(v)
        rows.append(r)
    labels = [c.removesuffix("_ticks") for c in table.column_names
              if c.endswith("_ticks") and c != "ticks"]
    base = path.parent
    links: dict[str, list[str]] = {}
    for r in rows:
        if r["start"] is None:
            continue
        folder = f"{r['unit']}/{stamp(int(r['start']))}"
        d = base / "tasks" / folder
        links[folder] = [n for n in ("report.html", "compare.html") if (d / n).is_file()]
    page = render_fleet_report(rows, labels, links)
    target = Path(out) if out else base / "report.html"
    target.write_text(page, encoding="utf-8")
    return target


def _ns(v: Any) -> int:
    """A pyarrow timestamp value (datetime or pandas Timestamp) -> UTC ns."""
    ns = getattr(v, "value", None)  # pandas.Timestamp
    if isinstance(ns, int):
        return ns
    from datetime import datetime

    assert isinstance(v, datetime)
    delta = v - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def _query(args: argparse.Namespace) -> int:
    from services.fleet.dataset import format_table, query

    names, rows = query(args.dir, args.sql)
    if args.format == "json":
        print(json.dumps([dict(zip(names, r, strict=True)) for r in rows], default=str,
                         indent=1))
    elif args.format == "csv":
        import csv

        w = csv.writer(sys.stdout)
        w.writerow(names)
        w.writerows(rows)
    else:
        print(format_table(names, rows))
    return 0
