"""Key expressions: DESIGN section 3 names, and matching checked against Zenoh itself."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

import schemas
from services.transport import keys


def test_keys_of_design_section_3() -> None:
    assert keys.raw() == "hrsg/u1/raw"
    assert keys.sample("u2") == "hrsg/u2/sample"
    assert keys.estimate() == "hrsg/u1/estimate"
    assert keys.leak() == "hrsg/u1/leak"
    assert keys.gains() == "hrsg/u1/gains"
    assert keys.command() == "hrsg/u1/command"
    assert keys.event() == "hrsg/u1/event"
    assert keys.health("u1", "replay") == "hrsg/u1/health/replay"
    assert keys.replay_control() == "hrsg/u1/replay/control"
    assert keys.disturbance() == "hrsg/u1/disturbance"


@pytest.mark.parametrize("bad", ["", "a/b", "u*", "u 1", "$x", "a?b"])
def test_unit_must_be_one_plain_chunk(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.prefix(bad)


def test_every_stream_key_has_a_shipped_schema() -> None:
    for key in (keys.raw(), keys.sample(), keys.estimate(), keys.leak(), keys.gains(),
                keys.command(), keys.event(), keys.health("u1", "x"), keys.disturbance()):
        name = keys.schema_name(key)
        assert name in schemas.names(), key
    assert keys.schema_name("hrsg/u1/replay/control") is None
    assert keys.schema_name("other/thing") is None
    assert keys.service_of_health("hrsg/u1/health/recorder") == "recorder"
    assert keys.service_of_health("hrsg/u1/sample") is None


CHUNKS = st.sampled_from(["a", "b", "ab", "*", "**", "a$*", "$*b", "u1"])
EXPRS = st.lists(CHUNKS, min_size=1, max_size=5).map("/".join)


@settings(max_examples=400, deadline=None)
@given(EXPRS, EXPRS)
def test_intersects_agrees_with_zenoh(a: str, b: str) -> None:
    ka, kb = zenoh.KeyExpr.autocanonize(a), zenoh.KeyExpr.autocanonize(b)
    assert keys.intersects(str(ka), str(kb)) == ka.intersects(kb), (str(ka), str(kb))


def test_intersects_examples() -> None:
    assert keys.intersects("hrsg/**", "hrsg/u1/health/replay")
    assert keys.intersects("hrsg/u1/health/*", "hrsg/u1/health/replay")
    assert not keys.intersects("hrsg/u1/health/*", "hrsg/u1/sample")
    assert keys.intersects("hrsg/**", "hrsg")  # ** matches zero chunks
