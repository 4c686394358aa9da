"""The model of a run: which plant model and valve curve the estimator and leak detector use.

Resolved **once per run, before the services start** (:func:`prepare_run_model`, called by
``hrsg replay``, ``hrsg up`` and :func:`services.runtime.pipeline_run.prepare`), so threads,
``--processes`` children and restarts get the same model:

1. ``--model model.toml`` (``[services.model] path``): a model file written by ``hrsg fit``.
   Its valve curve is used as is; the valve lag and the residual noise of that curve (which a
   model file does not hold) are measured on the first ``fit_hours`` of the replay input when
   there is one, else the detector's defaults apply.
2. otherwise, identified from the first ``fit_hours`` (default 6 h) of the replay input
   (from ``--start`` when given, whatever ``--end``): :func:`pipeline.identify.window.identify`.
   Deterministic: the same input and options give the same model, byte for byte.
3. when identification fails (a required signal missing, too little data), the paper's
   default parameters, with a warning (the ``model.ready`` event says so).

The result (:class:`RunModel`) travels as ``RunConfig.model`` (its JSON form,
:class:`~services.runtime.config.PreparedModel`, the model file's TOML text included), so it
reaches every ``--processes`` child and is recorded in the MCAP (the ``hrsg.run`` metadata
and the ``config.json`` attachment hold the run configuration); with ``--record OUT.mcap``
it is also written to ``OUT.model.toml`` for reuse with ``--model``. A service built
without a prepared model (``hrsg serve``, a test) resolves it itself the same way.

**No replay file and no model** (a live feed): the unit's reference model when the live
source's tag map names one (``[unit] model``, :func:`live_unit_model`), loaded as
``--model`` is; otherwise :class:`~pipeline.identify.window.WarmUp`
buffers the first ``fit_hours`` of samples and identifies the model from them; meanwhile
the estimator runs on the prior (paper defaults) and the detector is held (it publishes
``normal`` with ``fault = "warming_up"``). Holding the streams back instead would stall
every consumer that joins them by ``t_ns`` (the controller reads at most a few hundred
ticks ahead), so the streams run on from the first tick.

:class:`ModelService` is the base of the estimator and leakage services: a
:class:`services.runtime.stream.JoinedService` that also ends after a stop request when
every sample producer has gone without announcing its end (a replay that failed on a
damaged file).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np
from numpy.typing import NDArray

from pipeline import estimator as est
from pipeline.errors import ConfigError, InputError
from pipeline.identify.modelfile import FittedModel, load_model, model_from_toml, model_to_toml
from pipeline.identify.window import (  # noqa: F401  (re-exported for the services' users)
    NS,
    WarmUp,
    WindowModel,
    identify,
    noise_levels,
    period_of,
    samples_to_arrays,
    valve_stats,
)
from pipeline.leakage import AlarmConfig, LeakConfig, ValveFit
from pipeline.leakage.valvefamily import ExtrapolationBand
from pipeline.leakage.valvefit import valve_fit_from_dict
from pipeline.messages import PlantSample
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve
from services.runtime.config import PreparedModel, PreparedValve, RunConfig
from services.runtime.loader import options
from services.runtime.loader import overrides as config_overrides
from services.runtime.startup import StartUp, resolve_beside
from services.runtime.stream import JoinedService
from services.transport.bus import Bus
from services.transport.clock import Clock

if TYPE_CHECKING:
    from services.storage.sources import Window

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# Options


class ModelOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """``[services.model]`` of a site TOML, or ``hrsg replay --model/--fit-hours``."""

    path: str | None = None  # model file from `hrsg fit`; None = identify from the input
    fit_hours: float = 6.0  # identification window: first hours of the input (or live feed) [h]
    narx: bool = False  # also fit the NARX dx2 term (the estimator does not use it) [-]
    standing_flow_is_fault: bool = True  # flow at a shut valve is reported as leak/offset [-]
    write: bool = True  # with --record OUT.mcap, write the model to OUT.model.toml [-]
    worker: bool = True  # identify in a forked worker beside the start-up [-]

    def __post_init__(self) -> None:
        if not (self.fit_hours > 0 and math.isfinite(self.fit_hours)):
            raise ValueError("fit_hours must be a positive number of hours")

    @property
    def model_file(self) -> str | None:
        """The model file to load; None: identify (``path`` unset or empty)."""
        return self.path or None

    @classmethod
    def from_run(cls, cfg: RunConfig) -> ModelOptions:
        return options(cfg, "model", cls)


def with_model_options(cfg: RunConfig, **values: Any) -> RunConfig:
    """``cfg`` with ``[services.model]`` options set (the replay command, tests)."""
    sc = dict(cfg.services_cfg)
    sc["model"] = {**sc.get("model", {}), **{k: v for k, v in values.items() if v is not None}}
    return replace(cfg, services_cfg=sc)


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
    balance_ref_kg_s: float | None = None  # the meter against the DSH energy balance
    #                                        (WindowModel); None: not measured
    meter_offset_kg_s: float = 0.0  # meter offset found over the identification window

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
        kw.update(config_overrides(est.EstimatorConfig, overrides, "services.estimator.filter",
                                   skip=("params", "valve")))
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
            "balance_ref_kg_s": self.balance_ref_kg_s,
        }
        kw.update(config_overrides(LeakConfig, t, "services.leakage.detector",
                                   skip=("valve", "params", "alarm")))
        if alarm_t is not None:
            if not isinstance(alarm_t, Mapping):
                raise ConfigError("[services.leakage.detector.alarm] must be a table")
            kw["alarm"] = replace(AlarmConfig(), **config_overrides(
                AlarmConfig, alarm_t, "services.leakage.detector.alarm"))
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
            "balance_ref_kg_s": self.balance_ref_kg_s,
            "meter_offset_kg_s": self.meter_offset_kg_s,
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

    # --- JSON form (RunConfig.model) --------------------------------------------------
    def to_prepared(self) -> PreparedModel:
        vf = self.valve_fit
        return PreparedModel(
            toml=self.toml, source=self.source, origin=self.origin, period_s=self.period_s,
            noise=dict(self.noise), window=self.window, warnings=self.warnings,
            standing_flow_is_fault=self.standing_flow_is_fault,
            balance_ref_kg_s=self.balance_ref_kg_s, meter_offset_kg_s=self.meter_offset_kg_s,
            valve_fit=None if vf is None else PreparedValve(
                demand=tuple(vf.curve.demand), flow=tuple(vf.curve.flow),
                zero_flow_kg_s=vf.zero_flow_kg_s,
                zero_flow_se_kg_s=(vf.zero_flow_se_kg_s if math.isfinite(vf.zero_flow_se_kg_s)
                                   else None),
                lag_s=vf.lag_s, residual_std_kg_s=vf.residual_std_kg_s,
                residual_lr_std_kg_s=vf.residual_lr_std_kg_s, n_used=vf.n_used,
                demand_min=vf.demand_min, demand_max=vf.demand_max,
                extrapolated=vf.extrapolated, knots=tuple(vf.knots), family=vf.family,
                band_demand=() if vf.band is None else tuple(vf.band.demand),
                band_sigma=() if vf.band is None else tuple(vf.band.sigma),
                full_scale=vf.full_scale, shows_standing_flow=vf.shows_standing_flow,
                admissible=tuple(vf.admissible), unjudged_zero_flow=vf.unjudged_zero_flow,
                unjudged_origin=vf.unjudged_origin))

    @classmethod
    def from_prepared(cls, p: PreparedModel) -> RunModel:
        model = model_from_toml(p.toml, path="RunConfig.model")
        v = p.valve_fit
        vf = None if v is None else ValveFit(
            curve=ValveCurve(tuple(float(x) for x in v.demand), tuple(float(x) for x in v.flow)),
            zero_flow_kg_s=float(v.zero_flow_kg_s),
            zero_flow_se_kg_s=math.inf if v.zero_flow_se_kg_s is None
            else float(v.zero_flow_se_kg_s),
            lag_s=float(v.lag_s), residual_std_kg_s=float(v.residual_std_kg_s),
            residual_lr_std_kg_s=float(v.residual_lr_std_kg_s), n_used=int(v.n_used),
            demand_min=float(v.demand_min), demand_max=float(v.demand_max),
            extrapolated=bool(v.extrapolated), knots=tuple(float(x) for x in v.knots),
            family=v.family, band=ExtrapolationBand(tuple(v.band_demand), tuple(v.band_sigma))
            if v.band_demand else None, full_scale=v.full_scale,
            shows_standing_flow=v.shows_standing_flow, admissible=tuple(v.admissible),
            unjudged_zero_flow=None if v.unjudged_zero_flow is None
            else (float(v.unjudged_zero_flow[0]), float(v.unjudged_zero_flow[1])),
            unjudged_origin=None if v.unjudged_origin is None
            else (str(v.unjudged_origin[0]), float(v.unjudged_origin[1])))
        return cls(model=model, valve_fit=vf, noise={k: float(x) for k, x in p.noise.items()},
                   period_s=float(p.period_s), source=p.source, origin=p.origin,
                   window=None if p.window is None else tuple(int(x) for x in p.window),  # type: ignore[arg-type]
                   warnings=tuple(p.warnings), standing_flow_is_fault=p.standing_flow_is_fault,
                   toml=p.toml, balance_ref_kg_s=p.balance_ref_kg_s,
                   meter_offset_kg_s=p.meter_offset_kg_s)

    def to_table(self) -> dict[str, Any]:
        """The JSON form as plain builtins (what ``RunConfig.model`` holds, as a dict)."""
        table: dict[str, Any] = msgspec.to_builtins(self.to_prepared())
        return table

    @classmethod
    def from_table(cls, t: Mapping[str, Any]) -> RunModel:
        """:meth:`to_table`'s inverse; ConfigError when it is malformed."""
        try:
            return cls.from_prepared(msgspec.convert(dict(t), type=PreparedModel))
        except msgspec.ValidationError as exc:
            raise ConfigError(f"prepared model is malformed: {exc}") from None

    @classmethod
    def of_window(cls, wm: WindowModel, origin: str, standing_flow_is_fault: bool
                  ) -> RunModel:
        """The run's model from what a window of ticks gave (:func:`identify`)."""
        return cls(model=wm.model, valve_fit=wm.valve_fit, noise=wm.noise,
                   period_s=wm.period_s, source=wm.source, origin=origin, window=wm.window,
                   warnings=wm.warnings, standing_flow_is_fault=standing_flow_is_fault,
                   toml=model_to_toml(wm.model), balance_ref_kg_s=wm.balance_ref_kg_s,
                   meter_offset_kg_s=wm.meter_offset_kg_s)


