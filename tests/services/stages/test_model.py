"""The run's model (services.stages.model): identified from the first hours of the input, or
a model file; the same for every service of the run; recorded; warm-up on a live feed."""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hrsg.cli import main
from pipeline.errors import InputError
from pipeline.identify import load_model, save_model
from pipeline.leakage.valvefit import lagged_demand
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig, from_json, to_json
from services.runtime.startup import StartUp
from services.stages.model import (
    ModelOptions,
    RunModel,
    identify_window,
    model_file_for,
    prepare_run_model,
    resolve,
    samples_to_arrays,
    valve_stats,
    warm_up,
    with_model_options,
)
from tests.conftest import RECORDINGS
from tests.estimator.paper_sim import SimSpec, simulate
from tests.services.stages.model_helpers import arrays, samples, train_model, with_sensor_noise

DEMO = RECORDINGS / "demo" / "demo-leak-ramp6.csv"


@pytest.fixture(scope="module")
def rm() -> RunModel:
    return train_model()


def test_identified_model_is_the_simulated_plant_and_deterministic(rm: RunModel) -> None:
    true = PaperParams()  # what tests/estimator/paper_sim.py simulates
    p = rm.model.params
    assert rm.source == "fit" and rm.window is not None and rm.window[2] == 3600
    for name in ("K2", "d1_0", "K3"):
        assert getattr(p, name) == pytest.approx(getattr(true, name), rel=0.2), name
    # The valve of the simulation is the identity curve (flow = demand), leak-free.
    vf = rm.valve_fit
    assert vf is not None and vf.zero_flow_kg_s < 0.05
    u = np.linspace(1.0, 4.0, 7)
    assert np.allclose(rm.valve_curve().flow_at(u), ValveCurve().flow_at(u), atol=0.05)
    # Sensors of known std (paper_sim: 0.3 degC, 0.05 kg/s) -> the noise levels found.
    assert rm.noise["T_sh_out"] == pytest.approx(0.3, rel=0.15)
    assert rm.noise["m_spray"] == pytest.approx(0.05, rel=0.15)
    again = train_model()
    assert again.toml == rm.toml and again.sha256 == rm.sha256 and again.to_prepared() == \
        rm.to_prepared()


def test_prepared_model_crosses_the_process_boundary_unchanged(rm: RunModel) -> None:
    cfg = RunConfig(model=rm.to_prepared())
    back = resolve(from_json(to_json(cfg)))  # what a --processes child reads
    assert back is not None and back.sha256 == rm.sha256
    assert back.estimator_config() == rm.estimator_config()
    assert back.leak_config() == rm.leak_config()
    ec = rm.estimator_config({"q_x1": 0.02, "gate_prob": 0.99})
    assert ec.q_x1 == 0.02 and ec.gate_prob == 0.99 and ec.params == rm.model.params
    lc = rm.leak_config({"min_leak_kg_s": 0.5, "alarm": {"on_delay_s": 30.0}})
    assert lc.min_leak_kg_s == 0.5 and lc.alarm.on_delay_s == 30.0
    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match="bogus"):
        rm.estimator_config({"bogus": 1.0})
    with pytest.raises(ConfigError, match="on_delay_s"):
        rm.leak_config({"alarm": {"on_delay_s": "soon"}})


def test_valve_statistics_of_a_given_curve_find_its_lag_and_standing_flow() -> None:
    """A model file's curve on data with a known lag (8 s), standing flow (0.4 kg/s) and
    meter noise (0.03 kg/s): what the leak detector needs beside the curve."""
    rng = np.random.default_rng(5)
    n = 6000
    u = np.clip(2.0 + np.cumsum(rng.normal(0, 0.05, n)), 0.0, 6.0)
    curve = ValveCurve((0.0, 3.0, 6.0), (0.0, 2.4, 6.0))
    m = curve.flow_at(lagged_demand(u, 1.0, 8.0)) + 0.4 + rng.normal(0, 0.03, n)
    vf = valve_stats(curve, u, m, np.ones(n, bool), 1.0)
    assert vf.lag_s == 8.0 and vf.curve == curve
    assert vf.zero_flow_kg_s == pytest.approx(0.4, abs=0.005)
    assert vf.residual_std_kg_s == pytest.approx(0.03, rel=0.1)
    assert vf.residual_lr_std_kg_s >= vf.residual_std_kg_s


