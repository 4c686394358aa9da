"""Unscented Kalman filter on the paper's model with the leak state (one tick per step).

State ``x = [x1, x2, f]`` (degC, degC, kg/s), covariance ``P`` (3, 3). One step at tick ``k``:

1. **Predict** (filterpy ``UnscentedKalmanFilter.predict`` with ``MerweScaledSigmaPoints``):
   sigma points ``X = [x, x + U_i, x - U_i]``, ``U = chol((n + lambda) P)`` (upper, rows
   ``U_i``), propagated through :func:`pipeline.estimator.model.fx_sigmas` with the inputs of
   tick ``k-1`` held over ``dt``; ``x- = sum Wm_i X_i``,
   ``P- = sum Wc_i (X_i - x-)(X_i - x-)^T + Q dt``, ``Q = diag(q_x1, q_x2, q_leak)``.
2. **Update** with the usable measurements only (bad, stale, questionable, missing or
   non-finite rows are *skipped*; their rows are dropped from ``H``, ``R``, ``z``). The
   measurement model is linear, so the unscented update on sigma points redrawn from
   ``(x-, P-)`` (what filterpy does) equals the Kalman update exactly::

       y = z - (H x- + c),   S = H P- H^T + R,   K = P- H^T S^-1,   x+ = x- + K y
       P+ = (I - K H) P- (I - K H)^T + K R K^T          (Joseph form)

3. **Gate**: ``NIS = y^T S^-1 y`` against the chi-square quantile ``gate_prob`` (99.9 %) with
   ``m`` degrees of freedom. Beyond it, the row with the largest ``y_i^2 / S_ii`` is
   *rejected* and the test repeated with the rest. A row rejected ``reject_persist_ticks``
   times in a row is a change, not an outlier (a leak starting, a plant-model offset): its
   state variance is *inflated* by ``y_i^2 - S_ii`` and the row accepted (reported).
4. **Keep the filter sane**: ``f := max(f, 0)``; ``P := (P + P^T)/2``; the Cholesky factor for
   the next step is taken here and, if it fails, eigenvalues are floored at ``eig_floor``
   so ``P`` stays symmetric positive definite. A gap longer than ``max_dt_s`` or a
   non-finite result re-initialises from the measurements (reported).

The Zenoh service wraps this as ``state = init(cfg)`` then, per PlantSample,
``state, out = step(cfg, state, s.t_ns, s.values, s.quality)`` and publishes
``out.message(seq)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from statistics import NormalDist

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import ConfigError, InputError
from pipeline.estimator.model import (
    MEASUREMENTS,
    Held,
    constants,
    lag_step,
    rk4,
    substeps,
    valve_flow,
)
from pipeline.messages import StateEstimate
from pipeline.plant.model import Disturbances, PaperParams, steady_state
from pipeline.plant.valve import ValveCurve
from pipeline.signals import usable_value

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimator settings. ``params`` and ``valve`` come from identification
    (:mod:`pipeline.identify`, :func:`pipeline.leakage.fit_valve_curve`); noise levels from
    :func:`pipeline.estimator.noise.measurement_noise_std` on normal data, or the defaults."""

    params: PaperParams = field(default_factory=PaperParams)  # model parameters (DESIGN 5)
    valve: ValveCurve = field(default_factory=ValveCurve)  # demand -> valve flow, leak excluded
    valve_lag_s: float = 0.0  # first-order lag of the valve flow behind the demand [s]; 0 = none
    # Process noise, continuous white-noise spectral densities (Q = diag(q) * dt):
    q_x1: float = 0.01  # unmodelled SH dynamics [degC^2/s]
    q_x2: float = 0.05  # unmodelled DSH dynamics [degC^2/s]
    q_leak: float = 1e-5  # leak random walk [(kg/s)^2/s]; 1e-5: 0.19 kg/s std per hour
    # Measurement noise, standard deviations (R = diag(r^2)):
    r_T_sh_out_c: float = 0.5  # T_sh_out sensor [degC]
    r_T_dsh_out_c: float = 0.5  # T_dsh_out sensor [degC]
    r_m_spray_kg_s: float = 0.05  # spray flow meter [kg/s]
    # Initial uncertainty of states not measured on the first tick:
    p0_temp_c: float = 5.0  # x1, x2 [degC std]
    p0_leak_kg_s: float = 1.0  # f [kg/s std]
    gate_prob: float = 0.999  # chi-square gate probability on the NIS [-]
    reject_persist_ticks: int = 5  # consecutive rejections of a row before inflating [ticks]
    eig_floor: float = 1e-10  # smallest eigenvalue kept in P [state units^2]
    courant: float = 0.5  # RK4 substep: h * lambda_max <= courant [-]
    max_dt_s: float = 600.0  # a longer gap between ticks re-initialises the filter [s]
    T_spray_default_c: float = 150.0  # d5 until a spray-water temperature is seen [degC]
    m_steam_default_kg_s: float = 65.0  # d2 until a steam flow is seen [kg/s] (paper nominal)
    alpha: float = 1.0  # Merwe sigma-point spread [-] (1: no negative-weight blow-up)
    beta: float = 2.0  # Merwe prior-knowledge weight [-] (2: Gaussian)
    kappa: float = 0.0  # Merwe secondary scaling [-] (3 - n = 0 for n = 3)

    def __post_init__(self) -> None:
        positive = ("r_T_sh_out_c", "r_T_dsh_out_c", "r_m_spray_kg_s", "p0_temp_c",
                    "p0_leak_kg_s", "courant", "max_dt_s", "alpha", "eig_floor")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"estimator: {name} must be > 0")
        for name in ("q_x1", "q_x2", "q_leak", "valve_lag_s"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"estimator: {name} must be >= 0")
        if not 0.5 < self.gate_prob < 1.0:
            raise ConfigError("estimator: gate_prob must lie in (0.5, 1)")
        if self.reject_persist_ticks < 1:
            raise ConfigError("estimator: reject_persist_ticks must be >= 1")
        if 3 + self.lambda_ <= 0:
            raise ConfigError("estimator: alpha^2 (3 + kappa) must be > 0")

    @property
    def lambda_(self) -> float:
        """Merwe ``lambda = alpha^2 (n + kappa) - n`` with n = 3."""
        return self.alpha**2 * (3.0 + self.kappa) - 3.0

    @property
    def r_std(self) -> tuple[float, float, float]:
        """Measurement noise std in :data:`MEASUREMENTS` order."""
        return (self.r_T_sh_out_c, self.r_T_dsh_out_c, self.r_m_spray_kg_s)


