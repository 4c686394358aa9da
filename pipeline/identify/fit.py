"""Model identification from a window of plant ticks: the core of ``hrsg fit``.

Arrays in, :class:`FitResult` out (:func:`fit_ticks`), so the same function serves the command
line, and the estimator fitting itself from the first hours of a replay
(:func:`fit_batches` takes the reader's ``TickBatch`` list). Steps:

1. clean the window and split it 80/20 by time (:mod:`pipeline.identify.data`);
2. physical parameters by nonlinear least squares (:mod:`pipeline.identify.physics`);
3. the valve's installed characteristic from demand and measured flow (when the leak
   detector's ``pipeline.leakage.fit_valve_curve`` is available and both are measured);
4. the NARX correction of dx2 (:mod:`pipeline.identify.narx`, :mod:`pipeline.identify.noe`):
   for every candidate lag set a network is trained by Levenberg-Marquardt on equation
   error (the one-tick change of x2 physics does not explain) over the first 75 % of the
   training part; the best few are refined by Levenberg-Marquardt on output error (the
   free-run residuals of chunks, exact sensitivities); every network is judged by its
   free-run on the last 25 % of the training part (validation, still inside the 80 %) with
   the score ``sqrt(rmse_x1^2 + (w2 rmse_x2)^2)``. The best output-error network is kept
   only if it lowers both that score and the x1 error of physics alone;
5. held-out (last 20 %) one-step and free-run errors with and without the NARX term.

Free-run on held-out data: each held-out segment is simulated from its first measured state
to its end, never reset. Progress goes to an optional ``progress(stage, fraction)`` callback.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.historian.types import TickBatch
from pipeline.identify.data import FitData, WindowOptions, prepare
from pipeline.identify.modelfile import FittedModel
from pipeline.identify.narx import NarxModel, train_lm
from pipeline.identify.noe import train_output_error
from pipeline.identify.physics import (
    PhysicsFit,
    PhysicsOptions,
    derived,
    fit_physics,
    nominal_point,
    period_holds,
)
from pipeline.identify.simulate import (
    Inputs,
    chunks,
    cut,
    inputs_from,
    linear_ok,
    one_step,
    simulate_chunks,
    simulate_linear,
)
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve

FloatArray = NDArray[np.float64]
Progress = Callable[[str, float], None]

# Candidate NARX lag sets, in seconds: (x2 delays, water delays). Converted to ticks of the
# data's period (duplicates dropped), so the same set serves 1 s and 5 s data.
DEFAULT_LAGS_S: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...] = (
    ((1.0,), (0.0,)),
    ((1.0, 2.0), (0.0, 1.0, 2.0)),
    ((1.0, 5.0), (0.0, 5.0, 10.0, 15.0)),
    ((1.0, 5.0, 10.0), (0.0, 5.0, 10.0, 15.0, 20.0, 30.0)),
)


@dataclass(frozen=True)
class NarxOptions:
    """NARX training and lag selection."""

    enabled: bool = True  # fit the dx2 correction at all (needs T_dsh_out measured)
    hidden: int = 10  # tanh units in the hidden layer [-]
    lags_s: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...] = DEFAULT_LAGS_S
    validation_fraction: float = 0.25  # last part of the training ticks used to choose lags
    max_samples: int = 4000  # equation-error samples per network (strided in time) [-]
    weight_decay: float = 1e-3  # ridge penalty on the weights, per mean squared residual [-]
    max_nfev: int = 40  # equation-error Levenberg-Marquardt evaluations per network [-]
    oe_candidates: int = 2  # best equation-error networks refined by output error [-]
    oe_max_nfev: int = 20  # output-error Levenberg-Marquardt evaluations per network [-]
    oe_chunk_s: float = 600.0  # output-error chunk length [s]
    oe_max_chunks: int = 48  # output-error chunks, spread evenly over the fit part [-]
    oe_stride_s: float = 5.0  # output-error residuals every this many seconds [s]
    oe_x2_weight: float = 0.3  # weight of the x2 free-run residual beside x1's [-]
    eval_chunk_s: float = 1800.0  # validation free-run chunk length [s]
    min_improvement: float = 0.01  # keep the network only if validation error drops this much
    smooth_s: float = 0.0  # centred moving average of x2 before forming targets [s]; 0 = none
    seed: int = 0  # weight initialisation seed [-]


@dataclass(frozen=True)
class FitOptions:
    """Everything ``hrsg fit`` can be told; the defaults suit 1 s data of a day or more."""

    window: WindowOptions = field(default_factory=WindowOptions)
    physics: PhysicsOptions = field(default_factory=PhysicsOptions)
    narx: NarxOptions = field(default_factory=NarxOptions)
    prior: PaperParams = field(default_factory=PaperParams)  # start and held values
    T_spray_default_c: float = 165.0  # spray water temperature when not measured [degC]
    fit_valve: bool = True  # identify the valve curve (needs u_cmd and m_spray)
    valve_full_scale: float | None = None  # u_cmd at full travel (the tag map's full_scale_kg_s
    #                                        of a demand in %): the valve characteristic's prior


@dataclass
class FitResult:
    """The model and the report (a JSON-able dict, see :func:`pipeline.identify.report`)."""

    model: FittedModel
    report: dict[str, Any]
    data: FitData


def _stack(batches: Sequence[TickBatch]) -> tuple[tuple[str, ...], Any, Any, Any]:
    if not batches:
        raise InputError("no ticks to fit")
    sig = batches[0].signals
    for b in batches:
        if b.signals != sig:
            raise InputError("tick batches with different signal columns")
    return (
        sig,
        np.concatenate([b.t_ns for b in batches]),
        np.concatenate([b.values for b in batches]),
        np.concatenate([b.quality for b in batches]),
    )


def fit_batches(
    batches: Sequence[TickBatch],
    options: FitOptions | None = None,
    progress: Progress | None = None,
    source: str | None = None,
) -> FitResult:
    """:func:`fit_ticks` on the historian reader's batches (e.g. the first hours of a replay,
    collected by the estimator service before it switches to the fitted model)."""
    sig, t, v, q = _stack(batches)
    return fit_ticks(sig, t, v, q, options, progress, source=source)


def _rmse(e: FloatArray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if len(e) else float("nan")


def _errors(
    p: PaperParams, inp: Inputs, pieces: list[tuple[int, int]], narx: NarxModel | None,
    chunk_ticks: int | None = None,
) -> dict[str, float]:
    """One-step and free-run errors of x1 (and x2 when measured) over ``pieces``."""
    out: dict[str, float] = {}
    if not pieces:
        return out
    runs = cut(pieces, chunk_ticks)
    ch = chunks(inp, runs, history=narx.depth if narx else 0)
    if linear_ok(narx):
        s1, s2 = simulate_linear(p, ch, inp.period_s, narx)
    else:
        s1, s2 = simulate_chunks(p, ch, inp.period_s, narx)
    m = ch.mask.copy()
    m[:, 0] = False
    e1 = (s1 - ch.x1)[m]
    out["free_run_x1_rmse"] = _rmse(e1)
    out["free_run_x1_mae"] = float(np.mean(np.abs(e1[np.isfinite(e1)])))
    out["free_run_x1_max"] = float(np.max(np.abs(e1[np.isfinite(e1)])))
    if ch.x2 is not None:
        out["free_run_x2_rmse"] = _rmse((s2 - ch.x2)[m])
    # One-step: x2 from the measurement, or from the free-run when not measured.
    x2_state = None
    if inp.x2 is None:
        x2_state = np.full(len(inp.x1), np.nan)
        x2_state[ch.index[ch.mask]] = s2[ch.mask]
    k, a1, a2 = one_step(p, inp, pieces, narx, x2_state)
    out["one_step_x1_rmse"] = _rmse(a1 - inp.x1[k])
    if inp.x2 is not None:
        out["one_step_x2_rmse"] = _rmse(a2 - inp.x2[k])
    out["ticks"] = float(sum(b - a for a, b in pieces))
    return out


def _split_validation(
    pieces: list[tuple[int, int]], fraction: float, min_len: int
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Split training pieces by time: the last ``fraction`` of their ticks for validation."""
    total = sum(b - a for a, b in pieces)
    target = (1.0 - fraction) * total
    fit: list[tuple[int, int]] = []
    val: list[tuple[int, int]] = []
    seen = 0
    for a, b in pieces:
        if seen + (b - a) <= target:
            fit.append((a, b))
        elif seen >= target:
            val.append((a, b))
        else:
            s = a + int(target - seen)
            if s - a >= min_len:
                fit.append((a, s))
            if b - s >= min_len:
                val.append((s, b))
        seen += b - a
    return fit, val


