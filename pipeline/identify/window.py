"""The model of a run from a window of ticks: identification, valve statistics, noise levels.

Pure (arrays in, a :class:`WindowModel` out). The shell (``services.stages.model``) reads
the window (the first ``fit_hours`` of the replay input, or of a live feed: :class:`WarmUp`)
and turns the result into the run's model, which the estimator and the leak detector share.

- :func:`identify`: the plant parameters (:func:`pipeline.identify.fit_ticks`) and the valve
  curve (:func:`pipeline.leakage.fit_valve_curve`) of the window, or, for a model file, the
  valve statistics of its curve on the window (:func:`valve_stats`);
- :func:`noise_levels`: the measurement noise of the estimator's rows
  (:func:`pipeline.estimator.measurement_noise_std`), floored at the archive's resolution.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from pipeline import estimator as est
from pipeline import leakage
from pipeline.errors import InputError
from pipeline.identify.fit import FitOptions, NarxOptions, fit_ticks
from pipeline.identify.modelfile import FittedModel
from pipeline.leakage import ValveFit
from pipeline.leakage.changepoint import find_change
from pipeline.leakage.energy import SteamProperties, spray_series
from pipeline.leakage.valvefit import (
    DEFAULT_LAGS_S,
    describe_extrapolation,
    lag_criterion,
    lagged_demand,
    long_run_std,
    valve_fit_from_dict,
    valve_fit_to_dict,
)
from pipeline.messages import PlantSample
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve
from pipeline.signals import QUALITIES, usable_codes

NS = 1_000_000_000
MEASURED = ("T_sh_out", "T_dsh_out", "m_spray")  # the estimator's measurement rows
# Smallest measurement noise std kept [signal units]: a signal interpolated between sparse
# historian points has almost no second difference, so its estimate needs a floor.
NOISE_FLOOR = {"T_sh_out": 0.1, "T_dsh_out": 0.1, "m_spray": 0.01}


@dataclass(frozen=True)
class WindowModel:
    """What a window of ticks says about the plant (:func:`identify`)."""

    model: FittedModel  # plant parameters and valve curve (the valve alone, leak excluded)
    valve_fit: ValveFit | None  # valve lag and residual scales of that curve; None: unknown
    noise: dict[str, float]  # measurement noise std of T_sh_out [degC], T_dsh_out, m_spray
    period_s: float  # tick period of the data [s]
    source: str  # "fit" (identified), "file" (a model file's curve measured), "prior"
    window: tuple[int, int, int] | None  # (first t_ns, last t_ns, ticks) of the data used
    warnings: tuple[str, ...]  # what was assumed or could not be identified
    # Extensions (issue 15): the meter against the DSH energy balance over the window
    balance_ref_kg_s: float | None = None  # m_spray - w_E of the meter as corrected (the
    #                                        balance's own level); None: not measured
    meter_offset_kg_s: float = 0.0  # meter offset the balance showed over the whole
    #                                 window (removed before the valve fit) [kg/s]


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


BALANCE_SIGNALS = ("m_steam", "T_dsh_in", "T_dsh_out", "T_spray", "p_steam")
BALANCE_TOL_KG_S = 0.12  # |median(m_spray - w_E)| over the window above this: a meter offset
# (about 1.5 degC of relative DSH thermocouple error at the tuning seeds' balance
# sensitivity, 0.06-0.09 kg/s per degC at 1-2 kg/s of spray, flow_sensitivity; the balance's
# own level on seeds 0-39 was within +-0.02 kg/s; offsets to be found: 0.25-0.4 kg/s)
BALANCE_MIN_SHARE = 0.5  # ... judged when the balance is defined on this share of ticks


def balance_water(signals: Sequence[str], values: NDArray[np.float64],
                  quality: NDArray[np.int8], props: SteamProperties | None = None
                  ) -> NDArray[np.float64] | None:
    """The water the DSH energy balance implies on each tick
    (:func:`pipeline.leakage.energy.spray_series`; NaN where a signal is unusable or the
    balance undefined), or None when one of :data:`BALANCE_SIGNALS` is not measured."""
    col = {s: i for i, s in enumerate(signals)}
    if any(s not in col for s in BALANCE_SIGNALS):
        return None
    cols = []
    for s in BALANCE_SIGNALS:
        x = values[:, col[s]]
        cols.append(np.where(_usable(quality[:, col[s]], x), x, np.nan))
    m, t_in, t_out, t_w, p = cols
    return spray_series(props or SteamProperties(), m, t_in, t_out, t_w, p)


def meter_against_balance(water: NDArray[np.float64] | None, m: NDArray[np.float64],
                          ok: NDArray[np.bool_]) -> float | None:
    """Median of ``m - water`` over the ticks where both are usable: the meter's level
    against the DSH energy balance (independent of the valve: a leak is water, which both
    see; a meter offset is not), or None when the balance is not measured or defined on
    fewer than ``BALANCE_MIN_SHARE`` of the usable ticks (at least 20)."""
    if water is None:
        return None
    sel = ok & np.isfinite(water)
    n = int(sel.sum())
    if n < max(20, BALANCE_MIN_SHARE * int(ok.sum())):
        return None
    return float(np.median(m[sel] - water[sel]))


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


def identify(
    signals: Sequence[str], t_ns: NDArray[np.int64], values: NDArray[np.float64],
    quality: NDArray[np.int8], *, origin: str, narx: bool = False,
    standing_flow_is_fault: bool = True, deadbands: Mapping[str, float] | None = None,
    model: FittedModel | None = None, valve_full_scale: float | None = None,
    model_origin: str | None = None,
) -> WindowModel:
    """The model of a window of ticks: signals (k,), t_ns (n,), values (n, k), quality
    (n, k) ``Q_*`` codes. With ``model`` (a loaded model file) only the valve statistics
    and the noise are measured here; otherwise the plant is identified
    (:func:`pipeline.identify.fit_ticks`, physics only unless ``narx``) and the valve
    curve fitted on the same ticks (:func:`pipeline.leakage.fit_valve_curve`), which
    replaces the model's valve, so model, estimator and detector hold one curve. When the
    identification fails, the paper's defaults, with a warning. ``origin`` names the data
    (for the fit report). Deterministic: the same ticks give the same model.

    Not the event: without a model, the window is cut before the first change of the valve
    residual or, where the DSH energy balance is measured (:func:`balance_water`), of the
    meter against the balance (:func:`pipeline.leakage.changepoint.find_change`), so a fault
    that starts in it is not learnt, and a warning says where. A model that carries its own valve
    statistics and noise (``[valve_fit]``, ``[noise]``: the unit's reference model from
    ``hrsg fit`` on healthy data, named ``model_origin``) is used as it is: nothing is learnt
    from this window. ``valve_full_scale``: the demand at full travel (the prior of the
    installed characteristic the valve curve continues as beyond the data)."""
    sig = tuple(signals)
    col = {s: i for i, s in enumerate(sig)}
    warnings: list[str] = []
    n = len(t_ns)
    period = period_of(t_ns, model.period_s if model is not None else 1.0)
    source = "file" if model is not None else "fit"
    if model is None and "u_cmd" in col and "m_spray" in col and n:
        # Not the event: fit on the stretch before the first change of the valve residual
        # or of the meter against the energy balance
        u0, m0 = values[:, col["u_cmd"]], values[:, col["m_spray"]]
        ok0 = _usable(quality[:, col["u_cmd"]], u0) & _usable(quality[:, col["m_spray"]], m0)
        water = balance_water(sig, values, quality)
        ch = find_change(u0, m0, ok0, period, water=water, full_scale=valve_full_scale)
        if ch is not None:
            cut = ch.index
            what = ("the spray meter's reading against the DSH energy balance changed by "
                    f"{ch.shift_kg_s:+.3f} kg/s there (a meter offset?)"
                    if ch.channel == "balance" else
                    f"the valve residual changed by {ch.shift_kg_s:+.3f} kg/s there (a leak, "
                    "a meter or positioner offset?)")
            warnings.append(
                f"identification window cut at {_iso(int(t_ns[cut]))}: {what}; the model is "
                f"fitted on the {(cut * period) / 3600:.2f} h before it, so that change "
                f"stays visible to the detector")
            t_ns, values, quality = t_ns[:cut], values[:cut], quality[:cut]
            n = cut
    # The meter against the energy balance over the window (fit): a level beyond the
    # balance's tolerance is an offset of the meter present from the start, which no change
    # point can show; the valve and the plant are fitted on the water (the meter less it).
    bal_ref: float | None = None
    meter_off = 0.0
    if model is None and "u_cmd" in col and "m_spray" in col and n:
        jm = col["m_spray"]
        m_w = values[:, jm]
        ok_m = _usable(quality[:, jm], m_w)
        lvl = meter_against_balance(balance_water(sig, values, quality), m_w, ok_m)
        if lvl is not None and abs(lvl) > BALANCE_TOL_KG_S:
            meter_off, bal_ref = lvl, 0.0
            values = values.copy()
            values[:, jm] = m_w - lvl
            warnings.append(
                f"spray meter: reads {lvl:+.3f} kg/s off the DSH energy balance over the "
                f"identification window (more than {BALANCE_TOL_KG_S:g} kg/s): a meter "
                "offset (a leak is water, which the balance sees); the valve curve and the "
                "model are fitted on the meter less that offset, and the detector reports "
                "it as meter_offset")
        elif lvl is not None:
            bal_ref = lvl
    if model is None:
        try:
            res = fit_ticks(sig, t_ns, values, quality,
                            FitOptions(narx=NarxOptions(enabled=narx)), source=origin)
            model = res.model
            warnings += [str(w) for w in res.report.get("warnings", [])]
        except InputError as exc:
            model = FittedModel(params=PaperParams(), period_s=period,
                                meta={"source": origin, "identification": f"failed: {exc}"})
            warnings.append(f"identification failed ({exc}): paper default parameters")
            source = "prior"
    vf: ValveFit | None = None
    reference = source == "file" and bool(model.valve_fit)  # the unit's reference model
    if reference:
        # Its valve and noise as fitted on its own (healthy) window: nothing is learnt from
        # the file replayed, so a fault in it stays visible.
        try:
            vf = valve_fit_from_dict(model.valve_fit)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"[valve_fit] of the model is malformed: {exc}",
                             file=model_origin or origin) from None
        warnings.append(f"unit model {model_origin or origin}: valve and noise from its own "
                        f"fit window; nothing learnt from {origin}")
    elif "u_cmd" in col and "m_spray" in col and n:
        u, m = values[:, col["u_cmd"]], values[:, col["m_spray"]]
        ok = _usable(quality[:, col["u_cmd"]], u) & _usable(quality[:, col["m_spray"]], m)
        try:
            if source == "file" and model.valve is not None:
                vf = valve_stats(model.valve, u, m, ok, period)
            else:
                vf = leakage.fit_valve_curve(u, m, ok, period_s=period,
                                             full_scale=valve_full_scale)
                # one curve and its statistics: the file, the estimator, the detector
                model = replace(model, valve=vf.curve, valve_fit=valve_fit_to_dict(vf))
        except InputError as exc:
            warnings.append(f"valve: {exc}; the detector's defaults apply")
    else:
        warnings.append("valve: u_cmd or m_spray not measured; no valve statistics")
    if vf is not None and vf.extrapolated:
        warnings.append(describe_extrapolation(vf))
    noise = dict(model.noise) if reference and model.noise else \
        noise_levels(sig, values, quality, deadbands)
    if vf is not None and "m_spray" in noise and not reference:
        # The estimator measures m_spray = valve(lag(u_cmd)) + f + noise: the meter's noise
        # about the valve curve is the valve fit's residual (the second difference of the
        # reading also holds the demand's own tick-to-tick moves).
        noise["m_spray"] = max(vf.residual_std_kg_s, _floor("m_spray", deadbands))
    window = (int(t_ns[0]), int(t_ns[-1]), n) if n else None
    if not reference:
        model = replace(model, noise=dict(noise))  # the model file carries what was used
    return WindowModel(model=model, valve_fit=vf, noise=noise, period_s=period,
                       source=source, window=window, warnings=tuple(warnings),
                       balance_ref_kg_s=bal_ref, meter_offset_kg_s=meter_off)


def _iso(t_ns: int) -> str:
    from pipeline.historian.reader import iso_utc

    return iso_utc(t_ns) or "?"


class WarmUp:
    """Buffers the first ``hours`` of samples of a live feed, then identifies the model.

    ``push(sample)`` returns the identified :class:`WindowModel` once, on the first sample
    at least ``hours`` after the first one buffered; None before and after.
    """

    def __init__(self, hours: float, origin: str = "the live feed", *, narx: bool = False,
                 standing_flow_is_fault: bool = True) -> None:
        self.hours = hours
        self.origin = origin
        self.narx = narx
        self.standing_flow_is_fault = standing_flow_is_fault
        self.samples: list[PlantSample] = []
        self.done = False

    def push(self, sample: PlantSample) -> WindowModel | None:
        if self.done:
            return None
        self.samples.append(sample)
        if sample.t_ns - self.samples[0].t_ns < self.hours * 3600 * NS:
            return None
        self.done = True
        wm = self.identify()
        self.samples = []
        return wm

    def identify(self) -> WindowModel:
        signals, t, v, q = samples_to_arrays(self.samples)
        return identify(signals, t, v, q, origin=self.origin, narx=self.narx,
                        standing_flow_is_fault=self.standing_flow_is_fault)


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
