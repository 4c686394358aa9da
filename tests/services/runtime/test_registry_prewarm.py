"""services.runtime.registry.prewarm: what the services of a run import, ahead of building them."""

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
from pipeline.plant.steam import cached_steam_tables
print(json.dumps({"before": before, "services": list(registry.selected(cfg)),
                  "after": {m: m in sys.modules for m in ("torch", "scipy.optimize")},
                  "tables_cached": len(cached_steam_tables())}))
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


def test_precomputed_results_installed_here_are_what_the_services_would_derive() -> None:
    """registry.precompute (the worker's part) then registry.install: the plant's steam
    tables and the detector's CUSUM threshold cached here are those built here."""
    import pickle

    from pipeline.leakage import cusum
    from pipeline.plant.hifi import HifiParams
    from pipeline.plant.steam import _build_tables, steam_tables
    from services.runtime import registry
    from services.runtime.config import ReplayOptions, RunConfig
    from services.stages.model import prepare_run_model

    cfg = RunConfig(replay=ReplayOptions(file=str(DEMO)), controller="proposed", mode="twin")
    cfg, rm, _ = prepare_run_model(cfg)
    assert rm is not None
    done = pickle.loads(pickle.dumps(registry.precompute(cfg, rm)))  # as it crosses
    assert set(done) == {"plant", "leakage"}
    p = HifiParams()
    fresh = _build_tables(p.p_steam_bar, p.p_spray_bar)
    assert pickle.dumps(done["plant"]) == pickle.dumps(fresh)
    registry.install(cfg, done)
    assert pickle.dumps(steam_tables(p.p_steam_bar, p.p_spray_bar)) == pickle.dumps(fresh)
    lc = rm.leak_config()
    key = (cusum.arl0_ticks(lc.false_alarms_per_day, lc.period_s), lc.nu, lc.sigma_kg_s,
           lc.sigma_lr)
    assert done["leakage"][key] == cusum._threshold(*key) == lc.threshold()
