"""DCS exports with lines before the header (a ``PROCESSDATA`` block), explicit
``header_line``, and blank header cells."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.historian import open_historian

from .helpers import collect, tagmap

PREAMBLE = ["PROCESSDATA", "Plant;Unit 10;HRSG", "From;01.03.2024 00:00:00",
            "To;01.03.2024 00:05:00", "Interval;10 s"]
HEADER = "Time;10HAH50CT001;10LAE50AA001;10LAE50CF001"


def _export(path: Path, preamble: list[str], header: str = HEADER, n: int = 30) -> Path:
    rows = [f"2024-03-01 00:{10 * i // 60:02d}:{10 * i % 60:02d};{510 + i * 0.1:.1f};"
            f"{2.0 + (i % 5) * 0.1:.1f};{7.2 + (i % 5) * 0.36:.2f}" for i in range(n)]
    path.write_text("\n".join([*preamble, header, *rows]) + "\n", encoding="utf-8")
    return path


TM = {"T_sh_out": {"tag": "10HAH50CT001", "unit": "degC"},
      "u_cmd": {"tag": "10LAE50AA001", "unit": "kg/s"},
      "m_spray": {"tag": "10LAE50CF001", "unit": "t/h"}}


def _read(path: Path, **source: object) -> tuple[dict, object, tuple[str, ...], int]:
    tm = tagmap(TM, period_s=10.0, max_gap_s=30.0, **source)
    with open_historian(path, tm) as r:
        got = collect(r.iter_batches())
        header_line = r._source.header.header_line  # type: ignore[union-attr]
        return got, r.accounting, r.signals, header_line


@pytest.mark.parametrize("explicit", [False, True])
def test_processdata_preamble_is_skipped(tmp_path: Path, explicit: bool) -> None:
    p = _export(tmp_path / "dcs.csv", PREAMBLE)
    kw = {"header_line": 6} if explicit else {}
    got, acc, sig, header_line = _read(p, **kw)
    assert header_line == 6
    assert acc.rows_read == 30 and acc.rows_used == 30 and acc.balanced  # preamble: not rows
    np.testing.assert_allclose(got["values"][:, sig.index("T_sh_out")],
                               510 + 0.1 * np.arange(30), atol=1e-9)
    np.testing.assert_allclose(got["values"][:, sig.index("m_spray")],
                               (7.2 + (np.arange(30) % 5) * 0.36) / 3.6, atol=1e-9)
    assert got["raw_line"].min() == 7  # line numbers stay those of the file


def test_blank_lines_before_the_header(tmp_path: Path) -> None:
    p = _export(tmp_path / "b.csv", ["", "  "])
    _, acc, _, header_line = _read(p)
    assert header_line == 3 and acc.rows_read == 30 and acc.balanced


def test_wrong_header_line_is_a_clear_error(tmp_path: Path) -> None:
    p = _export(tmp_path / "dcs.csv", PREAMBLE)
    with pytest.raises(InputError, match="header"):
        _read(p, header_line=3)  # "From;..." is no header: no timestamp column, no tags
    with pytest.raises(InputError, match="header_line = 99"):
        _read(p, header_line=99)


def test_blank_header_cell_is_named_column_n(tmp_path: Path) -> None:
    # a wide export whose third column has no name: it becomes "column_3" (documented)
    p = _export(tmp_path / "x.csv", [], header="Time;10HAH50CT001;;10LAE50CF001")
    tm = tagmap({"T_sh_out": {"tag": "10HAH50CT001", "unit": "degC"},
                 "u_cmd": {"tag": "column_3", "unit": "kg/s"},
                 "m_spray": {"tag": "10LAE50CF001", "unit": "t/h"}}, period_s=10.0)
    with open_historian(p, tm) as r:
        got = collect(r.iter_batches())
        sig = r.signals
    assert got["values"][0, sig.index("u_cmd")] == 2.0
