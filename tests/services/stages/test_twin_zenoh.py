"""The service family end to end over loopback Zenoh (`hrsg replay`, real sessions, real
MCAP): the closed-loop twin is the same in every layout and at every speed, shadow mode
advises beside the DCS, a user plant plugs in through DESIGN section 4's protocol."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from hrsg.cli import main
from pipeline import kpi
from pipeline.messages import ControlCommand, Event, Gains, PlantSample
from services.runtime import registry
from services.runtime.config import ReplayOptions, RunConfig
from services.storage.mcap_store import iter_messages, topic_digests, verify
from services.transport import keys
from tests.services.stages import user_plant

pytestmark = pytest.mark.zenoh

USER = "tests.services.stages.user_plant:FirstOrderPlant"


def _replay(*args: str) -> int:
    return main(["-q", "replay", *args])


def _read(path: Path, key: str, typ: type) -> list:  # type: ignore[type-arg]
    return [msgspec.json.decode(m.payload, type=typ) for m in iter_messages(path, [key])]


def _digests(path: Path) -> dict[str, str]:
    return {k: v for k, v in topic_digests(path).items() if "/health/" not in k}


def test_twin_is_the_same_in_every_layout_and_at_any_speed(ramp_export: Path,
                                                          tmp_path: Path) -> None:
    runs = {
        "threads": ["--afap"],
        "processes": ["--afap", "--processes"],
        "paced": ["--speed", "600"],  # 1 200 s of plant time in about 2 s
    }
    for name, extra in runs.items():
        assert _replay(str(ramp_export), "--mode", "twin", "--controller", "proposed",
                       "--record", str(tmp_path / f"{name}.mcap"), *extra) == 0, name
    ref = _digests(tmp_path / "threads.mcap")
    assert {keys.sample(), keys.disturbance(), keys.command(), keys.gains(), keys.raw(),
            keys.event()} <= set(ref)
    for name in runs:
        assert verify(tmp_path / f"{name}.mcap").ok
        assert _digests(tmp_path / f"{name}.mcap") == ref, name
    run = tmp_path / "threads.mcap"
    smp = _read(run, keys.sample(), PlantSample)
    dist = _read(run, keys.disturbance(), PlantSample)
    cmd = _read(run, keys.command(), ControlCommand)
    gains = _read(run, keys.gains(), Gains)
    n = len(dist)
    assert n == 1200 and len(smp) == len(cmd) == len(gains) == n
    assert [s.seq for s in smp] == [d.seq for d in dist] == list(range(n))
    assert all(s.source == "plant" for s in smp) and all(c.mode == "twin" for c in cmd)
    # Lock-step: the spray the plant reports at tick k is the command of tick k - 1.
    assert [s.values["u_cmd"] for s in smp[1:]] == [c.u_kg_s for c in cmd[:-1]]
    # Closed loop on the high-fidelity plant vs. what the plant's DCS did on the same day
    # (the historian): the proposed controller overshoots the +25 MW ramp less.
    t = np.array([s.t_ns for s in smp]) / 1e9
    twin = kpi.control_kpis(t, [s.values["T_sh_out"] for s in smp],
                            [s.values["T_sp"] for s in smp], [c.u_kg_s for c in cmd])
    dcs = kpi.control_kpis(t, [d.values["T_sh_out"] for d in dist],
                           [d.values["T_sp"] for d in dist], [d.values["u_cmd"] for d in dist])
    assert dcs["peak_overshoot_c"] > 4.0  # the ramp is in the file
    assert twin["peak_overshoot_c"] < 0.5 * dcs["peak_overshoot_c"]
    assert twin["rmse_c"] < 0.5 * dcs["rmse_c"]
    assert max(g.weight_max_abs for g in gains) <= 1.0 + 1e-12
    for m in (*smp, *cmd):  # no NaN anywhere (JSON would carry null)
        vals = m.values.values() if isinstance(m, PlantSample) else (m.u_kg_s, m.p, m.i)
        assert all(v is not None and math.isfinite(v) for v in vals)
    ends = [e.source for e in _read(run, keys.event(), Event) if e.kind == "service.end"]
    want = set(registry.selected(RunConfig(replay=ReplayOptions(file=str(ramp_export)),
                                           mode="twin", controller="proposed")))
    assert {"controller", "gains", "plant", "replay"} <= want
    assert sorted(ends) == sorted(want)


def test_shadow_baseline_advice_reproduces_the_dcs(ramp_export: Path, tmp_path: Path) -> None:
    """In shadow mode the baseline controller is the plant's own cascade PI tracking the DCS:
    its advice must follow what the DCS actually commanded (the historian's u_cmd)."""
    out = tmp_path / "shadow.mcap"
    assert _replay(str(ramp_export), "--afap", "--controller", "baseline",
                   "--record", str(out)) == 0
    smp = _read(out, keys.sample(), PlantSample)
    cmd = _read(out, keys.command(), ControlCommand)
    assert len(cmd) == len(smp) == 1200 and keys.gains() not in topic_digests(out)
    assert [c.t_ns for c in cmd] == [s.t_ns for s in smp]
    assert all(c.mode == "shadow" and c.controller == "baseline" for c in cmd)
    diff = np.abs(np.array([c.u_kg_s - s.values["u_cmd"] for c, s in zip(cmd, smp,
                                                                          strict=True)]))
    assert diff.mean() < 0.05 and diff.max() < 0.3  # kg/s, on a 0-10 kg/s valve


def test_user_plant_in_the_twin(leak_export: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "user.mcap"
    assert _replay(str(leak_export), "--afap", "--mode", "twin", "--controller", "ff",
                   "--plant", USER, "--end", "+10m", "--record", str(out)) == 0
    smp = _read(out, keys.sample(), PlantSample)
    cmd = _read(out, keys.command(), ControlCommand)
    dist = _read(out, keys.disturbance(), PlantSample)
    # Replay the user plant's exact solution with the recorded commands and disturbances
    # and the true leak it must have been given (truth file beside the export).
    import pandas as pd

    truth = pd.read_csv(str(leak_export) + ".truth.csv")
    leak = np.interp([d.t_ns for d in dist], truth["t_ns"], truth["leak_kg_s"])
    assert leak.min() > 0.2  # leak-persistent: a leak from the start
    p = user_plant.FirstOrderPlant()
    from services.stages.plant import disturbances_of

    first = {**disturbances_of(dist[0]), "leak_kg_s": float(leak[0])}
    want = [p.reset(first)["T_sh_out"]]
    for k in range(1, len(dist)):
        d = {**disturbances_of(dist[k]), "leak_kg_s": float(leak[k])}
        want.append(p.step(cmd[k - 1].u_kg_s, d, 1.0)["T_sh_out"])
    assert [s.values["T_sh_out"] for s in smp] == want
    capsys.readouterr()
    assert _replay(str(leak_export), "--afap", "--mode", "twin", "--plant", "nowhere:Plant") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere:Plant" in err[0] and "Traceback" not in err[0]


def test_pinn_model_option(ramp_export: Path, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    """--pinn-model picks the gains service's checkpoint; a missing one is one line, exit 2."""
    from pipeline.pinn import checkpoint
    from pipeline.pinn.config import PinnConfig
    from pipeline.pinn.network import GainNet

    cfg = PinnConfig(seed=7)
    ck = tmp_path / "untrained.pt"
    checkpoint.save(ck, GainNet(cfg), cfg)
    runs = {}
    for name, extra in (("shipped", []), ("untrained", ["--pinn-model", str(ck)])):
        out = tmp_path / f"{name}.mcap"
        assert _replay(str(ramp_export), "--afap", "--no-raw", "--end", "+5m",
                       "--record", str(out), *extra) == 0
        runs[name] = _read(out, keys.gains(), Gains)
    assert len(runs["shipped"]) == len(runs["untrained"]) == 301
    assert runs["shipped"][-1].kp != runs["untrained"][-1].kp
    capsys.readouterr()
    assert _replay(str(ramp_export), "--afap", "--end", "+1m",
                   "--pinn-model", str(tmp_path / "missing.pt")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.pt" in err[0] and "Traceback" not in err[0]
