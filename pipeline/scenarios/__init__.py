"""Named scenarios of the simulated unit and the historian-export writer (``hrsg simulate``).

```python
result = simulate_scenario("leak-persistent", hours=2, seed=1)   # SimResult, arrays
write_export(result, Path("demo.csv"), fmt="long")               # + .tags.toml, .truth.csv
```
"""

from __future__ import annotations

from pipeline.scenarios.catalog import SCENARIOS, build_spec, scenario_names
from pipeline.scenarios.sim import Progress, run
from pipeline.scenarios.spec import TRUTH_COLUMNS, ScenarioSpec, SensorFault, SimResult

__all__ = [
    "SCENARIOS",
    "TRUTH_COLUMNS",
    "Progress",
    "ScenarioSpec",
    "SensorFault",
    "SimResult",
    "build_spec",
    "run",
    "scenario_names",
    "simulate_scenario",
]


def simulate_scenario(
    name: str, hours: float | None = None, seed: int = 0, progress: Progress | None = None
) -> SimResult:
    """Build scenario ``name`` (``hours`` None = its default) and simulate it in closed loop
    with the plant's DCS baseline controller; raises InputError for an unknown name."""
    return run(build_spec(name, hours, seed), progress=progress)
