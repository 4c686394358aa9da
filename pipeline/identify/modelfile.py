"""The fitted-model file: one TOML file the estimator, the PINN's physics loss and the twin load.

Layout (every table but ``[params]`` optional; units in the comments the writer emits)::

    format = "hrsg-model"            # fixed
    version = 1                      # file layout version
    [meta]                           # where the model comes from
    [params]                         # PaperParams fields (pipeline.plant.model)
    [ci95]                           # 95 % half-widths of identified parameters
    [identified]                     # parameter -> true when the data determine it
    [fixed]                          # parameter -> why it was held at the prior
    [defaults]                       # disturbance values to use when a signal is missing
    [valve]                          # demand = [...], flow = [...]  (ValveCurve)
    [valve_fit]                      # the valve's lag, residual scales, standing flow and
                                     # installed characteristic on the fit window
                                     # (pipeline.leakage.valvefit.valve_fit_to_dict)
    [noise]                          # measurement noise std of T_sh_out, T_dsh_out, m_spray
    [narx]                           # NarxModel.as_dict()
    [metrics]                        # held-out figures of the fit report

The model's input ``u`` is water through the valve (kg/s), ``u + f`` the water sprayed; to
drive the model from a DCS demand, pass the demand through ``valve.flow_at`` first.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from pipeline import __version__
from pipeline.errors import InputError
from pipeline.identify.narx import NarxModel
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve

FORMAT = "hrsg-model"
VERSION = 1


@dataclass(frozen=True)
class FittedModel:
    """A model identified by ``hrsg fit`` (or built by hand: every field but params defaults).

    ``narx`` is callable with :func:`pipeline.plant.model.derivatives`' ``narx`` hook
    signature; see :mod:`pipeline.identify.narx` for its history.
    """

    params: PaperParams
    valve: ValveCurve | None = None  # installed characteristic u_cmd [kg/s] -> flow [kg/s]
    narx: NarxModel | None = None  # dx2 correction, or None (physics only)
    period_s: float = 1.0  # tick of the data the model was fitted on [s]
    defaults: Mapping[str, float] = field(default_factory=dict)  # signal -> value when missing
    ci95: Mapping[str, float] = field(default_factory=dict)  # parameter -> 95 % half-width
    identified: Mapping[str, bool] = field(default_factory=dict)  # parameter -> determined
    fixed: Mapping[str, str] = field(default_factory=dict)  # parameter -> why held
    metrics: Mapping[str, float] = field(default_factory=dict)  # held-out errors [degC]
    meta: Mapping[str, Any] = field(default_factory=dict)  # source, window, counts, version
    # Extensions (issue 15): what a replay with this model as the unit's reference takes
    # from it instead of measuring on the file it replays.
    valve_fit: Mapping[str, Any] = field(default_factory=dict)  # valve statistics of the fit
    noise: Mapping[str, float] = field(default_factory=dict)  # measurement noise std

    def default(self, signal: str, fallback: float) -> float:
        """The value to use for a missing disturbance signal."""
        return float(self.defaults.get(signal, fallback))


def _finite(d: Mapping[str, float]) -> dict[str, float]:
    return {k: float(v) for k, v in d.items() if math.isfinite(float(v))}


def _clean(v: Any) -> Any:
    """TOML has no null: drop None values, recursively; tuples become lists."""
    if isinstance(v, Mapping):
        return {str(k): _clean(x) for k, x in v.items() if x is not None}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v if x is not None]
    return v


def model_to_toml(model: FittedModel) -> str:
    """The TOML text of a model (see the module docstring)."""
    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "meta": _clean({"written_by": f"hrsg {__version__}", **dict(model.meta)}),
        "period_s": float(model.period_s),
        "params": model.params.as_dict(),
    }
    if model.ci95:
        doc["ci95"] = _finite(model.ci95)
    if model.identified:
        doc["identified"] = {k: bool(v) for k, v in model.identified.items()}
    if model.fixed:
        doc["fixed"] = {k: str(v) for k, v in model.fixed.items()}
    if model.defaults:
        doc["defaults"] = _finite(model.defaults)
    if model.valve is not None:
        doc["valve"] = {"demand": list(model.valve.demand), "flow": list(model.valve.flow)}
    if model.narx is not None:
        doc["narx"] = model.narx.as_dict()
    if model.metrics:
        doc["metrics"] = _finite(model.metrics)
    if model.valve_fit:
        doc["valve_fit"] = _clean(dict(model.valve_fit))
    if model.noise:
        doc["noise"] = _finite(model.noise)
    head = (
        "# hrsg fitted model (DESIGN section 5). Units: K1 [kg/s per unit of d1 * degC],\n"
        "# K2 [1/kg], K3 [1/kg], d1_0/d3 [kg/s*degC], g1 [kg/s], T_gt0/d4_0/h_evap_c/t_ref\n"
        "# [degC], g4 [-], m_in [kg], ua [kg/s], u_max [kg/s]; valve demand/flow [kg/s];\n"
        "# narx output [degC/s]; metrics [degC]. Load with pipeline.identify.load_model.\n"
    )
    return head + tomli_w.dumps(doc)


def save_model(model: FittedModel, path: str | Path) -> None:
    """Write ``model`` to ``path`` as TOML (atomically: a temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(model_to_toml(model), encoding="utf-8")
    tmp.replace(path)


def model_from_toml(text: str, *, path: str | None = None) -> FittedModel:
    """Parse a model file's text; raises InputError naming the file and the problem."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not a TOML model file: {exc}", file=path) from None
    if doc.get("format") != FORMAT:
        raise InputError(f"not an hrsg model file (format = {doc.get('format')!r})", file=path)
    if doc.get("version") != VERSION:
        raise InputError(f"model file version {doc.get('version')!r} not supported", file=path)
    try:
        params = PaperParams.from_dict(dict(doc["params"]))
    except KeyError as exc:
        raise InputError(f"[params]: {exc.args[0]}", file=path) from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"[params]: {exc}", file=path) from None
    valve = None
    if "valve" in doc:
        try:
            valve = ValveCurve(
                tuple(float(v) for v in doc["valve"]["demand"]),
                tuple(float(v) for v in doc["valve"]["flow"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"[valve]: {exc}", file=path) from None
    narx = None
    if "narx" in doc:
        try:
            narx = NarxModel.from_dict(dict(doc["narx"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"[narx]: {exc}", file=path) from None
    try:
        period_s = float(doc.get("period_s", 1.0))
        tables = {
            k: dict(doc.get(k, {}))
            for k in ("ci95", "identified", "fixed", "defaults", "metrics", "meta",
                      "valve_fit", "noise")
        }
        return FittedModel(
            params=params,
            valve=valve,
            narx=narx,
            period_s=period_s,
            defaults={k: float(v) for k, v in tables["defaults"].items()},
            ci95={k: float(v) for k, v in tables["ci95"].items()},
            identified={k: bool(v) for k, v in tables["identified"].items()},
            fixed={k: str(v) for k, v in tables["fixed"].items()},
            metrics={k: float(v) for k, v in tables["metrics"].items()},
            meta=tables["meta"],
            valve_fit=tables["valve_fit"],
            noise={k: float(v) for k, v in tables["noise"].items()},
        )
    except (TypeError, ValueError) as exc:
        raise InputError(f"malformed table: {exc}", file=path) from None


def load_model(path: str | Path) -> FittedModel:
    """Read a model file written by :func:`save_model` (or by hand)."""
    p = Path(path)
    return model_from_toml(p.read_text(encoding="utf-8"), path=str(p))
