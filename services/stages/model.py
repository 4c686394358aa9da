"""The model of a run: which plant model and valve curve the estimator and leak detector use.

Resolved **once per run, before the services start** (:func:`prepare_run_model`, called by
``hrsg replay``), so threads and ``--processes`` children get the same model:

1. ``--model model.toml`` (``[services.model] path``): a model file written by ``hrsg fit``.
   Its valve curve is used as is; the valve lag and the residual noise of that curve (which a
   model file does not hold) are measured on the first ``fit_hours`` of the replay input when
   there is one, else the detector's defaults apply.
2. otherwise, identified from the first ``fit_hours`` (default 6 h) of the replay input
   (from ``--start`` when given, whatever ``--end``): :func:`pipeline.identify.fit_ticks`
   (physics only: the estimator does not use the NARX term) and
   :func:`pipeline.leakage.fit_valve_curve` on the same ticks; the model's valve is replaced
   by that fit's curve, so the model file, the estimator and the detector hold one curve.
   Deterministic: the same input and options give the same model, byte for byte.
3. when identification fails (a required signal missing, too little data), the paper's
   default parameters, with a warning (the ``model.ready`` event says so).

The result (:class:`RunModel`) travels in ``RunConfig.services_cfg["model"]["prepared"]``
(JSON-able, the model file's TOML text included), so it reaches every ``--processes`` child
and is recorded in the MCAP (the ``hrsg.run`` metadata and the ``config.json`` attachment
hold the run configuration); with ``--record OUT.mcap`` it is also written to
``OUT.model.toml`` for reuse with ``--model``. A service built without a prepared model
(``run_replay`` called directly, ``hrsg serve``) resolves it itself the same way (cached per
process, so threads fit once).

**No replay file and no model** (a live feed): :class:`WarmUp` buffers the first
``fit_hours`` of samples and identifies the model from them; meanwhile the estimator runs on
the prior (paper defaults) and the detector is held (it publishes ``normal`` with
``fault = "warming_up"``). Holding the streams back instead would stall every consumer that
joins them by ``t_ns`` (the controller reads at most a few hundred ticks ahead), so the
streams run on from the first tick.

:class:`ModelService` is the base of the estimator and leakage services: a
:class:`services.runtime.stream.JoinedService` (deterministic ``t_ns`` join, bad-message
handling, end of stream) that also ends after a stop request when the sample producer has
gone without announcing its end (a replay that failed on a damaged file).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline import estimator as est
from pipeline import leakage
from pipeline.errors import ConfigError, InputError
from pipeline.historian.types import TagMap
from pipeline.identify import FitOptions, FittedModel, NarxOptions, fit_ticks
from pipeline.identify.modelfile import load_model, model_from_toml, model_to_toml
from pipeline.leakage import AlarmConfig, LeakConfig, ValveFit
from pipeline.leakage.valvefit import DEFAULT_LAGS_S, lag_criterion, lagged_demand, long_run_std
from pipeline.messages import PlantSample
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve
from pipeline.signals import QUALITIES, usable_codes
from services.runtime.config import RunConfig, parse_time_spec
from services.runtime.forked import can_fork, run_beside
from services.runtime.stream import JoinedService
from services.transport import keys
from services.transport.bus import Bus, Subscription
from services.transport.clock import Clock

log = logging.getLogger(__name__)

NS = 1_000_000_000
MEASURED = ("T_sh_out", "T_dsh_out", "m_spray")  # the estimator's measurement rows
# Smallest measurement noise std kept [signal units]: a signal interpolated between sparse
# historian points has almost no second difference, so its estimate needs a floor.
NOISE_FLOOR = {"T_sh_out": 0.1, "T_dsh_out": 0.1, "m_spray": 0.01}
SAMPLE_PRODUCERS = ("replay", "plant", "tail")  # services that publish hrsg/<unit>/sample


# ---------------------------------------------------------------------------------------
# Options


@dataclass(frozen=True)
class ModelOptions:
    """``[services.model]`` of a site TOML, or ``hrsg replay --model/--fit-hours``."""

    path: str | None = None  # model file from `hrsg fit`; None = identify from the input
    fit_hours: float = 6.0  # identification window: first hours of the input (or live feed) [h]
    narx: bool = False  # also fit the NARX dx2 term (the estimator does not use it) [-]
    standing_flow_is_fault: bool = True  # flow at a shut valve is reported as leak/offset [-]
    write: bool = True  # with --record OUT.mcap, write the model to OUT.model.toml [-]
    worker: bool = True  # identify in a forked worker beside the start-up (resolve) [-]

    @classmethod
    def from_run(cls, cfg: RunConfig) -> ModelOptions:
        t = cfg.services_cfg.get("model", {})
        if not isinstance(t, Mapping):
            raise ConfigError("[services.model] must be a table")
        known = {f.name for f in fields(cls)} | {"prepared"}
        unknown = sorted(set(t) - known)
        if unknown:
            raise ConfigError(f"[services.model]: unknown option(s) {', '.join(unknown)}")
        path = t.get("path")
        hours = float(t.get("fit_hours", 6.0))
        if not (hours > 0 and math.isfinite(hours)):
            raise ConfigError("[services.model] fit_hours must be a positive number of hours")
        return cls(path=None if path in (None, "") else str(path), fit_hours=hours,
                   narx=bool(t.get("narx", False)),
                   standing_flow_is_fault=bool(t.get("standing_flow_is_fault", True)),
                   write=bool(t.get("write", True)), worker=bool(t.get("worker", True)))


def with_model_options(cfg: RunConfig, **options: Any) -> RunConfig:
    """``cfg`` with ``[services.model]`` options set (the replay command, tests)."""
    sc = dict(cfg.services_cfg)
    sc["model"] = {**sc.get("model", {}), **{k: v for k, v in options.items() if v is not None}}
    return replace(cfg, services_cfg=sc)


def _scalar(value: Any, like: Any, name: str, section: str) -> Any:
    """``value`` coerced to the type of the default ``like`` (bool, int, float, str)."""
    try:
        if isinstance(like, bool):
            if not isinstance(value, bool):
                raise TypeError("expected true or false")
            return value
        if isinstance(like, int):
            if isinstance(value, bool) or float(value) != int(value):
                raise TypeError("expected an integer")
            return int(value)
        if isinstance(like, float) or (like is None and isinstance(value, int | float)):
            if isinstance(value, bool):
                raise TypeError("expected a number")
            return float(value)
        if isinstance(like, str):
            return str(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[{section}] {name}: {exc}") from None
    raise ConfigError(f"[{section}] {name} cannot be set from the configuration")


def scalar_overrides(cls: type[Any], base: Any, table: Mapping[str, Any], section: str,
                     skip: Sequence[str] = ()) -> dict[str, Any]:
    """Keyword overrides of ``cls``'s scalar fields from a TOML table (unknown keys refused)."""
    out: dict[str, Any] = {}
    names = {f.name for f in fields(cls)}
    for k, v in table.items():
        if k in skip:
            continue
        if k not in names:
            raise ConfigError(f"[{section}]: unknown option {k!r}")
        out[k] = _scalar(v, getattr(base, k), k, section)
    return out