def test_identification_failure_falls_back_to_the_paper_defaults_with_a_warning() -> None:
    sim = simulate(SimSpec(n=600, seed=3))
    sig, t, V, Q = arrays(sim)
    keep = [i for i, s in enumerate(sig) if s != "m_steam"]  # a required signal missing
    rm = identify_window(tuple(sig[i] for i in keep), t, V[:, keep], Q[:, keep],
                         ModelOptions(), origin="x")
    assert rm.source == "prior" and rm.model.params == PaperParams()
    assert any("identification failed" in w and "m_steam" in w for w in rm.warnings)
    assert rm.valve_fit is not None  # the valve is still fitted from u_cmd and m_spray


def _demo_cfg(tmp_path: Path, **model: object) -> RunConfig:
    cfg = RunConfig(replay=ReplayOptions(file=str(DEMO)),
                    record=RecordOptions(out=str(tmp_path / "run.mcap")))
    return with_model_options(cfg, **model)


def test_prepare_identifies_once_writes_the_model_beside_the_recording(tmp_path: Path
                                                                        ) -> None:
    cfg, rm, _ = prepare_run_model(_demo_cfg(tmp_path, fit_hours=0.5))
    assert rm is not None and rm.source == "fit" and rm.origin == str(DEMO)
    assert rm.window is not None and rm.window[1] - rm.window[0] == 1800 * 10**9
    path = model_file_for(cfg)
    assert path == tmp_path / "run.model.toml" and path.read_text() == rm.toml
    assert load_model(path).params == rm.model.params
    assert cfg.model is not None and cfg.model.toml == rm.toml
    # A second resolution of the same run reads the prepared model: no second fit.
    again = resolve(cfg)
    assert again is not None and again.sha256 == rm.sha256
    # --start moves the window.
    _, later, _ = prepare_run_model(replace(_demo_cfg(tmp_path, fit_hours=0.5),
                                            replay=ReplayOptions(file=str(DEMO), start="+1h")))
    assert later is not None and later.window is not None
    assert later.window[0] - rm.window[0] == 3600 * 10**9


def test_model_file_keeps_its_curve_and_measures_the_valve_on_the_input(rm: RunModel,
                                                                        tmp_path: Path) -> None:
    f = tmp_path / "m.toml"
    save_model(rm.model, f)
    _cfg, got, _ = prepare_run_model(_demo_cfg(tmp_path, path=str(f), fit_hours=0.5))
    assert got is not None and got.source == "file" and got.origin == str(f)
    assert got.model.params == rm.model.params and got.model.valve == rm.model.valve
    assert got.valve_fit is not None and got.valve_fit.curve == rm.model.valve
    assert got.estimator_config().valve == rm.model.valve == got.leak_config().valve


