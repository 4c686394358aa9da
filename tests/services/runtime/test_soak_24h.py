"""24 h, 1 s export as fast as possible: every tick once, every used row (slow: `make soak`)."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest

from hrsg.cli import main
from pipeline.historian import inspect_file, load_tagmap
from services.storage.mcap_store import iter_messages, verify
from services.transport import keys
from tests.services.export import write_export

pytestmark = [pytest.mark.slow, pytest.mark.zenoh]


class _Seq(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int
    seq: int
    line: int = 0


@pytest.mark.parametrize("layout", ["threads", "processes"])
def test_24h_every_tick_once(tmp_path: Path, layout: str) -> None:
    exp = write_export(tmp_path / "day.csv", hours=24.0, seed=11)
    out = tmp_path / "day.mcap"
    extra = ["--processes"] if layout == "processes" else []
    assert main(["-q", "replay", str(exp.csv), "--afap", "--record", str(out), *extra]) == 0
    acc = inspect_file(exp.csv, load_tagmap(exp.tags))
    dec = msgspec.json.Decoder(_Seq)
    s = [dec.decode(m.payload) for m in iter_messages(out, [keys.sample()])]
    raw = [dec.decode(m.payload) for m in iter_messages(out, [keys.raw()])]
    assert len(s) == exp.ticks == acc.ticks == 86_401
    assert [x.seq for x in s] == list(range(len(s)))
    assert np.all(np.diff([x.t_ns for x in s]) > 0)
    assert len(raw) == acc.rows_used == exp.rows
    assert sorted(r.line for r in raw) == list(range(2, exp.rows + 2))
    assert verify(out).ok
