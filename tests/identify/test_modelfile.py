"""The model file: exact round trips (hypothesis), the NARX term surviving the trip, and a
clear InputError for a malformed file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.identify import (
    FittedModel,
    load_model,
    model_from_toml,
    model_to_toml,
    save_model,
)
from pipeline.identify.narx import train_lm
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(K2=finite, g1=finite, h=finite, ua=finite, ci=finite, period=st.floats(0.1, 60.0),
       src=st.text(max_size=30))
def test_round_trip_is_exact(K2: float, g1: float, h: float, ua: float, ci: float,
                             period: float, src: str) -> None:
    m = FittedModel(
        params=PaperParams(K2=K2, g1=g1, h_evap_c=h, ua=ua),
        valve=ValveCurve((0.0, 1.0, 5.0), (0.0, 0.5, 4.0)),
        period_s=period,
        defaults={"T_spray": 165.0},
        ci95={"K2": ci, "g1": float("nan")},  # NaN is dropped, not written
        identified={"K2": True},
        fixed={"K1": "scale"},
        metrics={"physics_free_run_x1_rmse": 0.3},
        meta={"source": src, "excluded_ticks": {"gap": 3}},
    )
    back = model_from_toml(model_to_toml(m))
    assert back.params == m.params
    assert back.valve == m.valve
    assert back.period_s == period
    assert dict(back.ci95) == {"K2": ci}
    assert back.fixed == {"K1": "scale"} and back.identified == {"K2": True}
    assert back.meta["source"] == src and back.meta["excluded_ticks"] == {"gap": 3}


def test_narx_survives_the_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    z = np.stack([470 + rng.normal(0, 3, 500), rng.uniform(0, 5, 500), rng.uniform(0, 5, 500)])
    net = train_lm(z, 0.01 * np.tanh(z[1] - 2), (1,), (0, 4), 1.0, max_nfev=10)
    m = FittedModel(params=PaperParams(), narx=net)
    path = tmp_path / "model.toml"
    save_model(m, path)
    back = load_model(path)
    assert back.narx is not None
    assert np.array_equal(back.narx.evaluate(z), net.evaluate(z))
    assert back.narx.x2_lags == (1,) and back.narx.w_lags == (0, 4)


@pytest.mark.parametrize(
    "text, what",
    [
        ("not toml = = 1", "not a TOML"),
        ('format = "other"\nversion = 1\n[params]\n', "not an hrsg model"),
        ('format = "hrsg-model"\nversion = 9\n[params]\n', "version"),
        ('format = "hrsg-model"\nversion = 1\n[params]\nK9 = 1.0\n', "K9"),
        ('format = "hrsg-model"\nversion = 1\n[params]\n[valve]\ndemand = [0.0, 0.0]\n'
         "flow = [0.0, 1.0]\n", "valve"),
        ('format = "hrsg-model"\nversion = 1\n[params]\n[narx]\nx2_lags = [1]\n', "narx"),
    ],
)
def test_malformed_file_is_an_input_error(tmp_path: Path, text: str, what: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=what) as exc:
        load_model(path)
    assert str(path) in str(exc.value)