# ---------------------------------------------------------------------------------------
# The model of a run


@dataclass(frozen=True)
class RunModel:
    """What the estimator and the detector are configured from (one per run)."""

    model: FittedModel  # plant parameters and valve curve (the valve alone, leak excluded)
    valve_fit: ValveFit | None  # valve lag and residual scales of that curve; None: unknown
    noise: Mapping[str, float]  # measurement noise std of T_sh_out [degC], T_dsh_out, m_spray
    period_s: float  # tick period of the data [s]
    source: str  # "fit" (identified from the input), "file" (--model), "prior" (defaults)
    origin: str  # the file identified from, or the model file
    window: tuple[int, int, int] | None  # (first t_ns, last t_ns, ticks) of the data used
    warnings: tuple[str, ...]  # what was assumed or could not be identified
    standing_flow_is_fault: bool = True  # ModelOptions.standing_flow_is_fault
    toml: str = ""  # the model file's text (pipeline.identify.model_to_toml)

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.toml.encode()).hexdigest()

    @property
    def judges_standing_flow(self) -> bool:
        """The flow at a shut valve is reported as a leak or offset: asked for
        (``standing_flow_is_fault``) and measured near enough to a shut valve
        (``ValveFit.zero_flow_credible``)."""
        vf = self.valve_fit
        return self.standing_flow_is_fault and vf is not None and vf.zero_flow_credible

    def valve_curve(self) -> ValveCurve:
        """The curve both components use (ValveFit semantics, docs/estimator-leak.md)."""
        if self.valve_fit is not None:
            vf = self.valve_fit
            return vf.curve if self.judges_standing_flow else vf.observed_curve()
        return self.model.valve if self.model.valve is not None else ValveCurve()

    def estimator_config(self, overrides: Mapping[str, Any] | None = None
                         ) -> est.EstimatorConfig:
        """EstimatorConfig from the model; ``overrides``: ``[services.estimator.filter]``."""
        base = est.EstimatorConfig()
        kw: dict[str, Any] = {
            "params": self.model.params,
            "valve": self.valve_curve(),
            "valve_lag_s": self.valve_fit.lag_s if self.valve_fit is not None else 0.0,
            "T_spray_default_c": self.model.default("T_spray", base.T_spray_default_c),
            "m_steam_default_kg_s": self.model.default("m_steam", base.m_steam_default_kg_s),
        }
        for sig, name in (("T_sh_out", "r_T_sh_out_c"), ("T_dsh_out", "r_T_dsh_out_c"),
                          ("m_spray", "r_m_spray_kg_s")):
            if sig in self.noise:
                kw[name] = float(self.noise[sig])
        kw.update(scalar_overrides(est.EstimatorConfig, base, overrides or {},
                                   "services.estimator.filter", skip=("params", "valve")))
        return est.EstimatorConfig(**kw)

    def leak_config(self, overrides: Mapping[str, Any] | None = None) -> LeakConfig:
        """LeakConfig from the valve fit (``LeakConfig.from_fit``) and the model;
        ``overrides``: ``[services.leakage.detector]`` (``alarm`` a sub-table)."""
        t = dict(overrides or {})
        alarm_t = t.pop("alarm", None)
        base = LeakConfig()
        kw: dict[str, Any] = {
            "params": self.model.params,
            "T_spray_default_c": self.model.default("T_spray", base.T_spray_default_c),
        }
        kw.update(scalar_overrides(LeakConfig, base, t, "services.leakage.detector",
                                   skip=("valve", "params", "alarm")))
        if alarm_t is not None:
            if not isinstance(alarm_t, Mapping):
                raise ConfigError("[services.leakage.detector.alarm] must be a table")
            a = AlarmConfig()
            kw["alarm"] = AlarmConfig(**{**{f.name: getattr(a, f.name) for f in fields(a)},
                                         **scalar_overrides(AlarmConfig, a, alarm_t,
                                                            "services.leakage.detector.alarm")})
        try:
            if self.valve_fit is not None:
                kw.setdefault("period_s", self.period_s)
                return LeakConfig.from_fit(self.valve_fit,
                                           standing_flow_is_fault=self.standing_flow_is_fault,
                                           **kw)
            kw.setdefault("period_s", self.period_s)
            return LeakConfig(valve=self.valve_curve(), **kw)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"[services.leakage.detector]: {exc}") from None

    def summary(self) -> dict[str, Any]:
        """Deterministic JSON-able summary (the ``model.ready`` event's data)."""
        vf = self.valve_fit
        return {
            "source": self.source, "origin": self.origin, "sha256": self.sha256,
            "period_s": self.period_s,
            "window": None if self.window is None else
            {"start_ns": self.window[0], "end_ns": self.window[1], "ticks": self.window[2]},
            "params": self.model.params.as_dict(),
            "noise": dict(self.noise),
            "valve": None if vf is None else {
                "zero_flow_kg_s": vf.zero_flow_kg_s, "lag_s": vf.lag_s,
                "residual_std_kg_s": vf.residual_std_kg_s,
                "residual_lr_std_kg_s": vf.residual_lr_std_kg_s,
                "demand_min": vf.demand_min, "demand_max": vf.demand_max,
                "extrapolated": vf.extrapolated, "zero_flow_credible": vf.zero_flow_credible},
            "standing_flow_is_fault": self.standing_flow_is_fault,
            "judges_standing_flow": self.judges_standing_flow,
            "warnings": list(self.warnings),
        }

    def describe(self) -> str:
        """One line for the command's output."""
        how = {"fit": "identified from", "file": "loaded from", "prior": "paper defaults for"}
        w = ""
        if self.window is not None:
            w = f" ({(self.window[1] - self.window[0]) / 3.6e12:.2f} h, {self.window[2]:,} ticks)"
        vf = self.valve_fit
        v = "" if vf is None else (f"; valve lag {vf.lag_s:g} s, flow at a shut valve "
                                   f"{vf.zero_flow_kg_s:.3f} kg/s")
        n = f"; {len(self.warnings)} warning(s)" if self.warnings else ""
        return f"model: {how.get(self.source, self.source)} {self.origin}{w}{v}{n}"

    # --- JSON form (RunConfig.services_cfg["model"]["prepared"]) ----------------------
    def to_table(self) -> dict[str, Any]:
        vf = self.valve_fit
        return {
            "toml": self.toml, "source": self.source, "origin": self.origin,
            "period_s": self.period_s, "noise": dict(self.noise),
            "window": None if self.window is None else list(self.window),
            "warnings": list(self.warnings),
            "standing_flow_is_fault": self.standing_flow_is_fault,
            "valve_fit": None if vf is None else {
                "demand": list(vf.curve.demand), "flow": list(vf.curve.flow),
                "zero_flow_kg_s": vf.zero_flow_kg_s, "zero_flow_se_kg_s": vf.zero_flow_se_kg_s,
                "lag_s": vf.lag_s, "residual_std_kg_s": vf.residual_std_kg_s,
                "residual_lr_std_kg_s": vf.residual_lr_std_kg_s, "n_used": vf.n_used,
                "demand_min": vf.demand_min, "demand_max": vf.demand_max,
                "extrapolated": vf.extrapolated, "knots": list(vf.knots)},
        }

    @classmethod
    def from_table(cls, t: Mapping[str, Any]) -> RunModel:
        try:
            model = model_from_toml(str(t["toml"]), path="[services.model.prepared]")
            v = t.get("valve_fit")
            vf = None
            if v is not None:
                vf = ValveFit(
                    curve=ValveCurve(tuple(float(x) for x in v["demand"]),
                                     tuple(float(x) for x in v["flow"])),
                    zero_flow_kg_s=float(v["zero_flow_kg_s"]),
                    zero_flow_se_kg_s=_float(v["zero_flow_se_kg_s"]),
                    lag_s=float(v["lag_s"]), residual_std_kg_s=float(v["residual_std_kg_s"]),
                    residual_lr_std_kg_s=float(v["residual_lr_std_kg_s"]),
                    n_used=int(v["n_used"]), demand_min=float(v["demand_min"]),
                    demand_max=float(v["demand_max"]), extrapolated=bool(v["extrapolated"]),
                    knots=tuple(float(x) for x in v["knots"]))
            w = t.get("window")
            return cls(model=model, valve_fit=vf,
                       noise={str(k): float(x) for k, x in dict(t.get("noise", {})).items()},
                       period_s=float(t["period_s"]), source=str(t["source"]),
                       origin=str(t["origin"]),
                       window=None if w is None else (int(w[0]), int(w[1]), int(w[2])),
                       warnings=tuple(str(x) for x in t.get("warnings", ())),
                       standing_flow_is_fault=bool(t.get("standing_flow_is_fault", True)),
                       toml=str(t["toml"]))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ConfigError(f"[services.model] prepared model is malformed: {exc}") from None


