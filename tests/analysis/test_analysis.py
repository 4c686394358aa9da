"""analyze() on recorded runs: hand-derived KPIs through the MCAP, partial runs, real data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import integrate as sp_integrate

from pipeline import messages as m
from pipeline.errors import ConfigError
from pipeline.report.analysis import AnalysisConfig, analyze, compare, config_from_mapping
from pipeline.report.html import render_report
from services.storage import runlog
from tests.analysis.runs import KEY, T0_NS, analytic_run, write_mcap

REQUIRED_KEYS = ("rmse_c", "peak_overshoot_c", "steady_state_error_c", "time_above_hh_s", "iae",
                 "spray_used_kg", "valve_travel_kg", "leak_detection_delay_s", "false_alarms")


@pytest.fixture(scope="module")
def analytic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pd.DataFrame]:
    run = analytic_run()
    d = tmp_path_factory.mktemp("analysis")
    assert run.truth is not None
    return run.write(d / "analytic.mcap"), run.truth


def test_kpis_of_the_analytic_run(analytic: tuple[Path, pd.DataFrame]) -> None:
    path, truth = analytic
    a = analyze(runlog.read_run(path), AnalysisConfig(hh_c=518.0), truth=truth)
    k = a.kpis
    n = 3600
    # T_sh_out = 517 + 2 sin(w t), T_sp = 517 over six whole periods.
    assert k["rmse_c"] == pytest.approx(math.sqrt(2.0), rel=1e-9)
    assert k["peak_overshoot_c"] == pytest.approx(2.0, abs=1e-4)
    assert k["time_above_hh_s"] == pytest.approx((n - 1) / 3.0, abs=1.0)  # sin > 1/2
    assert k["iae"] == pytest.approx(2.0 * 2.0 / math.pi * n, rel=1e-4)
    assert k["steady_state_error_c"] == pytest.approx(4.0 / math.pi, rel=3e-3)  # mean |2 sin|
    # Spray scored: the advisory command u = 2 + sin(w t); the DCS held 2 kg/s.
    assert k["command_source"] == "advisory"
    assert k["spray_used_kg"] == pytest.approx(2.0 * (n - 1), abs=0.05)
    assert k["dcs_spray_kg"] == pytest.approx(2.0 * (n - 1))
    assert k["measured_spray_kg"] == pytest.approx(2.0 * (n - 1) + 0.5 * (n - 1 - 1000),
                                                   abs=0.3)
    assert k["advisory_dcs_mae_kg_s"] == pytest.approx(2.0 / math.pi, rel=1e-3)
    assert k["advisory_dcs_max_abs_kg_s"] == pytest.approx(1.0, abs=1e-4)
    # Leak from 1000 s, confirmed from 1100 s, a false alarm over 300-310 s.
    assert k["leak_detection_delay_s"] == pytest.approx(100.0)
    assert k["false_alarms"] == 1
    assert k["false_alarms_per_day"] == pytest.approx(86_400.0 / 1000.0)
    assert k["leak_magnitude_error_kg_s"] == pytest.approx(0.1)
    j = a.to_json()
    for key in REQUIRED_KEYS:
        assert key in j
    assert j["context"]["command_source"] == "advisory"
    assert j["context"]["controller"] == "proposed" and j["context"]["mode"] == "shadow"
    assert j["context"]["run"]["run_id"] == "analytic-1"
    assert a.events is not None and a.events["kind"].tolist() == ["leak.confirmed"]


def test_a_replay_only_run_scores_the_dcs_and_nulls_the_rest(tmp_path: Path) -> None:
    # Sample and raw only: no command, leak, estimate or gains.
    run = analytic_run(n=600, with_command=False, with_leak=False)
    msgs = [(t, x) for t, x in run.msgs if t.endswith(("/sample", "/raw"))]
    path = write_mcap(tmp_path / "replay.mcap", msgs, run.meta)
    a = analyze(runlog.read_run(path))
    k = a.kpis
    assert k["command_source"] == "dcs"
    assert k["spray_used_kg"] == pytest.approx(2.0 * 599)  # u_cmd = 2 kg/s
    assert k["valve_travel_kg"] == 0.0 and k["valve_reversals"] == 0
    for key in ("leak_detection_delay_s", "false_alarms", "false_alarms_per_day", "alarms",
                "alarm_time_s", "leak_magnitude_error_kg_s", "advisory_dcs_mae_kg_s"):
        assert k[key] is None, key
    assert k["rmse_c"] == pytest.approx(math.sqrt(2.0), rel=1e-9)
    assert any("no command stream" in n for n in a.notes)
    assert any("no leak stream" in n for n in a.notes)


def test_missing_setpoint_and_temperature(tmp_path: Path) -> None:
    msgs = [(KEY + "sample", m.PlantSample(
        t_ns=T0_NS + k * 10**9, seq=k, values={"T_sh_out": 520.0 + (k % 2), "u_cmd": None},
        quality={"T_sh_out": "good", "u_cmd": "bad"})) for k in range(100)]
    path = write_mcap(tmp_path / "nosp.mcap", msgs)
    a = analyze(runlog.read_run(path))
    assert a.kpis["rmse_c"] is None and a.kpis["peak_temp_c"] == 521.0
    assert a.kpis["spray_used_kg"] is None
    b = analyze(runlog.read_run(path), AnalysisConfig(setpoint_c=520.0))
    assert b.kpis["peak_overshoot_c"] == pytest.approx(1.0)
    assert b.kpis["rmse_c"] == pytest.approx(math.sqrt(0.5))
    assert any("setpoint taken as 520" in n for n in b.notes)
    # A run without any stream we score: everything null, nothing raised.
    empty = write_mcap(tmp_path / "empty.mcap", [(KEY + "event", m.Event(
        t_ns=T0_NS, source="replay", kind="replay.start", severity="info", text="x"))])
    e = analyze(runlog.read_run(empty))
    assert all(e.kpis[k] is None for k in REQUIRED_KEYS)


def test_bad_quality_samples_are_not_scored(tmp_path: Path) -> None:
    msgs = []
    for k in range(20):
        q = "bad" if k == 10 else "good"
        msgs.append((KEY + "sample", m.PlantSample(
            t_ns=T0_NS + k * 10**9, seq=k, values={"T_sh_out": 600.0 if k == 10 else 517.0,
                                                   "T_sp": 517.0},
            quality={"T_sh_out": q, "T_sp": "good"})))
    a = analyze(runlog.read_run(write_mcap(tmp_path / "q.mcap", msgs)))
    assert a.kpis["peak_temp_c"] == 517.0 and a.kpis["rmse_c"] == 0.0


def test_several_controllers_pick_one_and_say_so(tmp_path: Path) -> None:
    msgs = []
    for k in range(10):
        t = T0_NS + k * 10**9
        msgs.append((KEY + "sample", m.PlantSample(t_ns=t, seq=k, values={"T_sh_out": 517.0},
                                                   quality={"T_sh_out": "good"})))
        for ctl, u in (("proposed", 1.0), ("baseline", 3.0)):
            msgs.append((KEY + "command", m.ControlCommand(
                t_ns=t, seq=k, u_kg_s=u, p=0, i=0, ff=0, saturated=False, mode="shadow",
                controller=ctl)))  # type: ignore[arg-type]
    rd = runlog.read_run(write_mcap(tmp_path / "two.mcap", msgs))
    a = analyze(rd)
    assert any("several controllers" in n for n in a.notes)
    b = analyze(rd, AnalysisConfig(controller="baseline"))
    assert b.kpis["spray_used_kg"] == pytest.approx(27.0)
    c = analyze(rd, AnalysisConfig(controller="proposed", command_source="dcs"))
    assert c.kpis["spray_used_kg"] is None  # no u_cmd in these samples


def test_compare_marks_the_better_run(analytic: tuple[Path, pd.DataFrame], tmp_path: Path) -> None:
    path, truth = analytic
    worse = analytic_run(amp_c=4.0)
    p2 = worse.write(tmp_path / "worse.mcap")
    a = analyze(runlog.read_run(path), truth=truth, label="A")
    b = analyze(runlog.read_run(p2), truth=truth, label="B")
    rows = {r.key: r for r in compare(a, b)}
    assert rows["rmse_c"].better == "a"
    assert rows["rmse_c"].diff == pytest.approx(math.sqrt(8.0) - math.sqrt(2.0), rel=1e-9)
    assert rows["rmse_c"].pct == pytest.approx(100.0, rel=1e-9)
    assert rows["false_alarms"].better is None and rows["false_alarms"].diff == 0


def test_config_from_mapping() -> None:
    cfg = config_from_mapping({"hh_c": 520, "alarm_states": ["suspected", "confirmed"],
                               "assume_no_leak": True})
    assert cfg.hh_c == 520.0 and cfg.alarm_states == ("suspected", "confirmed")
    with pytest.raises(ConfigError, match=r"unknown key analysis\.hh"):
        config_from_mapping({"hh": 520})
    with pytest.raises(ConfigError, match="must be a number"):
        config_from_mapping({"hh_c": "high"})
    with pytest.raises(ConfigError, match="command_source"):
        config_from_mapping({"command_source": "plc"})


def test_real_plant_data_replay_only(xinan_csv: Path, tmp_path: Path) -> None:
    """The Xin'an boiler's 30 s DCS data as a replay-only run: no setpoint, no command."""
    df = pd.read_csv(xinan_csv)
    t_ns = (pd.to_datetime(df["date"]).dt.tz_localize("Asia/Shanghai").dt.tz_convert("UTC")
            .astype("int64").to_numpy())
    temp = df["TE_8332A.AV_0#"].to_numpy(dtype=float)
    spray_kg_s = df["YJJWSLL.AV_0#"].to_numpy(dtype=float) / 3.6  # t/h -> kg/s
    valve = df["TV_8329ZC.AV_0#"].to_numpy(dtype=float) / 100.0 * 5.0  # % -> kg/s at 5 full
    msgs = [(KEY + "sample", m.PlantSample(
        t_ns=int(t_ns[k]), seq=k,
        values={"T_sh_out": float(temp[k]), "m_spray": float(spray_kg_s[k]),
                "u_cmd": float(valve[k])},
        quality={"T_sh_out": "good", "m_spray": "good", "u_cmd": "good"}))
        for k in range(len(df))]
    meta = {"run_id": "xinan", "input_file": str(xinan_csv)}
    path = write_mcap(tmp_path / "xinan.mcap", msgs, meta)
    a = analyze(runlog.read_run(path), AnalysisConfig(hh_c=545.0))
    k = a.kpis
    t_s = (t_ns - t_ns[0]) / 1e9
    assert k["peak_temp_c"] == pytest.approx(temp.max())
    assert k["measured_spray_kg"] == pytest.approx(sp_integrate.trapezoid(spray_kg_s, t_s),
                                                   rel=1e-9)
    # Time above 545 degC, independently: the linear interpolant on a 0.5 s grid.
    fine = np.arange(0.0, t_s[-1], 0.5)
    above = np.count_nonzero(np.interp(fine, t_s, temp) > 545.0) * 0.5
    assert k["time_above_hh_s"] == pytest.approx(above, abs=60.0)
    assert k["time_above_hh_s"] > 0
    assert k["rmse_c"] is None and k["command_source"] == "dcs"
    assert k["leak_detection_delay_s"] is None


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    streams=st.sets(st.sampled_from(["sample", "command", "leak", "gains", "event"])),
    n=st.integers(0, 40),
    data=st.data(),
)
def test_analyze_and_render_never_fail_on_partial_runs(
    tmp_path_factory: pytest.TempPathFactory, streams: set[str], n: int, data: st.DataObject
) -> None:
    num = st.one_of(st.none(), st.floats(-1e3, 1e3))
    msgs: list[tuple[str, object]] = []
    for k in range(n):
        t = T0_NS + k * 10**9 * data.draw(st.integers(1, 40))
        if "sample" in streams:
            vals = {s: data.draw(num) for s in ("T_sh_out", "T_sp", "u_cmd", "m_spray", "P_gt")}
            qual = {s: data.draw(st.sampled_from(["good", "bad", "stale", "questionable"]))
                    for s in vals}
            msgs.append((KEY + "sample", m.PlantSample(t_ns=t, seq=k, values=vals, quality=qual)))
        if "command" in streams:
            msgs.append((KEY + "command", m.ControlCommand(
                t_ns=t, seq=k, u_kg_s=data.draw(st.floats(0, 10)), p=0, i=0, ff=0,
                saturated=False, mode="shadow", controller="proposed")))
        if "leak" in streams:
            msgs.append((KEY + "leak", m.LeakStatus(
                t_ns=t, seq=k, residual_kg_s=data.draw(num), leak_kg_s=0.1, statistic=1.0,
                state=data.draw(st.sampled_from(["normal", "suspected", "confirmed"])),
                cause="none")))
        if "gains" in streams:
            msgs.append((KEY + "gains", m.Gains(t_ns=t, seq=k, kp=0.5, ki=0.01, kff=0.0,
                                                loss=data.draw(num), weight_norm=1.0,
                                                weight_max_abs=0.5, adapting=False)))
        if "event" in streams:
            msgs.append((KEY + "event", m.Event(t_ns=t, source="x", kind="k",
                                                severity="info", text="<b>&</b>")))
    d = tmp_path_factory.mktemp("partial")
    path = write_mcap(d / "p.mcap", msgs, {"run_id": "p"})
    truth = pd.DataFrame({"t_ns": [T0_NS, T0_NS + 10**10], "leak_kg_s": [0.0, 0.3]})
    a = analyze(runlog.read_run(path), truth=truth if data.draw(st.booleans()) else None)
    j = json.dumps(a.to_json(), allow_nan=False)
    for key in REQUIRED_KEYS:
        assert f'"{key}"' in j
    page = render_report([a])
    assert "<b>&</b>" not in page  # event text is escaped