def identify_window(
    signals: Sequence[str], t_ns: NDArray[np.int64], values: NDArray[np.float64],
    quality: NDArray[np.int8], opts: ModelOptions, *, origin: str,
    deadbands: Mapping[str, float] | None = None, model: FittedModel | None = None,
    model_origin: str | None = None, valve_full_scale: float | None = None,
) -> RunModel:
    """The run's model from a window of ticks (:func:`pipeline.identify.window.identify`
    with the ``[services.model]`` options)."""
    wm = identify(signals, t_ns, values, quality, origin=origin, narx=opts.narx,
                  standing_flow_is_fault=opts.standing_flow_is_fault, deadbands=deadbands,
                  model=model, valve_full_scale=valve_full_scale, model_origin=model_origin)
    return RunModel.of_window(wm, model_origin or origin, opts.standing_flow_is_fault)


def warm_up(opts: ModelOptions) -> WarmUp:
    """The warm-up of a live feed without a model (``[services.model]`` options)."""
    return WarmUp(opts.fit_hours, narx=opts.narx,
                  standing_flow_is_fault=opts.standing_flow_is_fault)


def from_model_file(path: str, opts: ModelOptions) -> RunModel:
    """A model file alone (no data to measure the valve on: the detector's defaults)."""
    model = _load(path)
    if model.valve_fit:  # the unit's reference model: its own valve statistics and noise
        try:
            vf = valve_fit_from_dict(model.valve_fit)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"[valve_fit] of the model is malformed: {exc}", file=path) \
                from None
        return RunModel(model=model, valve_fit=vf, noise=dict(model.noise),
                        period_s=model.period_s, source="file", origin=path, window=None,
                        warnings=(f"unit model {path}: valve and noise from its own fit "
                                  "window",),
                        standing_flow_is_fault=opts.standing_flow_is_fault,
                        toml=model_to_toml(model))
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
# Resolving the model of a run


