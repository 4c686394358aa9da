"""Pure core of the HRSG steam-temperature pipeline.

Physics, historian parsing, estimator, leak detector, PINN, control law, KPIs and report.
Nothing here imports zenoh, mcap, argparse or reads the wall clock: every component is a
step over explicit state, ``step(state, inputs) -> (state, outputs)``.
"""

__version__ = "0.1.0"
