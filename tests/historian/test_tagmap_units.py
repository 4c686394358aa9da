"""Tag maps (TOML -> typed, errors naming file, line and key) and unit conversion (physics)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.historian import default_tagmap_for, load_tagmap, parse_tagmap
from pipeline.historian.units import affine_for, known_units, lookup

GOOD = """\
[source]
format = "long"
timezone = "Asia/Tehran"
timestamp_format = "%d-%b-%Y %H:%M:%S"
period_s = 1.0
max_gap_s = 30.0

[signals.T_sh_out]
tag = "10HAH50CT001"
unit = "degC"

[signals.u_cmd]
tag = "10LAE50AA001"
unit = "%"
full_scale_kg_s = 10.0
"""


def test_design_example_parses() -> None:
    tm = parse_tagmap(GOOD, path="x.toml")
    assert tm.source.format == "long"
    assert tm.source.timezone == "Asia/Tehran"
    assert tm.source.timestamp_format == "%d-%b-%Y %H:%M:%S"
    assert tm.signals["u_cmd"].full_scale_kg_s == 10.0
    assert tm.by_tag()["10HAH50CT001"].signal == "T_sh_out"
    assert tm.text == GOOD


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (('unit = "degC"', 'untis = "degC"'), ["signals.T_sh_out.untis", "unknown key", ":10:"]),
        (('unit = "degC"', 'unit = "furlong"'), ["signals.T_sh_out.unit", "furlong"]),
        (('unit = "degC"', 'unit = "t/h"'), ["does not convert", "degC"]),
        (("[signals.T_sh_out]", "[signals.T_shout]"), ["unknown canonical signal", "T_shout"]),
        (("period_s = 1.0", "period_s = -1.0"), ["source.period_s", "> 0"]),
        (("Asia/Tehran", "Mars/Olympus"), ["source.timezone", "Mars/Olympus"]),
        (('format = "long"', 'format = "xlsx"'), ["source.format", "xlsx"]),
        (('format = "long"', 'colour = "red"'), ["source.colour", "unknown key"]),
        (("full_scale_kg_s = 10.0\n", ""), ["full_scale_kg_s", "u_cmd"]),
        (('tag = "10LAE50AA001"', 'tag = "10HAH50CT001"'), ["already mapped", "T_sh_out"]),
        (("%d-%b-%Y %H:%M:%S", "no percent"), ["timestamp_format"]),
        (("max_gap_s = 30.0", "max_gap_s = [30]"), ["max_gap_s", "number"]),
        (('tag = "10HAH50CT001"', "tag = 5"), ["signals.T_sh_out.tag"]),
    ],
)
def test_mistakes_name_file_key_and_line(edit: tuple[str, str], words: list[str]) -> None:
    text = GOOD.replace(*edit, 1)
    assert text != GOOD
    with pytest.raises(InputError) as ei:
        parse_tagmap(text, path="site.tags.toml")
    msg = str(ei.value)
    assert msg.startswith("site.tags.toml"), msg
    for w in words:
        assert w in msg, msg


def test_toml_syntax_error_gives_line() -> None:
    with pytest.raises(InputError, match=r"m\.toml:3: not valid TOML"):
        parse_tagmap("[source]\nperiod_s = 1\nbroken = = 2\n", path="m.toml")


def test_no_signals_is_an_error() -> None:
    with pytest.raises(InputError, match="maps no signals"):
        parse_tagmap("[source]\nperiod_s = 1.0\n")


def test_unknown_table() -> None:
    with pytest.raises(InputError, match="unknown table"):
        parse_tagmap(GOOD + "\n[plant]\nname = 'x'\n")


def test_fixed_offset_zone_accepted() -> None:
    tm = parse_tagmap(GOOD.replace("Asia/Tehran", "UTC+03:30"))
    assert tm.source.timezone == "UTC+03:30"


def test_default_tagmap_beside_file(tmp_path: Path) -> None:
    data = tmp_path / "export.csv"
    data.write_text("Tag,Timestamp,Value\n")
    with pytest.raises(InputError, match=r"no tag map: give --tags MAP.toml or put "
                                         r"export.csv.tags.toml beside it"):
        default_tagmap_for(data)
    (tmp_path / "export.csv.tags.toml").write_text(GOOD)
    assert default_tagmap_for(data).signals["T_sh_out"].tag == "10HAH50CT001"
    assert load_tagmap(tmp_path / "export.csv.tags.toml").path == str(
        tmp_path / "export.csv.tags.toml")


# ---------------------------------------------------------------- units against physics

# Reference conversions from their definitions (NIST SP 811): not from our table.
REFERENCE = {
    ("degF", 212.0): 100.0,  # water boils
    ("degF", 32.0): 0.0,
    ("degF", -40.0): -40.0,
    ("K", 273.15): 0.0,
    ("K", 373.15): 100.0,
    ("t/h", 3.6): 1.0,  # 3600 kg per 3600 s
    ("kg/h", 3600.0): 1.0,
    ("klb/h", 1.0): 453.59237 / 3600.0,  # 1 lb = 0.45359237 kg exactly
    ("lb/s", 1.0): 0.45359237,
    ("MPa", 1.0): 10.0,  # 1 bar = 1e5 Pa
    ("kPa", 101.325): 1.01325,
    ("psi", 14.503773773): 1.0,
    ("kW", 25_000.0): 25.0,
    ("MW", 25.0): 25.0,
    ("mbar", 1013.25): 1.01325,
}


@pytest.mark.parametrize(("unit", "x"), list(REFERENCE))
def test_units_convert_like_their_definitions(unit: str, x: float) -> None:
    u = lookup(unit)
    assert u is not None
    a, b = affine_for(u)
    assert a * x + b == pytest.approx(REFERENCE[(unit, x)], rel=1e-9, abs=1e-9)


def test_percent_uses_full_scale() -> None:
    u = lookup("%")
    assert u is not None
    a, b = affine_for(u, full_scale_kg_s=8.0)
    assert (a * 25.0 + b) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        affine_for(u)


@settings(max_examples=50, deadline=None)
@given(x=st.floats(-1e4, 1e4), scale=st.floats(0.1, 10), offset=st.floats(-100, 100))
def test_scale_and_offset_apply_after_conversion(x: float, scale: float, offset: float) -> None:
    u = lookup("degF")
    assert u is not None
    a, b = affine_for(u, scale=scale, offset=offset)
    assert a * x + b == pytest.approx((x - 32.0) * 5.0 / 9.0 * scale + offset, abs=1e-6)


def test_spellings() -> None:
    for spelling, name in (("°C", "degC"), ("deg C", "degC"), ("TPH", "t/h"), ("klb/hr", "klb/h"),
                           ("mpa", "MPa"), ("pct", "%")):
        u = lookup(spelling)
        assert u is not None and u.name == name
    assert lookup("furlong/fortnight") is None
    assert "degF" in known_units()