def _smooth(v: FloatArray, pieces: list[tuple[int, int]], n: int) -> FloatArray:
    if n <= 1:
        return v
    out = v.copy()
    kern = np.ones(n) / n
    for a, b in pieces:
        if b - a > n:
            seg = np.convolve(v[a:b], kern, mode="same")
            h = n // 2
            seg[:h] = v[a : a + h]
            seg[-h:] = v[b - h : b]
            out[a:b] = seg
    return out


def narx_targets(
    p: PaperParams, inp: Inputs, pieces: list[tuple[int, int]], x2_lags: tuple[int, ...],
    w_lags: tuple[int, ...], smooth_ticks: int,
) -> tuple[FloatArray, FloatArray]:
    """Features z (p + q, m) and targets (m,) [degC/s]: the one-tick change of measured x2
    the physics does not explain, ``(x2[k+1] - x2_phys[k+1]) / T``, with ``z`` from the
    measured history (lags clamped at each piece's start)."""
    assert inp.x2 is not None
    x2m = _smooth(inp.x2, pieces, smooth_ticks)
    sm = Inputs(**{**inp.__dict__, "x2": x2m})
    k1, _, a2 = one_step(p, sm, pieces, None)
    k = k1 - 1
    target = (x2m[k1] - a2) / inp.period_s
    start_of = np.concatenate([np.full(b - 1 - a, a) for a, b in pieces])
    rows = []
    for lag in x2_lags:
        rows.append(x2m[np.maximum(k - lag, start_of)])
    for lag in w_lags:
        rows.append(inp.w[np.maximum(k - lag, start_of)])
    z = np.stack(rows, axis=0)
    ok = np.isfinite(target) & np.all(np.isfinite(z), axis=0)
    return z[:, ok], target[ok]


