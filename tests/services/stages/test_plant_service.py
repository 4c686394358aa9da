"""Twin plant service on the in-memory bus and a manual clock: lock-step with the command
stream, the plant's measured signals replacing the historian's, the true leak from a truth
file, user plants through DESIGN section 4's protocol, bad messages."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.messages import ControlCommand, PlantSample
from pipeline.plant.hifi import HifiPlant
from services.runtime.config import ReplayOptions, RunConfig
from services.stages.plant import (
    LeakTruth,
    PlantError,
    PlantService,
    disturbances_of,
    load_plant,
)
from services.transport import keys
from services.transport.bus import InMemoryBus
from services.transport.clock import ManualClock
from tests.services.stages import user_plant
from tests.services.stages.join_helpers import S_NS, T0_NS, Tap, pump, put, replay_end, sample

USER = "tests.services.stages.user_plant:FirstOrderPlant"


def _cmd(t_ns: int, u: float, seq: int = 0) -> ControlCommand:
    return ControlCommand(t_ns=t_ns, u_kg_s=u, p=0.0, i=u, ff=0.0, saturated=False,
                          mode="twin", controller="ff", seq=seq)


def _service(cfg: RunConfig) -> tuple[PlantService, InMemoryBus, Tap]:
    bus = InMemoryBus()
    tap = Tap(bus)
    svc = PlantService(cfg, bus, ManualClock())
    svc.start()
    return svc, bus, tap


def _twin_cfg(plant: str | None = None, **kw: object) -> RunConfig:
    return RunConfig(mode="twin", plant=plant, services=("replay", "controller", "plant"),
                     **kw)  # type: ignore[arg-type]


def test_lock_step_with_the_command_of_the_previous_tick() -> None:
    svc, bus, tap = _service(_twin_cfg(USER))
    dist = [sample(k, T_gt=600.0 + (5.0 if k >= 3 else 0.0), T_sh_out=999.0, u_cmd=2.5)
            for k in range(6)]
    for d in dist:
        put(bus, keys.disturbance(), d)
    pump([svc])
    assert [s.seq for s in tap.samples()] == [0]  # sample 1 needs command(t0)
    u = [2.5, 3.0, 3.0, 1.0, 0.0]
    for k in range(5):
        put(bus, keys.command(), _cmd(dist[k].t_ns, u[k], k))
        pump([svc])
        assert [s.seq for s in tap.samples()] == list(range(k + 2))
    put(bus, keys.event(), replay_end(5))
    pump([svc])
    assert svc.ended
    out = tap.samples()
    assert all(s.source == "plant" for s in out)
    assert [s.t_ns for s in out] == [d.t_ns for d in dist]
    # The plant's measured signals replace the historian's; the rest pass through.
    assert all(s.values["T_sh_out"] != 999.0 and s.quality["T_sh_out"] == "good" for s in out)
    assert [s.values["u_cmd"] for s in out[1:]] == u
    assert all(s.values["T_gt"] == d.values["T_gt"] for s, d in zip(out, dist, strict=True))
    # The exact first-order solution, tick by tick (user_plant's docstring).
    K, G, tau = user_plant.K_C_PER_KG_S, user_plant.G_GT, user_plant.TAU_S
    T = 517.0
    base = 517.0 + K * 2.5
    for k in range(1, 6):
        target = base + G * (dist[k].values["T_gt"] - 600.0) - K * u[k - 1]  # type: ignore[operator]
        T = target + (T - target) * math.exp(-1.0 / tau)
        assert out[k].values["T_sh_out"] == pytest.approx(T, abs=1e-12)


def test_default_plant_is_the_high_fidelity_one_driven_exactly() -> None:
    svc, bus, tap = _service(_twin_cfg())
    assert isinstance(svc.twin.plant, HifiPlant)
    dist = [sample(k, T_gt=600.0 + 0.5 * k, m_steam=65.0 - 0.05 * k,
                   quality={"T_dsh_in": "bad"} if k == 4 else None) for k in range(30)]
    u = [2.5 + 0.05 * k for k in range(30)]
    for k, d in enumerate(dist):
        put(bus, keys.disturbance(), d)
        if k:
            put(bus, keys.command(), _cmd(dist[k - 1].t_ns, u[k - 1], k - 1))
        pump([svc], 1)
    out = tap.samples()
    ref = HifiPlant()
    want = [ref.reset(disturbances_of(dist[0]))]
    want += [ref.step(u[k - 1], disturbances_of(dist[k]), 1.0) for k in range(1, 30)]
    assert "T_dsh_in" not in disturbances_of(dist[4])  # bad quality: the plant holds it
    for s, w in zip(out, want, strict=True):
        for name, v in w.items():
            assert s.values[name] == v, name


def test_a_plant_without_u_cmd_gets_the_applied_command_reported() -> None:
    svc, bus, tap = _service(_twin_cfg("tests.services.stages.user_plant:TemperatureOnlyPlant"))
    put(bus, keys.disturbance(), sample(0, u_cmd=2.5, m_spray=2.6))
    pump([svc])
    put(bus, keys.disturbance(), sample(1, u_cmd=9.0, m_spray=9.1))  # the old DCS's values
    put(bus, keys.command(), _cmd(T0_NS, 1.25))
    pump([svc])
    s0, s1 = tap.samples()
    assert s0.values["u_cmd"] == 2.5  # at reset: what the plant was started at
    assert s1.values["u_cmd"] == 1.25  # then: the command the plant was given
    assert s1.values["m_spray"] == 9.1  # not reported by this plant: the historian's


def test_gaps_give_the_plant_the_real_interval() -> None:
    svc, bus, _ = _service(_twin_cfg(USER))
    ts = [T0_NS, T0_NS + S_NS, T0_NS + 31 * S_NS]  # a 30 s gap in the historian
    for k, t in enumerate(ts):
        put(bus, keys.disturbance(), sample(k, t_ns=t))
        if k:
            put(bus, keys.command(), _cmd(ts[k - 1], 1.0, k - 1))
        pump([svc])
    calls = svc.twin.plant.calls  # type: ignore[attr-defined]
    assert [c[3] for c in calls] == [0.0, 1.0, 30.0]


def test_true_leak_from_the_truth_file(tmp_path: Path) -> None:
    csv = tmp_path / "x.csv"
    csv.write_text("")
    truth = tmp_path / "x.csv.truth.csv"
    # Decimated truth (every 2 s), as the bundled recordings have it.
    truth.write_text("t_ns,T_sh_out,leak_kg_s\n" + "".join(
        f"{T0_NS + 2 * k * S_NS},517,{0.1 * k}\n" for k in range(5)))
    cfg = _twin_cfg(USER, replay=ReplayOptions(file=str(csv)))
    svc, bus, _ = _service(cfg)
    for k in range(9):
        put(bus, keys.disturbance(), sample(k))
        if k:
            put(bus, keys.command(), _cmd(T0_NS + (k - 1) * S_NS, 1.0, k - 1))
        pump([svc])
    leaks = [c[2]["leak_kg_s"] for c in svc.twin.plant.calls]  # type: ignore[attr-defined]
    assert leaks == pytest.approx([0.05 * k for k in range(9)])  # linear between the rows
    off = PlantService(_twin_cfg(USER, replay=ReplayOptions(file=str(csv)),
                                 services_cfg={"plant": {"truth": False}}),
                       InMemoryBus(), ManualClock())
    assert off.twin.truth is None


def test_meter_offset_from_the_truth_file_reaches_the_plant(tmp_path: Path) -> None:
    # A truth file with meter_offset_kg_s (hrsg simulate --scenario meter-offset): the twin's
    # plant gets the offset with the leak, so its meter reads the same as the export's did.
    from pipeline.plant import paramfile
    from pipeline.plant.hifi import HifiParams

    csv = tmp_path / "x.csv"
    csv.write_text("")
    (tmp_path / "x.csv.truth.csv").write_text(
        "t_ns,leak_kg_s,meter_offset_kg_s,sensor_fault\n" + "".join(
            f"{T0_NS + k * S_NS},0,{0.3 if k >= 4 else 0},\n" for k in range(8)))
    plant_file = tmp_path / "x.csv.plant.toml"
    paramfile.write(plant_file, HifiParams(noise_scale=0.0))
    svc, bus, tap = _service(_twin_cfg(str(plant_file), replay=ReplayOptions(file=str(csv))))
    assert isinstance(svc.twin.plant, HifiPlant)
    assert svc.twin.truth is not None and svc.twin.truth.offset_at(T0_NS + 5 * S_NS) == 0.3
    for k in range(8):
        put(bus, keys.disturbance(), sample(k))
        if k:
            put(bus, keys.command(), _cmd(T0_NS + (k - 1) * S_NS, 2.0, k - 1))
        pump([svc])
    got = tap.samples()
    ref = HifiPlant(HifiParams(noise_scale=0.0))
    want = [ref.reset(disturbances_of(sample(0)) | {"leak_kg_s": 0.0,
                                                     "meter_offset_kg_s": 0.0})]
    for k in range(1, 8):
        d = disturbances_of(sample(k)) | {"leak_kg_s": 0.0,
                                          "meter_offset_kg_s": 0.3 if k >= 4 else 0.0}
        want.append(ref.step(2.0, d, 1.0))
    assert [s.values["m_spray"] for s in got] == [w["m_spray"] for w in want]
    assert got[-1].values["m_spray"] - ref.truth.spray_kg_s == pytest.approx(0.3, abs=0.05)


def test_leak_truth_reader_rejects_what_is_not_a_truth_file(tmp_path: Path) -> None:
    from pipeline.errors import InputError

    bad = tmp_path / "bad.truth.csv"
    bad.write_text("time,value\n1,2\n")
    with pytest.raises(InputError, match=r"bad\.truth\.csv"):
        LeakTruth.read(bad)
    t = LeakTruth(np.array([10, 20]), np.array([0.0, 1.0]))
    assert (t.at(5), t.at(15), t.at(25)) == (0.0, 0.5, 1.0)


def test_leak_truth_reader_agrees_with_pandas(tmp_path: Path) -> None:
    """The truth reader (csv module) against pandas.read_csv + to_numeric(coerce): the
    bundled demo's truth file, and one with blank, non-numeric and unsorted rows."""
    import pandas as pd

    from tests.conftest import RECORDINGS

    odd = tmp_path / "odd.truth.csv"
    odd.write_text("x,leak_kg_s,t_ns\n1,0.5,30\n2,,40\n3,abc,50\n4,0.25,10\n"
                   "5,-0.1,20\n6,0.7,\n7,1e-1,60\n")
    for path in (RECORDINGS / "demo" / "demo-leak-ramp6.csv.truth.csv", odd):
        df = pd.read_csv(path, usecols=["t_ns", "leak_kg_s"])
        t = pd.to_numeric(df["t_ns"], errors="coerce")
        f = pd.to_numeric(df["leak_kg_s"], errors="coerce")
        ok = (t.notna() & f.notna()).to_numpy()
        tt = t.to_numpy()[ok].astype(np.int64)
        order = np.argsort(tt, kind="stable")
        got = LeakTruth.read(path)
        assert np.array_equal(got.t_ns, tt[order])
        assert np.array_equal(got.leak_kg_s,
                              np.maximum(f.to_numpy(dtype=np.float64)[ok][order], 0.0))
    assert LeakTruth.read(odd).t_ns.tolist() == [10, 20, 30, 60]


