"""The fleet dataset on disk: ``DIR/fleet.parquet`` (pyarrow) and DuckDB over it.

Types: text columns are strings, ``start``/``end``/``leak_first_confirmed`` timestamps
(ns, UTC), every other column float64 (null where not computable). The file is written to
a temporary name and renamed, so a reader never sees half a dataset; the same rows give
the same bytes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import InputError, UsageError
from pipeline.fleet.rows import column_kind, columns

TABLE = "fleet"  # the dataset's table name in `hrsg fleet query`


def write_dataset(path: Path, rows: Sequence[dict[str, Any]], labels: Sequence[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = columns(labels)
    arrays = []
    fields = []
    for c in cols:
        kind = column_kind(c)
        vals = [r.get(c) for r in rows]
        if kind == "str":
            typ: Any = pa.string()
        elif kind == "time":
            typ = pa.timestamp("ns", tz="UTC")
        else:
            typ = pa.float64()
            vals = [None if v is None else float(v) for v in vals]
        arrays.append(pa.array(vals, type=typ))
        fields.append(pa.field(c, typ))
    table = pa.Table.from_arrays(arrays, schema=pa.schema(fields))
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(path)


def dataset_path(root: str | Path) -> Path:
    p = Path(root)
    if p.is_file() and p.suffix == ".parquet":
        return p
    f = p / "fleet.parquet"
    if not f.is_file():
        raise InputError("no fleet dataset here (run `hrsg fleet run FLEET.toml --out DIR` "
                         "first)", file=str(f))
    return f


def query(root: str | Path, sql: str) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Run ``sql`` with the dataset as table ``fleet``: (column names, rows)."""
    import duckdb

    path = dataset_path(root)
    con = duckdb.connect(":memory:")
    try:
        lit = str(path).replace("'", "''")
        con.execute(f"CREATE VIEW {TABLE} AS SELECT * FROM read_parquet('{lit}')")
        try:
            cur = con.execute(sql)
        except duckdb.Error as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise UsageError(f"query: {first}") from None
        names = [d[0] for d in cur.description] if cur.description else []
        return names, cur.fetchall() if names else []
    finally:
        con.close()


def format_table(names: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Aligned text table of a query result."""
    def cell(v: Any) -> str:
        if v is None:
            return "null"
        if isinstance(v, float):
            return f"{v:.6g}"
        return str(v)

    body = [[cell(v) for v in r] for r in rows]
    w = [max([len(n), *(len(r[i]) for r in body)]) for i, n in enumerate(names)]
    out = ["  ".join(n.ljust(w[i]) for i, n in enumerate(names)),
           "  ".join("-" * x for x in w)]
    out += ["  ".join(c.rjust(w[i]) if _numeric(c) else c.ljust(w[i])
                      for i, c in enumerate(r)) for r in body]
    return "\n".join(out)


def _numeric(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