@lru_cache(maxsize=64)
def _weights(alpha: float, beta: float, kappa: float) -> tuple[Vec, Vec]:
    """Merwe scaled weights (Wm, Wc), 7 each, as filterpy's MerweScaledSigmaPoints(3, ...)."""
    n = 3
    lam = alpha**2 * (n + kappa) - n
    c = 0.5 / (n + lam)
    Wm = np.full(2 * n + 1, c)
    Wc = np.full(2 * n + 1, c)
    Wm[0] = lam / (n + lam)
    Wc[0] = lam / (n + lam) + (1.0 - alpha**2 + beta)
    return Wm, Wc


def chi2_ppf(prob: float, dof: int) -> float:
    """Chi-square quantile for 1 to 3 degrees of freedom, closed forms (no scipy at import):
    dof 1: ``Phi^-1((1 + p)/2)^2``; dof 2: ``-2 ln(1 - p)``; dof 3: the root of
    ``F(x) = erf(sqrt(x/2)) - sqrt(2x/pi) exp(-x/2) = p`` by bisection."""
    if dof == 1:
        return NormalDist().inv_cdf(0.5 * (1.0 + prob)) ** 2
    if dof == 2:
        return -2.0 * math.log1p(-prob)
    if dof == 3:
        lo, hi = 0.0, 200.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            cdf = math.erf(math.sqrt(0.5 * mid)) - math.sqrt(2.0 * mid / math.pi) * math.exp(
                -0.5 * mid)
            if cdf < prob:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)
    raise ValueError("chi2_ppf: dof must be 1, 2 or 3")


@lru_cache(maxsize=16)
def _gates(prob: float) -> tuple[float, float, float, float]:
    """Chi-square quantiles ``prob`` for 0..3 degrees of freedom (index = dof)."""
    return (0.0, chi2_ppf(prob, 1), chi2_ppf(prob, 2), chi2_ppf(prob, 3))


