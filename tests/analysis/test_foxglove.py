"""The Foxglove layout refers only to topics we record and fields our schemas define."""

from __future__ import annotations

import json
import re
from typing import Any

import schemas
from pipeline.signals import SIGNALS
from tests.conftest import RECORDINGS

LAYOUT = RECORDINGS / "foxglove" / "hrsg-layout.json"
TOPIC = re.compile(r"^hrsg/u1/([a-z]+)$")
PLAIN_TOPIC = re.compile(r"^[a-zA-Z0-9_/-]+$")  # Foxglove's unquoted topic names
PLAIN_FIELD = re.compile(r"^[a-zA-Z0-9_-]+$")


def leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return leaves(node["first"]) + leaves(node["second"])


def field_exists(schema: dict[str, Any], fields: list[str]) -> bool:
    node: dict[str, Any] = schema
    for i, f in enumerate(fields):
        props = node.get("properties")
        if props is not None and f in props:
            node = props[f]
        elif "additionalProperties" in node and i > 0 and fields[i - 1] == "values":
            return f in SIGNALS and i == len(fields) - 1
        else:
            return False
    return True


def split_path(value: str) -> tuple[str, list[str]]:
    topic, _, rest = value.partition(".")
    return topic, rest.split(".") if rest else []


def test_layout_is_consistent() -> None:
    doc = json.loads(LAYOUT.read_text())
    for key in ("configById", "layout", "globalVariables", "userNodes", "playbackConfig"):
        assert key in doc
    ids = leaves(doc["layout"])
    assert sorted(ids) == sorted(doc["configById"]), "every panel placed once, none missing"
    kinds = {i.split("!")[0] for i in ids}
    assert {"Plot", "RawMessages", "StateTransitions"} <= kinds


def test_every_path_names_a_recorded_topic_and_a_schema_field() -> None:
    doc = json.loads(LAYOUT.read_text())
    seen: set[str] = set()
    for pid, cfg in doc["configById"].items():
        values = [p["value"] for p in cfg.get("paths", [])]
        if "topicPath" in cfg:
            values.append(cfg["topicPath"])
        assert values, pid
        for v in values:
            topic, fields = split_path(v)
            m = TOPIC.match(topic)
            assert m and PLAIN_TOPIC.match(topic), v
            stream = m.group(1)
            assert stream in schemas.STREAM_SCHEMAS, v
            schema = schemas.load(schemas.STREAM_SCHEMAS[stream])
            assert all(PLAIN_FIELD.match(f) for f in fields), v
            assert field_exists(schema, fields), f"{pid}: {v} is not a field of {schema['title']}"
            seen.add(v)
        for p in cfg.get("paths", []):
            assert p.get("timestampMethod") == "receiveTime"  # log_time = t_ns
    # What the brief asks for: T_sh_out vs T_sp, spray, leak statistic, gains, events.
    for want in ("hrsg/u1/sample.values.T_sh_out", "hrsg/u1/sample.values.T_sp",
                 "hrsg/u1/command.u_kg_s", "hrsg/u1/sample.values.m_spray",
                 "hrsg/u1/leak.statistic", "hrsg/u1/gains.kp", "hrsg/u1/event"):
        assert want in seen, want
