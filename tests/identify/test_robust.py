"""Robustness: gaps, bad-quality stretches and a stuck sensor in the fitting window are
excluded and counted, never fitted; the parameters survive them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hrsg.commands.fit import read_ticks
from pipeline.historian import default_tagmap_for
from pipeline.historian.types import Q_BAD
from pipeline.identify import FitOptions, NarxOptions, fit_ticks
from pipeline.scenarios import simulate_scenario
from pipeline.scenarios.export import write_export
from tests.identify.plants import PAPER_TRUE

NO_NARX = FitOptions(narx=NarxOptions(enabled=False))


def test_faults_excluded_counted_and_parameters_still_recovered(
    paper_data: tuple[Any, ...],
) -> None:
    sig, t_ns, v, q, _ = paper_data
    v = v.copy()
    q = q.copy()
    keep = np.ones(len(t_ns), dtype=bool)
    keep[3000:3400] = False  # a 400 s collector gap: no rows
    j_dsh = sig.index("T_dsh_out")
    q[6000:6500, j_dsh] = Q_BAD  # a bad-quality stretch ("I/O Timeout")
    v[6000:6500, j_dsh] = np.nan
    j_sh = sig.index("T_sh_out")
    v[9000:10200, j_sh] = v[9000, j_sh]  # SH thermocouple stuck for 20 min
    v[12000:12600, sig.index("m_steam")] = 0.0  # and a steam-flow transmitter stuck at 0
    res = fit_ticks(sig, t_ns[keep], v[keep], q[keep], NO_NARX)
    ex = res.report["exclusions"]
    assert ex["excluded_ticks"]["gap"] == 400
    assert ex["excluded_ticks"]["bad_quality"] == 500
    assert ex["excluded_ticks"]["stuck"] == 1200 + 600
    assert ex["total_ticks"] == len(t_ns)
    assert ex["used_ticks"] + sum(ex["excluded_ticks"].values()) == ex["total_ticks"]
    assert {r["signal"] for r in ex["stuck_runs"]} == {"T_sh_out", "m_steam"}
    usable = res.data.usable
    for a, b in ((3000, 3400), (6000, 6500), (9000, 10200), (12000, 12600)):
        assert not usable[a:b].any()
    p = res.model.params
    for name in ("K2", "K3", "g1", "h_evap_c", "ua"):
        assert getattr(p, name) == pytest.approx(getattr(PAPER_TRUE, name), rel=0.05), name


def test_sensor_fault_scenario_through_the_reader(tmp_path: Path) -> None:
    # The historian export path: digital states, a frozen flow meter, spikes, a gap.
    res = simulate_scenario("sensor-faults", hours=2.0, seed=2)
    path = tmp_path / "sf.csv"
    write_export(res, path, "long")
    sig, t, v, q, _ = read_ticks(str(path), default_tagmap_for(path), None, 0.0, None)
    fit = fit_ticks(sig, t, v, q, NO_NARX)
    usable = fit.data.usable
    t0 = fit.data.t_ns[0]
    rel_s = (fit.data.t_ns - t0) / 1e9
    for f in res.spec.faults:
        if f.kind == "gap":
            inside = (rel_s >= f.start_s + 1) & (rel_s < f.start_s + f.duration_s - 1)
            assert not usable[inside].any()
        elif f.kind == "bad":
            inside = (rel_s >= f.start_s + 1) & (rel_s < f.start_s + f.duration_s - 1)
            assert not usable[inside].any(), f
        elif f.kind == "frozen":
            # after the reconstruction has reached the frozen value (one archive interval)
            inside = (rel_s >= f.start_s + 90) & (rel_s < f.start_s + f.duration_s)
            assert not usable[inside].any()
    ex = fit.report["exclusions"]
    assert ex["excluded_ticks"]["gap"] >= 300
    assert ex["excluded_ticks"]["bad_quality"] > 0
    assert any(r["signal"] == "m_spray" for r in ex["stuck_runs"])
    assert ex["used_ticks"] + sum(ex["excluded_ticks"].values()) == ex["total_ticks"]
    assert np.isfinite(fit.report["held_out"]["physics"]["free_run_x1_rmse"])
