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
    fx_sigmas,
    lag_step,
    substeps,
    valve_flow,
)
from pipeline.messages import StateEstimate
from pipeline.plant.model import Disturbances, PaperParams, steady_state
from pipeline.plant.valve import ValveCurve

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


def _usable(values: Mapping[str, float | None], quality: Mapping[str, str], name: str
            ) -> float | None:
    """The value of ``name`` if present, finite and of usable quality (absent quality = good)."""
    v = values.get(name)
    if v is None:
        return None
    q = quality.get(name, "good")
    if q != "good" and q != "substituted":
        return None
    v = float(v)
    return v if math.isfinite(v) else None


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
    u = _usable(values, quality, "u_cmd")
    T_gt = _usable(values, quality, "T_gt")
    m = _usable(values, quality, "m_steam")
    T_in = _usable(values, quality, "T_dsh_in")
    T_sp = _usable(values, quality, "T_spray")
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
    z = [_usable(values, quality, n) for n in MEASUREMENTS]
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


def predict(cfg: EstimatorConfig, x: Vec, L: Vec, held: Held, dt_s: float) -> tuple[Vec, Vec]:
    """Unscented predict over ``dt_s`` with the inputs ``held``: ``(x-, P-)``.

    ``L`` is the lower Cholesky factor of the posterior ``P``; the sigma points are
    ``x +- sqrt(n + lambda) L[:, i]`` (filterpy's ``x +- U[i]``, ``U = chol_upper((n+lambda)P)``).
    """
    Wm, Wc = _weights(cfg.alpha, cfg.beta, cfg.kappa)
    U = math.sqrt(3.0 + cfg.lambda_) * L.T  # rows U[i] = columns of the lower factor
    X = np.empty((7, 3))
    X[0] = x
    X[1:4] = x + U
    X[4:7] = x - U
    c = constants(cfg.params, held)
    n = substeps(c, float(x[2]), dt_s, cfg.courant)
    Xf = fx_sigmas(c, X, dt_s, n)
    xp: Vec = Wm @ Xf
    dX = Xf - xp
    Pp: Vec = (dX.T * Wc) @ dX
    Pp[0, 0] += cfg.q_x1 * dt_s
    Pp[1, 1] += cfg.q_x2 * dt_s
    Pp[2, 2] += cfg.q_leak * dt_s
    return xp, Pp


_SUBSETS: dict[tuple[int, ...], tuple[NDArray[np.intp], tuple[NDArray[np.intp], ...]]] = {}


def _ix(rows: tuple[int, ...]) -> tuple[NDArray[np.intp], tuple[NDArray[np.intp], ...]]:
    got = _SUBSETS.get(rows)
    if got is None:
        idx = np.array(rows, dtype=np.intp)
        got = (idx, np.ix_(idx, idx))
        _SUBSETS[rows] = got
    return got


def _innovation(
    xp: Vec, Pp: Vec, z: Vec, c: Vec, rows: tuple[int, ...], R: Vec
) -> tuple[Vec, Vec, Vec]:
    """(y, S, S^-1) of the ``rows``: ``y = z - (x- + c)``, ``S = P- + R`` on the rows."""
    idx, ix = _ix(rows)
    y: Vec = z[idx] - xp[idx] - c[idx]
    S: Vec = Pp[ix] + np.diag(R[idx])
    Si: Vec = np.linalg.inv(S).astype(np.float64, copy=False)
    return y, S, Si


def update(
    xp: Vec, Pp: Vec, z: Vec, c: Vec, rows: tuple[int, ...], R: Vec
) -> tuple[Vec, Vec, float]:
    """Kalman update on ``rows`` in Joseph form: ``(x+, P+, NIS)``.

    ``z`` (3,) measurements, ``c`` (3,) known offsets of ``h(x) = x + c``, ``R`` (3,) noise
    variances; only ``rows`` are used.
    """
    y, _, Si = _innovation(xp, Pp, z, c, rows, R)
    return _apply(xp, Pp, y, Si, rows, R)


def _apply(xp: Vec, Pp: Vec, y: Vec, Si: Vec, rows: tuple[int, ...], R: Vec
           ) -> tuple[Vec, Vec, float]:
    """Joseph-form update from the innovation ``y`` and ``S^-1`` of ``rows``."""
    idx, _ = _ix(rows)
    K = Pp[:, idx] @ Si  # P- H^T S^-1
    x: Vec = xp + K @ y
    A = np.eye(3)
    A[:, idx] -= K  # I - K H
    P: Vec = A @ Pp @ A.T + (K * R[idx]) @ K.T
    return x, P, float(y @ Si @ y)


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

    xp, Pp = predict(cfg, state.x, state.L, state.held, dt_s)
    held = held_inputs(cfg, state.held, values, quality, dt_s)

    zs = [_usable(values, quality, n) for n in MEASUREMENTS]
    avail = tuple(i for i in range(3) if zs[i] is not None)
    skipped = tuple(MEASUREMENTS[i] for i in range(3) if zs[i] is None)
    z = np.array([0.0 if v is None else v for v in zs])
    c = np.array([0.0, 0.0, held.q_valve])
    r = cfg.r_std
    R = np.array([r[0] * r[0], r[1] * r[1], r[2] * r[2]])
    gates = _gates(cfg.gate_prob)

    innov: dict[str, float] = {}
    rows = avail
    rejected: list[int] = []
    inflated: list[int] = []
    if avail:
        y0 = z - xp - c
        innov = {MEASUREMENTS[i]: float(y0[i]) for i in avail}
    y = Si = np.empty(0)
    while rows:
        y, S, Si = _innovation(xp, Pp, z, c, rows, R)
        nis = float(y @ Si @ y)
        if nis <= gates[len(rows)]:
            break
        cand = [(y[j] * y[j] / S[j, j], j) for j, i in enumerate(rows) if i not in inflated]
        if not cand:
            break
        _, j = max(cand)
        i = rows[j]
        if state.reject_run[i] + 1 >= cfg.reject_persist_ticks:
            Pp = Pp.copy()
            Pp[i, i] += max(float(y[j] * y[j] - S[j, j]), 0.0)  # make y_i^2 / S_ii = 1
            inflated.append(i)
            y = np.empty(0)  # recompute with the inflated P-
        else:
            rejected.append(i)
            rows = rows[:j] + rows[j + 1 :]

    if rows:
        if len(y) != len(rows):  # the loop ended without a fresh innovation for these rows
            y, _, Si = _innovation(xp, Pp, z, c, rows, R)
        x, P, nis_v = _apply(xp, Pp, y, Si, rows, R)
        nis_out: float | None = nis_v
    else:
        x, P, nis_out = xp, Pp, None
    if x[2] < 0.0:
        x = x.copy()
        x[2] = 0.0
    P = 0.5 * (P + P.T)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
        return _start(cfg, t_ns, values, quality, state.ticks, held)
    P, L = _chol(P, cfg.eig_floor)
    run = tuple(
        state.reject_run[i] + 1 if i in rejected else (0 if i in rows else state.reject_run[i])
        for i in range(3)
    )
    new = EstimatorState(True, t_ns, x, P, L, held, (run[0], run[1], run[2]), state.ticks + 1)
    out = _out(
        t_ns, x, P, nis_out, len(rows), innov,
        tuple(MEASUREMENTS[i] for i in rejected), skipped,
        tuple(MEASUREMENTS[i] for i in inflated), False,
    )
    return new, out