def _float(x: Any) -> float:
    return math.inf if x is None else float(x)


# ---------------------------------------------------------------------------------------
# Identification from a window of ticks (pure apart from nothing: arrays in, RunModel out)


def _usable(quality: NDArray[np.int8], values: NDArray[np.float64]) -> NDArray[np.bool_]:
    ok: NDArray[np.bool_] = usable_codes(quality) & np.isfinite(values)
    return ok


def period_of(t_ns: NDArray[np.int64], fallback_s: float = 1.0) -> float:
    """Median tick spacing [s]."""
    if len(t_ns) < 2:
        return fallback_s
    return float(np.median(np.diff(t_ns))) / NS


def noise_levels(signals: Sequence[str], values: NDArray[np.float64],
                 quality: NDArray[np.int8], deadbands: Mapping[str, float] | None = None
                 ) -> dict[str, float]:
    """Measurement noise std of the estimator's rows (:func:`est.measurement_noise_std`).

    Floored at ``NOISE_FLOOR`` and at the archive's reconstruction error: a tag map's
    ``deadband`` d bounds the error of the historian's interpolation, taken as uniform on
    [-d, d] (std d / sqrt(3)).
    """
    col = {s: i for i, s in enumerate(signals)}
    out: dict[str, float] = {}
    for s in MEASURED:
        if s not in col:
            continue
        j = col[s]
        out[s] = est.measurement_noise_std(values[:, j], _usable(quality[:, j], values[:, j]),
                                           floor=_floor(s, deadbands))
    return out


