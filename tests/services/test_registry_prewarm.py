"""services.registry.prewarm: what the services of a run import, ahead of building them."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import RECORDINGS

DEMO = RECORDINGS / "demo" / "demo-leak-ramp6.csv"

_SCRIPT = """
import json, sys
from services import registry
from services.config import RunConfig, ReplayOptions
cfg = RunConfig(replay=ReplayOptions(file=sys.argv[1]), controller=sys.argv[2],
                mode=sys.argv[3])
before = {m: m in sys.modules for m in ("torch", "scipy.optimize")}
registry.prewarm(cfg)
from pipeline.plant.steam import steam_tables
print(json.dumps({"before": before, "services": list(registry.selected(cfg)),
                  "after": {m: m in sys.modules for m in ("torch", "scipy.optimize")},
                  "tables_cached": steam_tables.cache_info().currsize}))
"""


def _prewarm(controller: str, mode: str) -> dict[str, object]:
    p = subprocess.run([sys.executable, "-c", _SCRIPT, str(DEMO), controller, mode],
                       capture_output=True, text=True, check=True)
    out: dict[str, object] = json.loads(p.stdout)
    return out


def test_the_twin_with_the_pinn_imports_torch_scipy_and_builds_the_steam_tables() -> None:
    got = _prewarm("proposed", "twin")
    assert got["before"] == {"torch": False, "scipy.optimize": False}
    assert "gains" in got["services"] and "plant" in got["services"]  # type: ignore[operator]
    assert got["after"] == {"torch": True, "scipy.optimize": True}
    assert got["tables_cached"] == 1


def test_a_run_without_the_pinn_or_the_twin_does_not_import_torch() -> None:
    got = _prewarm("baseline", "shadow")
    assert "gains" not in got["services"]  # type: ignore[operator]
    assert got["after"]["torch"] is False  # type: ignore[index]
    assert got["tables_cached"] == 0
