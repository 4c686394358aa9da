"""JSON Schemas of the bus messages, one file per type (DESIGN section 3).

These files are what is registered in MCAP (schema encoding ``jsonschema``) and what other
tools validate against. They are generated from :mod:`pipeline.messages` by
``python -m schemas.generate`` and a test keeps them equal to the types.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any

# Schema name (message type) for each stream name (last key segment, or "health").
STREAM_SCHEMAS: dict[str, str] = {
    "raw": "RawPoint",
    "sample": "PlantSample",
    "disturbance": "PlantSample",
    "estimate": "StateEstimate",
    "leak": "LeakStatus",
    "gains": "Gains",
    "command": "ControlCommand",
    "event": "Event",
    "health": "Heartbeat",
}


def names() -> list[str]:
    """All schema names (message type names) shipped in this folder."""
    files = resources.files(__name__).iterdir()
    return sorted(f.name[: -len(".json")] for f in files if f.name.endswith(".json"))


@cache
def load_bytes(name: str) -> bytes:
    """The schema file's bytes, as registered in MCAP."""
    return resources.files(__name__).joinpath(f"{name}.json").read_bytes()


def load(name: str) -> dict[str, Any]:
    """The schema as a dict."""
    result: dict[str, Any] = json.loads(load_bytes(name))
    return result