def _floor(signal: str, deadbands: Mapping[str, float] | None) -> float:
    floor = NOISE_FLOOR[signal]
    d = (deadbands or {}).get(signal)
    if d is not None and d > 0:
        floor = max(floor, d / math.sqrt(3.0))
    return floor


def valve_stats(curve: ValveCurve, u: NDArray[np.float64], m: NDArray[np.float64],
                ok: NDArray[np.bool_], period_s: float) -> ValveFit:
    """Lag and residual scales of a *given* valve curve on data (a model file's curve).

    The lag is the one of :data:`DEFAULT_LAGS_S` with the smallest long-run residual scale
    (:func:`pipeline.leakage.valvefit.lag_criterion`), as the fit chooses it;
    ``zero_flow_kg_s`` the median residual (flow beyond the curve, >= 0), the scales those
    of ``m - curve(lag(u)) - median``, as :func:`pipeline.leakage.fit_valve_curve` reports.
    """
    best: tuple[float, float, float, NDArray[np.float64]] | None = None
    for tau in [t for t in DEFAULT_LAGS_S if t == 0.0 or t >= 0.5 * period_s] or [0.0]:
        v = lagged_demand(np.where(np.isfinite(u), u, np.nan), period_s, tau)
        sel = ok & np.isfinite(v)
        if sel.sum() < 20:
            continue
        r = np.full(len(u), np.nan)
        r[sel] = m[sel] - curve.flow_at(v[sel])
        med = float(np.median(r[sel]))
        scale = float(1.4826 * np.median(np.abs(r[sel] - med)))
        crit = lag_criterion(r - med, sel, scale)
        if best is None or crit < best[0] * (1.0 - 1e-6):
            best = (crit, scale, tau, r)
    if best is None:
        raise InputError("valve statistics: fewer than 20 usable (u_cmd, m_spray) samples")
    _, scale, tau, r = best
    sel = np.isfinite(r)
    med = float(np.median(r[sel]))
    lr = long_run_std(r - med, sel)
    lr = max(lr if math.isfinite(lr) else scale, scale)
    us = u[sel]
    lo, hi = float(np.min(us)), float(np.max(us))
    return ValveFit(curve=curve, zero_flow_kg_s=max(med, 0.0),
                    zero_flow_se_kg_s=lr / math.sqrt(max(int(sel.sum()), 1)), lag_s=float(tau),
                    residual_std_kg_s=scale, residual_lr_std_kg_s=lr, n_used=int(sel.sum()),
                    demand_min=lo, demand_max=hi,
                    extrapolated=lo > 0.02 * max(abs(hi), 1e-12),
                    knots=tuple(float(x) for x in curve.demand))