def test_bad_commands_and_disturbances_are_counted_and_skipped() -> None:
    svc, bus, tap = _service(_twin_cfg(USER))
    put(bus, keys.disturbance(), sample(0))
    put(bus, keys.disturbance(), b"not json")
    put(bus, keys.disturbance(), sample(0))  # duplicate
    pump([svc])
    put(bus, keys.command(), _cmd(T0_NS + 5 * S_NS, 1.0))  # a tick not simulated yet
    put(bus, keys.command(), b'{"t_ns": 1}')  # not a ControlCommand
    put(bus, keys.command(), _cmd(T0_NS, 1.0))
    put(bus, keys.command(), _cmd(T0_NS, 2.0))  # a second command for the same tick
    put(bus, keys.disturbance(), sample(1))
    pump([svc])
    put(bus, keys.command(), _cmd(T0_NS, 3.0))  # late: its tick is done
    put(bus, keys.event(), replay_end(1))
    pump([svc])
    assert [s.seq for s in tap.samples()] == [0, 1] and svc.ended
    assert svc.dropped == 6
    assert svc.twin.plant.calls[1][1] == 1.0  # type: ignore[attr-defined]
    assert len(tap.events("message.rejected")) == 6


def test_user_plant_loading_errors(tmp_path: Path) -> None:
    for spec, match in (("no_colon_here", "expected module:Class"),
                        ("tests.services.stages.nowhere:Plant", "cannot load"),
                        ("tests.services.stages.user_plant:Missing", "cannot load"),
                        ("tests.services.stages.user_plant:NeedsArguments", "no arguments")):
        with pytest.raises(ConfigError, match=match):
            load_plant(spec)
    svc, bus, _ = _service(_twin_cfg("tests.services.stages.user_plant:NotAPlant"))
    put(bus, keys.disturbance(), sample(0))
    pump([svc])
    put(bus, keys.disturbance(), sample(1))
    put(bus, keys.command(), _cmd(T0_NS, 1.0))
    with pytest.raises(PlantError, match="returned list"):
        pump([svc])


