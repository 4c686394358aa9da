"""A simulated normal day replayed as ``hrsg replay`` sets it up: no leak alarm.

The day has no fault (its truth file says so). The model is identified from the export's
first 6 h (``prepare_run_model``), which are a night with the spray valve shut and one
opening ramp; the evening peak then takes the demand well beyond that window. The valve lag
identified from such a window was 60 s (the plant's actuator: 3 s), and the evening ramp
confirmed a leak at 16.6 h (benchmarks/run_all.py's 24 h run).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import estimator as est
from pipeline import leakage
from pipeline.errors import InputError
from pipeline.plant.hifi import HifiParams
from pipeline.scenarios import build_spec
from pipeline.scenarios import run as simulate_spec
from pipeline.scenarios.export import write_export
from pipeline.signals import QUALITIES
from services.runtime.config import ReplayOptions, RunConfig
from services.stages.model import prepare_run_model
from services.storage.sources import open_source

pytestmark = pytest.mark.slow  # 24 h simulated and replayed: about a minute


def test_a_normal_day_identified_from_its_first_hours_raises_no_leak(tmp_path: Path) -> None:
    csv = tmp_path / "normal-day-24h.csv"
    spec = build_spec("normal-day", 24.0, 0)
    summary = write_export(simulate_spec(spec), csv, "long")
    truth = pd.read_csv(summary.truth_path)
    assert truth["leak_kg_s"].max() == 0.0  # the premise: no leak all day

    cfg = RunConfig(replay=ReplayOptions(file=str(csv), afap=True, progress=False),
                    services=("replay", "estimator", "leakage"))
    cfg, rm, _ = prepare_run_model(cfg)
    assert rm is not None and rm.valve_fit is not None
    ecfg, lcfg = rm.estimator_config(), rm.leak_config()

    es, ls = est.init(ecfg), leakage.init(lcfg)
    qname = np.array(QUALITIES, dtype=object)
    opened = open_source(str(csv), None, cfg.unit)
    src = opened.open()
    kinds: list[tuple[float, str]] = []
    ticks = 0
    t0: int | None = None
    try:
        for b in src.iter_batches(max_ticks=4096):
            vals = [[None if x != x else x for x in row] for row in b.values.tolist()]
            quals = qname[b.quality].tolist()
            for t, v, q in zip(b.t_ns.tolist(), vals, quals, strict=True):
                t0 = t if t0 is None else t0
                values, quality = dict(zip(b.signals, v, strict=True)), dict(
                    zip(b.signals, q, strict=True))
                f: float | None = None
                var: float | None = None
                try:
                    es, eo = est.step(ecfg, es, t, values, quality)
                    f, var = eo.leak_kg_s, eo.var_leak
                except (InputError, ValueError, ArithmeticError):
                    pass  # as the estimator service: no estimate for this tick
                ls, lo = leakage.step(lcfg, ls, t, values, quality, f, var)
                kinds += [((e.t_ns - t0) / 3.6e12, e.kind) for e in lo.events]
                ticks += 1
    finally:
        close = getattr(src, "close", None)
        if close is not None:
            close()
        opened.close()
    assert ticks == 86400
    leak_events = [(h, k) for h, k in kinds if k in ("leak.confirmed", "leak.suspected")]
    assert not leak_events, leak_events
    # The valve answers its demand in seconds (actuator lag, meter damping); what the fit
    # finds may be longer (the archive's reconstruction of the demand), not minutes.
    p = HifiParams()
    assert rm.valve_fit.lag_s <= 4 * (p.valve_tau_s + p.meter_tau_s)
