"""Spray-valve leak detector (issue 4): valve-curve identification, CUSUM, cause, alarms.

Step API (docs/internals.md)::

    fit = fit_valve_curve(demand, flow, usable, period_s=1.0)
    cfg = LeakConfig.from_fit(fit, params=...)
    state = init(cfg)
    state, out = step(cfg, state, s.t_ns, s.values, s.quality, est_leak_kg_s, est_leak_var)
    out.message(seq); out.events          # messages.LeakStatus, messages.Event
    state, events = acknowledge(cfg, state, t_ns)    # shelve(cfg, state, t_ns, until_t_ns)
"""

from pipeline.leakage import cusum
from pipeline.leakage.alarm import AlarmConfig, AlarmState
from pipeline.leakage.detector import (
    DetectorState,
    LeakConfig,
    LeakOut,
    acknowledge,
    init,
    shelve,
    step,
    thermal_water,
    unshelve,
)
from pipeline.leakage.valvefit import ValveFit, fit_valve_curve, lagged_demand, long_run_std

__all__ = [
    "AlarmConfig",
    "AlarmState",
    "DetectorState",
    "LeakConfig",
    "LeakOut",
    "ValveFit",
    "acknowledge",
    "cusum",
    "fit_valve_curve",
    "init",
    "lagged_demand",
    "long_run_std",
    "shelve",
    "step",
    "thermal_water",
    "unshelve",
]