def identify_window(
    signals: Sequence[str], t_ns: NDArray[np.int64], values: NDArray[np.float64],
    quality: NDArray[np.int8], opts: ModelOptions, *, origin: str,
    deadbands: Mapping[str, float] | None = None, model: FittedModel | None = None,
    model_origin: str | None = None,
) -> RunModel:
    """The run's model from a window of ticks: signals (k,), t_ns (n,), values (n, k),
    quality (n, k) ``Q_*`` codes. With ``model`` (a loaded model file) only the valve
    statistics and the noise are measured here; otherwise the model is identified."""
    sig = tuple(signals)
    col = {s: i for i, s in enumerate(sig)}
    warnings: list[str] = []
    n = len(t_ns)
    period = period_of(t_ns, model.period_s if model is not None else 1.0)
    source = "file" if model is not None else "fit"
    if model is None:
        try:
            res = fit_ticks(sig, t_ns, values, quality,
                            FitOptions(narx=NarxOptions(enabled=opts.narx)), source=origin)
            model = res.model
            warnings += [str(w) for w in res.report.get("warnings", [])]
        except InputError as exc:
            model = FittedModel(params=PaperParams(), period_s=period,
                                meta={"source": origin, "identification": f"failed: {exc}"})
            warnings.append(f"identification failed ({exc}): paper default parameters")
            source = "prior"
    vf: ValveFit | None = None
    if "u_cmd" in col and "m_spray" in col and n:
        u, m = values[:, col["u_cmd"]], values[:, col["m_spray"]]
        ok = _usable(quality[:, col["u_cmd"]], u) & _usable(quality[:, col["m_spray"]], m)
        try:
            if source == "file" and model.valve is not None:
                vf = valve_stats(model.valve, u, m, ok, period)
            else:
                vf = leakage.fit_valve_curve(u, m, ok, period_s=period)
                model = replace(model, valve=vf.curve)  # one curve: file, estimator, detector
        except InputError as exc:
            warnings.append(f"valve: {exc}; the detector's defaults apply")
    else:
        warnings.append("valve: u_cmd or m_spray not measured; no valve statistics")
    if vf is not None and opts.standing_flow_is_fault and not vf.zero_flow_credible:
        warnings.append(
            f"valve: demand seen only from {vf.demand_min:.3g} to {vf.demand_max:.3g}: the "
            f"flow at a shut valve ({vf.zero_flow_kg_s:.3f} kg/s) is an extrapolation, not "
            "judged as a leak; the detector watches for change from the observed curve")
    noise = noise_levels(sig, values, quality, deadbands)
    if vf is not None and "m_spray" in noise:
        # The estimator measures m_spray = valve(lag(u_cmd)) + f + noise: the meter's noise
        # about the valve curve is the valve fit's residual (the second difference of the
        # reading also holds the demand's own tick-to-tick moves).
        noise["m_spray"] = max(vf.residual_std_kg_s, _floor("m_spray", deadbands))
    window = (int(t_ns[0]), int(t_ns[-1]), n) if n else None
    return RunModel(model=model, valve_fit=vf, noise=noise, period_s=period, source=source,
                    origin=model_origin or origin, window=window, warnings=tuple(warnings),
                    standing_flow_is_fault=opts.standing_flow_is_fault,
                    toml=model_to_toml(model))


def from_model_file(path: str, opts: ModelOptions) -> RunModel:
    """A model file alone (no data to measure the valve on: the detector's defaults)."""
    model = _load(path)
    return RunModel(model=model, valve_fit=None, noise={}, period_s=model.period_s,
                    source="file", origin=path, window=None,
                    warnings=("no data to measure the valve lag and residual noise on: the "
                              "detector's defaults apply",),
                    standing_flow_is_fault=opts.standing_flow_is_fault,
                    toml=model_to_toml(model))


