"""Model identification (``hrsg fit``): physical parameters, valve, NARX correction.

```python
result = fit_ticks(signals, t_ns, values, quality, FitOptions(), progress)  # arrays in
result = fit_batches(batches)          # the historian reader's TickBatch list
save_model(result.model, "model.toml"); model = load_model("model.toml")
model.params (PaperParams), model.valve (ValveCurve | None), model.narx (hook | None)
report_text(result.report)             # result.report is the JSON form
plant = FittedPlant.from_file("model.toml")   # DESIGN section 4 plant protocol
```
"""

from pipeline.identify.data import Exclusions, FitData, WindowOptions, prepare
from pipeline.identify.fit import (
    FitOptions,
    FitResult,
    NarxOptions,
    fit_batches,
    fit_ticks,
)
from pipeline.identify.modelfile import (
    FittedModel,
    load_model,
    model_from_toml,
    model_to_toml,
    save_model,
)
from pipeline.identify.narx import LaggedDisturbances, NarxLags, NarxModel
from pipeline.identify.physics import PhysicsOptions
from pipeline.identify.report import report_text
from pipeline.identify.twin import FittedPlant, ModelState, model_step

__all__ = [
    "Exclusions",
    "FitData",
    "FitOptions",
    "FitResult",
    "FittedModel",
    "FittedPlant",
    "LaggedDisturbances",
    "ModelState",
    "NarxLags",
    "NarxModel",
    "NarxOptions",
    "PhysicsOptions",
    "WindowOptions",
    "fit_batches",
    "fit_ticks",
    "load_model",
    "model_from_toml",
    "model_step",
    "model_to_toml",
    "prepare",
    "report_text",
    "save_model",
]
