"""The high-fidelity plant file (``--plant FILE.plant.toml``): exact round trips, clear
errors, and ``load_plant`` building the very plant the file describes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import ConfigError
from pipeline.plant import paramfile
from pipeline.plant.hifi import HifiParams, HifiPlant
from pipeline.plant.valve import ValveCurve
from services.stages.plant import load_plant

_FLOATS = [f.name for f in dataclasses.fields(HifiParams)
           if f.name not in ("valve", "n_segments", "seed")]


@st.composite
def _valves(draw: st.DrawFn) -> ValveCurve:
    steps = draw(st.lists(st.floats(1e-3, 5.0), min_size=1, max_size=20))
    rises = draw(st.lists(st.floats(0.0, 5.0), min_size=len(steps), max_size=len(steps)))
    d, q = [0.0], [draw(st.floats(0.0, 1.0))]
    for s, r in zip(steps, rises, strict=True):
        d.append(d[-1] + s)
        q.append(q[-1] + r)
    return ValveCurve(tuple(d), tuple(q))


@st.composite
def _params(draw: st.DrawFn) -> HifiParams:
    changes: dict[str, object] = {
        name: draw(st.floats(allow_nan=False, allow_infinity=False, width=64))
        for name in draw(st.sets(st.sampled_from(_FLOATS)))
    }
    changes["n_segments"] = draw(st.integers(1, 12))
    changes["seed"] = draw(st.integers(0, 2**63 - 1))
    changes["valve"] = draw(_valves())
    return dataclasses.replace(HifiParams(), **changes)  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None)
@given(_params())
def test_round_trip_gives_the_same_params_bit_for_bit(p: HifiParams) -> None:
    assert paramfile.loads(paramfile.dumps(p, {"seed": 10004, "kind": "leak"})) == p


def test_defaults_round_trip_through_a_file(tmp_path: Path) -> None:
    path = tmp_path / "x.plant.toml"
    paramfile.write(path, HifiParams())
    assert paramfile.is_plant_file(path)
    assert paramfile.load(path) == HifiParams()
    # A hand-written file with only a few parameters: the rest keep their defaults.
    path.write_text('format = "hrsg-plant"\n[hifi]\nmetal_kj_k = 21000\n')
    assert paramfile.load(path) == HifiParams(metal_kj_k=21000.0)


@pytest.mark.parametrize(("text", "where"), [
    ('format = "hrsg-plant"\n[hifi]\nua_gas = 1.0\n', ":3: hifi.ua_gas: unknown parameter"),
    ('format = "hrsg-plant"\n[hifi]\n\nn_segments = 2.5\n', ":4: hifi.n_segments: must be an"),
    ('format = "hrsg-plant"\n[hifi]\nmetal_kj_k = "big"\n', ":3: hifi.metal_kj_k: must be a"),
    ('format = "hrsg-plant"\n[hifi.valve]\ndemand = [0, 1]\nflow = [1, 0]\n',
     ":2: hifi.valve: valve curve flow must not decrease"),
    ('format = "hrsg-model"\n[params]\n', ":1: format: not a plant file"),
    ('format = "hrsg-plant"\nextra = 1\n', ":2: extra: unknown key"),
    ("format = [", "not a TOML plant file"),
])
def test_bad_files_name_file_line_and_key(tmp_path: Path, text: str, where: str) -> None:
    path = tmp_path / "bad.plant.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        paramfile.load(path)
    assert str(e.value).startswith(str(path))
    assert where in str(e.value)


def test_load_plant_builds_the_files_plant(tmp_path: Path) -> None:
    p = HifiParams(metal_kj_k=21000.0, pipe_steam_kg=1100.0, noise_spray_kg_s=0.08,
                   valve=ValveCurve((0.0, 10.0), (0.0, 12.0)), seed=7)
    path = tmp_path / "case.csv.plant.toml"
    paramfile.write(path, p)
    plant = load_plant(str(path))
    assert isinstance(plant, HifiPlant) and plant.params == p
    ref = HifiPlant(p)
    first = {"T_gt": 605.0, "m_steam": 66.0, "T_dsh_in": 424.0, "T_spray": 165.0,
             "u_cmd": 2.0, "P_gt": 152.0}
    assert plant.reset(first) == ref.reset(first)
    for k in range(30):
        d = {**first, "T_gt": 605.0 + 0.3 * k, "meter_offset_kg_s": 0.3 if k > 10 else 0.0}
        assert plant.step(2.5, d, 5.0) == ref.step(2.5, d, 5.0)
    # A fitted-model file is not a plant file (load_plant reads it as a fitted model:
    # tests/control_services/test_plant_service.py), nor is a missing one.
    model = tmp_path / "unit1.model.toml"
    model.write_text('format = "hrsg-model"\nversion = 1\n[params]\n')
    assert not paramfile.is_plant_file(model)
    assert not paramfile.is_plant_file(tmp_path / "missing.toml")
