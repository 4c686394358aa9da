"""Every message type encodes to JSON that validates against its committed schema, and
round-trips exactly; the committed schema files equal what the types generate."""

from __future__ import annotations

import json
from typing import Any

import jsonschema
import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import schemas
from pipeline import messages as m
from schemas.generate import render

EXAMPLES: list[Any] = [
    m.RawPoint(t_ns=1, tag="10HAH50CT001", signal="T_sh_out", value=517.2, status="Good"),
    m.RawPoint(t_ns=2, tag="X", signal="u_cmd", value=None, status="Bad", text="I/O Timeout"),
    m.PlantSample(
        t_ns=10, seq=0, values={"T_sh_out": 517.0, "m_spray": None},
        quality={"T_sh_out": "good", "m_spray": "stale"},
    ),
    m.StateEstimate(
        t_ns=10, x1=517.0, x2=458.0, leak_kg_s=0.1,
        var={"x1": 0.1, "x2": 0.2, "leak_kg_s": 0.01}, nis=1.3,
    ),
    m.LeakStatus(
        t_ns=10, residual_kg_s=0.4, leak_kg_s=0.38, statistic=12.0, state="suspected",
        cause="leak",
    ),
    m.Gains(
        t_ns=10, kp=0.4, ki=0.01, kff=0.02, loss=None, weight_norm=3.0, weight_max_abs=0.9,
        adapting=False,
    ),
    m.ControlCommand(
        t_ns=10, u_kg_s=2.5, p=1.0, i=1.4, ff=0.1, saturated=False, mode="shadow",
        controller="proposed",
    ),
    m.Event(t_ns=10, source="replay", kind="replay.start", severity="info", text="started"),
    m.Heartbeat(service="estimator", status="running", processed=10, dropped=0),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda x: type(x).__name__)
def test_encoding_validates_and_round_trips(msg: Any) -> None:
    schema = schemas.load(type(msg).__name__)
    data = m.encode(msg)
    jsonschema.validate(json.loads(data), schema)
    assert m.decode(data, type(msg)) == msg


def test_committed_schemas_match_types() -> None:
    for t in m.MESSAGE_TYPES:
        assert schemas.load_bytes(t.__name__).decode() == render(t), (
            f"schemas/{t.__name__}.json is stale: run python -m schemas.generate"
        )
    assert sorted(t.__name__ for t in m.MESSAGE_TYPES) == schemas.names()


def test_required_fields_are_the_design_contract() -> None:
    design = {
        "RawPoint": {"t_ns", "tag", "signal", "value", "status"},
        "PlantSample": {"t_ns", "seq", "values", "quality"},
        "StateEstimate": {"t_ns", "x1", "x2", "leak_kg_s", "var", "nis"},
        "LeakStatus": {"t_ns", "residual_kg_s", "leak_kg_s", "statistic", "state", "cause"},
        "Gains": {"t_ns", "kp", "ki", "kff", "loss", "weight_norm", "weight_max_abs",
                  "adapting"},
        "ControlCommand": {"t_ns", "u_kg_s", "p", "i", "ff", "saturated", "mode",
                           "controller"},
        "Event": {"t_ns", "source", "kind", "severity", "text"},
        "Heartbeat": {"service", "status", "processed", "dropped"},
    }
    for name, fields in design.items():
        assert set(schemas.load(name)["required"]) == fields, name


def test_foreign_publisher_without_extensions_decodes() -> None:
    # Another tool publishing only the required fields (and extra ones of its own).
    raw = b'{"t_ns": 5, "seq": 1, "values": {"T_sh_out": 516}, "quality": {"T_sh_out": "good"},'
    raw += b' "vendor": "x"}'
    s = m.decode(raw, m.PlantSample)
    assert s.values["T_sh_out"] == 516.0 and s.source == "replay"


def test_bad_payload_raises_validation_error() -> None:
    with pytest.raises(msgspec.ValidationError):
        m.decode(b'{"t_ns": "noon", "seq": 0, "values": {}, "quality": {}}', m.PlantSample)


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=200, deadline=None)
@given(
    t=st.integers(min_value=0, max_value=2**63 - 1),
    seq=st.integers(min_value=0, max_value=2**40),
    vals=st.dictionaries(st.text(min_size=1, max_size=12), st.one_of(st.none(), finite),
                         max_size=12),
)
def test_sample_round_trip_property(t: int, seq: int, vals: dict[str, float | None]) -> None:
    q: dict[str, Any] = {k: ("good" if v is not None else "bad") for k, v in vals.items()}
    msg = m.PlantSample(t_ns=t, seq=seq, values=vals, quality=q)
    data = m.encode(msg)
    jsonschema.validate(json.loads(data), schemas.load("PlantSample"))
    assert m.decode(data, m.PlantSample) == msg
