"""``hrsg export RUN.mcap --topic KEY --out FILE.csv|FILE.parquet``: one topic as a table."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.errors import UsageError

if TYPE_CHECKING:  # pandas and mcap load only when the command runs
    import pandas as pd

NAME = "export"
HELP = "export one recorded topic to CSV or Parquet (nested fields flattened to columns)"
DESCRIPTION = (
    "Write every message of one topic of a recorded run as a row: log_time_ns and time_utc "
    "first, then the message fields, nested dicts flattened to columns such as "
    "values.T_sh_out and quality.T_sh_out; lists as JSON text. The format follows the "
    "extension of --out (.csv or .parquet)."
)

log = logging.getLogger(__name__)
FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN.mcap", help="recorded run")
    p.add_argument("--topic", required=True, metavar="KEY",
                   help="topic (key expression, e.g. hrsg/u1/sample) or stream name (sample)")
    p.add_argument("--out", required=True, metavar="FILE.csv|FILE.parquet", help="output file")
    p.add_argument("--unit", default=None, help="unit, when --topic is a stream name")
    p.add_argument("--salvage", action="store_true",
                   help="export what is readable of a truncated or damaged recording")


def _cell(v: Any) -> Any:
    """Lists and dicts as compact JSON text; other values unchanged."""
    if isinstance(v, list | tuple | dict):
        return json.dumps(v, separators=(",", ":"))
    return v


def tabulate(df: pd.DataFrame) -> pd.DataFrame:
    """The export table: ``log_time_ns``, ``time_utc``, then the fields; every column of one
    type (lists and mixed-type columns as text) so CSV and Parquet writers accept it."""
    import pandas as pd

    if len(df) == 0:
        return pd.DataFrame({"log_time_ns": pd.Series([], dtype="int64")})
    out = df.copy()
    for col in out.columns:
        if out[col].dtype == object:
            vals = out[col].map(_cell)
            kinds = {type(v) for v in vals if v is not None and not pd.isna(v)}
            if len(kinds) > 1 and not kinds <= {int, float}:
                vals = vals.map(lambda v: None if v is None else str(v))
            out[col] = vals
    order = ["log_time_ns"] + [c for c in out.columns if c != "log_time_ns"]
    out = out[order]
    out.insert(1, "time_utc", pd.to_datetime(out["log_time_ns"], unit="ns", utc=True))
    return out


def run(args: argparse.Namespace) -> int:
    dest = Path(args.out)
    fmt = FORMATS.get(dest.suffix.lower())
    if fmt is None:
        raise UsageError(f"--out {dest}: use a .csv or .parquet file name")
    from services.storage import runlog

    topic, df = runlog.read_topic(args.run, args.topic, unit=args.unit, salvage=args.salvage)
    table = tabulate(df)
    if fmt == "csv":
        table.to_csv(dest, index=False)
    else:
        table.to_parquet(dest, index=False)
    if not args.quiet:
        print(f"{topic}: {len(df):,} messages, {len(table.columns)} columns -> {dest}")
    return 0
