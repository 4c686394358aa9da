"""The start-up of a run (services.runtime.registry.prewarm and .precompute): what the
services of a run import, and compute, ahead of building them."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import RECORDINGS

DEMO = RECORDINGS / "demo" / "demo-leak-ramp6.csv"

_SCRIPT = """
import json, sys
from services.runtime import registry
from services.runtime.config import RunConfig, ReplayOptions
cfg = RunConfig(replay=ReplayOptions(file=sys.argv[1]), controller=sys.argv[2],
                mode=sys.argv[3])
before = {m: m in sys.modules for m in ("torch", "scipy.optimize")}
registry.prewarm(cfg)
print(json.dumps({"before": before, "services": list(registry.selected(cfg)),
                  "after": {m: m in sys.modules for m in ("torch", "scipy.optimize")},
                  "tables_cached": int("iapws" in sys.modules)}))
"""


def _prewarm(controller: str, mode: str) -> dict[str, object]:
    p = subprocess.run([sys.executable, "-c", _SCRIPT, str(DEMO), controller, mode],
                       capture_output=True, text=True, check=True)
    out: dict[str, object] = json.loads(p.stdout)
    return out


def test_the_twin_with_the_pinn_imports_torch_and_leaves_scipy_to_the_worker() -> None:
    got = _prewarm("proposed", "twin")
    assert got["before"] == {"torch": False, "scipy.optimize": False}
    assert "gains" in got["services"] and "plant" in got["services"]  # type: ignore[operator]
    # torch here; scipy and the steam tables are precompute()'s, in the worker
    assert got["after"] == {"torch": True, "scipy.optimize": False}
    assert got["tables_cached"] == 0


def test_a_run_without_the_pinn_or_the_twin_does_not_import_torch() -> None:
    got = _prewarm("baseline", "shadow")
    assert "gains" not in got["services"]  # type: ignore[operator]
    assert got["after"]["torch"] is False  # type: ignore[index]
    assert got["tables_cached"] == 0


def test_precomputed_results_handed_to_the_services_are_what_they_would_derive() -> None:
    """registry.precompute (the worker's part), pickled as it crosses, handed to
    registry.build: the plant gets the steam tables built there, the detector the CUSUM
    threshold derived there, and both equal what each would derive itself."""
    import pickle

    from pipeline.leakage import cusum
    from pipeline.plant.hifi import HifiParams
    from pipeline.plant.steam import _build_tables
    from services.runtime import registry
    from services.runtime.config import ReplayOptions, RunConfig
    from services.stages.leakage import threshold_key
    from services.stages.model import prepare_run_model
    from services.transport.bus import InMemoryBus
    from services.transport.clock import ManualClock

    cfg = RunConfig(replay=ReplayOptions(file=str(DEMO)), controller="proposed", mode="twin")
    cfg, rm, _ = prepare_run_model(cfg)
    assert rm is not None
    cfg = RunConfig(**{**cfg.__dict__, "services": registry.selected(cfg)})
    done = pickle.loads(pickle.dumps(registry.precompute(cfg, rm)))  # as it crosses
    assert set(done) == {"plant", "leakage"}
    p = HifiParams()
    fresh = _build_tables(p.p_steam_bar, p.p_spray_bar)
    assert pickle.dumps(done["plant"]) == pickle.dumps(fresh)
    lc = rm.leak_config()
    assert done["leakage"].key == threshold_key(lc)
    assert done["leakage"].h == cusum._threshold(*done["leakage"].key) == lc.threshold()
    bus, clock = InMemoryBus(), ManualClock()
    plant = registry.build("plant", cfg, bus, clock, done)
    assert plant.twin.plant.tables is done["plant"]  # type: ignore[attr-defined]
    leak = registry.build("leakage", cfg, bus, clock, done)
    assert leak.state.h == done["leakage"].h  # type: ignore[attr-defined]
    # a threshold of another configuration is not taken: derived again
    other = pickle.loads(pickle.dumps(done))
    other["leakage"] = type(done["leakage"])((1.0, 2.0, 3.0, 4.0), -1.0)
    again = registry.build("leakage", cfg, bus, clock, other)
    assert again.state.h == lc.threshold()  # type: ignore[attr-defined]