def resolve(cfg: RunConfig, progress: Callable[[str], None] | None = None) -> RunModel | None:
    """The run's model: prepared (``cfg.model``), from ``--model``, or identified from the
    replay input, in this process; None when neither a model nor a readable input file is
    given (a live feed, an injected tick source: the warm-up)."""
    if cfg.model is not None:
        return RunModel.from_prepared(cfg.model)
    opts = ModelOptions.from_run(cfg)
    cfg = _readable(cfg)
    if opts.model_file is None and cfg.replay is None:
        return _live_unit_model(cfg, opts)
    return _resolve(cfg, opts, progress)


def live_unit_model(cfg: RunConfig) -> str | None:
    """The unit's reference model that the tag map of the run's live source names
    (``[unit] model``: the tail's, the OPC UA source's), or None."""
    from services.runtime.topology import live_tagmap

    tm = live_tagmap(cfg)
    return None if tm is None else tm.unit_model


def _live_unit_model(cfg: RunConfig, opts: ModelOptions) -> RunModel | None:
    """A live feed without ``--model``: its tag map's unit model, else None (the warm-up)."""
    path = live_unit_model(cfg)
    return None if path is None else from_model_file(path, opts)


def _readable(cfg: RunConfig) -> RunConfig:
    """``cfg`` without its replay when the replay's file is not there to read ahead (an
    injected tick source, or no such file: the replay itself reports that)."""
    if cfg.replay is not None and not os.path.isfile(cfg.replay.file):
        return replace(cfg, replay=None)
    return cfg


