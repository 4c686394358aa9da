"""Real plant data: the Xin'an CFB boiler export through the historian reader and tag map.

The spray meter reads about 1.8 t/h (0.5 kg/s) with the valve nearly shut. The detector
must report that standing flow as a suspected leak or meter offset, with its size; without
DSH temperatures it cannot tell which, so it must not confirm a leak alarm. The estimator
runs on the paper model's default parameters (this is a CFB boiler, not an HRSG: the model
is far off) and must stay finite.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pipeline import estimator as est
from pipeline.historian import Q_GOOD, Q_SUBSTITUTED, load_tagmap, open_historian
from pipeline.leakage import LeakConfig, fit_valve_curve, init, step
from pipeline.signals import QUALITIES
from tests.conftest import RECORDINGS


@pytest.fixture(scope="module")
def ticks() -> tuple[tuple[str, ...], np.ndarray, np.ndarray,
                                                    np.ndarray]:
    from tests.conftest import XINAN_CSV

    if not XINAN_CSV.exists():
        pytest.fail(f"real plant data missing: {XINAN_CSV} (expected ../shared/data)")
    tagmap = load_tagmap(RECORDINGS / "tagmaps" / "xinan-cfb.toml")
    t, vals, qual = [], [], []
    with open_historian(Path(XINAN_CSV), tagmap) as reader:
        for batch in reader.iter_batches(max_ticks=4096):
            signals = batch.signals
            t.append(batch.t_ns)
            vals.append(batch.values)
            qual.append(batch.quality)
    return signals, np.concatenate(t), np.concatenate(vals), np.concatenate(qual)


def test_standing_spray_flow_is_reported_as_suspected_leak_with_its_size(ticks) -> None:
    signals, t_ns, values, quality = ticks
    col = {s: i for i, s in enumerate(signals)}
    u = values[:, col["u_cmd"]]
    m = values[:, col["m_spray"]]
    good = np.isin(quality, (Q_GOOD, Q_SUBSTITUTED))
    usable = good[:, col["u_cmd"]] & good[:, col["m_spray"]]
    fs = load_tagmap(RECORDINGS / "tagmaps" / "xinan-cfb.toml").signals["u_cmd"].full_scale_kg_s
    fit = fit_valve_curve(u, m, usable, period_s=30.0, full_scale=fs)
    assert fit.extrapolated and 0.3 <= fit.zero_flow_kg_s <= 0.7
    assert fit.zero_flow_credible  # beyond the installed characteristic's spread

    lcfg = LeakConfig.from_fit(fit, period_s=30.0)
    ecfg = est.EstimatorConfig(valve=fit.curve, valve_lag_s=fit.lag_s)
    es = est.init(ecfg)
    ls = init(lcfg)
    names = list(signals)
    qnames = np.array(QUALITIES)
    leak_sizes, states, causes, kinds = [], [], set(), []
    for k in range(len(t_ns)):
        row = values[k]
        v = {n: (None if math.isnan(row[i]) else float(row[i])) for i, n in enumerate(names)}
        q = dict(zip(names, qnames[quality[k]].tolist(), strict=True))
        es, eo = est.step(ecfg, es, int(t_ns[k]), v, q)
        assert all(math.isfinite(x) for x in (eo.x1, eo.x2, eo.leak_kg_s, eo.var_x1,
                                              eo.var_x2, eo.var_leak))
        ls, out = step(lcfg, ls, int(t_ns[k]), v, q, eo.leak_kg_s, eo.var_leak)
        s = out.status
        states.append(s.state)
        kinds += [e.kind for e in out.events]
        if s.state == "suspected":
            leak_sizes.append(s.meter_offset_kg_s if s.cause == "meter_offset" else s.leak_kg_s)
            causes.add(s.cause)
    assert "confirmed" not in states  # temperatures cannot tell leak from meter offset here
    frac = states.count("suspected") / len(states)
    assert frac > 0.9, frac
    # no DSH outlet temperature: water or meter offset cannot be told, the cause unresolved
    assert causes == {"unresolved"} or causes <= {"leak", "unresolved"}
    assert "unresolved" in causes
    assert 0.3 <= float(np.median(leak_sizes)) <= 0.6
    assert kinds[0] == "leak.unresolved"  # at once: no temperature could ever tell