def test_fitted_model_file_as_plant(tmp_path: Path) -> None:
    from pipeline.identify import FittedModel, FittedPlant, save_model
    from pipeline.plant.model import PaperParams

    path = tmp_path / "model.toml"
    model = FittedModel(params=PaperParams())
    save_model(model, path)
    svc, bus, tap = _service(_twin_cfg(str(path)))
    assert isinstance(svc.twin.plant, FittedPlant)
    ref = FittedPlant(model)
    dist = [sample(k) for k in range(10)]
    want = [ref.reset(disturbances_of(dist[0]))]
    for k, d in enumerate(dist):
        put(bus, keys.disturbance(), d)
        if k:
            put(bus, keys.command(), _cmd(dist[k - 1].t_ns, 3.0, k - 1))
            want.append(ref.step(3.0, disturbances_of(d), 1.0))
        pump([svc])
    got = tap.samples()
    assert [s.values["T_sh_out"] for s in got] == [w["T_sh_out"] for w in want]


def test_sample_messages_validate_against_their_type() -> None:
    svc, bus, tap = _service(_twin_cfg(USER))
    put(bus, keys.disturbance(), sample(0))
    pump([svc])
    raw = tap.drain().got[keys.sample()][0]
    s = msgspec.json.decode(raw, type=PlantSample)
    assert s.source == "plant" and set(s.values) >= {"T_sh_out", "m_spray", "T_sp"}