def fit_narx(
    p: PaperParams, inp: Inputs, train: list[tuple[int, int]], opt: NarxOptions,
    min_len: int, progress: Progress | None = None,
) -> tuple[NarxModel | None, list[dict[str, Any]], float]:
    """Lag selection and training (module docstring, step 4). Returns the network (or None
    when none beats physics on validation), the candidate table and the physics-only
    validation free-run RMSE of x1."""
    T = inp.period_s
    fit_part, val_part = _split_validation(train, opt.validation_fraction, min_len)
    if not fit_part or not val_part:
        return None, [], float("nan")
    eval_ticks = max(min_len, round(opt.eval_chunk_s / T))
    wx2 = opt.oe_x2_weight

    def score(err: dict[str, float]) -> float:
        """Validation criterion: sqrt(x1^2 + (w2 x2)^2) of the free-run RMSEs."""
        x2 = err.get("free_run_x2_rmse", 0.0)
        return float(np.hypot(err["free_run_x1_rmse"], wx2 * x2))

    base_err = _errors(p, inp, val_part, None, eval_ticks)
    base = base_err["free_run_x1_rmse"]
    base_score = score(base_err)
    smooth = max(1, round(opt.smooth_s / T)) if opt.smooth_s > 0 else 1
    cands: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
    for x2s, ws in opt.lags_s:
        c = (
            tuple(sorted({max(1, round(s / T)) for s in x2s})),
            tuple(sorted({max(0, round(s / T)) for s in ws})),
        )
        if c not in cands:
            cands.append(c)
    n_steps = len(cands) + opt.oe_candidates
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress:
            progress("narx: lags and training", min(1.0, done / n_steps))

    if progress:
        progress("narx: lags and training", 0.0)
    table: list[dict[str, Any]] = []
    scored: list[tuple[float, NarxModel]] = []

    table.append({
        "x2_lags": [], "w_lags": [], "training": "none (physics alone)",
        "validation_free_run_x1_rmse": base,
        "validation_free_run_x2_rmse": base_err.get("free_run_x2_rmse", float("nan")),
        "validation_score": base_score,
    })
    x1_of: dict[int, float] = {}

    def judge(net: NarxModel, training: str) -> float:
        err = _errors(p, inp, val_part, net, eval_ticks)
        v = score(err)
        x1_of[id(net)] = err["free_run_x1_rmse"]
        table.append({
            "x2_lags": list(net.x2_lags), "w_lags": list(net.w_lags), "training": training,
            "validation_free_run_x1_rmse": err["free_run_x1_rmse"],
            "validation_free_run_x2_rmse": err.get("free_run_x2_rmse", float("nan")),
            "validation_score": v,
        })
        return v

    # 1. Equation error for every lag set (cheap): the ranking and the starting points.
    for i, (xl, wl) in enumerate(cands):
        z, t = narx_targets(p, inp, fit_part, xl, wl, smooth)
        n_theta = opt.hidden * (len(xl) + len(wl) + 2) + 1
        if len(t) < 2 * n_theta:
            tick()
            continue
        stride = max(1, len(t) // opt.max_samples)
        net = train_lm(
            z[:, ::stride], t[::stride], xl, wl, T, hidden=opt.hidden,
            weight_decay=opt.weight_decay, max_nfev=opt.max_nfev, seed=opt.seed + i,
        )
        net.info["training"] = 0.0
        v = judge(net, "equation error")
        if np.isfinite(v):
            scored.append((v, net))
        tick()
    # 2. Output error (free-run residuals) from the best few, on chunks of the fit part.
    scored.sort(key=lambda sv: sv[0])
    oe_ticks = max(min_len, round(opt.oe_chunk_s / T))
    pieces = cut(fit_part, oe_ticks, min_len)
    if len(pieces) > opt.oe_max_chunks:
        sel = np.linspace(0, len(pieces) - 1, opt.oe_max_chunks).round().astype(int)
        pieces = [pieces[i] for i in sorted(set(sel.tolist()))]
    # Equation-error networks are starting points only: what is kept must have been trained
    # on the free-run it is judged by (unless output error is switched off).
    results = [] if opt.oe_max_nfev > 0 else list(scored)
    for _v, net0 in scored[: opt.oe_candidates]:
        if opt.oe_max_nfev <= 0 or not pieces:
            break
        ch = chunks(inp, pieces, history=net0.depth)
        net = train_output_error(
            net0, p, ch, T, x2_weight=opt.oe_x2_weight, weight_decay=opt.weight_decay,
            max_nfev=opt.oe_max_nfev, stride=max(1, round(opt.oe_stride_s / T)),
        )
        net.info["training"] = 1.0
        v = judge(net, "output error")
        if np.isfinite(v):
            results.append((v, net))
        tick()
    if progress:
        progress("narx: lags and training", 1.0)
    if not results:
        return None, table, base
    # The best by the combined score that also lowers the x1 error itself.
    ok = [(v, n) for v, n in results if x1_of[id(n)] < base]
    if not ok:
        return None, table, base
    best_v, best = min(ok, key=lambda sv: sv[0])
    if not best_v < (1.0 - opt.min_improvement) * base_score:
        return None, table, base
    best.info["validation_free_run_x1_rmse"] = x1_of[id(best)]
    best.info["validation_physics_x1_rmse"] = base
    best.info["validation_score"] = best_v
    best.info["validation_physics_score"] = base_score
    return best, table, base


def _references(prior: PaperParams, inp: Inputs, idx: NDArray[np.int64], has_T_gt: bool,
                has_x2: bool) -> PaperParams:
    """Keep the prior's reference points when they lie inside the data, else centre them."""
    p = prior
    if has_T_gt:
        lo, med, hi = np.nanpercentile(inp.T_gt[idx], [1.0, 50.0, 99.0])
        if not lo <= p.T_gt0 <= hi:
            p = p.with_(T_gt0=round(float(med), 1))
    if has_x2 and inp.x2 is not None:
        mid = 0.5 * (inp.x1[idx] + inp.x2[idx])
        lo, med, hi = np.nanpercentile(mid, [1.0, 50.0, 99.0])
        if not lo <= p.t_ref <= hi:
            p = p.with_(t_ref=round(float(med), 1))
    return p


def _fit_valve(data: FitData, full_scale: float | None = None
               ) -> tuple[ValveCurve | None, str, Any]:
    """The valve curve by the leak detector's fit, when it exists and the data allow, its
    note, and the whole ValveFit (None when not fitted)."""
    if data.demand is None or "m_spray" not in data.columns:
        return None, "needs both u_cmd and m_spray", None
    try:
        from pipeline import leakage  # the leak detector's module (another component)
    except ImportError:
        return None, "pipeline.leakage.fit_valve_curve not available", None
    fitter = getattr(leakage, "fit_valve_curve", None)
    if fitter is None:
        return None, "pipeline.leakage.fit_valve_curve not available", None
    flow = data.columns["m_spray"]
    usable = np.isfinite(flow) & np.isfinite(data.demand)
    try:
        res = fitter(data.demand, flow, usable, period_s=data.period_s, full_scale=full_scale)
    except (ValueError, InputError) as exc:
        return None, f"valve fit failed: {exc}", None
    curve = getattr(res, "curve", res)
    if not isinstance(curve, ValveCurve):
        return None, "valve fit returned no ValveCurve", None
    zero = float(getattr(res, "zero_flow_kg_s", float("nan")))
    lag = float(getattr(res, "lag_s", float("nan")))
    note = (f"fitted by pipeline.leakage.fit_valve_curve (flow at zero demand {zero:.3g} kg/s, "
            f"valve lag {lag:g} s)")
    if getattr(res, "extrapolated", False):
        note += (f"; zero demand lies below the data: the flow there is extrapolated as a "
                 f"{getattr(res, 'family', 'piecewise')} characteristic")
    return curve, note, res


def _valve_fit_dict(vfit: Any) -> dict[str, Any]:
    from pipeline.leakage.valvefit import valve_fit_to_dict

    return dict(valve_fit_to_dict(vfit))


def _noise(data: FitData, vfit: Any) -> dict[str, float]:
    """Measurement noise std of the estimator's rows on the fit window (for a replay that
    takes the model as the unit's reference and measures nothing on its own file)."""
    from pipeline.estimator.noise import measurement_noise_std

    out: dict[str, float] = {}
    for s, floor in (("T_sh_out", 0.1), ("T_dsh_out", 0.1)):
        if s in data.columns:
            out[s] = measurement_noise_std(data.columns[s], floor=floor)
    if vfit is not None:
        out["m_spray"] = max(float(vfit.residual_std_kg_s), 0.01)
    return out


def _status(name: str, phys: PhysicsFit) -> str:
    """A parameter's status in the report: ``identified``, ``poorly identified``, ``not
    assessed`` (free, but too few clusters for an interval), ``regressed`` or ``held``."""
    ok = phys.identifiable.get(name)
    if name in phys.free:
        if ok is None:
            return "not assessed"
        return "identified" if ok else "poorly identified"
    if name in phys.regressed:
        return "regressed" if ok else "poorly identified"
    return "held"


def fit_ticks(
    signals: tuple[str, ...],
    t_ns: NDArray[np.int64],
    values: FloatArray,
    quality: NDArray[np.int8],
    options: FitOptions | None = None,
    progress: Progress | None = None,
    *,
    source: str | None = None,
) -> FitResult:
    """Identify the model from one window of ticks (module docstring).

    signals: (k,) canonical names; t_ns: (n,) UTC ns; values: (n, k) canonical units, NaN
    for null; quality: (n, k) ``Q_*`` codes. Raises InputError when the window cannot be
    fitted (a required signal absent, nothing usable).
    """
    opt = options or FitOptions()
    if progress:
        progress("window", 0.0)
    data = prepare(tuple(signals), t_ns, values, quality, opt.window)
    has_T_gt = "T_gt" in data.columns
    has_x2 = "T_dsh_out" in data.columns
    prior0 = opt.prior
    T_spray_fill = opt.T_spray_default_c
    inp0 = inputs_from(data, prior0.T_gt0, T_spray_fill, opt.physics.fit_m_in)
    train_idx = np.concatenate([np.arange(a, b) for a, b in data.train])
    prior = _references(prior0, inp0, train_idx, has_T_gt, has_x2)
    inp = inputs_from(data, prior.T_gt0, T_spray_fill, opt.physics.fit_m_in)
    T = data.period_s
    min_len = max(2, round(opt.window.min_segment_s / T))

    # Physics: output-error chunks spread evenly over the training part.
    chunk_ticks = max(opt.physics.min_chunk_ticks, round(opt.physics.chunk_s / T))
    pieces = cut(data.train, chunk_ticks, opt.physics.min_chunk_ticks)
    if not pieces:
        raise InputError("training stretches too short for the output-error fit")
    if len(pieces) > opt.physics.max_chunks:
        sel = np.linspace(0, len(pieces) - 1, opt.physics.max_chunks).round().astype(int)
        pieces = [pieces[i] for i in sorted(set(sel.tolist()))]
    ch = chunks(inp, pieces)
    holds, period_warnings = period_holds(prior, nominal_point(inp, train_idx), T)
    popt = opt.physics
    if holds:  # dynamics faster than the ticks: fit the statics only
        popt = replace(popt, hold=(*popt.hold, *holds))
    phys: PhysicsFit = fit_physics(prior, inp, ch, data.train, has_T_gt, popt, progress)
    p = phys.params

    valve, valve_note, vfit = (None, "not requested", None)
    if progress:
        progress("valve", 0.0)
    if opt.fit_valve:
        valve, valve_note, vfit = _fit_valve(data, opt.valve_full_scale)

    narx: NarxModel | None = None
    cand_table: list[dict[str, Any]] = []
    narx_note = "not requested"
    if opt.narx.enabled and has_x2:
        narx, cand_table, _ = fit_narx(p, inp, data.train, opt.narx, min_len, progress)
        narx_note = (
            "kept: lowers the validation free-run error" if narx is not None
            else "dropped: no lag set beat physics alone on validation"
        )
    elif opt.narx.enabled:
        narx_note = "T_dsh_out not measured: the dx2 correction cannot be trained"

    if progress:
        progress("held-out errors", 0.0)
    held_phys = _errors(p, inp, data.test, None)
    held_narx = _errors(p, inp, data.test, narx) if narx is not None else {}
    if progress:
        progress("held-out errors", 1.0)

    nominal = nominal_point(inp, train_idx)
    figures = derived(p, nominal)
    defaults = {
        "T_spray": nominal["T_spray"],
        "T_gt": nominal["T_gt"],
        "m_steam": nominal["m_steam"],
    }
    if "T_dsh_in" in nominal:
        defaults["T_dsh_in"] = nominal["T_dsh_in"]
    metrics = {f"physics_{k}": v for k, v in held_phys.items() if k != "ticks"}
    metrics.update({f"narx_{k}": v for k, v in held_narx.items() if k != "ticks"})
    warnings = list(data.warnings) + period_warnings + list(phys.warnings)
    if "T_spray" not in data.columns:
        warnings.append(
            f"T_spray not measured: {T_spray_fill:g} degC assumed (h_evap_c absorbs the error)"
        )
    if not has_T_gt:
        warnings.append(f"T_gt not measured: held at T_gt0 = {prior.T_gt0:g} degC")

    identified = {n: bool(phys.identifiable.get(n)) for n in (*phys.free, *phys.regressed)}
    fixed = dict(phys.fixed)
    for n in ("T_gt0", "t_ref", "u_max"):
        fixed.setdefault(n, "reference value, not a fitted parameter")
    meta: dict[str, Any] = {
        "source": source,
        "start_ns": int(data.t_ns[0]),
        "end_ns": int(data.t_ns[-1]),
        "split_ns": int(data.t_ns[min(data.split_index, len(data.t_ns) - 1)]),
        "train_ticks": data.n_train,
        "test_ticks": data.n_test,
        "water_signal": data.water_signal,
        "measured": sorted(data.columns),
        "narx": narx_note,
        "valve": valve_note,
        "excluded_ticks": {k: v for k, v in data.exclusions.ticks.items()},
        "ci_method": None if phys.covariance is None else phys.covariance.method,
    }
    noise = _noise(data, vfit)
    model = FittedModel(
        params=p,
        valve=valve,
        valve_fit={} if vfit is None else _valve_fit_dict(vfit),
        noise=noise,
        narx=narx,
        period_s=T,
        defaults=defaults,
        ci95=phys.ci95,
        identified=identified,
        fixed=fixed,
        metrics=metrics,
        meta=meta,
    )
    report = {
        "source": source,
        "period_s": T,
        "window": {
            "start_ns": int(data.t_ns[0]),
            "end_ns": int(data.t_ns[-1]),
            "split_ns": meta["split_ns"],
            "train_ticks": data.n_train,
            "test_ticks": data.n_test,
            "train_segments": len(data.train),
            "test_segments": len(data.test),
        },
        "exclusions": data.exclusions.as_dict(),
        "measured": sorted(data.columns),
        "water_signal": data.water_signal,
        "params": {
            n: {
                "value": v,
                "ci95": phys.ci95.get(n),
                "status": _status(n, phys),
                "reason": fixed.get(n),
            }
            for n, v in p.as_dict().items()
        },
        "correlated": [{"a": a, "b": b, "corr": c} for a, b, c in phys.correlated],
        "derived": figures,
        "nominal": nominal,
        "physics_fit": {
            "equation_error_rms": phys.cost_eq,
            "output_error_rms": phys.rmse_chunks,
            "chunks": phys.n_chunks,
            "confidence": None if phys.covariance is None else phys.covariance.as_dict(),
        },
        "held_out": {"physics": held_phys, "narx": held_narx},
        "narx": {
            "status": narx_note,
            "candidates": cand_table,
            "chosen": None if narx is None else {
                "x2_lags": list(narx.x2_lags), "w_lags": list(narx.w_lags),
                "hidden": narx.hidden, "bound_degc_s": narx.bound(),
                "training": "output error" if narx.info.get("training") else "equation error",
                **{k: v for k, v in narx.info.items() if k != "training"},
            },
            "improvement_free_run_x1": (
                1.0 - held_narx["free_run_x1_rmse"] / held_phys["free_run_x1_rmse"]
                if held_narx and held_phys.get("free_run_x1_rmse") else None
            ),
        },
        "valve": {
            "status": valve_note,
            "demand": None if valve is None else list(valve.demand),
            "flow": None if valve is None else list(valve.flow),
        },
        "warnings": warnings,
    }
    return FitResult(model=model, report=report, data=data)
