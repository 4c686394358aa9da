"""Installed valve characteristics that extrapolate like a valve (issue 15).

A piecewise-linear curve fitted on the demand a valve was seen at says nothing about the
demand it was not seen at: the slope of a narrow first segment, extended to zero demand, is
not a valve. Beyond the data the curve continues as a *parametric installed characteristic*
instead, in the demand's fraction of full scale ``x = v / full_scale``::

    flow(v) = q0 + Q * f(x),      f(0) = 0, f(1) = 1, f increasing

    linear            f(x) = x
    equal-percentage  f(x) = (R^x - 1) / (R - 1)          R = 30 (trim rangeability)
    quick-opening     f(x) = 1 - (1 - x)^2

each also with a seat dead zone of ``SEAT`` (2 % of travel passes nothing:
``f((x - s) / (1 - s))``, 0 below ``s``), as real trims have;
``Q`` is the flow at full travel (its prior: the tag map's full scale, the flow a valve is
sized for); ``q0`` the standing flow at a shut valve, held at 0 (through the origin) unless
the data show one: the model with ``q0`` free must fit clearly better (BIC over the data's
effective sample count), ``q0`` must exceed three standard errors, and no valve through the
origin may come near it, installed ones included: each family also at an authority ``a`` of
0.5 and 0.25 (a line taking ``1 - a`` of the pressure drop at full flow,
``f_a = f / sqrt(a + (1 - a) f^2)``, the textbook installed characteristic; named
``linear/a0.50``) must leave at least ``SHAPE_TOL`` times the free fit's shape error (its
residual scale with the RMS misfit over equal stretches of the demand, :func:`_shape_error`,
so the few samples nearest a shut valve weigh as much as the band the valve dwells in).
A band far from a shut valve is fitted about as well by a free ``q0`` as by a valve whose
shape the families lack (a quick-opening trim at authority 0.85 is more concave than any of
them): the BIC then sees a shape error as a standing flow, on 10 of 192 randomized tuning
plants, healthy ones among them, at 0.1-5 kg/s; there the valves through the origin come
within 0.8-1.7x of the free fit, where Xin'an's standing flow leaves 9.3x (the default 6 h
window; 5.1x over a day). The installed variants decide this only; the curve beyond the
data is one of the six families. Each family is fitted
by Huber-weighted least squares with a weak ridge prior pulling ``Q`` to the full scale (so a
narrow band still gives a finite gain); the family with the smallest residual scale is
chosen, and every family whose scale is within ``ADMISSIBLE`` of it stays *admissible*: the
data cannot tell them apart.

The extrapolation's uncertainty at a demand ``v`` (:class:`ExtrapolationBand`) is the
spread of the admissible families' flows at ``v`` (each anchored to the data's end, so they
agree inside the data) plus the chosen family's parameter standard error there. The leak
detector allows that much flow error beyond the fitted range, and the reported leak size and
the standing flow carry it. Pure numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]
RANGEABILITY = 30.0  # equal-percentage trim [-]
SEAT = 0.02  # seat dead zone of the "+seat" variants [fraction of travel]
FAMILIES = ("linear", "equal_percentage", "quick_opening", "linear+seat",
            "equal_percentage+seat", "quick_opening+seat")
ADMISSIBLE = 0.10  # families within this share of the best residual scale stay admissible
TIE = 0.005  # scales within this share are a tie: the simpler family is chosen
PRIOR_REL_SD = 0.5  # the ridge prior on Q: full scale +- this share of it
BAND_POINTS = 9  # points of the extrapolation band below and above the data
AUTHORITIES = (0.5, 0.25)  # installed variants tried against a standing flow
INSTALLED = tuple(f"{fam}/a{a:.2f}" for a in AUTHORITIES for fam in FAMILIES)
SHAPE_TOL = 2.0  # a standing flow: every valve through the origin leaves this x the free
#                  fit's shape error (module docstring, _shape_error)
SHAPE_BINS = 8  # equal stretches of the demand seen, for the shape error
SHAPE_MIN_BIN = 5  # samples a stretch needs to count


def shape(family: str, x: Vec | float) -> Vec:
    """``f(x)`` of a family, ``x`` clipped to [0, 1.5] (the curve continues past 100 %)."""
    if "/a" in family:  # installed at an authority a: f / sqrt(a + (1 - a) f^2)
        trim, a_txt = family.split("/a", 1)
        a = float(a_txt)
        if not 0.0 < a <= 1.0:
            raise ValueError(f"valve family {family!r}: authority outside (0, 1]")
        f = shape(trim, x)
        inst: Vec = f / np.sqrt(a + (1.0 - a) * f * f)
        return inst
    if family.endswith("+seat"):
        xs = (np.asarray(x, dtype=float) - SEAT) / (1.0 - SEAT)
        return shape(family[: -len("+seat")], np.maximum(xs, 0.0))
    xx: Vec = np.clip(np.asarray(x, dtype=float), 0.0, 1.5)
    out: Vec
    if family == "linear":
        out = xx
    elif family == "equal_percentage":
        out = (RANGEABILITY ** xx - 1.0) / (RANGEABILITY - 1.0)
    elif family == "quick_opening":
        out = np.where(xx <= 1.0, 1.0 - (1.0 - xx) ** 2, 1.0)
    else:
        raise ValueError(f"unknown valve family {family!r}")
    return out


@dataclass(frozen=True)
class FamilyFit:
    """One family fitted to (demand, flow)."""

    family: str
    q0_kg_s: float  # standing flow at a shut valve (0 when held)
    gain_kg_s: float  # Q: flow at full travel [kg/s]
    q0_free: bool  # q0 fitted (the data show a standing flow) or held at 0
    scale_kg_s: float  # robust residual scale [kg/s]
    cov: tuple[tuple[float, float], tuple[float, float]]  # covariance of (q0, Q) [(kg/s)^2]
    full_scale: float  # demand at x = 1 (the demand's unit)

    def flow(self, v: Vec | float) -> Vec:
        return self.q0_kg_s + self.gain_kg_s * shape(self.family, np.asarray(v) / self.full_scale)

    def se(self, v: Vec | float) -> Vec:
        """Standard error of the fitted flow at ``v`` [kg/s]."""
        f = shape(self.family, np.asarray(v, dtype=float) / self.full_scale)
        (a, b), (_, d) = self.cov
        return np.sqrt(np.maximum(a + 2.0 * b * f + d * f * f, 0.0))


def _huber_ls(A: Vec, m: Vec, info: float, prior_mean: Vec, prior_prec: Vec, iters: int = 6
              ) -> tuple[Vec, Vec, float]:
    """Huber IRLS of ``m ~ A c`` in information units: each sample carries ``info`` (the
    effective samples per sample over the long-run variance), plus a ridge prior (mean and
    precision per coefficient). Returns (coefficients, their covariance, the robust
    residual scale)."""
    w: Vec = np.ones(len(m))
    c: Vec = np.zeros(A.shape[1])
    scale = 1e-9
    cov: Vec = np.full((A.shape[1], A.shape[1]), np.inf)
    for _ in range(iters):
        Aw = A * w[:, None]
        G = info * (Aw.T @ A) + np.diag(prior_prec)
        rhs = info * (Aw.T @ m) + prior_prec * prior_mean
        G += np.eye(len(c)) * 1e-12 * max(float(np.trace(G)), 1e-300)
        try:
            c = np.asarray(np.linalg.solve(G, rhs), dtype=np.float64)
            cov = np.asarray(np.linalg.inv(G), dtype=np.float64)
        except np.linalg.LinAlgError:
            break
        r = m - A @ c
        scale = max(float(1.4826 * np.median(np.abs(r - np.median(r)))), 1e-9)
        k = 1.345 * scale
        a = np.abs(r)
        w = np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
    return c, cov, scale


def fit_family(family: str, v: Vec, m: Vec, full_scale: float, sigma_lr: float,
               n_eff: float, q0_free: bool) -> FamilyFit:
    """Fit one family; ``sigma_lr``/``n_eff`` size the standard errors (correlated data)."""
    f = shape(family, v / full_scale)
    info = n_eff / max(len(v), 1) / max(sigma_lr, 1e-9) ** 2
    q_prec = 1.0 / (PRIOR_REL_SD * full_scale) ** 2  # the ridge prior on Q
    if q0_free:
        A = np.column_stack([np.ones(len(v)), f])
        c, cov, scale = _huber_ls(A, m, info, np.array([0.0, full_scale]),
                                  np.array([0.0, q_prec]))
        q0, Q = float(c[0]), float(c[1])
        cv = ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1])))
    else:
        c, cov, scale = _huber_ls(f[:, None], m, info, np.array([full_scale]),
                                  np.array([q_prec]))
        q0, Q = 0.0, float(c[0])
        cv = ((0.0, 0.0), (0.0, float(cov[0, 0])))
    return FamilyFit(family, q0, max(Q, 0.0), q0_free, scale, cv, full_scale)


@dataclass(frozen=True)
class FamilyChoice:
    """The families fitted to one valve and what they say beyond the data."""

    chosen: FamilyFit
    admissible: tuple[FamilyFit, ...]  # the chosen one first
    shows_standing_flow: bool  # the data show a standing flow (q0 free, selected, > 3 se)
    q0_kg_s: float  # the standing flow (0 when not shown)
    q0_se_kg_s: float  # its standard error, the family spread included
    set_aside: tuple[float, float] | None = None  # (q0, se) the free fit found, not shown
    #   because a valve through the origin comes within SHAPE_TOL of it
    through_origin: FamilyFit | None = None  # the best valve through the origin, installed
    #                                          variants included
    shape_ratio: float = math.inf  # its shape error over the free fit's (_shape_error);
    #                                inf when the BIC found no standing flow to test


def _shape_error(ff: FamilyFit, v: Vec, m: Vec, bins: NDArray[np.intp]) -> float:
    """How far a fitted curve is from the data across the demand they span: its robust
    residual scale combined with the RMS of the median residual in ``SHAPE_BINS`` equal
    stretches of demand (those holding ``SHAPE_MIN_BIN`` samples or more). The residual
    scale alone is set by where the demand dwells and down-weights the few samples nearest a
    shut valve as outliers, which are the ones that tell a standing flow from a valve's
    curvature; each stretch of demand counts alike here."""
    r = m - ff.flow(v)
    meds = [float(np.median(r[bins == b])) for b in range(SHAPE_BINS)
            if int(np.count_nonzero(bins == b)) >= SHAPE_MIN_BIN]
    bias2 = float(np.mean(np.square(meds))) if meds else 0.0
    return math.sqrt(ff.scale_kg_s ** 2 + bias2)


def choose_family(v: Vec, m: Vec, full_scale: float, sigma_lr: float, n_eff: float
                  ) -> FamilyChoice:
    """Fit every family with q0 held and free; choose (module docstring)."""
    n = max(n_eff, 2.0)
    held = [fit_family(fam, v, m, full_scale, sigma_lr, n_eff, False) for fam in FAMILIES]
    free = [fit_family(fam, v, m, full_scale, sigma_lr, n_eff, True) for fam in FAMILIES]

    def bic(ff: FamilyFit, k: int) -> float:
        return n * math.log(max(ff.scale_kg_s, 1e-9) ** 2) + k * math.log(n)

    def best_of(fits: list[FamilyFit]) -> FamilyFit:
        """The smallest residual scale; on a tie (within TIE) the first in FAMILIES order:
        the plain trims before the seat variants, an assumption the data must ask for."""
        lo = min(ff.scale_kg_s for ff in fits)
        return next(ff for ff in fits if ff.scale_kg_s <= lo * (1.0 + TIE))

    best_held = best_of(held)
    best_free = best_of(free)
    q0_se_param = math.sqrt(max(best_free.cov[0][0], 0.0))
    free_ok = [ff for ff in free if ff.scale_kg_s <= best_free.scale_kg_s * (1 + ADMISSIBLE)]
    spread = float(np.ptp([ff.q0_kg_s for ff in free_ok])) / 2.0 if len(free_ok) > 1 else 0.0
    q0_se = math.hypot(q0_se_param, spread)
    evidence = (bic(best_free, 2) + 10.0 < bic(best_held, 1)  # clearly better: BIC
                and best_free.q0_kg_s > 3.0 * q0_se)
    origin, ratio = best_held, math.inf
    if evidence:  # no valve through the origin, installed ones included, comes near it
        edges = np.linspace(float(v.min()), float(v.max()), SHAPE_BINS + 1)[1:-1]
        bins = np.searchsorted(edges, v)
        origins = held + [fit_family(fam, v, m, full_scale, sigma_lr, n_eff, False)
                          for fam in INSTALLED]
        shape_err = [_shape_error(ff, v, m, bins) for ff in origins]
        i = int(np.argmin(shape_err))
        origin = origins[i]
        ratio = shape_err[i] / max(_shape_error(best_free, v, m, bins), 1e-12)
    shows = evidence and ratio >= SHAPE_TOL
    pool = free if shows else held
    best = best_free if shows else best_held
    adm = [best] + [ff for ff in pool if ff is not best
                    and ff.scale_kg_s <= best.scale_kg_s * (1 + ADMISSIBLE)]
    return FamilyChoice(best, tuple(adm), shows, best.q0_kg_s if shows else 0.0,
                        q0_se if shows else math.sqrt(max(best_held.cov[1][1], 0.0)) *
                        float(shape(best_held.family, v.min() / full_scale)),
                        set_aside=(best_free.q0_kg_s, q0_se) if evidence and not shows
                        else None, through_origin=origin, shape_ratio=ratio)


def label(family: str) -> str:
    """A family's name for people: ``quick_opening+seat/a0.50`` -> ``quick-opening+seat
    installed at authority 0.50``."""
    trim, _, a = family.partition("/a")
    name = trim.replace("_", "-")
    return f"{name} installed at authority {a}" if a else name


@dataclass(frozen=True)
class ExtrapolationBand:
    """1-sigma flow uncertainty of the valve curve by demand [kg/s]: 0 inside the fitted
    range, growing beyond it (module docstring). ``sigma_at(v)`` interpolates."""

    demand: tuple[float, ...]
    sigma: tuple[float, ...]

    def sigma_at(self, v: float) -> float:
        return float(np.interp(v, self.demand, self.sigma))


def extension(choice: FamilyChoice, anchor_lo: tuple[float, float],
              anchor_hi: tuple[float, float]) -> tuple[Callable[[Vec], Vec],
                                                       ExtrapolationBand]:
    """The curve beyond the data and its band: the chosen family anchored at the data's
    ends ``(demand, flow)`` (below: through the standing flow; above: from the last point),
    and the admissible families' spread plus the parameter error."""
    lo_v, lo_q = anchor_lo
    hi_v, hi_q = anchor_hi
    fs = choice.chosen.full_scale
    q0 = choice.q0_kg_s

    def below(ff: FamilyFit, v: Vec) -> Vec:
        # anchored at (lo_v, lo_q) and at (0, q0): the family's shape in between
        f_lo = float(shape(ff.family, lo_v / fs))
        f = shape(ff.family, v / fs)
        if f_lo <= 1e-12:
            return np.full_like(v, lo_q)
        return q0 + (lo_q - q0) * f / f_lo

    def above(ff: FamilyFit, v: Vec) -> Vec:
        return hi_q + ff.gain_kg_s * (shape(ff.family, v / fs) - float(shape(ff.family,
                                                                             hi_v / fs)))

    def ext(v: Vec) -> Vec:
        x = np.asarray(v, dtype=float)
        return np.where(x < lo_v, below(choice.chosen, x), above(choice.chosen, x))

    lo_pts = np.linspace(0.0, lo_v, BAND_POINTS) if lo_v > 0 else np.zeros(0)
    hi_top = max(1.2 * fs, hi_v * 1.5, hi_v + 1e-6)
    hi_pts = np.linspace(hi_v, hi_top, BAND_POINTS)
    sig_lo, sig_hi = [], []
    for v in lo_pts.tolist():
        vals = [float(below(ff, np.array([v]))[0]) for ff in choice.admissible]
        gap = (lo_v - v) / max(lo_v, 1e-12)  # 0 at the data, 1 at a shut valve
        sig_lo.append(math.hypot((max(vals) - min(vals)) / 2.0, choice.q0_se_kg_s * gap))
    for v in hi_pts.tolist():
        vals = [float(above(ff, np.array([v]))[0]) for ff in choice.admissible]
        se = float(choice.chosen.se(v)) - float(choice.chosen.se(hi_v))
        sig_hi.append(math.hypot((max(vals) - min(vals)) / 2.0, max(se, 0.0)))
    d = [*lo_pts.tolist()[:-1], lo_v, hi_v, *hi_pts.tolist()[1:]]
    s = [*sig_lo[:-1], 0.0, 0.0, *sig_hi[1:]]
    dd: list[float] = []
    ss: list[float] = []
    for a, b in zip(d, s, strict=True):  # strictly increasing demand
        if dd and a <= dd[-1]:
            ss[-1] = max(ss[-1], b)
            continue
        dd.append(a)
        ss.append(b)
    if len(dd) < 2:
        dd, ss = [0.0, max(hi_top, 1.0)], [0.0, 0.0]
    return ext, ExtrapolationBand(tuple(dd), tuple(ss))