def prior_model(opts: ModelOptions, period_s: float = 1.0) -> RunModel:
    """The paper's defaults (the warm-up's provisional model)."""
    model = FittedModel(params=PaperParams(), period_s=period_s, meta={"source": "prior"})
    return RunModel(model=model, valve_fit=None, noise={}, period_s=period_s, source="prior",
                    origin="paper defaults", window=None, warnings=("provisional",),
                    standing_flow_is_fault=opts.standing_flow_is_fault,
                    toml=model_to_toml(model))


def _load(path: str) -> FittedModel:
    try:
        return load_model(path)
    except FileNotFoundError:
        raise InputError("model file not found", file=path) from None
    except IsADirectoryError:
        raise InputError("model path is a directory", file=path) from None


# ---------------------------------------------------------------------------------------
# Reading the window of a replay input


@dataclass
class Window:
    signals: tuple[str, ...]
    t_ns: NDArray[np.int64]
    values: NDArray[np.float64]
    quality: NDArray[np.int8]
    deadbands: dict[str, float] = field(default_factory=dict)


def read_window(cfg: RunConfig, hours: float) -> Window:
    """The first ``hours`` of the replay input from ``--start`` (through the replay's own
    tick sources: historian files and hrsg MCAP recordings alike)."""
    from services.storage.sources import open_source

    assert cfg.replay is not None
    opened = open_source(cfg.replay.file, cfg.replay.tags, cfg.unit)
    tm: TagMap | None = opened.tagmap
    deadbands = {} if tm is None else {s: float(m.deadband) for s, m in tm.signals.items()
                                       if m.deadband is not None}
    src = opened.open()
    t_l: list[NDArray[np.int64]] = []
    v_l: list[NDArray[np.float64]] = []
    q_l: list[NDArray[np.int8]] = []
    sig: tuple[str, ...] = ()
    lo: int | None = None
    hi: int | None = None
    try:
        for b in src.iter_batches(max_ticks=4096):
            if not len(b.t_ns):
                continue
            if lo is None:
                lo = int(b.t_ns[0])
                if cfg.replay.start:
                    lo = parse_time_spec(cfg.replay.start, opened.timezone).resolve(lo)
                hi = lo + round(hours * 3600 * NS)
            assert hi is not None
            if sig and b.signals != sig:  # an MCAP input may grow signals: align columns
                b_vals, b_q = _align(b.signals, b.values, b.quality, sig)
            else:
                sig = b.signals
                b_vals, b_q = b.values, b.quality
            a = int(np.searchsorted(b.t_ns, lo, side="left"))
            z = int(np.searchsorted(b.t_ns, hi, side="right"))
            if z > a:
                t_l.append(b.t_ns[a:z])
                v_l.append(b_vals[a:z])
                q_l.append(b_q[a:z])
            if z < len(b.t_ns):
                break
    finally:
        close = getattr(src, "close", None)
        if close is not None:
            close()
        opened.close()
    if not t_l:
        return Window(sig, np.zeros(0, np.int64), np.zeros((0, len(sig))),
                      np.zeros((0, len(sig)), np.int8), deadbands)
    return Window(sig, np.concatenate(t_l), np.concatenate(v_l), np.concatenate(q_l),
                  deadbands)


def _align(signals: tuple[str, ...], values: NDArray[np.float64], quality: NDArray[np.int8],
           want: tuple[str, ...]) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    col = {s: i for i, s in enumerate(signals)}
    v = np.full((len(values), len(want)), np.nan)
    q = np.full((len(values), len(want)), QUALITIES.index("bad"), dtype=np.int8)
    for j, s in enumerate(want):
        if s in col:
            v[:, j] = values[:, col[s]]
            q[:, j] = quality[:, col[s]]
    return v, q


# ---------------------------------------------------------------------------------------
# Resolving the model of a run



def resolve(cfg: RunConfig, progress: Callable[[str], None] | None = None) -> RunModel | None:
    """The run's model: prepared, from ``--model``, or identified from the replay input;
    None when neither a model nor a readable input file is given (a live feed, an injected
    tick source: :class:`WarmUp`). In this process (:func:`prepare_run_model` can fit in a
    worker beside the command's own start-up)."""
    return _resolve_timed(cfg, progress, StartUp())[0]


@dataclass(frozen=True)
class StartUp:
    """A command's own start-up work, arranged around the model's identification
    (:func:`prepare_run_model`): ``meanwhile()`` here, while the model is read and fitted
    in a forked worker (:mod:`services.runtime.forked`, on another core) when the model comes from
    the replay input and ``[services.model] worker`` allows; ``beside(model)`` (model None
    when there is none), after the fit and in the same worker, returns picklable results
    that ``settle(results)`` takes here. Without a worker, all three run here, in that
    order after the fit."""

    meanwhile: Callable[[], None] | None = None
    beside: Callable[[RunModel | None], Any] | None = None
    settle: Callable[[Any], None] | None = None

    def here(self, rm: RunModel | None) -> None:
        """The three in this process."""
        if self.meanwhile is not None:
            self.meanwhile()
        if self.beside is not None:
            done = self.beside(rm)
            if self.settle is not None:
                self.settle(done)