@dataclass(frozen=True, slots=True)
class EstimatorState:
    """All memory of the filter. Arrays are never modified in place once stored."""

    started: bool = False  # False until the first tick initialised the filter
    t_ns: int = 0  # time of the last tick [UTC ns]
    x: Vec = field(default_factory=lambda: np.zeros(3))  # [x1 degC, x2 degC, f kg/s]
    P: Vec = field(default_factory=lambda: np.eye(3))  # (3, 3) covariance
    L: Vec = field(default_factory=lambda: np.eye(3))  # lower Cholesky factor of P
    held: Held | None = None  # inputs of the last tick, held over the next interval
    reject_run: tuple[int, int, int] = (0, 0, 0)  # consecutive rejections per measurement
    ticks: int = 0  # ticks processed


@dataclass(frozen=True, slots=True)
class EstimateOut:
    """Per-tick estimate and diagnostics (the fields of messages.StateEstimate)."""

    t_ns: int  # [UTC ns]
    x1: float  # SH outlet temperature estimate [degC]
    x2: float  # DSH outlet temperature estimate [degC]
    leak_kg_s: float  # leak estimate f >= 0 [kg/s]
    var_x1: float  # posterior variance [degC^2]
    var_x2: float  # [degC^2]
    var_leak: float  # [(kg/s)^2]
    nis: float | None  # NIS of the accepted update; None when no row was used
    nis_dof: int  # rows used in the update
    innovation: dict[str, float]  # measured - predicted, every usable row (rejected too)
    rejected: tuple[str, ...]  # rows gated out this tick
    skipped: tuple[str, ...]  # rows bad/stale/missing this tick
    inflated: tuple[str, ...]  # rows accepted after persistent rejection (variance inflated)
    reinitialised: bool  # the filter (re)started from the measurements on this tick

    def message(self, seq: int = 0) -> StateEstimate:
        """The ``hrsg/<unit>/estimate`` message of this output."""
        return StateEstimate(
            t_ns=self.t_ns,
            seq=seq,
            x1=self.x1,
            x2=self.x2,
            leak_kg_s=self.leak_kg_s,
            var={"x1": self.var_x1, "x2": self.var_x2, "leak_kg_s": self.var_leak},
            nis=self.nis,
            nis_dof=self.nis_dof,
            innovation=dict(self.innovation),
            rejected=list(self.rejected),
            skipped=list(self.skipped),
            inflated=list(self.inflated),
            reinitialised=self.reinitialised,
        )


def init(
    cfg: EstimatorConfig,
    t_ns: int | None = None,
    x0: tuple[float, float, float] | None = None,
    P0: Vec | None = None,
    held: Held | None = None,
) -> EstimatorState:
    """A filter waiting for its first tick (no arguments), or started at a known state.

    With ``t_ns`` and ``x0`` (and optionally ``P0`` (3, 3), default from the config, and the
    inputs ``held`` over the next interval) the filter starts there; otherwise the first
    call of :func:`step` initialises it from that tick's measurements.
    """
    if t_ns is None or x0 is None:
        return EstimatorState()
    P = np.diag([cfg.p0_temp_c**2, cfg.p0_temp_c**2, cfg.p0_leak_kg_s**2]) if P0 is None else P0
    P, L = _chol(np.array(P, dtype=float), cfg.eig_floor)
    return EstimatorState(True, int(t_ns), np.array(x0, dtype=float), P, L, held)


