"""Closed-loop simulation of a scenario: GT profile -> gt.py -> hifi plant, DCS in the loop.

Per 1 s tick ``k`` (time ``t_k``)::

    record measured m_k and true state x_k
    u_k = DCS cascade PI(m_k["T_sh_out"], m_k["T_dsh_out"], T_sp[k])
    GT/HRSG chain advanced over [t_k, t_k+1) at load P_gt[k]
    m_k+1 = plant.step(u_k, boundary conditions at t_k+1, leak[k+1], dt)
            (and the meter offset of t_k+1, where the scenario has one)

The run starts in steady state at the first tick's load with the spray demand that holds
the SH outlet at its setpoint (zero when even a shut valve leaves it below: low load).
Disturbance measurements (exhaust temperature, steam flow, ...) get their sensor noise and
lags after the loop, vectorised: the baseline DCS does not use them.
"""

from __future__ import annotations

import zlib
from array import array
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from pipeline.plant import dcs, gt
from pipeline.plant.hifi import HifiParams, HifiPlant
from pipeline.scenarios.spec import TRUTH_COLUMNS, ScenarioSpec, SimResult

Progress = Callable[[int, int], None]  # (ticks done, ticks total)

# Sensor noise (1 sigma, canonical units) and lags of the disturbance measurements.
_DIST_NOISE = {
    "T_gt": 0.8,  # exhaust thermocouple-rake average [degC]
    "m_steam": 0.25,  # main steam flow nozzle [kg/s]
    "T_dsh_in": 0.2,  # DSH inlet thermocouple [degC]
    "T_spray": 0.3,  # spray-water RTD [degC]
    "P_gt": 0.15,  # generator power transducer [MW]
}
_DIST_LAG_S = {"T_dsh_in": 8.0, "T_spray": 5.0, "m_steam": 1.0}  # sensor lags [s]


def stream_seed(name: str, seed: int, stream: int) -> np.random.SeedSequence:
    """Independent, reproducible random stream ``stream`` of scenario ``name``, ``seed``."""
    return np.random.SeedSequence([zlib.crc32(name.encode()), seed, stream])


def _boundary(o: gt.GTOutputs) -> dict[str, float]:
    return {
        "T_gt": o.T_gt_c,
        "m_gas_kg_s": o.m_gas_kg_s,
        "m_steam": o.m_steam_kg_s,
        "T_dsh_in": o.T_dsh_in_c,
        "T_spray": o.T_spray_c,
        "p_steam": o.p_steam_bar,
        "P_gt": o.P_gt_mw,
    }


def steady_spray(
    plant: HifiPlant, first: dict[str, float], T_sp: float, leak_kg_s: float = 0.0
) -> float:
    """Spray demand [kg/s] that holds the SH outlet at ``T_sp`` in steady state (bisection;
    0 when the outlet is below the setpoint with the valve shut)."""
    base = {**first, "leak_kg_s": leak_kg_s}
    plant.reset({**base, "u_cmd": 0.0})
    if plant.x1 <= T_sp:
        return 0.0
    lo, hi = 0.0, plant.params.u_max_kg_s
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        plant.reset({**base, "u_cmd": mid})
        if plant.x1 > T_sp:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _lag(x: NDArray[np.float64], tau_s: float, dt_s: float) -> NDArray[np.float64]:
    """First-order lag (exact discretisation), started at steady state."""
    from scipy.signal import lfilter  # imported when used: scipy pulls in argparse

    a = float(np.exp(-dt_s / tau_s))
    y, _ = lfilter([1.0 - a], [1.0, -a], x, zi=[a * x[0]])
    out: NDArray[np.float64] = np.asarray(y, dtype=np.float64)
    return out


