"""`hrsg replay` end to end with the estimator and leak detector: the bundled demo (a leaking
valve, judged against its truth file), threads against --processes, the real Xin'an data."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path

import msgspec
import numpy as np
import pytest

from hrsg.cli import main
from pipeline.identify import load_model
from pipeline.messages import Event, LeakStatus, StateEstimate
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
from services.runtime.pipeline_run import run_replay
from services.stages.model import prepare_run_model
from services.storage.mcap_store import iter_messages, scan, topic_digests
from services.storage.runlog import read_truth
from services.transport import keys
from tests.conftest import RECORDINGS

pytestmark = pytest.mark.zenoh

DEMO = RECORDINGS / "demo" / "demo-leak-ramp6.csv"
NS = 10**9


def _decode(path: Path, topic: str, typ: type) -> list:  # type: ignore[type-arg]
    return [msgspec.json.decode(m.payload, type=typ) for m in iter_messages(path, [topic])]


def test_demo_replay_confirms_the_leak_and_analyze_reports_its_delay(tmp_path: Path) -> None:
    out = tmp_path / "demo.mcap"
    assert main(["-q", "replay", str(DEMO), "--afap", "--record", str(out)]) == 0
    truth = read_truth(DEMO.with_name(DEMO.name + ".truth.csv"))
    leak_t = truth["t_ns"].to_numpy()
    leak_true = truth["leak_kg_s"].to_numpy()
    onset = int(leak_t[np.flatnonzero(leak_true > 0)[0]])  # the truth's onset (file start)
    ls = _decode(out, keys.leak(), LeakStatus)
    samples = list(iter_messages(out, [keys.sample()]))
    assert len(ls) == len(samples) == 7200
    confirmed = [x for x in ls if x.state == "confirmed"]
    assert confirmed, "the demo's leak was never confirmed"
    delay_s = (confirmed[0].t_ns - onset) / NS
    assert 0 <= delay_s <= 120  # issue 4's goal for a leak >= 0.3 kg/s
    # Size against the truth: within 10 % after 10 minutes (ticks at which the detector
    # judged the meter frozen, and the tick after, when no deviation is open, carry none).
    late = [x for x in ls if x.t_ns >= onset + 600 * NS and x.cause == "leak"
            and x.onset_t_ns is not None]
    assert len(late) > 0.95 * (len(ls) - 600)
    true_at = np.interp([x.t_ns for x in late], leak_t, leak_true)
    err = np.abs(np.array([x.leak_kg_s for x in late]) - true_at) / true_at
    assert float(np.median(err)) < 0.05 and float(np.max(err)) < 0.10
    kpis = tmp_path / "k.json"
    assert main(["-q", "analyze", str(out), "--json", str(kpis)]) == 0
    k = json.loads(kpis.read_text())
    assert k["leak_detected"] is True
    assert k["leak_detection_delay_s"] == pytest.approx(delay_s, abs=1.0)
    # The model: written beside the recording, recorded in the MCAP, announced by an event.
    mfile = tmp_path / "demo.model.toml"
    text = mfile.read_text()
    assert load_model(mfile).valve is not None
    sha = hashlib.sha256(text.encode()).hexdigest()
    ev = _decode(out, keys.event(), Event)
    ready = [e for e in ev if e.kind == "model.ready"]
    assert len(ready) == 1 and ready[0].data["sha256"] == sha
    assert ready[0].data["source"] == "fit"
    # The flow at a shut valve found by the identification is the truth's leak (0.485 kg/s).
    assert ready[0].data["valve"]["zero_flow_kg_s"] == pytest.approx(float(leak_true[0]),
                                                                     rel=0.05)
    meta = scan(out).metadata["hrsg.run"]
    cfg = json.loads(meta["config"])
    assert cfg["model"]["toml"] == text
    assert {"estimator", "leakage"} <= set(meta["services"].split(","))
    ests = _decode(out, keys.estimate(), StateEstimate)
    assert all(math.isfinite(e.x1) and math.isfinite(e.leak_kg_s) for e in ests)


def test_threads_and_processes_give_the_same_streams(tmp_path: Path) -> None:
    """Reproducibility with the services in the run: the model resolved once and passed to
    the children; every recorded stream (health aside) identical in both layouts."""
    digests = {}
    for layout in ("threads", "processes"):
        cfg = RunConfig(
            replay=ReplayOptions(file=str(DEMO), afap=True, end="+30m", progress=False),
            record=RecordOptions(out=str(tmp_path / f"{layout}.mcap")),
            processes=layout == "processes",
            services_cfg={"gains": {"enabled": False}, "controller": {"enabled": False},
                          "model": {"fit_hours": 1.0}})
        cfg, rm, _ = prepare_run_model(cfg)
        assert rm is not None
        summary = run_replay(cfg, quiet=True)
        assert summary.ticks == 1801 and summary.processes == (layout == "processes")
        digests[layout] = topic_digests(tmp_path / f"{layout}.mcap")
    assert {keys.estimate(), keys.leak(), keys.event(), keys.sample()} <= set(digests["threads"])
    assert digests["threads"] == digests["processes"]


def test_real_xinan_data_standing_flow_reported_as_a_suspected_leak(xinan_csv: Path,
                                                                    tmp_path: Path) -> None:
    """Real DCS data (30 s ticks, no DSH temperatures, no spray temperature): the estimates
    stay finite; the meter's ~1.8 t/h (0.5 kg/s) at a nearly shut valve is reported as a
    suspected leak (or meter offset) of about that size, never confirmed: without DSH
    temperatures the cause cannot be told."""
    tags = RECORDINGS / "tagmaps" / "xinan-cfb.toml"
    out = tmp_path / "xinan.mcap"
    # Identified on the first day: the valve is seen from ~3 % open, so the flow at a shut
    # valve is measured, not extrapolated (2 h at 13-19 % open would not tell it). The
    # estimator and the detector only: no setpoint or DSH temperatures for a controller.
    cfg = RunConfig(replay=ReplayOptions(file=str(xinan_csv), tags=str(tags), afap=True,
                                         progress=False),
                    record=RecordOptions(out=str(out)),
                    services_cfg={"gains": {"enabled": False},
                                  "controller": {"enabled": False},
                                  "model": {"fit_hours": 24.0}})
    assert run_replay(cfg, quiet=True).ticks == 14401
    ests = _decode(out, keys.estimate(), StateEstimate)
    ls = _decode(out, keys.leak(), LeakStatus)
    assert len(ests) == len(ls) == 14401
    assert all(math.isfinite(v) for e in ests for v in (e.x1, e.x2, e.leak_kg_s,
                                                           *e.var.values()))
    assert all("T_dsh_out" in e.skipped for e in ests)
    states = [x.state for x in ls]
    assert "confirmed" not in states
    sus = [x for x in ls if x.state == "suspected"]
    assert len(sus) / len(ls) > 0.9
    # no DSH temperatures: water or meter offset cannot be told, the cause is unresolved
    assert {x.cause for x in sus} == {"unresolved"}
    assert all(x.candidates == ["leak", "positioner_zero", "meter_offset"] for x in sus)
    size = [x.leak_kg_s for x in sus]
    # The meter's reading at the lowest openings is ~1.8 t/h (0.49 kg/s); the tag map's
    # own least-squares intercept is 1.74 t/h (0.48 kg/s).
    assert 0.3 <= float(np.median(size)) <= 0.6
    assert all(not x.cause_resolved for x in sus)
    ready = next(e for e in _decode(out, keys.event(), Event) if e.kind == "model.ready")
    assert any("T_dsh_out not measured" in w for w in ready.data["warnings"])
    assert ready.data["period_s"] == 30.0


def test_model_file_from_a_recording_replays_with_the_same_curve(tmp_path: Path) -> None:
    """--model: the identified model of one run reused by another (fit once, replay often)."""
    first = tmp_path / "a.mcap"
    cfg = RunConfig(replay=ReplayOptions(file=str(DEMO), afap=True, end="+10m",
                                         progress=False),
                    record=RecordOptions(out=str(first)),
                    services_cfg={"gains": {"enabled": False},
                                  "controller": {"enabled": False},
                                  "model": {"fit_hours": 1.0}})
    cfg1, rm1, _ = prepare_run_model(cfg)
    run_replay(cfg1, quiet=True)
    mfile = tmp_path / "a.model.toml"
    cfg2 = replace(cfg, record=RecordOptions(out=str(tmp_path / "b.mcap")),
                   services_cfg={**cfg.services_cfg, "model": {"path": str(mfile)}})
    cfg2, rm2, _ = prepare_run_model(cfg2)
    assert rm1 is not None and rm2 is not None and rm2.source == "file"
    assert rm2.model.params == rm1.model.params and rm2.valve_curve() == rm1.valve_curve()
    run_replay(cfg2, quiet=True)
    setup = [e for e in _decode(tmp_path / "b.mcap", keys.event(), Event)
             if e.kind == "leak.setup"]
    assert setup[0].data["valve_flow"] == list(rm1.valve_curve().flow)