def held_inputs(
    cfg: EstimatorConfig,
    prev: Held | None,
    values: Mapping[str, float | None],
    quality: Mapping[str, str],
    dt_s: float,
) -> Held:
    """This tick's inputs: usable values, else the last ones held, else the defaults.

    Defaults: u_cmd 0, T_gt = T_gt0 (so d1 = d1_0), T_dsh_in from the d4 relation,
    T_spray and m_steam from the config. The demand passes the valve lag.
    """
    p = cfg.params
    u = usable_value(values, quality, "u_cmd")
    T_gt = usable_value(values, quality, "T_gt")
    m = usable_value(values, quality, "m_steam")
    T_in = usable_value(values, quality, "T_dsh_in")
    T_sp = usable_value(values, quality, "T_spray")
    if prev is None:
        u = 0.0 if u is None else u
        T_gt = p.T_gt0 if T_gt is None else T_gt
        m = cfg.m_steam_default_kg_s if m is None else m
        T_sp = cfg.T_spray_default_c if T_sp is None else T_sp
        v = u
        d6 = 0.0
    else:
        u = prev.u_cmd if u is None else u
        T_gt = prev.T_gt if T_gt is None else T_gt
        m = prev.m_steam if m is None else m
        T_sp = prev.T_spray if T_sp is None else T_sp
        d6 = 0.0
        if T_in is None:
            T_in = prev.T_dsh_in
        elif prev.T_dsh_in is not None and dt_s > 0:
            d6 = (T_in - prev.T_dsh_in) / dt_s
        v = lag_step(prev.v_lag, u, dt_s, cfg.valve_lag_s)
    return Held(u, v, valve_flow(cfg.valve, v), T_gt, m, T_in, T_sp, d6)


def _chol(P: Vec, floor: float) -> tuple[Vec, Vec]:
    """``(P, L)``: ``P`` with eigenvalues floored at ``floor`` when it is not safely SPD, and
    its lower Cholesky factor ``L``."""
    L: Vec
    try:
        L = np.linalg.cholesky(P).astype(np.float64, copy=False)
        if np.all(np.diag(L) > math.sqrt(floor)):
            return P, L
    except np.linalg.LinAlgError:
        pass
    P = floor_eigenvalues(P, floor)
    L = np.linalg.cholesky(P).astype(np.float64, copy=False)
    return P, L


def floor_eigenvalues(P: Vec, floor: float) -> Vec:
    """``V diag(max(lambda, floor)) V^T`` of the symmetric part of ``P``."""
    S = 0.5 * (P + P.T)
    lam, V = np.linalg.eigh(S)
    out: Vec = (V * np.maximum(lam, floor)) @ V.T
    return 0.5 * (out + out.T)


def _start(
    cfg: EstimatorConfig,
    t_ns: int,
    values: Mapping[str, float | None],
    quality: Mapping[str, str],
    ticks: int,
    prev: Held | None = None,
) -> tuple[EstimatorState, EstimateOut]:
    """Initialise from this tick's measurements (steady state of the model where missing)."""
    held = held_inputs(cfg, prev, values, quality, 0.0)
    z = [usable_value(values, quality, n) for n in MEASUREMENTS]
    f0 = 0.0 if z[2] is None else max(z[2] - held.q_valve, 0.0)
    d = Disturbances(T_gt=held.T_gt, m_steam=held.m_steam, T_spray=held.T_spray,
                     T_dsh_in=held.T_dsh_in)
    s1, s2 = steady_state(cfg.params, held.q_valve, f0, d)
    x = np.array([s1 if z[0] is None else z[0], s2 if z[1] is None else z[1], f0])
    r = cfg.r_std
    var = [
        cfg.p0_temp_c**2 if z[0] is None else r[0] ** 2,
        cfg.p0_temp_c**2 if z[1] is None else r[1] ** 2,
        cfg.p0_leak_kg_s**2 if z[2] is None else r[2] ** 2 + cfg.p0_leak_kg_s**2 * 0.01,
    ]
    if not np.all(np.isfinite(x)):  # a model without equilibrium here: fall back to inputs
        x = np.array([z[0] or held.T_dsh_in or 0.0, z[1] or held.T_dsh_in or 0.0, f0])
        x = np.nan_to_num(x)
    P, L = _chol(np.diag(var), cfg.eig_floor)
    state = EstimatorState(True, t_ns, x, P, L, held, (0, 0, 0), ticks + 1)
    skipped = tuple(n for n, v in zip(MEASUREMENTS, z, strict=True) if v is None)
    return state, _out(t_ns, x, P, None, 0, {}, (), skipped, (), True)