def _resolve_timed(cfg: RunConfig, progress: Callable[[str], None] | None,
                   startup: StartUp) -> tuple[RunModel | None, float]:
    """:func:`resolve` and the seconds the model took, the start-up work not counted."""
    t0 = time.perf_counter()
    t = cfg.services_cfg.get("model", {})
    opts = None
    rm: RunModel | None = None
    if isinstance(t, Mapping) and t.get("prepared") is not None:
        rm = RunModel.from_table(t["prepared"])
    else:
        opts = ModelOptions.from_run(cfg)
        if cfg.replay is not None and not os.path.isfile(cfg.replay.file):
            # Nothing to read ahead (an injected tick source, or no such file: the replay
            # itself reports that): the model comes from --model, or the stream (warm-up).
            cfg = replace(cfg, replay=None)
    if opts is not None and cfg.replay is not None and opts.worker and can_fork() \
            and (startup.meanwhile is not None or startup.beside is not None):
        return identify_beside(cfg, opts, progress, startup)
    if opts is not None and (opts.path is not None or cfg.replay is not None):
        rm = _resolve(cfg, opts, progress)
    secs = time.perf_counter() - t0
    startup.here(rm)
    return rm, secs


def identify_beside(cfg: RunConfig, opts: ModelOptions,
                    progress: Callable[[str], None] | None,
                    startup: StartUp) -> tuple[RunModel, float]:
    """:func:`_resolve` from the replay input in a forked worker while
    ``startup.meanwhile()`` runs here (:func:`services.runtime.forked.run_beside`), then
    ``startup.beside`` in the worker and ``startup.settle`` here: the model and the fit's
    seconds. The same model, byte for byte: its JSON form crosses, as to a
    ``--processes`` child."""

    def work(say: Callable[[str], None]) -> tuple[dict[str, Any], float, Any]:
        t0 = time.perf_counter()
        rm = _resolve(cfg, opts, say if progress is not None else None)
        secs = time.perf_counter() - t0
        table = rm.to_table()
        # beside() sees the model as this process will have it (from its JSON form)
        done = startup.beside(RunModel.from_table(table)) if startup.beside is not None \
            else None
        return table, secs, done

    table, secs, done = run_beside(work, startup.meanwhile, progress)
    if startup.beside is not None and startup.settle is not None:
        startup.settle(done)
    return RunModel.from_table(table), secs


def _resolve(cfg: RunConfig, opts: ModelOptions,
             progress: Callable[[str], None] | None) -> RunModel:
    if cfg.replay is None:
        assert opts.path is not None
        return from_model_file(opts.path, opts)
    model = _load(opts.path) if opts.path is not None else None
    t0 = time.perf_counter()
    w = read_window(cfg, opts.fit_hours)
    if progress is not None:
        what = "measuring the valve of the model on" if model is not None else "identifying " \
            "the model from"
        progress(f"{what} the first {opts.fit_hours:g} h of {cfg.replay.file} "
                 f"({len(w.t_ns):,} ticks)")
    if not len(w.t_ns):
        if model is not None:
            return from_model_file(str(opts.path), opts)
        rm = prior_model(opts)
        return replace(rm, warnings=("no ticks in the identification window: paper default "
                                     "parameters",), origin=cfg.replay.file)
    rm = identify_window(w.signals, w.t_ns, w.values, w.quality, opts,
                         origin=cfg.replay.file, deadbands=w.deadbands, model=model,
                         model_origin=opts.path)
    log.info("%s in %.2f s", rm.describe(), time.perf_counter() - t0)
    return rm


def wants_model(cfg: RunConfig) -> bool:
    """True when a service of the run needs the model (estimator or leakage)."""
    from services.runtime import registry

    names = cfg.services or registry.selected(cfg)
    return "estimator" in names or "leakage" in names


def model_file_for(cfg: RunConfig) -> Path | None:
    """``OUT.model.toml`` beside the recording (``--record OUT.mcap``), or None."""
    if cfg.record is None:
        return None
    out = Path(cfg.record.out)
    return out.with_name(out.stem + ".model.toml")


