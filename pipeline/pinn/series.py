"""Time series the PINN learns from, its input features and the nominal model residual.
numpy only (no torch): the same functions serve offline training and the online step.

A :class:`Series` holds ``n`` ticks of ``COLUMNS`` (one row per tick, period ``period_s``).
Row ``k``'s spray demand ``u`` is the demand in force from tick ``k`` to ``k + 1`` (the
historian's zero-order hold), so the model's step from row ``k`` to ``k + 1`` uses
``w_k = valve(u_{k - D}) + f_k`` with ``D`` the spray delay in ticks.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.pinn.config import N_FEATURES, PinnConfig
from pipeline.plant.model import Disturbances, PaperParams, rk4_step
from pipeline.plant.valve import ValveCurve

COLUMNS: tuple[str, ...] = (
    "x1",  # T_sh_out, SH outlet temperature [degC]
    "x2",  # T_dsh_out, DSH outlet temperature [degC]
    "u",  # spray demand applied [kg/s]
    "f",  # leak (estimate, or truth in simulation) [kg/s]
    "T_gt",  # GT exhaust temperature [degC]
    "m_steam",  # steam flow into the DSH, d2 [kg/s]
    "T_dsh_in",  # DSH inlet temperature, d4 [degC]
    "T_spray",  # spray water temperature, d5 [degC]
    "T_sp",  # setpoint [degC]
)
X1, X2, U, F, TGT, MST, TIN, TSPR, SP = range(len(COLUMNS))

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Series:
    """``values`` (n, 9) in ``COLUMNS`` order and ``valid`` (n,): the row may be learned from.
    Invalid rows hold the last valid values so every number stays finite."""

    values: Array
    valid: NDArray[np.bool_]
    period_s: float = 1.0

    def __post_init__(self) -> None:
        if self.values.ndim != 2 or self.values.shape[1] != len(COLUMNS):
            raise ValueError(f"values must be (n, {len(COLUMNS)}), got {self.values.shape}")
        if self.valid.shape != (self.values.shape[0],):
            raise ValueError("valid must have one flag per row")

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def column(self, name: str) -> Array:
        return self.values[:, COLUMNS.index(name)]

    def sha256(self) -> str:
        """Hash of the numbers (for the checkpoint's record of its training data)."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.values, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.valid, dtype=np.uint8).tobytes())
        h.update(repr(float(self.period_s)).encode())
        return h.hexdigest()

    @classmethod
    def concat(cls, parts: list[Series]) -> Series:
        """Series one after the other, each followed by an invalid row, so that no window
        or residual spans two of them."""
        if not parts:
            raise ValueError("nothing to concatenate")
        period = parts[0].period_s
        if any(p.period_s != period for p in parts):
            raise ValueError("series of different periods")
        vals = [a for p in parts for a in (p.values, p.values[-1:])]
        flags = [a for p in parts for a in (p.valid, np.zeros(1, dtype=bool))]
        return cls(values=np.concatenate(vals), valid=np.concatenate(flags), period_s=period)

    @classmethod
    def from_columns(
        cls,
        cols: Mapping[str, ArrayLike],
        period_s: float = 1.0,
        *,
        T_spray_default_c: float = 165.0,
        setpoint_c: float | None = None,
    ) -> Series:
        """Build from per-signal arrays (``COLUMNS`` names; ``T_sh_out``/``T_dsh_out``/
        ``u_cmd``/``leak_kg_s`` accepted as aliases). ``f`` defaults to 0, ``T_spray`` to
        ``T_spray_default_c``, ``T_sp`` to ``setpoint_c``. NaN marks a row invalid; invalid
        rows are filled with the previous valid row (the first valid row before it starts)."""
        alias = {"T_sh_out": "x1", "T_dsh_out": "x2", "u_cmd": "u", "leak_kg_s": "f"}
        named = {alias.get(k, k): np.asarray(v, dtype=float) for k, v in cols.items()}
        n = max(len(v) for v in named.values()) if named else 0
        if "f" not in named:
            named["f"] = np.zeros(n)
        if "T_spray" not in named:
            named["T_spray"] = np.full(n, T_spray_default_c)
        if "T_sp" not in named and setpoint_c is not None:
            named["T_sp"] = np.full(n, setpoint_c)
        missing = [c for c in COLUMNS if c not in named]
        if missing:
            raise ValueError(f"series lacks column(s): {', '.join(missing)}")
        values = np.column_stack([np.broadcast_to(named[c], (n,)) for c in COLUMNS])
        return cls.from_values(values, period_s)

    @classmethod
    def from_values(cls, values: Array, period_s: float = 1.0) -> Series:
        """From a (n, 9) array; rows with a non-finite entry are invalid and held."""
        v = np.array(values, dtype=float)
        valid = np.all(np.isfinite(v), axis=1)
        if len(v) and not valid.any():
            raise ValueError("series has no valid row")
        if len(v) and not valid.all():
            idx = np.where(valid, np.arange(len(v)), 0)
            np.maximum.accumulate(idx, out=idx)
            first = int(np.argmax(valid))
            idx[:first] = first
            v = v[idx]
        return cls(values=v, valid=valid, period_s=float(period_s))


def valve_of(cfg: PinnConfig) -> ValveCurve:
    return ValveCurve(tuple(cfg.valve_demand), tuple(cfg.valve_flow))


def water(cfg: PinnConfig, values: Array) -> Array:
    """Water into the DSH per row, w_k = valve(u_{k-D}) + f_k [kg/s]; (n,). The first D rows
    use u_0 (the demand before the series is unknown)."""
    d = cfg.spray_delay_ticks
    u = values[:, U]
    if d:
        u = np.concatenate([np.full(min(d, len(u)), u[0]), u[:-d]]) if len(u) > d else \
            np.full(len(u), u[0])
    return valve_of(cfg).flow_at(u) + values[:, F]


def residual(cfg: PinnConfig, values: Array) -> Array:
    """Nominal model residual per row, r_k = x_k - RK4(x_{k-1}, w_{k-1}, d_{k-1}) [degC];
    (n, 2) with columns (x1, x2), row 0 zero. Uses :func:`pipeline.plant.model.rk4_step`
    with the config's parameters and no correction."""
    n = len(values)
    out = np.zeros((n, 2))
    if n < 2:
        return out
    prev = values[:-1]
    w = water(cfg, values)[:-1]
    d = Disturbances(T_gt=prev[:, TGT], m_steam=prev[:, MST], T_spray=prev[:, TSPR],
                     T_dsh_in=prev[:, TIN])
    x1, x2 = rk4_step(cfg.params, prev[:, X1], prev[:, X2], w, np.zeros(n - 1), d, cfg.period_s)
    out[1:, 0] = values[1:, X1] - x1
    out[1:, 1] = values[1:, X2] - x2
    return out


def valve_flow_scalar(demand: tuple[float, ...], flow: tuple[float, ...], u: float) -> float:
    """:meth:`pipeline.plant.valve.ValveCurve.flow_of` for one float, without numpy."""
    n = len(demand)
    i = 0
    while i < n - 2 and u >= demand[i + 1]:
        i += 1
    q = flow[i] + (flow[i + 1] - flow[i]) / (demand[i + 1] - demand[i]) * (u - demand[i])
    return q if q > 0.0 else 0.0


def residual_one(cfg: PinnConfig, prev: Array, row: Array, u_delayed: float) -> tuple[float, float]:
    """:func:`residual` of one row from the previous one, with floats: ``u_delayed`` is the
    demand D ticks before ``prev`` (``prev``'s own when D = 0)."""
    pv = prev.tolist()
    w = valve_flow_scalar(cfg.valve_demand, cfg.valve_flow, u_delayed) + pv[F]
    x1, x2 = _rk4_scalar(cfg.params, pv[X1], pv[X2], w, pv[TGT], pv[MST], pv[TSPR], pv[TIN],
                         cfg.period_s)
    return float(row[X1]) - x1, float(row[X2]) - x2


def _rk4_scalar(p: PaperParams, x1: float, x2: float, u: float, T_gt: float, d2: float,
                d5: float, d4: float, dt_s: float) -> tuple[float, float]:
    """``rk4_step(p, x1, x2, u, 0.0, Disturbances(T_gt, d2, d5, d4), dt_s)`` for floats: the
    same operations in the same order, the terms that do not change within the step
    (``pipeline.plant.model.derivatives``: d1, the outlet flow, the spray's enthalpy term,
    d6 = 0) taken once."""
    w = u + 0.0  # u + f, f = 0
    K1d1 = p.K1 * (p.d1_0 + p.g1 * (T_gt - p.T_gt0))
    ua, t_ref, K2, d3, K3 = p.ua, p.t_ref, p.K2, p.d3, p.K3
    d7 = d2 + w
    e = w * (d4 - d5 + p.h_evap_c)
    g = p.m_in * 0.0

    def der(a: float, b: float) -> tuple[float, float]:
        pickup = K1d1 - ua * (0.5 * (a + b) - t_ref)
        return K2 * (pickup + d7 * (b - a) - d3), K3 * (d7 * (d4 - b) - e + g)

    h2 = 0.5 * dt_s
    k1a, k1b = der(x1, x2)
    k2a, k2b = der(x1 + h2 * k1a, x2 + h2 * k1b)
    k3a, k3b = der(x1 + h2 * k2a, x2 + h2 * k2b)
    k4a, k4b = der(x1 + dt_s * k3a, x2 + dt_s * k3b)
    h6 = dt_s / 6.0
    return (x1 + h6 * (k1a + 2 * k2a + 2 * k3a + k4a), x2 + h6 * (k1b + 2 * k2b + 2 * k3b + k4b))


def features_one(cfg: PinnConfig, values: Array, resid: Array) -> Array:
    """:func:`features` at the last row of ``values`` (with floats; the online path)."""
    k = len(values) - 1
    v = values[k].tolist()
    vd = values[max(k - cfg.delay_ticks, 0)].tolist()
    sp = v[SP] if cfg.setpoint_c is None else cfg.setpoint_c
    half = 0.5 * cfg.u_max_kg_s
    lo = max(k + 1 - cfg.resid_ticks, 0)
    r0, r1 = resid[lo:k + 1].sum(axis=0).tolist()
    n = k + 1 - lo
    r = (r0 / n, r1 / n)
    se = cfg.scale_e_c
    return np.array([
        (v[TGT] - cfg.t_gt0_c) / cfg.scale_T_gt_c,
        (v[TGT] - vd[TGT]) / cfg.scale_dT_gt_c,
        (v[X1] - sp) / se,
        (v[X1] - vd[X1]) / se,
        (v[U] - half) / half,
        (v[U] - vd[U]) / cfg.scale_du_kg_s,
        r[0] / (cfg.scale_resid_c * cfg.period_s),
        r[1] / (cfg.scale_resid_c * cfg.period_s),
    ])


def masked_residual(cfg: PinnConfig, values: Array, valid: NDArray[np.bool_]) -> Array:
    """:func:`residual` with rows whose own or previous row is invalid set to zero."""
    r = residual(cfg, values)
    ok = valid.copy()
    ok[1:] &= valid[:-1]
    r[~ok] = 0.0
    return r


def features(cfg: PinnConfig, values: Array, resid: Array, idx: ArrayLike) -> Array:
    """Network inputs at rows ``idx``: (len(idx), 8), each normalised to order 1::

        (T_gt - T_gt0) / s_T,        (T_gt[k] - T_gt[k-d]) / s_dT,
        (x1 - T_sp) / s_e,           (x1[k] - x1[k-d]) / s_e,
        (u - u_max/2) / (u_max/2),   (u[k] - u[k-d]) / s_du,
        mean(r1 over the last R rows) / s_r,   mean(r2 over the last R rows) / s_r

    with d = delay_ticks, R = resid_ticks, rows before 0 clamped to 0, and
    ``s_r = scale_resid_c * period_s``: a one-tick residual grows with the tick (the model's
    error integrates over it), so it is taken per second of tick, as the network learnt it
    at 1 s.
    """
    k = np.atleast_1d(np.asarray(idx, dtype=np.int64))
    kd = np.maximum(k - cfg.delay_ticks, 0)
    v = values
    sp = v[k, SP] if cfg.setpoint_c is None else cfg.setpoint_c
    half = 0.5 * cfg.u_max_kg_s
    R = cfg.resid_ticks
    csum = np.concatenate([np.zeros((1, 2)), np.cumsum(resid, axis=0)])
    lo = np.maximum(k + 1 - R, 0)
    r_mean = (csum[k + 1] - csum[lo]) / (k + 1 - lo)[:, None]
    out = np.empty((len(k), N_FEATURES))
    out[:, 0] = (v[k, TGT] - cfg.t_gt0_c) / cfg.scale_T_gt_c
    out[:, 1] = (v[k, TGT] - v[kd, TGT]) / cfg.scale_dT_gt_c
    out[:, 2] = (v[k, X1] - sp) / cfg.scale_e_c
    out[:, 3] = (v[k, X1] - v[kd, X1]) / cfg.scale_e_c
    out[:, 4] = (v[k, U] - half) / half
    out[:, 5] = (v[k, U] - v[kd, U]) / cfg.scale_du_kg_s
    out[:, 6:8] = r_mean / (cfg.scale_resid_c * cfg.period_s)  # per second of tick: the
    return out                                             # same order at any period
