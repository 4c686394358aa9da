"""Leak vs meter offset on the high-fidelity plant, with the model identified from the data
(issue 15, Deliver 6).

Each run is a random unit of :mod:`pipeline.scenarios.randomized` (IAPWS mixing, transport
delay, sensor lags, its own valve characteristic and meter noise) under its DCS, with the
faults set here. The valve curve and the detector's configuration come from
:func:`pipeline.identify.window.identify` on the first hour, as ``hrsg replay`` does; the
detector then runs tick by tick over the whole run. What must hold is physics: a meter offset
is not water, so the DSH energy balance does not see it and it is never a leak; a leak is
water, which the balance sees.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.identify.window import BALANCE_TOL_KG_S, identify
from pipeline.leakage import LeakConfig, init, step
from pipeline.messages import LeakStatus
from pipeline.scenarios import randomized

FIT_H = 1.0  # identification window [h]
HOURS = 2.25  # run length [h]


def _run(seed: int, offset: float = 0.0, offset_on_s: float | None = None,
         leak: float = 0.0, leak_on_s: float | None = None
         ) -> tuple[np.ndarray, list[LeakStatus], float, float | None]:
    """(t [s], statuses, meter offset identified, balance reference) of one run."""
    c = replace(randomized.case(seed), hours=HOURS, offset_kg_s=offset,
                offset_onset_s=offset_on_s, leak_kg_s=leak, leak_onset_s=leak_on_s,
                leak_rise_s=0.0)
    res = randomized.simulate(c)
    sig = tuple(res.measured)
    values = np.column_stack([res.measured[s] for s in sig])
    quality = np.zeros(values.shape, dtype=np.int8)  # Q_GOOD
    n_fit = round(FIT_H * 3600)
    wm = identify(sig, res.t_ns[:n_fit], values[:n_fit], quality[:n_fit], origin="test",
                  valve_full_scale=10.0)
    assert wm.valve_fit is not None
    cfg = LeakConfig.from_fit(wm.valve_fit, params=wm.model.params, period_s=wm.period_s,
                              balance_ref_kg_s=wm.balance_ref_kg_s)
    st = init(cfg)
    out: list[LeakStatus] = []
    for k in range(len(res.t_ns)):
        st, o = step(cfg, st, int(res.t_ns[k]), dict(zip(sig, values[k].tolist(),
                                                         strict=True)), {})
        out.append(o.status)
    t = (res.t_ns - res.t_ns[0]) * 1e-9
    return t, out, wm.meter_offset_kg_s, wm.balance_ref_kg_s


def _share(out: list[LeakStatus], t: np.ndarray, after_s: float, cause: str) -> float:
    sel = [s.cause == cause for s, tt in zip(out, t, strict=True) if tt >= after_s]
    return float(np.mean(sel))


# seeds: a plant whose valve works in a narrow band (3), one held shut (13), a wide band (23)
@pytest.mark.parametrize(("seed", "offset"), [(3, 0.3), (13, -0.3), (23, 0.27)])
def test_an_offset_present_from_the_start_is_a_meter_offset_never_a_leak(seed: int,
                                                                          offset: float) -> None:
    t, out, found, ref = _run(seed, offset=offset, offset_on_s=0.0)
    # the identification sees it against the energy balance (no change point can)
    assert found == pytest.approx(offset, abs=BALANCE_TOL_KG_S / 2)
    assert ref == 0.0
    assert not any(s.state == "confirmed" for s in out)
    assert _share(out, t, 600.0, "meter_offset") >= 0.8
    late = [s.meter_offset_kg_s for s, tt in zip(out, t, strict=True)
            if tt >= 600.0 and s.meter_offset_kg_s is not None]
    assert float(np.median(late)) == pytest.approx(offset, abs=0.1)


def test_a_healthy_meter_is_not_called_offset_and_raises_nothing() -> None:
    t, out, found, ref = _run(23)
    assert found == 0.0 and ref is not None and abs(ref) <= BALANCE_TOL_KG_S
    assert not any(s.state == "confirmed" for s in out)
    assert _share(out, t, 0.0, "meter_offset") <= 0.05


@pytest.mark.parametrize(("seed", "leak"), [(3, 0.45), (23, 0.4)])
def test_a_leak_on_a_meter_with_an_offset_is_confirmed_as_a_leak(seed: int, leak: float
                                                                 ) -> None:
    on = 1.5 * 3600.0
    t, out, found, _ = _run(seed, offset=0.3, offset_on_s=0.0, leak=leak, leak_on_s=on)
    assert found == pytest.approx(0.3, abs=BALANCE_TOL_KG_S / 2)
    before = [s for s, tt in zip(out, t, strict=True) if tt < on]
    assert not any(s.state == "confirmed" for s in before)
    conf = [tt for s, tt in zip(out, t, strict=True) if tt >= on and s.state == "confirmed"]
    assert conf and conf[0] - on <= 120.0
    last = out[-1]
    assert last.cause == "leak"
    # the offset is reported beside the leak, and the leak sized without it
    assert last.meter_offset_kg_s == pytest.approx(0.3, abs=0.1)
    assert last.leak_kg_s == pytest.approx(leak, rel=0.2)


@pytest.mark.parametrize(("seed", "leak"), [(3, 0.45), (23, 0.4)])
def test_an_offset_that_comes_during_a_leak_is_reported_beside_it(seed: int, leak: float
                                                                  ) -> None:
    on, off_on = 1.25 * 3600.0, 1.75 * 3600.0
    t, out, _, _ = _run(seed, offset=0.3, offset_on_s=off_on, leak=leak, leak_on_s=on)
    conf = [tt for s, tt in zip(out, t, strict=True) if tt >= on and s.state == "confirmed"]
    assert conf and conf[0] - on <= 120.0
    last = out[-1]
    assert last.state == "confirmed" and last.cause == "leak"
    assert last.meter_offset_kg_s == pytest.approx(0.3, abs=0.1)
    assert last.leak_kg_s == pytest.approx(leak, rel=0.2)  # not leak + offset


def test_a_leak_after_a_negative_offset_is_confirmed_on_the_corrected_meter() -> None:
    # The meter starts reading 0.4 kg/s low after the identification; half an hour later a
    # leak no larger than the offset comes: on the raw meter it only brings the reading back
    # towards the valve curve. The offset, held with the water unchanged, becomes the meter's
    # zero, so the leak is seen, confirmed on the balance and sized without the offset.
    off_on, on = 1.1 * 3600.0, 1.6 * 3600.0
    seed, leak = 23, 0.35  # a wide band (the shut-valve plant, seed 13, the same: 0.3 kg/s)
    t, out, _, _ = _run(seed, offset=-0.4, offset_on_s=off_on, leak=leak, leak_on_s=on)
    before = [s for s, tt in zip(out, t, strict=True) if tt < on]
    assert not any(s.state == "confirmed" for s in before)
    held = [s for s, tt in zip(out, t, strict=True) if off_on + 900.0 <= tt < on]
    assert all(s.state == "suspected" and s.cause == "meter_offset" for s in held)
    assert float(np.median([s.meter_offset_kg_s for s in held])) == pytest.approx(-0.4,
                                                                                  abs=0.1)
    conf = [tt for s, tt in zip(out, t, strict=True) if tt >= on and s.state == "confirmed"]
    assert conf and conf[0] - on <= 120.0
    last = out[-1]
    assert last.state == "confirmed" and last.cause == "leak"
    assert last.leak_kg_s == pytest.approx(leak, rel=0.2)
    assert last.meter_offset_kg_s == pytest.approx(-0.4, abs=0.1)