def test_missing_model_file_is_one_line_exit_2(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(InputError, match="not found"):
        prepare_run_model(_demo_cfg(tmp_path, path=str(tmp_path / "nope.toml")))
    rc = main(["-q", "replay", str(DEMO), "--afap", "--model", str(tmp_path / "nope.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nope.toml" in err[0], err


def test_no_readable_input_means_warm_up_or_the_model_file(rm: RunModel, tmp_path: Path
                                                           ) -> None:
    """An injected tick source (tests) or a live feed: nothing to read ahead."""
    cfg = RunConfig(replay=ReplayOptions(file=str(tmp_path / "synth.csv")))
    assert resolve(cfg) is None  # the services warm up on the stream
    f = tmp_path / "m.toml"
    save_model(rm.model, f)
    got = resolve(with_model_options(cfg, path=str(f)))
    # the model file carries the valve statistics and noise of its own fit window
    assert got is not None and got.source == "file" and got.valve_fit == rm.valve_fit
    assert got.noise == rm.noise
    assert got.leak_config().valve == rm.leak_config().valve


def test_warm_up_identifies_from_the_first_window_of_samples() -> None:
    sim = with_sensor_noise(simulate(SimSpec(n=1500, seed=4, gt_amp_c=15.0)), 4)
    ss = samples(sim)
    w = warm_up(ModelOptions(fit_hours=1200 / 3600))
    got = [w.push(s) for s in ss]
    k = next(i for i, g in enumerate(got) if g is not None)
    assert ss[k].t_ns - ss[0].t_ns == 1200 * 10**9  # the first sample a window after
    assert all(g is None for g in got[k + 1:]) and w.done
    wm = got[k]
    assert wm is not None and wm.source == "fit"
    rm = RunModel.of_window(wm, w.origin, True)
    sig, t, V, Q = samples_to_arrays(ss[: k + 1])
    direct = identify_window(sig, t, V, Q, ModelOptions(fit_hours=1200 / 3600),
                             origin="the live feed")
    assert direct.sha256 == rm.sha256 and direct.to_prepared() == rm.to_prepared()
    assert np.array_equal(t, sim.t_ns[: k + 1])
    assert all(math.isclose(V[i, sig.index("T_sh_out")], sim.values["T_sh_out"][i])
               for i in range(0, k + 1, 97))


def test_valve_warnings_say_what_happened(rm: RunModel) -> None:
    # A fitted valve: no "not measured" warning; its standing flow judged or not, said once.
    assert rm.valve_fit is not None
    assert not any("u_cmd or m_spray not measured" in w for w in rm.warnings), rm.warnings
    credible = rm.valve_fit.zero_flow_credible
    said = [w for w in rm.warnings if w.startswith("valve: demand seen from")]
    assert len(said) == (1 if rm.valve_fit.extrapolated else 0)
    if said and not credible:  # through the origin, with the families that fit as well
        assert "no standing flow" in said[0] and "through the origin" in said[0]
    assert rm.judges_standing_flow == credible


def test_identification_beside_the_start_up_gives_the_same_model(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch
                                                                 ) -> None:
    """``prepare_run_model(startup=StartUp(meanwhile=...))``: the fit runs in a forked
    worker while ``meanwhile`` runs here; the model, its file and the progress lines are
    those of the fit in this process."""
    import services.runtime.startup as ms
    from services.runtime.forked import can_fork

    forks: list[int] = []
    real = ms.run_beside

    def spy(*a: object, **k: object) -> object:
        forks.append(1)
        return real(*a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(ms, "run_beside", spy)
    inline_lines: list[str] = []
    cfg1, rm1, _ = prepare_run_model(_demo_cfg(tmp_path, fit_hours=0.5), inline_lines.append)
    assert not forks  # no meanwhile: nothing to overlap, the fit runs here
    calls: list[int] = []
    lines: list[str] = []
    cfg2, rm2, secs = prepare_run_model(
        _demo_cfg(tmp_path, fit_hours=0.5), lines.append,
        startup=StartUp(meanwhile=lambda: calls.append(os.getpid())))
    assert calls == [os.getpid()] and forks == ([1] if can_fork() else [])
    assert rm1 is not None and rm2 is not None and secs > 0
    assert rm2.to_prepared() == rm1.to_prepared() and rm2.sha256 == rm1.sha256
    assert cfg2.model == cfg1.model
    assert lines == inline_lines and lines[0].startswith("identifying the model from")
    assert model_file_for(cfg2).read_text() == rm1.toml  # type: ignore[union-attr]
    # [services.model] worker = false keeps the fit here.
    forks.clear()
    calls.clear()
    _, rm3, _ = prepare_run_model(_demo_cfg(tmp_path, fit_hours=0.5, worker=False),
                                  startup=StartUp(meanwhile=lambda: calls.append(1)))
    assert forks == [] and calls == [1] and rm3 is not None and rm3.sha256 == rm1.sha256


def test_an_error_of_the_worker_is_the_error_of_the_command(tmp_path: Path) -> None:
    from services.runtime.forked import can_fork

    cfg = _demo_cfg(tmp_path, path=str(tmp_path / "missing.toml"))
    calls: list[int] = []
    with pytest.raises(InputError, match=r"missing\.toml: model file not found") as ei:
        prepare_run_model(cfg, startup=StartUp(meanwhile=lambda: calls.append(1)))
    # in the worker, the command's own start-up ran meanwhile; without one (another thread
    # of this test process running) the fit ran here first, and failed before it
    assert ei.value.file == str(tmp_path / "missing.toml") and calls == ([1] if can_fork()
                                                                          else [])


def test_startup_work_beside_the_fit_runs_in_the_worker_and_settles_here(tmp_path: Path
                                                                         ) -> None:
    from services.runtime.forked import can_fork

    order: list[str] = []
    settled: list[object] = []

    def beside(model: RunModel | None) -> tuple[int, str | None]:
        return os.getpid(), None if model is None else model.sha256

    su = StartUp(meanwhile=lambda: order.append("meanwhile"), beside=beside,
                 settle=settled.append)
    _, rm, _ = prepare_run_model(_demo_cfg(tmp_path, fit_hours=0.5), startup=su)
    assert rm is not None and order == ["meanwhile"] and len(settled) == 1
    pid, sha = settled[0]  # type: ignore[misc]
    assert sha == rm.sha256  # the model as the services will have it
    assert (pid != os.getpid()) == can_fork()
    # Without a model to resolve (no estimator, no detector): all three here, model None.
    settled.clear()
    cfg = with_model_options(_demo_cfg(tmp_path), fit_hours=0.5)
    cfg = replace(cfg, services_cfg={**cfg.services_cfg, "estimator": {"enabled": False},
                                     "leakage": {"enabled": False}})
    _, none, _ = prepare_run_model(cfg, startup=su)
    assert none is None and settled == [(os.getpid(), None)]