def run(
    spec: ScenarioSpec,
    *,
    plant_params: HifiParams | None = None,
    gt_params: gt.GTParams | None = None,
    dcs_cfg: dcs.CascadePIConfig | None = None,
    progress: Progress | None = None,
) -> SimResult:
    """Simulate ``spec`` in closed loop; returns the arrays of every tick (module doc)."""
    n = spec.n
    dt = spec.period_s
    gp = gt_params or gt.GTParams()
    cfg = dcs_cfg or dcs.CascadePIConfig()
    noise_seed = int(stream_seed(spec.name, spec.seed, 1).generate_state(1)[0])
    pp = (plant_params or HifiParams()).with_(seed=noise_seed)
    plant = HifiPlant(pp)
    P = spec.P_gt
    sp = spec.T_sp
    leak = spec.leak_kg_s
    offset = spec.meter_offset_kg_s  # None: a healthy meter (nothing passed to the plant)
    gs = gt.initial_state(gp, float(P[0]))
    first = _boundary(gt.outputs(gp, gs, float(P[0])))
    u0 = steady_spray(plant, first, float(sp[0]), float(leak[0]))
    start = {**first, "u_cmd": u0, "leak_kg_s": float(leak[0])}
    if offset is not None:
        start["meter_offset_kg_s"] = float(offset[0])
    m = plant.reset(start)
    c = dcs.initial_state(cfg, m["T_sh_out"], m["T_dsh_out"], u0, float(sp[0]))

    # array('d'): appends as fast as a list, 8 bytes a value, and numpy views it in place
    # (a 120 h run stays small).
    cols: dict[str, array[float]] = {k: array("d") for k in TRUTH_COLUMNS}
    off_col: array[float] = array("d")
    meas: dict[str, array[float]] = {
        k: array("d") for k in ("T_sh_out", "T_dsh_out", "m_spray", "p_steam")
    }
    d_p: array[float] = array("d")
    d_i: array[float] = array("d")
    d_sat: array[float] = array("d")
    d_trk: array[float] = array("d")
    bnd = first
    step_every = max(1, n // 200)
    Inputs = dcs.CascadePIInputs
    for k in range(n):
        sp_k = float(sp[k])
        c, out = dcs.step(cfg, c, Inputs(m["T_sh_out"], m["T_dsh_out"], sp_k, dt))
        u = out.u_kg_s
        # Record tick k: measured and true values at t_k, the demand computed at t_k.
        meas["T_sh_out"].append(m["T_sh_out"])
        meas["T_dsh_out"].append(m["T_dsh_out"])
        meas["m_spray"].append(m["m_spray"])
        meas["p_steam"].append(m["p_steam"])
        cols["T_sh_out"].append(plant.x1)
        cols["T_dsh_out"].append(plant.x2)
        cols["leak_kg_s"].append(plant.leak)
        cols["valve_flow_kg_s"].append(plant.q_valve)
        cols["spray_kg_s"].append(plant.w)
        cols["u_cmd_kg_s"].append(u)
        cols["T_gt"].append(bnd["T_gt"])
        cols["P_gt"].append(bnd["P_gt"])
        cols["m_steam"].append(bnd["m_steam"])
        cols["T_dsh_in"].append(bnd["T_dsh_in"])
        cols["T_spray"].append(bnd["T_spray"])
        cols["T_sp"].append(sp_k)
        cols["T_dsh_sp"].append(out.T_dsh_sp)
        cols["valve_pos_kg_s"].append(plant.valve_pos)
        cols["m_gas_kg_s"].append(bnd["m_gas_kg_s"])
        cols["p_steam"].append(bnd["p_steam"])
        if offset is not None:
            off_col.append(plant.meter_offset)
        d_p.append(out.p)
        d_i.append(out.i)
        d_sat.append(1.0 if out.saturated else 0.0)
        d_trk.append(1.0 if out.tracking else 0.0)
        # Advance to t_k+1.
        gs, go = gt.step(gp, gs, float(P[k]), dt)
        bnd = _boundary(go)
        bnd["leak_kg_s"] = float(leak[k + 1] if k + 1 < n else leak[k])
        if offset is not None:
            bnd["meter_offset_kg_s"] = float(offset[k + 1] if k + 1 < n else offset[k])
        m = plant.step(u, bnd, dt)
        if progress is not None and (k % step_every == 0 or k == n - 1):
            progress(k + 1, n)

    truth = {k: np.frombuffer(v, dtype=np.float64) for k, v in cols.items()}
    if offset is not None:
        truth["meter_offset_kg_s"] = np.frombuffer(off_col, dtype=np.float64)
    measured = {k: np.frombuffer(v, dtype=np.float64) for k, v in meas.items()}
    measured["u_cmd"] = truth["u_cmd_kg_s"].copy()
    measured["T_sp"] = truth["T_sp"].copy()
    rng = np.random.default_rng(stream_seed(spec.name, spec.seed, 2))
    for sig, sigma in _DIST_NOISE.items():
        x = truth[sig]
        if sig in _DIST_LAG_S:
            x = _lag(x, _DIST_LAG_S[sig], dt)
        measured[sig] = x + sigma * pp.noise_scale * rng.standard_normal(n)
    t_ns = spec.start_ns + np.arange(n, dtype=np.int64) * round(dt * 1e9)
    dcs_arrays = {
        k: np.frombuffer(v, dtype=np.float64)
        for k, v in (("p", d_p), ("i", d_i), ("saturated", d_sat), ("tracking", d_trk))
    }
    return SimResult(spec=spec, t_ns=t_ns, truth=truth, measured=measured, dcs=dcs_arrays)