def _out(
    t_ns: int,
    x: Vec,
    P: Vec,
    nis: float | None,
    dof: int,
    innov: dict[str, float],
    rejected: tuple[str, ...],
    skipped: tuple[str, ...],
    inflated: tuple[str, ...],
    reinit: bool,
) -> EstimateOut:
    return EstimateOut(
        t_ns, float(x[0]), float(x[1]), float(x[2]), float(P[0, 0]), float(P[1, 1]),
        float(P[2, 2]), nis, dof, innov, rejected, skipped, inflated, reinit,
    )


# The filter's arithmetic runs on plain Python floats: for 3 states and at most 3 rows, numpy's
# per-call overhead (about 1 us per operation) costs more than the arithmetic itself. The
# public numpy forms below (predict, update) wrap the same functions; the differential test
# holds all of it to filterpy's UKF.
M3 = list[list[float]]


@lru_cache(maxsize=64)
def _weights_py(alpha: float, beta: float, kappa: float) -> tuple[tuple[float, ...],
                                                                  tuple[float, ...]]:
    """:func:`_weights` as tuples of floats (the hot path's form)."""
    Wm, Wc = _weights(alpha, beta, kappa)
    return tuple(Wm.tolist()), tuple(Wc.tolist())


def _predict_py(cfg: EstimatorConfig, x: list[float], L: M3, held: Held, dt_s: float
                ) -> tuple[list[float], M3]:
    wm, wc = _weights_py(cfg.alpha, cfg.beta, cfg.kappa)
    g = math.sqrt(3.0 + cfg.lambda_)
    c = constants(cfg.params, held)
    n = substeps(c, x[2], dt_s, cfg.courant)
    h = dt_s / n
    x0, x1, x2 = x
    L0, L1, L2 = L
    pts = [(x0, x1, x2)]
    for sg in (g, -g):  # sign * g: exact for a sign of +-1
        for i in range(3):  # column i of the lower factor = row i of filterpy's upper U
            pts.append((x0 + sg * L0[i], x1 + sg * L1[i], x2 + sg * L2[i]))
    m0 = m1 = m2 = 0.0
    prop = []
    for w, (a, b, f) in zip(wm, pts, strict=True):
        a, b = rk4(c, a, b, f, h, n)
        prop.append((a, b, f))
        m0 += w * a
        m1 += w * b
        m2 += w * f
    p00 = p01 = p02 = p11 = p12 = p22 = 0.0
    for w, (a, b, f) in zip(wc, prop, strict=True):
        d0, d1, d2 = a - m0, b - m1, f - m2
        p00 += w * d0 * d0
        p01 += w * d0 * d1
        p02 += w * d0 * d2
        p11 += w * d1 * d1
        p12 += w * d1 * d2
        p22 += w * d2 * d2
    p00 += cfg.q_x1 * dt_s
    p11 += cfg.q_x2 * dt_s
    p22 += cfg.q_leak * dt_s
    return [m0, m1, m2], [[p00, p01, p02], [p01, p11, p12], [p02, p12, p22]]


def _inv(S: M3) -> M3:
    """Inverse of a 1x1, 2x2 or 3x3 symmetric matrix (cofactors)."""
    m = len(S)
    if m == 1:
        return [[1.0 / S[0][0]]]
    if m == 2:
        a, b, d = S[0][0], S[0][1], S[1][1]
        det = a * d - b * b
        return [[d / det, -b / det], [-b / det, a / det]]
    a, b, c = S[0]
    _, d, e = S[1]
    f = S[2][2]
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    det = a * A + b * B + c * C
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    return [[A / det, B / det, C / det], [B / det, D / det, E / det], [C / det, E / det, F / det]]


def _innov_py(xp: list[float], Pp: M3, z: list[float], c: list[float], rows: tuple[int, ...],
              R: list[float]) -> tuple[list[float], M3, M3]:
    """(y, S, S^-1) of the ``rows``: ``y = z - (x- + c)``, ``S = P- + R`` on the rows."""
    y = [z[i] - xp[i] - c[i] for i in rows]
    S = []
    for i in rows:
        Pi, Ri = Pp[i], R[i]
        S.append([Pi[j] + (Ri if i == j else 0.0) for j in rows])
    return y, S, _inv(S)


