"""Regenerate ``schemas/*.json`` from :mod:`pipeline.messages`: ``python -m schemas.generate``."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import msgspec

from pipeline.messages import MESSAGE_TYPES

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def schema_for(type_: type[Any]) -> dict[str, Any]:
    """A flat (no ``$ref``) JSON Schema for one message type, as Foxglove reads it."""
    full = msgspec.json.schema(type_)
    root: dict[str, Any] = dict(full["$defs"][type_.__name__])
    return {"$schema": SCHEMA_DIALECT, "$id": f"hrsg/{type_.__name__}", **root}


def render(type_: type[Any]) -> str:
    return json.dumps(schema_for(type_), indent=2, sort_keys=False) + "\n"


def main() -> int:
    out = Path(__file__).parent
    for t in MESSAGE_TYPES:
        (out / f"{t.__name__}.json").write_text(render(t))
        print(f"wrote {out / (t.__name__ + '.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
