"""Bad input through `hrsg inspect`: fatal problems exit 2 with one line naming file, line or
tag, never a traceback; survivable ones are counted and the rest of the file is used."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import hrsg.cli
import hrsg.commands.inspect
from pipeline.errors import InputError
from pipeline.historian import default_tagmap_for, open_historian, tagmap_for

from .helpers import tagmap

TAGS = """\
[source]
period_s = 1.0
[signals.T_sh_out]
tag = "TT"
unit = "degC"
[signals.u_cmd]
tag = "UU"
unit = "kg/s"
"""
# The real `hrsg` entry point (parser, error handling, exit status); it imports only the
# chosen command's module.
ONLY_INSPECT = "import hrsg.cli; raise SystemExit(hrsg.cli.main())"


def main(argv: list[str]) -> int:
    return hrsg.cli.main(argv)


LONG_OK = ("Tag,Timestamp,Value,Status\n"
           "TT,2024-03-01 00:00:00,500,Good\nUU,2024-03-01 00:00:00,1,Good\n"
           "TT,2024-03-01 00:00:01,501,Good\nUU,2024-03-01 00:00:01,2,Good\n")


def inspect(tmp_path: Path, content: bytes | str, capsys: pytest.CaptureFixture[str],
            tags: str = TAGS, extra: tuple[str, ...] = ()) -> tuple[int, str, str]:
    data = tmp_path / "export.csv"
    data.write_bytes(content.encode() if isinstance(content, str) else content)
    (tmp_path / "export.csv.tags.toml").write_text(tags)
    rc = main(["inspect", str(data), *extra])
    out, err = capsys.readouterr()
    return rc, out, err


def fatal(rc: int, err: str, *words: str) -> None:
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("hrsg inspect: error: ")
    for w in words:
        assert w in lines[0], lines[0]


@pytest.mark.parametrize(("content", "words"), [
    (b"", ["export.csv", "empty file"]),
    (bytes(range(256)) * 64, ["export.csv", "binary data"]),
    (b"\x89MCAP0\r\n" + b"\x00" * 100, ["MCAP", "hrsg replay"]),
    (b"PK\x03\x04" + b"\x00" * 100, ["zip"]),
    (b"Tag,Timestamp,Value,Status\n", ["export.csv:1", "no data rows"]),
    (b"\n\n   \n", ["no header line"]),
    (b"Name;When;Reading\nTT;2024-03-01 00:00:00;500\n",
     ["cannot tell the layout", "'Name'", "'When'", "'Reading'"]),
    (b"Sensor,Time,Value\nTT,2024-03-01 00:00:00,500\n",
     ["cannot tell the layout", "'Sensor'"]),
    (b"Timestamp,TT\n2024-03-01 00:00:00,500\n", ["signal u_cmd", "tag 'UU'", "tag UU"]),
    (LONG_OK.replace("UU", "VV").encode(), ["signal u_cmd", "'UU'", "not in the data"]),
    (b"Tag Timestamp Value\nTT 2024-03-01T00:00:00 500\n", ["cannot find the delimiter"]),
    (b"Tag,Timestamp,Value\nTT,01/03/2024 00:00,500\n",
     ["export.csv:2", "no timestamp could be read", "timestamp_format"]),
])
def test_fatal(tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes,
               words: list[str]) -> None:
    rc, _, err = inspect(tmp_path, content, capsys)
    fatal(rc, err, *words)


def test_wrong_delimiter_in_tagmap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = inspect(tmp_path, LONG_OK.replace(",", ";"), capsys,
                         tags=TAGS.replace("[source]", '[source]\ndelimiter = ","'))
    fatal(rc, err, "export.csv:1", "one column", "looks ';'-delimited")


def test_wide_tag_missing_suggests_column(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = inspect(tmp_path, "Timestamp,TT.PV,UU.PV\n2024-03-01 00:00:00,1,2\n", capsys,
                         tags=TAGS.replace('tag = "UU"', 'tag = "UU.PVX"').replace(
                             'tag = "TT"', 'tag = "TT.PV"'))
    fatal(rc, err, "signal u_cmd", "'UU.PVX'", "did you mean 'UU.PV'")


def test_bad_tagmap_is_fatal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = inspect(tmp_path, LONG_OK, capsys, tags=TAGS.replace("kg/s", "gallons"))
    fatal(rc, err, "export.csv.tags.toml:8", "signals.u_cmd.unit", "gallons")


def test_required_signal_missing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = inspect(tmp_path, LONG_OK, capsys, extra=("--require", "T_sh_out,T_sp"))
    fatal(rc, err, "required signal T_sp", "not in the tag map")
    rc, _, err = inspect(tmp_path, LONG_OK, capsys, extra=("--require", "all"))
    fatal(rc, err, "required signal")
    rc, _, err = inspect(tmp_path, LONG_OK, capsys, extra=("--require", "T_shout"))
    fatal(rc, err, "unknown signal 'T_shout'")


def test_required_signal_absent_from_data_api(tmp_path: Path) -> None:
    p = tmp_path / "x.csv"
    p.write_text(LONG_OK.replace("UU", "VV"))
    tm = tagmap({"T_sh_out": {"tag": "TT", "unit": "degC"},
                 "u_cmd": {"tag": "UU", "unit": "kg/s", "optional": True}})
    with open_historian(p, tm) as r:  # optional: dropped with a warning
        assert r.signals == ("T_sh_out",)
        assert "optional signal u_cmd" in r.accounting.warnings[0]
    with pytest.raises(InputError, match=r"required signal u_cmd: its tag 'UU' is not in the data"):
        open_historian(p, tm, required=("u_cmd",)).scan()


def test_truncated_last_line_rest_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = inspect(tmp_path, LONG_OK + "TT,2024-03-01 00:00:02", capsys,
                           extra=("--json",))
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["rows_read"] == 5 and doc["rows_used"] == 4
    assert doc["rows_rejected"] == {"truncated_last_line": 1}
    assert doc["examples"]["truncated_last_line"] == [6]


def test_unknown_extra_columns_ignored(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    content = LONG_OK.replace("Status\n", "Status,Description\n").replace("Good\n", "Good,x\n")
    rc, out, _ = inspect(tmp_path, content, capsys, extra=("--json",))
    assert rc == 0
    doc = json.loads(out)
    assert doc["columns_ignored"] == ["Description"] and doc["rows_used"] == 4


def test_missing_file_and_tagmap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A missing FILE is named as such, whatever the tag map: without --tags, with a tag map
    # that exists, with one that does not.
    nope = tmp_path / "nope.csv"
    (tmp_path / "good.toml").write_text(TAGS)
    for tags in ((), ("--tags", str(tmp_path / "good.toml")),
                 ("--tags", str(tmp_path / "nope.toml"))):
        rc = main(["inspect", str(nope), *tags])
        fatal(rc, capsys.readouterr().err, f"{nope}: no such file")
    rc = main(["inspect", str(tmp_path)])
    fatal(rc, capsys.readouterr().err, f"{tmp_path}: is a directory")
    # The file exists, the tag map does not.
    data = tmp_path / "a.csv"
    data.write_text(LONG_OK)
    rc = main(["inspect", str(data)])
    fatal(rc, capsys.readouterr().err, "no tag map", "--tags")
    rc = main(["inspect", str(data), "--tags", str(tmp_path / "nope.toml")])
    fatal(rc, capsys.readouterr().err, "nope.toml")


def test_default_tagmap_for_a_missing_file(tmp_path: Path) -> None:
    nope = tmp_path / "nope.csv"
    with pytest.raises(InputError) as exc:
        default_tagmap_for(nope)
    assert exc.value.reason == "no such file" and exc.value.file == str(nope)
    with pytest.raises(InputError) as exc:
        tagmap_for(nope, tmp_path / "nope.toml")
    assert exc.value.reason == "no such file" and exc.value.file == str(nope)
    # A tag map beside a file that is not there yet (a live export): returned, so that the
    # tail can wait for the file.
    (tmp_path / "nope.csv.tags.toml").write_text(TAGS)
    assert default_tagmap_for(nope).path == str(tmp_path / "nope.csv.tags.toml")
    with pytest.raises(InputError, match="no such file"):
        tagmap_for(nope)


def test_real_process_exit_status_and_one_line(tmp_path: Path) -> None:
    data = tmp_path / "export.csv"
    data.write_bytes(b"\x00\x01\x02garbage" * 100)
    (tmp_path / "export.csv.tags.toml").write_text(TAGS)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    out = subprocess.run([sys.executable, "-c", ONLY_INSPECT, "inspect", str(data)],
                         capture_output=True, text=True, env=env, timeout=120)
    fatal(out.returncode, out.stderr, "binary data")
    assert out.stdout == ""


def test_stray_control_bytes_are_bad_rows_not_a_binary_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    content = LONG_OK + "TT,2024-03-01 00:00:02,5\x0001,Good\nTT,2024-03-01 00:00:03,\x01,Good\n"
    rc, out, err = inspect(tmp_path, content, capsys, extra=("--json",))
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["rows_read"] == 6 and doc["balanced"]
    assert doc["notes"]["digital_state"] == 2  # unreadable values: null, quality bad