def _apply_py(xp: list[float], Pp: M3, y: list[float], Si: M3, rows: tuple[int, ...],
              R: list[float]) -> tuple[list[float], M3, float]:
    """Joseph-form update ``P+ = (I - K H) P- (I - K H)^T + K R K^T`` from ``y``, ``S^-1``.

    The sums run in the order of a ``sum()`` from 0 over the rows (the same floats)."""
    m = len(rows)
    rng = range(m)
    K: M3 = []
    for Pa in Pp:
        Pr = [Pa[r] for r in rows]
        Ka = []
        for j in rng:
            v = 0.0
            for k in rng:
                v += Pr[k] * Si[k][j]
            Ka.append(v)
        K.append(Ka)
    x = []
    for a in range(3):
        Ka = K[a]
        v = 0.0
        for j in rng:
            v += Ka[j] * y[j]
        x.append(xp[a] + v)
    A = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    for j, col in enumerate(rows):
        for a in range(3):
            A[a][col] -= K[a][j]
    P0, P1, P2 = Pp
    AP = [(a0 * P0[0] + a1 * P1[0] + a2 * P2[0], a0 * P0[1] + a1 * P1[1] + a2 * P2[1],
           a0 * P0[2] + a1 * P1[2] + a2 * P2[2]) for a0, a1, a2 in A]
    Rr = [R[i] for i in rows]
    P = [[0.0] * 3 for _ in range(3)]
    for a in range(3):
        q0, q1, q2 = AP[a]
        Ka = K[a]
        for b in range(a, 3):
            Ab = A[b]
            v = q0 * Ab[0] + q1 * Ab[1] + q2 * Ab[2]
            Kb = K[b]
            for j in rng:
                v += Ka[j] * Rr[j] * Kb[j]
            P[a][b] = P[b][a] = v
    return x, P, _nis(y, Si)


def _nis(y: list[float], Si: M3) -> float:
    """``y^T S^-1 y``, summed in the order of a ``sum()`` from 0 (the same float)."""
    nis = 0.0
    for yi, Sr in zip(y, Si, strict=True):
        for Sij, yj in zip(Sr, y, strict=True):
            nis += yi * Sij * yj
    return nis


def _chol_py(P: M3, floor: float) -> M3 | None:
    """Lower Cholesky factor of a 3x3 matrix, or None when a pivot is below ``floor``."""
    a = P[0][0]
    if a <= floor:
        return None
    l00 = math.sqrt(a)
    l10 = P[1][0] / l00
    l20 = P[2][0] / l00
    b = P[1][1] - l10 * l10
    if b <= floor:
        return None
    l11 = math.sqrt(b)
    l21 = (P[2][1] - l20 * l10) / l11
    d = P[2][2] - l20 * l20 - l21 * l21
    if d <= floor:
        return None
    return [[l00, 0.0, 0.0], [l10, l11, 0.0], [l20, l21, math.sqrt(d)]]


def predict(cfg: EstimatorConfig, x: Vec, L: Vec, held: Held, dt_s: float) -> tuple[Vec, Vec]:
    """Unscented predict over ``dt_s`` with the inputs ``held``: ``(x-, P-)``.

    ``L`` is the lower Cholesky factor of the posterior ``P``; the sigma points are
    ``x +- sqrt(n + lambda) L[:, i]`` (filterpy's ``x +- U[i]``, ``U = chol_upper((n+lambda)P)``).
    """
    xp, Pp = _predict_py(cfg, x.tolist(), L.tolist(), held, dt_s)
    return np.array(xp), np.array(Pp)


def update(
    xp: Vec, Pp: Vec, z: Vec, c: Vec, rows: tuple[int, ...], R: Vec
) -> tuple[Vec, Vec, float]:
    """Kalman update on ``rows`` in Joseph form: ``(x+, P+, NIS)``.

    ``z`` (3,) measurements, ``c`` (3,) known offsets of ``h(x) = x + c``, ``R`` (3,) noise
    variances; only ``rows`` are used.
    """
    xl, Pl, zl, cl, Rl = xp.tolist(), Pp.tolist(), z.tolist(), c.tolist(), R.tolist()
    y, _, Si = _innov_py(xl, Pl, zl, cl, rows, Rl)
    x, P, nis = _apply_py(xl, Pl, y, Si, rows, Rl)
    return np.array(x), np.array(P), nis