def prepare_run_model(cfg: RunConfig, progress: Callable[[str], None] | None = None,
                      startup: StartUp | None = None,
                      ) -> tuple[RunConfig, RunModel | None, float]:
    """Resolve the run's model once, before the services start (module docstring).

    Returns ``(cfg with services_cfg["model"]["prepared"], the model, seconds it took)``;
    ``cfg`` unchanged when no service of the run needs a model or no model can be resolved
    before the stream (live feed). Writes ``OUT.model.toml`` beside a recording.
    ``startup``: the command's own start-up work, run once in any case, beside the
    identification when it can be (:class:`StartUp`); the seconds are the model's alone.
    """
    su = startup if startup is not None else StartUp()
    if not wants_model(cfg):
        su.here(None)
        return cfg, None, 0.0
    rm, elapsed = _resolve_timed(cfg, progress, su)
    if rm is None:
        return cfg, None, 0.0
    opts = ModelOptions.from_run(cfg)
    path = model_file_for(cfg)
    if path is not None and opts.write and path.parent.is_dir():
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(rm.toml, encoding="utf-8")
        tmp.replace(path)
    sc = dict(cfg.services_cfg)
    sc["model"] = {**sc.get("model", {}), "prepared": rm.to_table()}
    return replace(cfg, services_cfg=sc), rm, elapsed


# ---------------------------------------------------------------------------------------
# Live feed: warm-up


class WarmUp:
    """Buffers the first ``hours`` of samples of a live feed, then identifies the model.

    ``push(sample)`` returns the identified :class:`RunModel` once, on the first sample at
    least ``hours`` after the first one buffered; None before and after.
    """

    def __init__(self, opts: ModelOptions, origin: str = "the live feed") -> None:
        self.opts = opts
        self.origin = origin
        self.samples: list[PlantSample] = []
        self.done = False

    def push(self, sample: PlantSample) -> RunModel | None:
        if self.done:
            return None
        self.samples.append(sample)
        if sample.t_ns - self.samples[0].t_ns < self.opts.fit_hours * 3600 * NS:
            return None
        self.done = True
        rm = self.identify()
        self.samples = []
        return rm

    def identify(self) -> RunModel:
        signals, t, v, q = samples_to_arrays(self.samples)
        return identify_window(signals, t, v, q, self.opts, origin=self.origin)


def samples_to_arrays(samples: Sequence[PlantSample]
                      ) -> tuple[tuple[str, ...], NDArray[np.int64], NDArray[np.float64],
                                 NDArray[np.int8]]:
    """PlantSamples -> (signals, t_ns (n,), values (n, k), quality codes (n, k))."""
    names: dict[str, None] = {}
    for s in samples:
        for k in s.values:
            names.setdefault(k, None)
    sig = tuple(names)
    col = {s: i for i, s in enumerate(sig)}
    code = {q: i for i, q in enumerate(QUALITIES)}
    n = len(samples)
    t = np.empty(n, dtype=np.int64)
    v = np.full((n, len(sig)), np.nan)
    q = np.full((n, len(sig)), code["bad"], dtype=np.int8)
    for i, s in enumerate(samples):
        t[i] = s.t_ns
        for k, x in s.values.items():
            j = col[k]
            if x is not None:
                v[i, j] = x
            q[i, j] = code.get(s.quality.get(k, "good"), code["bad"])
    return sig, t, v, q


# ---------------------------------------------------------------------------------------
# Base of the estimator and leakage services


class ModelService(JoinedService):
    """A :class:`JoinedService` configured from the run's model (module docstring).

    Subclasses implement :meth:`configure` (build their core from a RunModel; called at
    construction, and once more when a warm-up ends) and :meth:`on_tick`.
    """

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.model_opts = ModelOptions.from_run(cfg)
        rm = resolve(cfg)
        self.warmup: WarmUp | None = None
        if rm is None:
            self.warmup = WarmUp(self.model_opts)
            rm = prior_model(self.model_opts)
        self.run_model: RunModel = rm
        self._src_live: Subscription | None = None
        self._src_alive: set[str] = set()
        self._src_seen: set[str] = set()

    @property
    def warming_up(self) -> bool:
        return self.warmup is not None and not self.warmup.done

    def setup(self) -> None:
        super().setup()
        self._src_live = self.bus.subscribe_liveliness(keys.health_all(self.unit))

    def teardown(self) -> None:
        if self._src_live is not None:
            self._src_live.close()
        super().teardown()

    def _sample_source_gone(self) -> bool:
        """A sample producer of this run was seen and none is alive any more."""
        sub = self._src_live
        if sub is not None:
            while (r := sub.try_recv()) is not None:
                name = keys.service_of_health(r.key)
                if name not in SAMPLE_PRODUCERS:
                    continue
                if r.kind == "put":
                    self._src_alive.add(name)
                    self._src_seen.add(name)
                else:
                    self._src_alive.discard(name)
        return bool(self._src_seen) and not self._src_alive

    def _finished(self) -> bool:
        if super()._finished():
            return True
        if self.stop_requested and self.replay_end is None and self._sample_source_gone():
            self.finish()  # the producer failed without replay.end: end cleanly, not hang
            return True
        return False

    def warm_step(self, sample: PlantSample) -> RunModel | None:
        """Feed the warm-up (live feed without a model); the model once identified."""
        if self.warmup is None or self.warmup.done:
            return None
        rm = self.warmup.push(sample)
        if rm is not None:
            self.run_model = rm
        return rm
