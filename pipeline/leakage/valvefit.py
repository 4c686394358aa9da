"""Identify the spray valve's installed characteristic from data: ``fit_valve_curve``.

Model, for usable samples ``k`` (flow meter and demand both good)::

    m_k = q0 + sum_i s_i b_i(v_k) + e_k,     s_i >= 0   (monotone: flow never falls with demand)

    v_k     demand after a first-order lag tau:
            ``v_k = v_{k-1} + (1 - exp(-dt/tau)) (u_k - v_{k-1})``
    b_0(v)  = min(v, k_1)                      first segment, extended linearly down to v = 0
    b_i(v)  = clip(v - k_i, 0, k_{i+1} - k_i)  inner segments
    b_K(v)  = max(v - k_{K-1}, 0)              last segment, extended linearly upward

so ``flow(v)`` is continuous piecewise linear with knots ``k_0..k_K`` at quantiles of the
usable demand (the lowest segment split at its quarter and half, so the curvature at low
openings does not bend the extrapolation), slope ``s_i`` on segment ``i`` (extended
linearly beyond both ends), and
``q0 = flow(0)``: the flow the meter shows at zero demand, i.e. the leak or meter offset
extrapolated to a shut valve (the real Xin'an valve never goes below 3 % open, so this is an
extrapolation there, flagged ``extrapolated``). A negative ``q0`` means a valve that passes
nothing below ``u0 = -q0 / s_0`` (dead band); then the standing flow is 0.

Fit: bounded linear least squares (``scipy.optimize.lsq_linear``, ``s_i >= 0``) inside
iteratively reweighted Huber loops (c = 1.345 sigma, sigma = 1.4826 MAD of the residuals), so
spikes and transients do not bend the curve. Knots at quantiles follow where the demand
stays; a stretch it only crosses (the opening ramp after a night with the valve shut) is split
so that no segment is wider than ``1 / segments`` of the demand range, and the first segment,
whose slope is extended to zero demand, is no narrower than a quarter of that (:func:`_knots`).
The lag ``tau`` is chosen among candidates by the smallest long-run residual scale
(:func:`lag_criterion`): a wrong lag shows as runs of one sign while the demand moves, which
the per-sample scale hardly sees.

Residual scales for the detector: ``sigma`` (per sample, robust) and the long-run ``sigma_lr``
by batch means, ``sigma_lr^2 = b var(block means of b samples)``, the variance per sample of
a long sum of correlated residuals, which is what a CUSUM accumulates.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.errors import InputError
from pipeline.leakage.valvefamily import (
    SHAPE_TOL,
    ExtrapolationBand,
    choose_family,
    extension,
    label,
)
from pipeline.plant.valve import ValveCurve

Vec = NDArray[np.float64]
MIN_SAMPLES = 20  # fewer usable samples than this cannot identify a curve
MIN_SEGMENT_SAMPLES = 40  # an inserted knot leaves at least this many samples per segment
MAX_EXTRAPOLATION = 0.25  # smallest demand at most this share of the largest (q0 credible)
SHUT_FRACTION = 0.02  # data down to this share of full scale reach a shut valve: q0 measured
DEFAULT_LAGS_S: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0, 30.0, 60.0)


@dataclass(frozen=True)
class ValveFit:
    """Result of :func:`fit_valve_curve`. Flows in kg/s, demand in the unit it was given."""

    curve: ValveCurve  # the valve alone: flow through the valve, 0 at zero demand (leak excl.)
    zero_flow_kg_s: float  # flow extrapolated to zero demand: the leak or meter offset, >= 0
    zero_flow_se_kg_s: float  # standard error of zero_flow_kg_s (long-run residual scale)
    lag_s: float  # first-order valve lag that fitted best [s]
    residual_std_kg_s: float  # robust per-sample std of m - observed_curve(v) [kg/s]
    residual_lr_std_kg_s: float  # long-run (batch-means) std per sample [kg/s]
    n_used: int  # usable samples in the fit
    demand_min: float  # smallest usable demand
    demand_max: float  # largest usable demand
    extrapolated: bool  # zero demand lies below the data (q0 is an extrapolation)
    knots: tuple[float, ...]  # segment knots of the fit (demand)
    # Extensions (issue 15; defaults keep older constructors working):
    family: str = "piecewise"  # installed characteristic beyond the data (valvefamily), or
    #                            "measured" when the data reach a shut valve
    band: ExtrapolationBand | None = None  # 1-sigma flow error of the curve by demand [kg/s]
    full_scale: float | None = None  # demand at full travel (the prior of the valve's size)
    shows_standing_flow: bool | None = None  # the data show the standing flow (see below);
    #                                          None = the older rule on the demand range
    admissible: tuple[str, ...] = ()  # families the data cannot tell from the chosen one
    unjudged_zero_flow: tuple[float, float] | None = None  # (q0, se) the free fit put at a
    #   shut valve, set aside: a valve through the origin fits nearly as well (valvefamily
    #   SHAPE_TOL); named in the model warning. None: none set aside
    unjudged_origin: tuple[str, float] | None = None  # that valve's family and its shape
    #   error over the free fit's (valvefamily._shape_error)

    @property
    def zero_flow_credible(self) -> bool:
        """The data reach near enough to a shut valve for :attr:`zero_flow_kg_s` to be a
        measurement, not a guess: they cover at least ``1 - MAX_EXTRAPOLATION`` of the way
        from zero demand to their largest demand (smallest demand <= MAX_EXTRAPOLATION x
        largest). A valve seen only between, say, 1.7 and 2.5 kg/s says little about the
        flow at 0 (a concave characteristic's chord does not pass through the origin), so a
        standing flow inferred from it is not reported as a leak (the detector then judges
        change from the observed curve instead). A valve held shut (demand 0 throughout) or seen
        from 3 % open (Xin'an, over days) is. With an installed characteristic fitted
        (``shows_standing_flow`` set): whether the data show a standing flow beyond its
        extrapolation uncertainty (:func:`pipeline.leakage.valvefamily.choose_family`)."""
        if self.shows_standing_flow is not None:
            return self.shows_standing_flow
        return self.demand_min <= MAX_EXTRAPOLATION * max(self.demand_max, 0.0)

    def observed_curve(self) -> ValveCurve:
        """What the meter reads in normal operation: ``curve(v) + zero_flow_kg_s``.

        Use it as the detector's valve when the fitting window is known to be leak-free
        (then a standing meter offset is not a leak); use :attr:`curve` to report the
        standing flow at a shut valve as a leak or offset (the real-data case).
        """
        d = self.curve.demand
        q = tuple(v + self.zero_flow_kg_s for v in self.curve.flow)
        return ValveCurve(d, q)


def lagged_demand(u: ArrayLike, period_s: float, tau_s: float) -> Vec:
    """First-order lag of the demand ``u`` (n,), NaN held: ``v_k = v_{k-1} + a (u_k - v_{k-1})``,
    ``a = 1 - exp(-period/tau)`` (``tau = 0``: ``v = u``)."""
    x = np.asarray(u, dtype=float)
    if tau_s <= 0.0:
        return x.copy()
    a = 1.0 - math.exp(-period_s / tau_s)
    out = np.empty_like(x)
    v = math.nan
    for k, uk in enumerate(x.tolist()):
        if math.isfinite(uk):
            v = uk if not math.isfinite(v) else v + a * (uk - v)
        out[k] = v
    return out


def _knots(vs: Vec, segments: int) -> Vec:
    """Segment knots for the demand samples ``vs`` (module docstring): quantiles, the lowest
    segment split at its quarter and half, and every segment wider than ``1 / segments`` of
    the demand range split evenly, as far as each piece keeps ``MIN_SEGMENT_SAMPLES``; the
    first segment no narrower than a quarter of that.

    Quantiles alone follow where the demand *stays*: a valve held shut for most of the
    window (a night at low load) piles them onto zero, and the range it crosses only on its
    way up becomes one straight segment. Its curvature then goes into the lag (a long lag
    bends a straight line's response to a ramp like a convex curve) and into the long-run
    residual scale, and the wrong lag raises flow residuals at every later fast move.
    """
    K = max(1, segments)
    probs = np.linspace(0.0, 1.0, K + 1)
    if len(vs) >= 40 * (K + 2) and K > 1:  # refine the low end, where q0 is extrapolated
        probs = np.concatenate(([0.0, 0.25 / K, 0.5 / K], probs[1:]))
    q = np.quantile(vs, probs)
    span = float(q[-1] - q[0])
    if span <= 1e-9 * max(1.0, abs(float(q[-1]))):
        raise InputError("valve fit: the demand does not vary in the usable data")
    width = span / K
    srt = np.sort(vs)
    cand = [float(q[0])]
    for a, b in zip(q[:-1].tolist(), q[1:].tolist(), strict=True):
        pieces = max(1, math.ceil((b - a) / width - 1e-9))
        while pieces > 1:  # evenly spaced, each piece holding enough samples for its slope
            edges = a + (b - a) * np.arange(pieces + 1) / pieces
            counts = np.diff(np.searchsorted(srt, edges, side="right"))
            if int(counts.min()) >= MIN_SEGMENT_SAMPLES:
                break
            pieces -= 1
        cand += [a + (b - a) * j / pieces for j in range(1, pieces)] + [b]
    knots = [cand[0]]
    for k in cand[1:]:
        if k - knots[-1] > 0.02 * span:
            knots.append(k)
    # The flow at zero demand extends the first segment's slope over the distance from the
    # lowest demand to zero: a first segment only as wide as a dwell at the lowest demand
    # (the low-end quantiles all fall there) would extrapolate the noise of that dwell.
    while len(knots) > 2 and knots[1] - knots[0] < 0.25 * width:
        del knots[1]
    if len(knots) < 2:
        knots.append(float(q[-1]))
    return np.array(knots)


def _basis(v: Vec, knots: Vec) -> Vec:
    """Design matrix (n, K+1): column 0 intercept (flow at v = 0), then segment slopes."""
    K = len(knots) - 1
    A = np.empty((len(v), K + 1))
    A[:, 0] = 1.0
    if K == 1:
        A[:, 1] = v
        return A
    A[:, 1] = np.minimum(v, knots[1])  # first segment, linear down to (and below) v = 0
    for i in range(1, K - 1):
        A[:, i + 1] = np.clip(v - knots[i], 0.0, knots[i + 1] - knots[i])
    A[:, K] = np.maximum(v - knots[K - 1], 0.0)
    return A


def _robust_scale(r: Vec) -> float:
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


def _bounded_ls(A: Vec, m: Vec, w: Vec) -> Vec:
    """``argmin sum w (A c - m)^2`` with ``c_0`` free and ``c_i >= 0``, solved on the
    normal equations' Cholesky factor (``G = A^T W A = R^T R``: the same objective up to a
    constant as ``|R c - R^-T A^T W m|^2``), so the bounded solver works on a p x p system."""
    from scipy.linalg import cholesky, solve_triangular  # imported when used: scipy pulls in
    from scipy.optimize import lsq_linear  # argparse, which the pure core must not import

    p = A.shape[1]
    Aw = A * w[:, None]
    G = Aw.T @ A
    G += np.eye(p) * (1e-12 * float(np.trace(G)) / p + 1e-300)
    R = cholesky(G, lower=False)
    y = solve_triangular(R, Aw.T @ m, trans="T", lower=False)
    lb = np.zeros(p)
    lb[0] = -np.inf
    coef: Vec = lsq_linear(R, y, bounds=(lb, np.full(p, np.inf)), method="bvls").x
    return coef


def _irls(A: Vec, m: Vec, iters: int = 6) -> tuple[Vec, Vec]:
    """Huber IRLS with bounds (intercept free, slopes >= 0): (coefficients, weights)."""
    w = np.ones(len(m))
    coef = np.zeros(A.shape[1])
    for _ in range(iters):
        coef = _bounded_ls(A, m, w)
        r = m - A @ coef
        s = max(_robust_scale(r), 1e-9)
        c = 1.345 * s
        a = np.abs(r)
        w = np.where(a <= c, 1.0, c / np.maximum(a, 1e-300))
    return coef, w


def long_run_std(r: ArrayLike, ok: ArrayLike | None = None, block: int | None = None) -> float:
    """Batch-means long-run std per sample of residuals ``r`` (n,): ``sqrt(b var(means))``.

    Blocks of ``block`` consecutive samples (default ``clip(n // 30, 5, 120)``) that are all
    ``ok``; never below the plain std. NaN when fewer than 5 blocks.
    """
    x = np.asarray(r, dtype=float)
    good = np.isfinite(x) if ok is None else (np.asarray(ok, dtype=bool) & np.isfinite(x))
    n = len(x)
    b = int(np.clip(n // 30, 5, 120)) if block is None else int(block)
    nb = n // b
    if nb < 5:
        return math.nan
    xs = x[: nb * b].reshape(nb, b)
    gs = good[: nb * b].reshape(nb, b).all(axis=1)
    if gs.sum() < 5:
        return math.nan
    means = xs[gs].mean(axis=1)
    plain = float(np.std(x[good]))
    return max(math.sqrt(b * float(np.var(means, ddof=1))), plain)


def lag_criterion(r: ArrayLike, sel: ArrayLike, scale: float) -> float:
    """What the lag is chosen by: the long-run (batch-means) std of the residuals ``r``
    (``sel`` usable), each clipped at 4 robust scales ``scale`` as the detector clips its
    CUSUM increments; ``scale`` itself when too few blocks.

    A wrong lag leaves a residual of one sign for as long as the demand keeps moving one
    way (a load ramp): rare in a window that mostly holds still, so the per-sample robust
    scale hardly sees it (and the curve, free to bend along a ramp seen once, absorbs part
    of it), but it is a run of same-signed residuals, which is what a CUSUM adds up and what
    the long-run std measures. The detector's threshold grows with that std, so this lag
    is also the one that lets it detect fastest at its false-alarm rate.
    """
    c = 4.0 * max(scale, 1e-12)
    lr = long_run_std(np.clip(np.asarray(r, dtype=float), -c, c), sel)
    return lr if math.isfinite(lr) else scale


def fit_valve_curve(
    demand: ArrayLike,
    flow: ArrayLike,
    usable: ArrayLike,
    *,
    period_s: float = 1.0,
    segments: int = 6,
    lags_s: tuple[float, ...] = DEFAULT_LAGS_S,
    full_scale: float | None = None,
) -> ValveFit:
    """Fit the monotone valve characteristic ``flow(demand)`` robustly (module docstring).

    demand: (n,) DCS demand, kg/s or % (consecutive ticks ``period_s`` apart).
    flow: (n,) measured spray flow, kg/s. usable: (n,) bool, both values good.
    full_scale: the demand at full travel (the tag map's ``full_scale_kg_s`` for a demand in
    %; default: 10 kg/s or 1.25 x the largest demand seen, whichever is larger): the prior of
    the installed characteristic that continues the curve beyond the data.
    Raises :class:`InputError` when fewer than 20 usable samples or the demand never varies.
    """
    u = np.asarray(demand, dtype=float)
    m = np.asarray(flow, dtype=float)
    ok = np.asarray(usable, dtype=bool)
    if not (u.shape == m.shape == ok.shape and u.ndim == 1):
        raise InputError("valve fit: demand, flow and usable must be 1-D arrays of one length")
    ok = ok & np.isfinite(u) & np.isfinite(m)
    if ok.sum() < MIN_SAMPLES:
        raise InputError(f"valve fit: {int(ok.sum())} usable samples, need {MIN_SAMPLES}")
    lags = [t for t in lags_s if t == 0.0 or t >= 0.5 * period_s] or [0.0]

    best: tuple[float, float, float, Vec, Vec, Vec, Vec] | None = None
    for tau in lags:
        v = lagged_demand(np.where(np.isfinite(u), u, np.nan), period_s, tau)
        sel = ok & np.isfinite(v)
        vs = v[sel]
        kn = _knots(vs, segments)
        A = _basis(vs, kn)
        coef, _ = _irls(A, m[sel])
        r_all = np.full(len(u), np.nan)
        r_all[sel] = m[sel] - A @ coef
        scale = _robust_scale(r_all[sel])
        crit = lag_criterion(r_all, sel, scale)
        if best is None or crit < best[0] * (1.0 - 1e-6):
            best = (crit, scale, tau, kn, coef, r_all, A)
    assert best is not None
    _, scale, tau, kn, coef, r_all, A = best
    sel = np.isfinite(r_all)
    sigma_lr = long_run_std(r_all, sel)
    if not math.isfinite(sigma_lr):
        sigma_lr = scale
    sigma_lr = max(sigma_lr, scale)

    # Flow at zero demand and its standard error: q0 = coef[0] (column 0 is flow(0)).
    q0 = float(coef[0])
    try:
        cov = np.linalg.inv(A.T @ A) * sigma_lr**2
        se = math.sqrt(max(float(cov[0, 0]), 0.0))
    except np.linalg.LinAlgError:
        se = math.inf
    slopes = coef[1:]
    flows_at_knots = _basis(kn, kn) @ coef  # fitted flow at each knot
    vmin, vmax = float(kn[0]), float(kn[-1])
    fs = float(full_scale) if full_scale is not None and full_scale > 0 else \
        max(10.0, 1.25 * vmax)
    measured = vmin <= SHUT_FRACTION * fs  # the data reach a shut valve: q0 is measured
    v_best = lagged_demand(np.where(np.isfinite(u), u, np.nan), period_s, tau)
    n_eff = max(float(sel.sum()) * (scale / max(sigma_lr, 1e-12)) ** 2, 2.0)
    choice = choose_family(v_best[sel], m[sel], fs, sigma_lr, n_eff)
    if measured:
        zero, zero_se, shows = (max(q0, 0.0) if slopes[0] > 0.0 else 0.0), se, None
    else:
        zero, zero_se, shows = choice.q0_kg_s, choice.q0_se_kg_s, choice.shows_standing_flow
    # Observed flow (valve + standing flow) at the knots inside the data; beyond them the
    # installed characteristic (valvefamily.extension), anchored at the data's ends.
    obs_at_knots = [float(x) for x in flows_at_knots]
    ext, band = extension(replace(choice, q0_kg_s=zero), (vmin, obs_at_knots[0]),
                          (vmax, obs_at_knots[-1]))
    if measured and (q0 < 0.0 and slopes[0] > 0.0):  # dead band: no flow below u0
        u0 = -q0 / float(slopes[0])
        d = [0.0, u0] + [float(k) for k in kn[1:] if k > u0]
        f = [0.0, 0.0] + [float(flows_at_knots[i]) for i in range(1, len(kn)) if kn[i] > u0]
    elif measured:
        d = [0.0] + [float(k) for k in kn[1:] if k > 0.0]
        f = [0.0] + [float(flows_at_knots[i] - zero) for i in range(1, len(kn)) if kn[i] > 0.0]
    else:
        below = [float(x) for x in band.demand if x < vmin]
        d = below + [float(k) for k in kn]
        f = [float(ext(np.array([x]))[0]) - zero for x in below] + \
            [q - zero for q in obs_at_knots]
    # (a dead band found beyond the data, u0 > vmax: a meter reading below zero at a shut
    # valve, a negative offset, continues from u0)
    above = [float(x) for x in band.demand if x > max(vmax, d[-1])]
    d += above
    f += [float(ext(np.array([x]))[0]) - zero for x in above]
    if len(d) < 2:  # every knot at or below zero: a single linear segment from 0
        d = [0.0, 1.0]
        f = [0.0, float(slopes[-1])]
    f = list(np.maximum.accumulate(np.maximum(np.array(f), 0.0)))
    f[0] = 0.0 if d[0] <= 0.0 else f[0]
    curve = ValveCurve(tuple(d), tuple(float(x) for x in f))
    return ValveFit(
        curve=curve,
        zero_flow_kg_s=zero,
        zero_flow_se_kg_s=zero_se,
        lag_s=float(tau),
        residual_std_kg_s=float(scale),
        residual_lr_std_kg_s=float(sigma_lr),
        n_used=int(sel.sum()),
        demand_min=vmin,
        demand_max=vmax,
        extrapolated=vmin > 0.02 * max(abs(vmax), 1e-12),
        knots=tuple(float(k) for k in kn),
        family="measured" if measured else choice.chosen.family,
        band=band,
        full_scale=fs,
        shows_standing_flow=shows,
        admissible=tuple(ff.family for ff in choice.admissible),
        unjudged_zero_flow=None if measured else choice.set_aside,
        unjudged_origin=None if measured or choice.set_aside is None or
        choice.through_origin is None else (choice.through_origin.family,
                                            choice.shape_ratio),
    )


def valve_fit_to_dict(vf: ValveFit) -> dict[str, object]:
    """Plain data of a :class:`ValveFit` (JSON and TOML: no None, no inf): the run's prepared
    model and the model file's ``[valve_fit]`` table."""
    d: dict[str, object] = {
        "demand": list(vf.curve.demand), "flow": list(vf.curve.flow),
        "zero_flow_kg_s": vf.zero_flow_kg_s, "lag_s": vf.lag_s,
        "residual_std_kg_s": vf.residual_std_kg_s,
        "residual_lr_std_kg_s": vf.residual_lr_std_kg_s, "n_used": vf.n_used,
        "demand_min": vf.demand_min, "demand_max": vf.demand_max,
        "extrapolated": vf.extrapolated, "knots": list(vf.knots), "family": vf.family,
        "admissible": list(vf.admissible),
    }
    if math.isfinite(vf.zero_flow_se_kg_s):
        d["zero_flow_se_kg_s"] = vf.zero_flow_se_kg_s
    if vf.band is not None:
        d["band_demand"] = list(vf.band.demand)
        d["band_sigma"] = list(vf.band.sigma)
    if vf.full_scale is not None:
        d["full_scale"] = vf.full_scale
    if vf.shows_standing_flow is not None:
        d["shows_standing_flow"] = vf.shows_standing_flow
    if vf.unjudged_zero_flow is not None:
        d["unjudged_zero_flow_kg_s"] = list(vf.unjudged_zero_flow)
    if vf.unjudged_origin is not None:
        d["unjudged_origin_family"] = vf.unjudged_origin[0]
        d["unjudged_origin_ratio"] = vf.unjudged_origin[1]
    return d


def valve_fit_from_dict(v: Mapping[str, Any]) -> ValveFit:
    """Inverse of :func:`valve_fit_to_dict` (KeyError, TypeError, ValueError when malformed)."""
    band = None
    if "band_demand" in v:
        band = ExtrapolationBand(tuple(float(x) for x in v["band_demand"]),
                                 tuple(float(x) for x in v["band_sigma"]))
    sf = v.get("shows_standing_flow")
    fs = v.get("full_scale")
    uz = v.get("unjudged_zero_flow_kg_s")
    return ValveFit(
        curve=ValveCurve(tuple(float(x) for x in v["demand"]),
                         tuple(float(x) for x in v["flow"])),
        zero_flow_kg_s=float(v["zero_flow_kg_s"]),
        zero_flow_se_kg_s=float(v.get("zero_flow_se_kg_s", math.inf)),
        lag_s=float(v["lag_s"]), residual_std_kg_s=float(v["residual_std_kg_s"]),
        residual_lr_std_kg_s=float(v["residual_lr_std_kg_s"]),
        n_used=int(v["n_used"]), demand_min=float(v["demand_min"]),
        demand_max=float(v["demand_max"]), extrapolated=bool(v["extrapolated"]),
        knots=tuple(float(x) for x in v["knots"]), family=str(v.get("family", "piecewise")),
        band=band, full_scale=None if fs is None else float(fs),
        shows_standing_flow=None if sf is None else bool(sf),
        admissible=tuple(str(x) for x in v.get("admissible", ())),
        unjudged_zero_flow=None if uz is None else (float(uz[0]), float(uz[1])),
        unjudged_origin=(str(v["unjudged_origin_family"]), float(v["unjudged_origin_ratio"]))
        if "unjudged_origin_family" in v else None)


def describe_extrapolation(vf: ValveFit) -> str:
    """One line on what the valve fit says beyond the demand it saw (a model warning, the
    detector's ``leak.setup`` event)."""
    fam = label(vf.family)
    at0 = f"{vf.zero_flow_kg_s:.3f} +- {vf.zero_flow_se_kg_s:.3f} kg/s"
    seen = f"valve: demand seen from {vf.demand_min:.3g} to {vf.demand_max:.3g} only"
    if vf.zero_flow_credible and vf.zero_flow_kg_s > 0:
        return (f"{seen}; extrapolated as a {fam} characteristic, the data show a standing "
                f"flow at a shut valve of {at0}: reported as a finding (a leak, a meter "
                f"offset or a positioner zero error)")
    if vf.zero_flow_credible:
        return f"{seen}; extrapolated as a {fam} characteristic: no standing flow"
    others = ", ".join(label(f) for f in vf.admissible[1:]) or "none"
    if vf.unjudged_zero_flow is not None:
        q, se = vf.unjudged_zero_flow
        how = ""
        if vf.unjudged_origin is not None:
            fam_o, ratio = vf.unjudged_origin
            how = f" (a {label(fam_o)} characteristic fits {ratio:.1f}x as far off)"
        return (f"{seen}; a standing flow at a shut valve ({q:.3f} +- {se:.3f} kg/s by a free "
                f"fit) is not judged: a valve through the origin explains the data nearly "
                f"as well{how}, so it is the band's shape carried to zero, not a "
                f"measurement (a standing flow must fit {SHAPE_TOL:g}x better); the {fam} "
                f"characteristic is extrapolated through the origin and the detector judges "
                f"change from the curve seen. A shut-valve test (close the valve, read the "
                f"meter) or a unit model (hrsg fit) from a period that reaches a shut valve "
                f"would measure it")
    return (f"{seen}; the data show no standing flow, the {fam} characteristic is "
            f"extrapolated through the origin (the detector allows for its spread, "
            f"{others} fitting as well)")
