"""Real plant data (Xin'an CFB boiler, 5 days at 30 s): the fit runs, says which parameters
the data can and cannot identify, and gives a held-out free-run error."""

from __future__ import annotations

import numpy as np
import pytest

from hrsg.commands.fit import read_ticks
from pipeline.historian import load_tagmap
from pipeline.identify import FitOptions, FitResult, fit_ticks
from tests.conftest import RECORDINGS, XINAN_CSV


@pytest.fixture(scope="module")
def xinan_fit() -> FitResult:
    if not XINAN_CSV.exists():
        pytest.fail(f"real plant data missing: {XINAN_CSV} (expected ../shared/data)")
    tagmap = load_tagmap(RECORDINGS / "tagmaps" / "xinan-cfb.toml")
    sig, t, v, q, _ = read_ticks(str(XINAN_CSV), tagmap, None, 0.0, None)
    return fit_ticks(sig, t, v, q, FitOptions(), source=str(XINAN_CSV))


def test_fit_runs_with_a_held_out_free_run_error(xinan_fit: FitResult) -> None:
    rep = xinan_fit.report
    assert rep["period_s"] == 30.0
    assert rep["window"]["test_ticks"] > 0.15 * rep["exclusions"]["used_ticks"]
    e = rep["held_out"]["physics"]
    # the boiler outlet swings by ~20 degC over the days; the model must follow it
    assert 0.0 < e["free_run_x1_rmse"] < 5.0
    x1 = xinan_fit.data.columns["T_sh_out"]
    assert e["free_run_x1_rmse"] < 0.6 * np.nanstd(x1)


def test_reports_what_is_and_is_not_identifiable(xinan_fit: FitResult) -> None:
    rep = xinan_fit.report
    st = {n: d["status"] for n, d in rep["params"].items()}
    # no DSH temperatures, no spray-water temperature: the DSH parameters are held, with
    # the reason; the SH inertia and the heat level are identified
    for n in ("K3", "ua", "d4_0", "g4"):
        assert st[n] == "held" and rep["params"][n]["reason"], n
    assert st["K2"] == "identified" and st["d1_0"] == "identified"
    assert any("T_dsh_out not measured" in w for w in rep["warnings"])
    assert any("T_spray not measured" in w for w in rep["warnings"])
    # the spray barely moves and the furnace temperature is a poor heat proxy: the report
    # says which of the freed parameters the data still fail to pin down
    weak = [n for n, d in rep["params"].items() if d["status"] == "poorly identified"]
    assert weak or rep["correlated"]
    assert xinan_fit.model.narx is None  # no DSH outlet: nothing to train it on
    # the furnace temperature (in the T_gt slot) is far from a GT's 600 degC: re-centred
    assert 700.0 < xinan_fit.model.params.T_gt0 < 850.0
    # a time constant of a large boiler's SH, minutes not seconds
    assert 120.0 < rep["derived"]["tau_sh_s"] < 3000.0
