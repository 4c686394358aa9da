"""Physical parameters of the paper's model by nonlinear least squares.

Which parameters the data can identify is decided first, from what is measured and how much
it moves (:func:`choose_free`); the rest are held at the prior with the reason recorded:

* ``K1`` is a scale: only ``K1 d1_0`` and ``K1 g1`` are identifiable (held at the prior, 1).
* ``d3`` (constant metal storage) is collinear with ``d1_0`` (held, 0).
* ``g1``/``g4`` need the GT exhaust to move; ``h_evap_c`` needs the spray to move.
* ``K3``, ``ua`` need the DSH outlet measured; ``d4_0``/``g4`` enter only when the DSH inlet
  is not measured (when it is, they are fitted by regression of ``T_dsh_in`` on ``T_gt``,
  the relation the estimator falls back on when that sensor fails).
* ``m_in`` (weight of dT_dsh_in/dt) only on request (``fit_m_in``): it needs a derivative
  of a noisy signal, which the estimator does not have.

Then two stages, both ``scipy.optimize.least_squares`` (trf, bounds) over scaled parameters
``theta_i = p_i / scale_i``:

1. equation error (fast, vectorised over all ticks): the measured change of each state over
   windows of ``eq_window_s`` against the model's derivatives integrated over the window
   (rectangle rule) from the measured states: ``x(t+W) - x(t) - sum f(x_k, d_k) T``;
2. output error (simulation): every training segment is cut into chunks of ``chunk_s``; each
   chunk is simulated from its first measured state; residuals ``x1_sim - x1`` (and
   ``x2_sim - x2`` when measured). This is what the free-run error measures.

95 % confidence half-widths come from the output-error Jacobian with a cluster-robust
(sandwich) covariance (:func:`cluster_covariance`): the simulation errors inside a chunk are
strongly correlated (each chunk starts from a noisy measured state, and the model's memory
carries every error forward), so the textbook ``s^2 (J^T J)^-1`` would be far too optimistic::

    cov = (J^T J)^-1 (sum_g S_g S_g^T) (J^T J)^-1,   S_g = J_g^T r_g   (clusters g = 1..G)

in its small-sample form (CR3, the delete-one-cluster jackknife, see
:func:`cluster_covariance`), and ``ci95 = t_{0.975, G-1} sqrt(diag(cov))``. The middle
term has rank <= G, so it needs many more clusters than free parameters ``k``: with
``G >= 2 k`` chunks (``clusters_per_param``) each chunk is a cluster; otherwise the chunks
are cut into blocks of at least ``block_memory_factor`` times the model's memory (its
slowest time constant, or the integrated autocorrelation time of the per-tick score if
longer) and each block is a cluster. When even that gives fewer than ``2 k`` clusters, the
window is too short to tell what it determines: no intervals (NaN), every free parameter's
status "not assessed", no confounding reported. Bounds keep ``ua`` and ``h_evap_c``
physical (>= 0: the heat picked up falls as the steam gets hotter; the latent heat is
positive).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.identify.simulate import (
    Chunks,
    Inputs,
    simulate_linear,
    stack_params,
    substeps,
    x2_steady,
)
from pipeline.plant.model import Disturbances, PaperParams, derivatives

FloatArray = NDArray[np.float64]
Progress = Callable[[str, float], None]

# Order, typical size (for scaling and for judging a confidence interval) and bounds.
ORDER = ("K2", "d1_0", "g1", "ua", "K3", "h_evap_c", "d4_0", "g4", "m_in")
SCALE: dict[str, float] = {
    "K2": 1e-4, "d1_0": 1000.0, "g1": 10.0, "ua": 10.0, "K3": 1e-3,
    "h_evap_c": 100.0, "d4_0": 100.0, "g4": 0.5, "m_in": 10.0,
}
# Below these magnitudes a parameter's effect is negligible: its interval is judged against
# max(|value|, floor) [parameter units].
FLOOR: dict[str, float] = {
    "K2": 1e-6, "d1_0": 10.0, "g1": 0.5, "ua": 1.0, "K3": 1e-5,
    "h_evap_c": 10.0, "d4_0": 1.0, "g4": 0.02, "m_in": 1.0,
}
BOUNDS: dict[str, tuple[float, float]] = {
    "K2": (1e-8, 1e-1), "d1_0": (-np.inf, np.inf), "g1": (-np.inf, np.inf),
    # ua >= 0: the heat picked up can only fall as the steam gets hotter; h_evap_c >= 0: the
    # latent heat of the spray water is positive (DESIGN section 5, pipeline.plant.model).
    "ua": (0.0, 5000.0), "K3": (1e-7, 1.0), "h_evap_c": (0.0, 10000.0),
    "d4_0": (-np.inf, np.inf), "g4": (-10.0, 10.0), "m_in": (-1e4, 1e4),
}


@dataclass(frozen=True)
class PhysicsOptions:
    """Options of the physical fit."""

    eq_window_s: float = 10.0  # equation-error window [s] (at least one tick)
    chunk_s: float = 900.0  # output-error chunk length [s]
    min_chunk_ticks: int = 20  # shortest chunk fitted [ticks]
    max_chunks: int = 96  # at most this many chunks, spread evenly in time [-]
    max_nfev: int = 60  # output-error function evaluations (each a batch simulation) [-]
    x2_weight: float = 1.0  # weight of the DSH outlet residual beside the SH outlet's [-]
    min_T_gt_range_c: float = 2.0  # GT exhaust p5-p95 range below which g1, g4 are held [degC]
    min_spray_range_kg_s: float = 0.2  # spray p5-p95 range below which h_evap_c is held [kg/s]
    fit_m_in: bool = False  # fit m_in (weight of dT_dsh_in/dt) when T_dsh_in is measured
    rel_ci_limit: float = 0.5  # CI half-width / max(|value|, FLOOR) above which: not identified
    corr_limit: float = 0.98  # |correlation| above which a pair is reported as confounded
    clusters_per_param: float = 2.0  # clusters needed per free parameter for the CIs [-]
    block_memory_factor: float = 2.0  # fallback blocks: at least this many model memories [-]
    min_block_s: float = 60.0  # fallback blocks: at least this long [s]
    hold: tuple[tuple[str, str], ...] = ()  # (parameter, why) held at the prior whatever the
    #                                         data (e.g. dynamics faster than the period)


@dataclass(frozen=True)
class CovarianceInfo:
    """How the confidence intervals were obtained (module docstring)."""

    method: str  # "chunks" (one cluster per chunk), "blocks" (chunks cut), "none" (too few)
    clusters: int  # clusters G the covariance was estimated from (that were available) [-]
    needed: int  # clusters required: ceil(clusters_per_param * free parameters) [-]
    block_s: float  # shortest block allowed (method "blocks" and "none") [s]; NaN for chunks
    memory_s: float  # the model's slowest time constant at the median flow [s]
    tau_int_s: float  # integrated autocorrelation time of the per-tick score [s]
    t95: float  # the 0.975 quantile of Student's t with G - 1 dof used for ci95 [-]

    def as_dict(self) -> dict[str, float | int | str]:
        return {"method": self.method, "clusters": self.clusters, "needed": self.needed,
                "block_s": self.block_s, "memory_s": self.memory_s,
                "tau_int_s": self.tau_int_s, "t95": self.t95}


@dataclass
class PhysicsFit:
    """Result of :func:`fit_physics`."""

    params: PaperParams
    free: tuple[str, ...]  # parameters fitted by output error
    fixed: dict[str, str]  # parameter -> why it was held
    regressed: dict[str, float]  # parameters fitted by a side regression -> CI half-width
    ci95: dict[str, float]  # 95 % half-widths [parameter units]; NaN when not assessed
    identifiable: dict[str, bool | None]  # free or regressed parameter -> CI small enough;
    #                                       None: not assessed (too few clusters)
    correlated: list[tuple[str, str, float]]  # pairs above corr_limit
    warnings: list[str] = field(default_factory=list)
    cost_eq: float = float("nan")  # equation-error RMS after stage 1 [degC]
    rmse_chunks: float = float("nan")  # output-error RMS after stage 2 [degC]
    n_chunks: int = 0
    covariance: CovarianceInfo | None = None  # how the intervals were obtained


def model_memory_s(p: PaperParams, m_steam_kg_s: float, w_kg_s: float) -> float:
    """The model's slowest time constant [s] at a flow: max(1 / (K2 (d7 + ua/2)), 1 / (K3 d7)),
    ``d7 = m_steam + w`` (the eigenvalues of the linearised SH and DSH equations)."""
    d7 = max(m_steam_kg_s + w_kg_s, 1e-9)
    rate_sh = abs(p.K2) * (d7 + 0.5 * abs(p.ua))
    rate_dsh = abs(p.K3) * d7
    return float(1.0 / max(min(rate_sh, rate_dsh), 1e-300))


def integrated_autocorrelation(G: FloatArray, window_c: float = 5.0) -> float:
    """Largest integrated autocorrelation time [ticks] over the components of a per-tick
    score ``G`` (c, L, k) (zero at padding), pooled over the c chunks and taken about zero
    (the score sums to zero at the optimum): ``tau = 1 + 2 sum_{l=1..M} rho_l`` with Sokal's
    window, the smallest ``M >= window_c tau(M)`` (all of the chunk when none is)."""
    _, L, k = G.shape
    nfft = 1 << int(np.ceil(np.log2(2 * L)))
    F = np.fft.rfft(G, n=nfft, axis=1)
    acov = np.fft.irfft(np.abs(F) ** 2, n=nfft, axis=1)[:, :L, :].sum(axis=0)  # (L, k)
    worst = 1.0
    for i in range(k):
        if not acov[0, i] > 0:
            continue
        tau = 1.0 + 2.0 * np.cumsum(acov[1:, i] / acov[0, i])  # tau(M) for M = 1 .. L-1
        ok = np.nonzero(np.arange(1, L) >= window_c * tau)[0]
        t_i = float(tau[ok[0]]) if len(ok) else float(tau[-1]) if len(tau) else 1.0
        worst = max(worst, t_i)
    return worst


def _cluster_labels(
    chunk: NDArray[np.int64], tick: NDArray[np.int64], lengths: NDArray[np.int64],
    block_ticks: int | None,
) -> tuple[NDArray[np.int64], int]:
    """Cluster of each residual: its chunk (``block_ticks`` None), or its block when each
    chunk is cut into ``max(1, length // block_ticks)`` blocks of equal length (a chunk
    shorter than a block is one short cluster). Returns the labels and the cluster count."""
    if block_ticks is None:
        return chunk, len(lengths)
    nb = np.maximum(1, lengths // block_ticks)
    first = np.concatenate([[0], np.cumsum(nb)[:-1]])
    # block of tick l in a chunk of n ticks cut into k equal blocks: floor(l k / n)
    within = (tick * nb[chunk]) // np.maximum(lengths[chunk], 1)
    return (first[chunk] + within).astype(np.int64), int(nb.sum())


def cluster_covariance(
    J: FloatArray,
    r: FloatArray,
    chunk: NDArray[np.int64],
    tick: NDArray[np.int64],
    lengths: NDArray[np.int64],
    period_s: float,
    memory_s: float,
    opt: PhysicsOptions,
) -> tuple[FloatArray | None, CovarianceInfo]:
    """Cluster-robust covariance of the scaled parameters (module docstring).

    J: (n, k) output-error Jacobian; r: (n,) residuals; chunk, tick: (n,) chunk and tick
    (within the chunk) of each residual; lengths: (c,) ticks per chunk. The clusters are the
    chunks when there are ``clusters_per_param * k`` of them, else blocks of the chunks at
    least ``block_memory_factor`` model memories long; None (and method "none") when even
    those are too few.

    Small-sample form (CR3, the delete-one-cluster jackknife): with ``M = J^T J``,
    ``M_g = J_g^T J_g`` and ``S_g = J_g^T r_g``, the Gauss-Newton step of leaving cluster g
    out is ``d_g = (M - M_g)^-1 S_g`` and ``cov = (G - 1) / G sum_g d_g d_g^T``. Unlike
    ``M^-1 (sum_g S_g S_g^T) M^-1`` it does not shrink when a few clusters carry much of the
    information (the fit absorbs part of their errors); infinite when a single cluster carries
    all the information on some direction.
    """
    n_free = J.shape[1]
    n_chunks = len(lengths)
    need = int(np.ceil(opt.clusters_per_param * n_free))
    G = np.zeros((n_chunks, int(lengths.max()), n_free))
    np.add.at(G, (chunk, tick), J * r[:, None])  # per-tick score: sum of J_row r_row
    tau_ticks = integrated_autocorrelation(G)
    tau_s = tau_ticks * period_s
    if n_chunks >= need:
        method, block_s, block = "chunks", float("nan"), None
    else:
        method = "blocks"
        block_s = max(opt.min_block_s, opt.block_memory_factor * max(memory_s, tau_s))
        block = max(1, int(np.ceil(block_s / period_s - 1e-9))) if np.isfinite(block_s) \
            else int(lengths.max()) + 1
    labels, n_cl = _cluster_labels(chunk, tick, lengths, block)
    if n_cl < need:
        return None, CovarianceInfo("none", n_cl, need, block_s, memory_s, tau_s, float("nan"))
    from scipy.special import stdtrit  # lazily: scipy is heavy to import

    t95 = float(stdtrit(n_cl - 1, 0.975))
    info = CovarianceInfo(method, n_cl, need, block_s, memory_s, tau_s, t95)
    M = J.T @ J
    D = 1.0 / np.sqrt(np.maximum(np.diag(M), 1e-300))  # normalise before factorising
    order = np.argsort(labels, kind="stable")
    cuts = np.searchsorted(labels[order], np.arange(1, n_cl))
    steps = []
    for rows in np.split(order, cuts):
        Jg = J[rows]
        A = (M - Jg.T @ Jg) * np.outer(D, D)
        try:
            L = np.linalg.cholesky(A)
        except np.linalg.LinAlgError:  # one cluster holds all the information somewhere
            return np.full((n_free, n_free), np.inf), info
        y = np.linalg.solve(L, D * (Jg.T @ r[rows]))
        steps.append(D * np.linalg.solve(L.T, y))  # d_g = (M - M_g)^-1 S_g
    d = np.array(steps)
    cov: FloatArray = d.T @ d * ((n_cl - 1) / n_cl)
    return cov, info


def _p5_p95(v: FloatArray) -> float:
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return 0.0
    lo, hi = np.percentile(v, [5.0, 95.0])
    return float(hi - lo)


def choose_free(
    inp: Inputs, has_T_gt: bool, opt: PhysicsOptions
) -> tuple[list[str], dict[str, str], list[str]]:
    """Free parameters, held ones with reasons, and excitation warnings (module docstring)."""
    fixed: dict[str, str] = {
        "K1": "scale only: K1 d1_0 and K1 g1 are what the data determine; K1 held at the prior",
        "d3": "constant metal storage is collinear with d1_0; held at the prior",
    }
    warnings: list[str] = []
    free = ["K2", "d1_0"]
    tgt_moves = has_T_gt and _p5_p95(inp.T_gt) >= opt.min_T_gt_range_c
    spray_range = _p5_p95(inp.w)
    spray_moves = spray_range >= opt.min_spray_range_kg_s
    x2m = inp.x2 is not None
    if tgt_moves:
        free.append("g1")
    else:
        why = "T_gt not measured" if not has_T_gt else "GT exhaust barely moves in the window"
        fixed["g1"] = f"{why}: GT sensitivity not identifiable; held at the prior"
        warnings.append(f"{why}: g1 (and g4) cannot be identified")
    if x2m:
        free += ["ua", "K3"]
    else:
        fixed["ua"] = "T_dsh_out not measured: SH attenuation not separable from d1_0"
        fixed["K3"] = "T_dsh_out not measured: DSH time constant not identifiable"
        warnings.append("T_dsh_out not measured: DSH parameters (K3, ua) held at the prior")
    if spray_moves:
        free.append("h_evap_c")
    else:
        fixed["h_evap_c"] = (
            f"no spray movement (p5-p95 range {spray_range:.3g} kg/s): spray effect not "
            "identifiable; held at the prior"
        )
        warnings.append(
            f"no spray movement (p5-p95 range {spray_range:.3g} kg/s): the spray's cooling "
            "effect (h_evap_c) cannot be identified"
        )
    if inp.T_dsh_in is None:
        if x2m:
            free.append("d4_0")
            if tgt_moves:
                free.append("g4")
            else:
                fixed["g4"] = "GT exhaust does not move: held at the prior"
        else:
            fixed["d4_0"] = "neither DSH inlet nor outlet measured: collinear with d1_0"
            fixed["g4"] = "neither DSH inlet nor outlet measured: collinear with g1"
    if inp.T_dsh_in is not None and opt.fit_m_in:
        free.append("m_in")
    else:
        fixed["m_in"] = (
            "T_dsh_in not measured" if inp.T_dsh_in is None else "not requested (fit_m_in)"
        ) + "; held at the prior"
    free = [n for n in ORDER if n in free]
    return free, fixed, warnings


def regress_dsh_inlet(
    inp: Inputs, idx: NDArray[np.int64], prior: PaperParams, fit_g4: bool
) -> tuple[dict[str, float], dict[str, float]]:
    """d4_0, g4 by linear least squares of measured T_dsh_in on (1, T_gt - T_gt0)."""
    assert inp.T_dsh_in is not None
    y = inp.T_dsh_in[idx]
    dT = inp.T_gt[idx] - prior.T_gt0
    ok = np.isfinite(y) & np.isfinite(dT)
    y, dT = y[ok], dT[ok]
    if fit_g4:
        A = np.column_stack([np.ones_like(dT), dT])
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        r = y - A @ coef
        s2 = float(r @ r) / max(1, len(y) - 2)
        cov = s2 * np.linalg.pinv(A.T @ A)
        # Autocorrelated residuals: inflate by the AR(1) factor (1 + rho) / (1 - rho).
        rho = float(np.clip(np.corrcoef(r[:-1], r[1:])[0, 1], 0.0, 0.999)) if len(r) > 3 else 0.0
        cov *= (1 + rho) / (1 - rho)
        vals = {"d4_0": float(coef[0]), "g4": float(coef[1])}
        ci = {"d4_0": 1.96 * float(np.sqrt(cov[0, 0])), "g4": 1.96 * float(np.sqrt(cov[1, 1]))}
        return vals, ci
    d4_0 = float(np.mean(y - prior.g4 * dT))
    return {"d4_0": d4_0}, {"d4_0": 1.96 * float(np.std(y)) / np.sqrt(max(1, len(y)))}


def _interior(theta: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """theta moved strictly inside finite bounds (least_squares requires lo < x < hi)."""
    with np.errstate(invalid="ignore"):
        eps_lo = np.where(np.isfinite(lo), 1e-9 * np.maximum(1.0, np.abs(lo)), 0.0)
        eps_hi = np.where(np.isfinite(hi), 1e-9 * np.maximum(1.0, np.abs(hi)), 0.0)
    out: FloatArray = np.minimum(np.maximum(theta, lo + eps_lo), hi - eps_hi)
    return out


def _params(prior: PaperParams, free: list[str], theta: FloatArray) -> PaperParams:
    return prior.with_(**{n: float(t * SCALE[n]) for n, t in zip(free, theta, strict=True)})


def _equation_error(
    prior: PaperParams,
    free: list[str],
    inp: Inputs,
    pieces: list[tuple[int, int]],
    opt: PhysicsOptions,
) -> tuple[PaperParams, float]:
    """Stage 1 (module docstring). Returns the parameters and the residual RMS [degC]."""
    T = inp.period_s
    m = max(1, round(opt.eq_window_s / T))
    starts_l, ends_l = [], []
    for a, b in pieces:
        s = np.arange(a, b - m, m)
        starts_l.append(s)
        ends_l.append(s + m)
    if not starts_l or sum(len(s) for s in starts_l) < 10:
        return prior, float("nan")
    starts = np.concatenate(starts_l)
    ends = np.concatenate(ends_l)
    ks = (starts[:, None] + np.arange(m)[None, :]).ravel()  # every tick inside the windows
    x1 = inp.x1[ks]
    x2m = inp.x2[ks] if inp.x2 is not None else None
    d = Disturbances(
        T_gt=inp.T_gt[ks],
        m_steam=inp.m_steam[ks],
        T_spray=inp.T_spray[ks],
        T_dsh_in=None if inp.T_dsh_in is None else inp.T_dsh_in[ks],
        dT_dsh_in_dt=inp.d6[ks],
    )
    w = inp.w[ks]
    dx1_meas = inp.x1[ends] - inp.x1[starts]
    dx2_meas = None if inp.x2 is None else inp.x2[ends] - inp.x2[starts]
    theta0 = np.array([getattr(prior, n) / SCALE[n] for n in free])
    lo = np.array([BOUNDS[n][0] / SCALE[n] for n in free])
    hi = np.array([BOUNDS[n][1] / SCALE[n] for n in free])
    theta0 = _interior(theta0, lo, hi)

    def resid(theta: FloatArray) -> FloatArray:
        p = _params(prior, free, theta)
        x2 = x2m if x2m is not None else x2_steady(
            p, w, d.m_steam, d.T_gt, d.T_spray, d.T_dsh_in
        )
        f1, f2 = derivatives(p, x1, x2, w, 0.0, d)
        r1: FloatArray = dx1_meas - (np.asarray(f1) * T).reshape(-1, m).sum(axis=1)
        if dx2_meas is None:
            return r1
        r2 = dx2_meas - (np.asarray(f2) * T).reshape(-1, m).sum(axis=1)
        return np.concatenate([r1, opt.x2_weight * r2])

    from scipy.optimize import least_squares  # lazily: scipy is heavy to import

    res = least_squares(resid, theta0, bounds=(lo, hi), method="trf", x_scale="jac",
                        max_nfev=200)
    p = _params(prior, free, res.x)
    return p, float(np.sqrt(np.mean(res.fun**2)))


def fit_physics(
    prior: PaperParams,
    inp: Inputs,
    ch: Chunks,
    pieces: list[tuple[int, int]],
    has_T_gt: bool,
    opt: PhysicsOptions | None = None,
    progress: Progress | None = None,
) -> PhysicsFit:
    """Identify the free parameters (module docstring) from training ``pieces`` (equation
    error) and their chunks ``ch`` (output error)."""
    opt = opt or PhysicsOptions()
    free, fixed, warnings = choose_free(inp, has_T_gt, opt)
    for name, why in opt.hold:
        if name in free:
            free.remove(name)
            fixed[name] = why
    idx = np.concatenate([np.arange(a, b) for a, b in pieces])
    regressed: dict[str, float] = {}
    p0 = prior
    if inp.T_dsh_in is not None:
        vals, ci = regress_dsh_inlet(inp, idx, prior, "g1" in free)
        p0 = p0.with_(**vals)
        regressed.update(ci)
        if "g4" not in vals:
            fixed["g4"] = "GT exhaust does not move: held at the prior"
    if progress:
        progress("physics: equation error", 0.0)
    p1, cost_eq = _equation_error(p0, free, inp, pieces, opt)

    # Stage 2: output error on chunks.
    theta0 = np.array([getattr(p1, n) / SCALE[n] for n in free])
    lo = np.array([BOUNDS[n][0] / SCALE[n] for n in free])
    hi = np.array([BOUNDS[n][1] / SCALE[n] for n in free])
    theta0 = _interior(theta0, lo, hi)
    T = inp.period_s
    m1 = ch.mask.copy()
    m1[:, 0] = False  # the first tick is the initial condition, not a prediction
    m2 = m1 & np.isfinite(ch.x2) if ch.x2 is not None else None
    calls = [0]

    def residuals(x1s: FloatArray, x2s: FloatArray) -> FloatArray:
        """Residual vector of one simulation: x1 at m1, then weighted x2 at m2."""
        r = (x1s - ch.x1)[m1]
        if ch.x2 is not None and m2 is not None:
            r = np.concatenate([r, opt.x2_weight * (x2s - ch.x2)[m2]])
        return np.where(np.isfinite(r), r, 1e3)  # a diverged simulation is a very bad fit

    def resid(theta: FloatArray) -> FloatArray:
        calls[0] += 1
        if progress:
            progress("physics: output error", min(1.0, calls[0] / opt.max_nfev))
        s1, s2 = simulate_linear(_params(p1, free, theta), ch, T)
        return residuals(s1, s2)

    def jac(theta: FloatArray) -> FloatArray:
        """Forward differences, all perturbed parameter sets simulated as one batch."""
        step = 1e-6 * np.maximum(1.0, np.abs(theta))
        step = np.where(theta + step > hi, -step, step)
        sets = [_params(p1, free, theta)]
        for i in range(len(free)):
            th = theta.copy()
            th[i] += step[i]
            sets.append(_params(p1, free, th))
        s1, s2 = simulate_linear(stack_params(sets), ch, T)
        base = residuals(s1[0], s2[0])
        cols = [(residuals(s1[i + 1], s2[i + 1]) - base) / step[i] for i in range(len(free))]
        return np.column_stack(cols)

    from scipy.optimize import least_squares  # lazily: scipy is heavy to import

    res = least_squares(resid, theta0, jac=jac, bounds=(lo, hi), method="trf",
                        x_scale="jac", max_nfev=opt.max_nfev)
    p = _params(p1, free, res.x)
    rmse = float(np.sqrt(np.mean(res.fun**2)))

    # Cluster-robust covariance (module docstring): one score row per residual.
    J = np.asarray(res.jac)
    c1, l1 = np.nonzero(m1)
    parts_c, parts_l = [c1], [l1]
    if m2 is not None:
        c2, l2 = np.nonzero(m2)
        parts_c.append(c2)
        parts_l.append(l2)
    lengths = ch.mask.sum(axis=1).astype(np.int64)
    memory = model_memory_s(p, float(np.nanmedian(inp.m_steam[idx])),
                            float(np.nanmedian(inp.w[idx])))
    cov, cinfo = cluster_covariance(J, np.asarray(res.fun), np.concatenate(parts_c),
                                    np.concatenate(parts_l), lengths, T, memory, opt)
    C = ch.shape[0]
    ci95: dict[str, float] = {}
    identifiable: dict[str, bool | None] = {}
    correlated: list[tuple[str, str, float]] = []
    if cov is None:
        for n in free:
            ci95[n] = float("nan")
            identifiable[n] = None
        warnings.append(
            f"confidence intervals not assessed: {cinfo.clusters} independent stretches of at "
            f"least {cinfo.block_s:.0f} s in the training part (the model's memory is "
            f"{cinfo.memory_s:.0f} s), {cinfo.needed} needed for {len(free)} free parameters; "
            "fit a longer window before trusting these parameters"
        )
    else:
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        ci95.update({n: cinfo.t95 * float(sd[i]) * SCALE[n] for i, n in enumerate(free)})
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(sd, sd)
        for i in range(len(free)):
            for j in range(i + 1, len(free)):
                cij = float(corr[i, j])
                if np.isfinite(cij) and abs(cij) >= opt.corr_limit:
                    correlated.append((free[i], free[j], cij))
    ci95.update(regressed)
    for n, half in ci95.items():
        if n in identifiable:  # not assessed
            continue
        size = max(abs(float(getattr(p, n))), FLOOR.get(n, 1.0))
        identifiable[n] = bool(np.isfinite(half) and half <= opt.rel_ci_limit * size)
        if not identifiable[n]:
            warnings.append(
                f"{n} poorly identified: 95 % interval +/- {ci95[n]:.3g} around "
                f"{float(getattr(p, n)):.4g}; the data do not excite it enough"
            )
    for a, b, cij in correlated:
        warnings.append(
            f"{a} and {b} are confounded (correlation {cij:+.3f}): the data "
            "determine a combination of them better than either"
        )
    for n in free:
        lo_n, hi_n = BOUNDS[n]
        v = float(getattr(p, n))
        tol = 1e-6 * max(SCALE[n], abs(v))
        if (np.isfinite(lo_n) and v - lo_n <= tol) or (np.isfinite(hi_n) and hi_n - v <= tol):
            edge = lo_n if v - lo_n <= tol else hi_n
            warnings.append(
                f"{n} ended at its bound {edge:g}: the data pull it outside its physical range"
            )
    return PhysicsFit(
        params=p,
        free=tuple(free),
        fixed=fixed,
        regressed=regressed,
        ci95=ci95,
        identifiable=identifiable,
        correlated=correlated,
        warnings=warnings,
        cost_eq=cost_eq,
        rmse_chunks=rmse,
        n_chunks=C,
        covariance=cinfo,
    )


def nominal_point(inp: Inputs, idx: NDArray[np.int64]) -> dict[str, float]:
    """Medians of the inputs over the training ticks (the point derived figures refer to)."""
    out = {
        "w": float(np.nanmedian(inp.w[idx])),
        "m_steam": float(np.nanmedian(inp.m_steam[idx])),
        "T_gt": float(np.nanmedian(inp.T_gt[idx])),
        "T_spray": float(np.nanmedian(inp.T_spray[idx])),
    }
    if inp.T_dsh_in is not None:
        out["T_dsh_in"] = float(np.nanmedian(inp.T_dsh_in[idx]))
    return out


def period_holds(prior: PaperParams, nominal: dict[str, float], period_s: float,
                 ticks_per_tau: float = 2.0) -> tuple[list[tuple[str, str]], list[str]]:
    """Parameters a tick of ``period_s`` cannot identify: a time constant needs at least
    ``ticks_per_tau`` ticks within it. The time constants are the prior's at the data's
    nominal point (a fit at such a period would return whatever fits the noise: a 600 s
    export "finds" SH time constants of hours). Returns (parameter, reason) pairs to hold
    and one warning per time scale held."""
    d7 = nominal["m_steam"] + nominal["w"]
    taus = {"SH": (1.0 / (prior.K2 * (d7 + 0.5 * prior.ua)), ("K2", "ua")),
            "DSH": (1.0 / (prior.K3 * d7), ("K3",))}
    holds: list[tuple[str, str]] = []
    warns: list[str] = []
    for what, (tau, names) in taus.items():
        need = tau / ticks_per_tau
        if period_s <= need:
            continue
        why = (f"the data's period {period_s:g} s is too long for the {what} time constant "
               f"(about {tau:.0f} s; it needs ticks of {need:.0f} s or shorter): held at "
               f"the prior")
        holds += [(n, why) for n in names]
        warns.append(f"period {period_s:g} s: the {what} dynamics (time constant about "
                     f"{tau:.0f} s) cannot be identified, {', '.join(names)} held at the "
                     f"prior; only the static relations are fitted from this data (an "
                     f"export at {need:.0f} s or finer would identify them)")
    return holds, warns


def derived(p: PaperParams, nominal: dict[str, float]) -> dict[str, float]:
    """Physical figures at the nominal point: time constants and steady-state gains.

    tau_sh = 1 / (K2 (d7 + ua/2)), tau_dsh = 1 / (K3 d7) [s]; spray and GT gains of the SH
    outlet by central differences of the steady state [degC per kg/s, degC per degC].
    """
    from pipeline.plant.model import steady_state

    w = nominal["w"]
    d = Disturbances(
        T_gt=nominal["T_gt"], m_steam=nominal["m_steam"], T_spray=nominal["T_spray"],
        T_dsh_in=nominal.get("T_dsh_in"),
    )
    d7 = nominal["m_steam"] + w
    x1, x2 = steady_state(p, w, 0.0, d)
    a = steady_state(p, w + 0.05, 0.0, d)[0]
    b = steady_state(p, max(0.0, w - 0.05), 0.0, d)[0]
    dw = w + 0.05 - max(0.0, w - 0.05)
    dg = Disturbances(
        T_gt=nominal["T_gt"] + 1.0, m_steam=nominal["m_steam"], T_spray=nominal["T_spray"],
        T_dsh_in=nominal.get("T_dsh_in"),
    )
    g = steady_state(p, w, 0.0, dg)[0] - x1
    return {
        "tau_sh_s": 1.0 / (p.K2 * (d7 + 0.5 * p.ua)),
        "tau_dsh_s": 1.0 / (p.K3 * d7),
        "spray_gain_degc_per_kg_s": (a - b) / dw,
        "gt_gain_degc_per_degc": g,
        "x1_steady_degc": x1,
        "x2_steady_degc": x2,
        "substeps_at_1s": float(substeps(p, nominal["m_steam"], w, 1.0)),
    }