def _resolve(cfg: RunConfig, opts: ModelOptions,
             progress: Callable[[str], None] | None) -> RunModel:
    if cfg.replay is None:
        assert opts.model_file is not None
        return from_model_file(opts.model_file, opts)
    from services.storage.sources import read_window

    model = _load(opts.model_file) if opts.model_file is not None else None
    t0 = time.perf_counter()
    w = read_window(cfg.replay, cfg.unit, opts.fit_hours)
    return model_of_window(cfg, opts, w, model, progress, t0)


def model_of_window(cfg: RunConfig, opts: ModelOptions, w: Window, model: FittedModel | None
                    = None, progress: Callable[[str], None] | None = None,
                    t0: float | None = None) -> RunModel:
    """The run's model from ``w``, the first ``fit_hours`` of its input from ``--start``
    (what :func:`resolve` does once it has read the window; a fleet task reads its window
    across the files of its slice, ``services.fleet.task``): ``--model`` (``model``, loaded
    here when None), else the tag map's ``[unit] model``, used as it is when it carries its
    own valve statistics and noise, else identified from the window."""
    assert cfg.replay is not None
    if model is None and opts.model_file is not None:
        model = _load(opts.model_file)
    t0 = time.perf_counter() if t0 is None else t0
    model_path = opts.model_file
    if model is None and w.unit_model is not None:  # the tag map's [unit] model
        model, model_path = _load(w.unit_model), w.unit_model
    if progress is not None:
        what = "measuring the valve of the model on" if model is not None else "identifying " \
            "the model from"
        progress(f"{what} the first {opts.fit_hours:g} h of {cfg.replay.file} "
                 f"({len(w.t_ns):,} ticks)")
    if not len(w.t_ns):
        if model is not None:
            return from_model_file(str(model_path), opts)
        rm = prior_model(opts)
        return replace(rm, warnings=("no ticks in the identification window: paper default "
                                     "parameters",), origin=cfg.replay.file)
    rm = identify_window(w.signals, w.t_ns, w.values, w.quality, opts,
                         origin=cfg.replay.file, deadbands=w.deadbands, model=model,
                         model_origin=model_path, valve_full_scale=w.valve_full_scale)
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

    Returns ``(cfg with cfg.model set, the model, seconds it took)``; ``cfg`` unchanged when
    no service of the run needs a model or no model can be resolved before the stream
    (live feed). Writes ``OUT.model.toml`` beside a recording. ``startup``: the command's
    own start-up work, run once in any case, beside the identification when it can be
    (:class:`~services.runtime.startup.StartUp`); the seconds are the model's alone.
    """
    su = startup if startup is not None else StartUp()
    if not wants_model(cfg):
        su.here(None)
        return cfg, None, 0.0
    t0 = time.perf_counter()
    rm: RunModel | None
    if cfg.model is not None:
        rm, secs = RunModel.from_prepared(cfg.model), 0.0
        su.here(rm)
    else:
        opts = ModelOptions.from_run(cfg)
        inputs = _readable(cfg)
        if inputs.replay is not None and opts.worker:
            got = resolve_beside(
                lambda say: _resolve(inputs, opts, say if progress is not None else None),
                RunModel.to_prepared, RunModel.from_prepared, su, progress)
        else:
            got = None
        if got is not None:
            rm, secs = got
        else:
            rm = _live_unit_model(inputs, opts) if opts.model_file is None and \
                inputs.replay is None else _resolve(inputs, opts, progress)
            secs = time.perf_counter() - t0
            su.here(rm)
    if rm is None:
        return cfg, None, 0.0
    opts = ModelOptions.from_run(cfg)
    path = model_file_for(cfg)
    if path is not None and opts.write and path.parent.is_dir():
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(rm.toml, encoding="utf-8")
        tmp.replace(path)
    return replace(cfg, model=rm.to_prepared()), rm, secs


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
            self.warmup = warm_up(self.model_opts)
            rm = prior_model(self.model_opts)
        self.run_model: RunModel = rm
        self.sample_producers = self.topology.producers("sample")

    @property
    def warming_up(self) -> bool:
        return self.warmup is not None and not self.warmup.done

    def _sample_source_gone(self) -> bool:
        """A sample producer of this run was seen and none is alive any more."""
        live = self.liveness
        if live is None:
            return False
        live.update()
        prod = self.sample_producers
        return bool(prod & live.seen) and not prod & live.alive

    def _finished(self) -> bool:
        if super()._finished():
            return True
        if self.stop_requested and self.replay_end is None and self._sample_source_gone() \
                and self.liveness is not None and self.liveness.stream_end is None:
            self.finish()  # the producer failed without replay.end: end cleanly, not hang
            return True
        return False

    def warm_step(self, sample: PlantSample) -> RunModel | None:
        """Feed the warm-up (live feed without a model); the model once identified."""
        if self.warmup is None or self.warmup.done:
            return None
        wm = self.warmup.push(sample)
        if wm is None:
            return None
        rm = RunModel.of_window(wm, self.warmup.origin, self.model_opts.standing_flow_is_fault)
        self.run_model = rm
        return rm


def __getattr__(name: str) -> Any:
    """``Window`` of earlier releases: :class:`services.storage.sources.Window` (lazily:
    storage loads mcap, which the stream services do not need)."""
    if name == "Window":
        from services.storage.sources import Window

        return Window
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
