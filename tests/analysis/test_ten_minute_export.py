"""A 10-minute export (one row every 600 s, as plants archive for a month of history):
``hrsg inspect``, ``hrsg fit`` and ``hrsg analyze`` say what is true of it.

- Read at the default 1 s tick, every signal is stale almost everywhere: inspect warns, per
  needed signal, with the measured interval and the tag-map line of the fix (the period);
  fit refuses in one line naming that cause, not a signal as missing.
- Read at its own 600 s period: fit holds the dynamics it cannot see (time constants far
  shorter than 600 s) and says so; the replay runs every service; analyze integrates over
  the run's own tick: the time above high-high and the spray used equal an independent
  integration of the same samples.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import hrsg.cli
from pipeline.historian import inspect_file, load_tagmap
from pipeline.identify import FitOptions, NarxOptions, fit_ticks
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
from services.runtime.pipeline_run import run_replay

P = 600  # s
N = 144  # 24 h
HH = 523.0
TAGS = {"T_sh_out": "TT", "T_dsh_out": "TD", "T_dsh_in": "TI", "T_spray": "TW",
        "m_steam": "MS", "u_cmd": "UC", "m_spray": "MW", "T_gt": "TG", "P_gt": "PG",
        "T_sp": "SP"}


def _series() -> dict[str, np.ndarray]:
    """Plausible 10-min means: a daily load cycle and four high-high excursions."""
    k = np.arange(N)
    load = 0.5 + 0.4 * np.sin(2 * np.pi * k / N)  # 0.1..0.9
    T = 517.0 + 0.4 * np.sin(k / 3.0)
    for start in (20, 55, 90, 120):  # 525 degC for three rows, ramps of one row each side
        T[start:start + 3] = 525.0
    u = 1.0 + 2.5 * load
    return {"T_sh_out": T, "T_dsh_out": 420 + 15 * load, "T_dsh_in": 450 + 20 * load,
            "T_spray": np.full(N, 160.0), "m_steam": 50 + 20 * load, "u_cmd": u,
            "m_spray": u * 1.02, "T_gt": 560 + 40 * load, "P_gt": 60 + 80 * load,
            "T_sp": np.full(N, 517.0)}


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("ten")
    s = _series()
    csv = d / "unit.csv"
    lines = ["Timestamp," + ",".join(TAGS.values())]
    for i in range(N):
        t = np.datetime64("2025-03-01T00:00:00") + np.timedelta64(i * P, "s")
        lines.append(f"{t}Z," + ",".join(f"{s[n][i]:.3f}" for n in TAGS))
    csv.write_text("\n".join(lines) + "\n")
    sig = "".join(f'[signals.{n}]\ntag = "{t}"\nunit = '
                  f'"{"kg/s" if n.startswith(("m_", "u_")) else "MW" if n == "P_gt" else "degC"}"\n'
                  for n, t in TAGS.items())
    default = d / "default.tags.toml"  # as a new user writes it: the 1 s default tick
    default.write_text('[source]\nformat = "wide"\nmax_gap_s = 30.0\n\n' + sig)
    own = d / "own.tags.toml"  # the export's own period
    own.write_text('[source]\nformat = "wide"\nperiod_s = 600.0\nmax_gap_s = 1800.0\n\n' + sig)
    return csv, default, own


def test_inspect_at_1s_warns_with_the_period_and_the_line(export: tuple[Path, Path, Path],
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    csv, default, _ = export
    assert hrsg.cli.main(["inspect", str(csv), "--tags", str(default), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    warns = doc["warnings"]
    for name in ("T_sh_out", "m_spray", "T_gt"):
        w = [x for x in warns if x.startswith(f"{name} is stale")]
        assert len(w) == 1, (name, warns)
        assert "records every 600 s" in w[0] and "period_s = 600" in w[0]
        assert f"{default}:1" in w[0]  # the [source] table: where period_s goes
        assert doc["signals"][name]["intervals"]["median_s"] == 600.0
    assert doc["balanced"]


def test_fit_at_1s_names_the_period_not_a_missing_signal(export: tuple[Path, Path, Path],
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    csv, default, _ = export
    rc = hrsg.cli.main(["-q", "fit", str(csv), "--tags", str(default), "--out",
                        str(csv.with_suffix(".m.toml")), "--no-narx"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "records every 600 s" in err[0] and "set period_s = 600" in err[0]
    assert "neither" not in err[0] and "not in the data" not in err[0]


def test_fit_at_600s_holds_the_dynamics_it_cannot_see(export: tuple[Path, Path, Path]) -> None:
    csv, _, own = export
    tm = load_tagmap(own)
    from pipeline.historian import open_historian

    with open_historian(csv, tm) as r:
        bs = list(r.iter_batches())
        sig = r.signals
    res = fit_ticks(sig, np.concatenate([b.t_ns for b in bs]),
                    np.concatenate([b.values for b in bs]),
                    np.concatenate([b.quality for b in bs]),
                    FitOptions(narx=NarxOptions(enabled=False)))
    rep = res.report
    assert rep["period_s"] == 600.0
    for name in ("K2", "K3"):  # SH ~100 s, DSH ~7 s: far shorter than one 600 s tick
        assert rep["params"][name]["status"] == "held"
        assert "period 600 s" in rep["params"][name]["reason"]
    assert any(w.startswith("period 600 s: the SH dynamics") for w in rep["warnings"])


def test_analyze_integrates_over_the_runs_own_tick(export: tuple[Path, Path, Path],
                                                   tmp_path: Path) -> None:
    csv, _, own = export
    out = tmp_path / "run.mcap"
    cfg = RunConfig(replay=ReplayOptions(file=str(csv), tags=str(own), afap=True),
                    record=RecordOptions(out=str(out)))
    summary = run_replay(cfg, quiet=True)
    assert summary.ticks == N
    kp = tmp_path / "k.json"
    assert hrsg.cli.main(["analyze", str(out), "--json", str(kp)]) == 0
    k = json.loads(kp.read_text())
    k = k.get("kpis", k)
    s = _series()
    t = np.arange(N) * float(P)
    # independent: the samples joined by straight lines, integrated on a 1 s grid
    fine = np.arange(0.0, t[-1] + 1.0, 1.0)
    above = float(np.sum(np.interp(fine, t, s["T_sh_out"]) > HH))
    assert k["hh_excursions"] == 4
    assert k["time_above_hh_s"] == pytest.approx(above, abs=8.0)  # 4 x 1,500 s
    assert k["dcs_spray_kg"] == pytest.approx(np.trapezoid(s["u_cmd"], t), rel=1e-3)
    assert k["measured_spray_kg"] == pytest.approx(np.trapezoid(s["m_spray"], t), rel=1e-3)
    assert k["context"]["max_gap_s"] == 1800.0


def test_inspect_file_counts_no_row_as_used_that_reaches_no_tick(
        export: tuple[Path, Path, Path]) -> None:
    csv, default, _ = export  # rows on whole seconds: at 1 s every row is an exact tick
    acc = inspect_file(csv, load_tagmap(default))
    assert acc.rows_used == N and acc.balanced
    assert not acc.rows_rejected