def step(
    cfg: EstimatorConfig,
    state: EstimatorState,
    t_ns: int,
    values: Mapping[str, float | None],
    quality: Mapping[str, str],
) -> tuple[EstimatorState, EstimateOut]:
    """Advance the filter to tick ``t_ns`` (UTC ns) with one PlantSample's values/quality.

    Raises :class:`InputError` when ``t_ns`` is not after the previous tick (the service
    counts and skips such a message).
    """
    if not state.started:
        return _start(cfg, t_ns, values, quality, state.ticks)
    dt_s = (t_ns - state.t_ns) * 1e-9
    if dt_s <= 0:
        raise InputError(f"estimator: tick t_ns {t_ns} is not after the previous {state.t_ns}")
    if dt_s > cfg.max_dt_s or state.held is None:
        return _start(cfg, t_ns, values, quality, state.ticks, state.held)

    xp, Pp = _predict_py(cfg, state.x.tolist(), state.L.tolist(), state.held, dt_s)
    held = held_inputs(cfg, state.held, values, quality, dt_s)

    zs = [usable_value(values, quality, n) for n in MEASUREMENTS]
    avail = tuple(i for i in range(3) if zs[i] is not None)
    skipped = tuple(MEASUREMENTS[i] for i in range(3) if zs[i] is None)
    z = [0.0 if v is None else v for v in zs]
    c = [0.0, 0.0, held.q_valve]
    r = cfg.r_std
    R = [r[0] * r[0], r[1] * r[1], r[2] * r[2]]
    gates = _gates(cfg.gate_prob)

    innov = {MEASUREMENTS[i]: z[i] - xp[i] - c[i] for i in avail}
    rows = avail
    rejected: list[int] = []
    inflated: list[int] = []
    y: list[float] = []
    Si: M3 = []
    while rows:
        y, S, Si = _innov_py(xp, Pp, z, c, rows, R)
        m = len(rows)
        nis = _nis(y, Si)
        if nis <= gates[m]:
            break
        cand = [(y[j] * y[j] / S[j][j], j) for j, i in enumerate(rows) if i not in inflated]
        if not cand:
            break
        _, j = max(cand)
        i = rows[j]
        if state.reject_run[i] + 1 >= cfg.reject_persist_ticks:
            Pp = [row[:] for row in Pp]
            Pp[i][i] += max(y[j] * y[j] - S[j][j], 0.0)  # make y_i^2 / S_ii = 1
            inflated.append(i)
            y = []  # recompute with the inflated P-
        else:
            rejected.append(i)
            rows = rows[:j] + rows[j + 1 :]

    nis_out: float | None = None
    if rows:
        if len(y) != len(rows):  # the loop ended without a fresh innovation for these rows
            y, _, Si = _innov_py(xp, Pp, z, c, rows, R)
        xl, Pl, nis_out = _apply_py(xp, Pp, y, Si, rows, R)
    else:
        xl, Pl = xp, Pp
    if xl[2] < 0.0:
        xl[2] = 0.0
    isfinite = math.isfinite
    for v in (*xl, *Pl[0], *Pl[1], *Pl[2]):
        if not isfinite(v):
            return _start(cfg, t_ns, values, quality, state.ticks, held)
    Ll = _chol_py(Pl, cfg.eig_floor)
    x = np.array(xl)
    if Ll is None:
        P, L = _chol(np.array(Pl), cfg.eig_floor)  # eigenvalues floored
    else:
        P, L = np.array(Pl), np.array(Ll)
    run = tuple(
        state.reject_run[i] + 1 if i in rejected else (0 if i in rows else state.reject_run[i])
        for i in range(3)
    )
    new = EstimatorState(True, t_ns, x, P, L, held, (run[0], run[1], run[2]), state.ticks + 1)
    out = EstimateOut(
        t_ns, xl[0], xl[1], xl[2], Pl[0][0], Pl[1][1], Pl[2][2], nis_out, len(rows), innov,
        tuple(MEASUREMENTS[i] for i in rejected), skipped,
        tuple(MEASUREMENTS[i] for i in inflated), False,
    )
    return new, out
