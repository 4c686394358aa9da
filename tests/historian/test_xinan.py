"""The real Xin'an CFB boiler export with recordings/tagmaps/xinan-cfb.toml, checked against
pandas reading the same file independently and against the plant's physics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import hrsg.cli
import hrsg.commands.inspect
from pipeline.historian import Q_SUBSTITUTED, load_tagmap, open_historian

from ..conftest import REPO
from .helpers import collect

TAGMAP = REPO / "recordings" / "tagmaps" / "xinan-cfb.toml"


@pytest.fixture(scope="module")
def read(request: pytest.FixtureRequest) -> dict:
    from ..conftest import XINAN_CSV

    if not XINAN_CSV.exists():
        pytest.fail(f"real plant data missing: {XINAN_CSV} (expected ../shared/data)")
    with open_historian(XINAN_CSV, load_tagmap(TAGMAP), block_bytes=256 << 10) as r:
        got = collect(r.iter_batches(max_ticks=1000))
        got["acc"] = r.accounting
        got["signals"] = r.signals
    got["pandas"] = pd.read_csv(XINAN_CSV)
    return got


def test_every_row_accounted(read: dict) -> None:
    acc = read["acc"]
    assert acc.rows_read == 14_401 and acc.rows_used == 14_401
    assert not acc.rows_rejected and acc.balanced
    assert acc.ticks == 14_401  # 30 s means, 30 s ticks, 5 days: one tick per row
    assert acc.format == "wide"
    assert set(read["signals"]) == {"T_sh_out", "u_cmd", "m_spray", "m_steam", "p_steam", "T_gt",
                                    "T_sp"}  # T_sp: the tag map's fixed setpoint
    j = read["signals"].index("T_sp")
    assert (read["values"][:, j] == 540.0).all() and (read["quality"][:, j] == Q_SUBSTITUTED).all()


def test_times_are_china_standard_time(read: dict) -> None:
    df = read["pandas"]
    local = pd.to_datetime(df["date"]).dt.tz_localize("Asia/Shanghai").dt.tz_convert("UTC")
    want = local.dt.as_unit("ns").astype("int64").to_numpy()  # ns since the epoch, UTC
    np.testing.assert_array_equal(read["t_ns"], want)


@pytest.mark.parametrize(("signal", "column", "factor", "offset"), [
    ("T_sh_out", "TE_8332A.AV_0#", 1.0, 0.0),
    ("m_spray", "YJJWSLL.AV_0#", 1 / 3.6, 0.0),  # t/h -> kg/s
    ("m_steam", "ZZQBCHLL.AV_0#", 1 / 3.6, 0.0),
    ("p_steam", "PTCA_8322A.AV_0#", 10.0, 0.0),  # MPa -> bar
    ("u_cmd", "TV_8329ZC.AV_0#", 1.80 / 100.0, 0.0),  # % of 1.80 kg/s
    ("T_gt", "TE_8313B.AV_0#", 1.0, 0.0),
])
def test_values_equal_pandas_in_canonical_units(read: dict, signal: str, column: str,
                                                factor: float, offset: float) -> None:
    j = read["signals"].index(signal)
    want = read["pandas"][column].to_numpy() * factor + offset
    np.testing.assert_allclose(read["values"][:, j], want, rtol=1e-12)
    assert (read["quality"][:, j] == 0).all()


def test_sensible_plant_values(read: dict) -> None:
    s = read["signals"]
    v = read["values"]
    t_sh = v[:, s.index("T_sh_out")]
    assert t_sh.min() > 510 and t_sh.max() < 560  # a subcritical boiler's final steam temperature
    m_steam = v[:, s.index("m_steam")]
    assert 14 < m_steam.mean() < 19  # ~60 t/h boiler
    # drum pressure ~9.8 MPa
    assert 94 < v[:, s.index("p_steam")].mean() < 101


def test_valve_line_is_the_raw_line_in_canonical_units(read: dict) -> None:
    # Spray flow against valve position, fitted by numpy on pandas' raw columns (t/h on %)
    # and on the reader's canonical ones (kg/s on kg/s): the same line, converted by the tag
    # map's factors (1/3.6 for t/h, full_scale_kg_s / 100 per %).
    df = read["pandas"]
    raw_slope, raw_icpt = np.polyfit(df["TV_8329ZC.AV_0#"], df["YJJWSLL.AV_0#"], 1)
    fs = load_tagmap(TAGMAP).signals["u_cmd"].full_scale_kg_s
    assert fs is not None
    s = read["signals"]
    slope, icpt = np.polyfit(read["values"][:, s.index("u_cmd")],
                             read["values"][:, s.index("m_spray")], 1)
    assert slope == pytest.approx(raw_slope / 3.6 / (fs / 100.0), rel=1e-9)
    assert icpt == pytest.approx(raw_icpt / 3.6, rel=1e-9)
    # docs/historian.md: full_scale_kg_s is that raw line's flow at 100 % (rounded to 0.01).
    assert fs == pytest.approx(raw_slope * 100.0 / 3.6, abs=0.005)


def test_inspect_json_on_real_data(capsys: pytest.CaptureFixture[str]) -> None:
    from ..conftest import XINAN_CSV

    rc = hrsg.cli.main(["inspect", str(XINAN_CSV), "--tags", str(TAGMAP), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    for key in ("rows_read", "rows_used", "rows_rejected", "signals", "start", "end", "ticks"):
        assert key in doc
    assert doc["rows_read"] == doc["rows_used"] == 14_401 and doc["rows_rejected"] == {}
    assert doc["start"] == "2022-03-27T06:28:30Z" and doc["end"] == "2022-04-01T06:28:30Z"
    sig = doc["signals"]["m_spray"]
    assert sig["tag"] == "YJJWSLL.AV_0#" and sig["unit"] == "t/h"
    assert sig["by_quality"]["good"] == 14_401
    rc = hrsg.cli.main(["inspect", str(XINAN_CSV), "--tags", str(TAGMAP)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "14,401" in table and "YJJWSLL.AV_0#" in table and "balanced" in table


def test_tagmap_file_is_in_repo() -> None:
    assert Path(TAGMAP).is_file()
