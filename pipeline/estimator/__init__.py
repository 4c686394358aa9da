"""State estimator: UKF on the paper's model with the leak state ``f`` (issue 4).

Step API (docs/internals.md)::

    cfg = EstimatorConfig(params=..., valve=...)
    state = init(cfg)
    state, out = step(cfg, state, sample.t_ns, sample.values, sample.quality)
    out.message(seq)            # messages.StateEstimate
"""

from pipeline.estimator.model import MEASUREMENTS, STATE_NAMES, Held, fx, hx
from pipeline.estimator.noise import measurement_noise_std
from pipeline.estimator.ukf import (
    EstimateOut,
    EstimatorConfig,
    EstimatorState,
    floor_eigenvalues,
    held_inputs,
    init,
    predict,
    step,
    update,
)

__all__ = [
    "MEASUREMENTS",
    "STATE_NAMES",
    "EstimateOut",
    "EstimatorConfig",
    "EstimatorState",
    "Held",
    "floor_eigenvalues",
    "fx",
    "held_inputs",
    "hx",
    "init",
    "measurement_noise_std",
    "predict",
    "step",
    "update",
]
