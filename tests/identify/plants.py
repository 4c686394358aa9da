"""Plant data for the identification tests and benchmark: known plants, known parameters.

Two sources of ticks in the historian reader's array layout (signals, t_ns, values, quality):

* :func:`paper_run`: the paper model itself (pipeline.plant.model) with known parameters,
  driven by a GT load profile through the upstream-HRSG model (pipeline.plant.gt) and a
  random-step spray, measured with white noise. A correct fit must recover the parameters.
* :func:`hifi_run`: the high-fidelity plant (pipeline.plant.hifi: IAPWS mixing, transport
  delay, metal, sensor lags) under the plant's own cascade PI (pipeline.plant.dcs) through a
  day of GT load moves: a plant the paper model cannot represent exactly.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.historian.types import Q_GOOD
from pipeline.plant import dcs, gt
from pipeline.plant.hifi import HifiParams, HifiPlant
from pipeline.plant.model import Disturbances, PaperParams, simulate, steady_state

T0_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z
SIGNALS = ("T_sh_out", "T_dsh_out", "T_dsh_in", "T_spray", "m_steam", "u_cmd", "m_spray",
           "T_gt", "P_gt", "T_sp")


def load_profile(n: int, dt_s: float, rng: np.random.Generator, lo: float = 110.0,
                 hi: float = 190.0) -> NDArray[np.float64]:
    """GT load [MW]: holds of 10-40 min and ramps of 3-8 MW/min between random levels."""
    P = np.empty(n)
    level = 150.0
    k = 0
    while k < n:
        hold = int(rng.uniform(600, 2400) / dt_s)
        P[k : k + hold] = level
        k += hold
        new = float(rng.uniform(lo, hi))
        rate = float(rng.uniform(3.0, 8.0)) / 60.0  # MW/s
        steps = max(1, int(abs(new - level) / rate / dt_s))
        ramp = np.linspace(level, new, steps + 1)[1:]
        P[k : k + steps] = ramp[: max(0, min(steps, n - k))]
        k += steps
        level = new
    return P[:n]


def boundaries(P: NDArray[np.float64], dt_s: float) -> dict[str, NDArray[np.float64]]:
    """GT exhaust, steam flow, DSH inlet and spray-water temperatures along a load profile."""
    gp = gt.GTParams()
    s = gt.initial_state(gp, float(P[0]))
    out = {k: np.empty(len(P)) for k in ("T_gt", "m_steam", "T_dsh_in", "T_spray", "m_gas")}
    for k, load in enumerate(P):
        s, o = gt.step(gp, s, float(load), dt_s)
        out["T_gt"][k] = o.T_gt_c
        out["m_steam"][k] = o.m_steam_kg_s
        out["T_dsh_in"][k] = o.T_dsh_in_c
        out["T_spray"][k] = o.T_spray_c
        out["m_gas"][k] = o.m_gas_kg_s
    return out


def random_steps(n: int, dt_s: float, rng: np.random.Generator, lo: float, hi: float,
                 min_s: float = 60.0, max_s: float = 400.0) -> NDArray[np.float64]:
    u = np.empty(n)
    k = 0
    while k < n:
        d = int(rng.uniform(min_s, max_s) / dt_s)
        u[k : k + d] = rng.uniform(lo, hi)
        k += d
    return u


def _pack(cols: dict[str, NDArray[np.float64]], dt_s: float):
    n = len(next(iter(cols.values())))
    sig = tuple(s for s in SIGNALS if s in cols)
    t_ns = T0_NS + (np.arange(n) * dt_s * 1e9).astype(np.int64)
    values = np.column_stack([cols[s] for s in sig])
    quality = np.full(values.shape, Q_GOOD, dtype=np.int8)
    return sig, t_ns, values, quality


PAPER_TRUE = PaperParams(K2=1.0 / 6500.0, K3=1.0 / 380.0, d1_0=4100.0, g1=17.0,
                         h_evap_c=420.0, ua=35.0)


def paper_run(hours: float = 6.0, seed: int = 1, dt_s: float = 1.0,
              params: PaperParams = PAPER_TRUE, noise: float = 1.0,
              spray_kg_s: float | None = None, noise_seed: int | None = None):
    """Ticks of the paper model with known ``params`` (module docstring); ``spray_kg_s``
    holds the spray constant instead of the random steps. ``noise_seed`` draws the
    measurement noise from its own stream (the same plant trajectory, independent noise);
    by default ``seed`` draws both. Also returns the true states."""
    rng = np.random.default_rng(seed)
    n = int(hours * 3600 / dt_s)
    P = load_profile(n, dt_s, rng)
    b = boundaries(P, dt_s)
    w = random_steps(n, dt_s, rng, 0.5, 5.0)
    if spray_kg_s is not None:
        w = np.full(n, spray_kg_s)
    d = Disturbances(T_gt=b["T_gt"], m_steam=b["m_steam"], T_spray=b["T_spray"],
                     T_dsh_in=b["T_dsh_in"])
    d0 = Disturbances(T_gt=float(b["T_gt"][0]), m_steam=float(b["m_steam"][0]),
                      T_spray=float(b["T_spray"][0]), T_dsh_in=float(b["T_dsh_in"][0]))
    x0 = steady_state(params, float(w[0]), 0.0, d0)
    x1, x2 = simulate(params, x0, w, np.zeros(n), d, dt_s)
    nz = noise
    if noise_seed is not None:
        rng = np.random.default_rng([seed, noise_seed])
    cols = {
        "T_sh_out": x1 + nz * 0.1 * rng.standard_normal(n),
        "T_dsh_out": x2 + nz * 0.2 * rng.standard_normal(n),
        "T_dsh_in": b["T_dsh_in"] + nz * 0.2 * rng.standard_normal(n),
        "T_spray": b["T_spray"] + nz * 0.2 * rng.standard_normal(n),
        "m_steam": b["m_steam"] + nz * 0.1 * rng.standard_normal(n),
        "u_cmd": w.copy(),
        "m_spray": w + nz * 0.01 * rng.standard_normal(n),
        "T_gt": b["T_gt"] + nz * 0.2 * rng.standard_normal(n),
        "P_gt": P,
        "T_sp": np.full(n, 517.0),
    }
    return (*_pack(cols, dt_s), (x1, x2))


def hifi_run(hours: float = 24.0, seed: int = 1, dt_s: float = 1.0, dither_kg_s: float = 0.0,
             noise: float = 1.0):
    """Ticks of the high-fidelity plant under the DCS cascade PI (module docstring)."""
    rng = np.random.default_rng(seed)
    n = int(hours * 3600 / dt_s)
    P = load_profile(n, dt_s, rng)
    b = boundaries(P, dt_s)
    sp = 517.0 + np.round(random_steps(n, dt_s, rng, -3.0, 3.0, 1800.0, 5400.0))
    dither = dither_kg_s * np.sign(random_steps(n, dt_s, rng, -1.0, 1.0, 30.0, 240.0))
    plant = HifiPlant(HifiParams(noise_scale=noise, seed=seed))
    first = {"T_gt": b["T_gt"][0], "m_steam": b["m_steam"][0], "T_dsh_in": b["T_dsh_in"][0],
             "T_spray": b["T_spray"][0], "m_gas_kg_s": b["m_gas"][0], "u_cmd": 2.5}
    m = plant.reset(first)
    cfg = dcs.CascadePIConfig()
    st = dcs.initial_state(cfg, m["T_sh_out"], m["T_dsh_out"], 2.5, float(sp[0]))
    cols = {k: np.empty(n) for k in ("T_sh_out", "T_dsh_out", "m_spray", "u_cmd")}
    u = 2.5
    for k in range(n):
        cols["T_sh_out"][k] = m["T_sh_out"]
        cols["T_dsh_out"][k] = m["T_dsh_out"]
        cols["m_spray"][k] = m["m_spray"]
        cols["u_cmd"][k] = u
        st, out = dcs.step(cfg, st, dcs.CascadePIInputs(m["T_sh_out"], m["T_dsh_out"],
                                                          float(sp[k]), dt_s))
        u = min(max(out.u_kg_s + dither[k], 0.0), 10.0)
        dist = {"T_gt": b["T_gt"][k], "m_steam": b["m_steam"][k], "T_dsh_in": b["T_dsh_in"][k],
                "T_spray": b["T_spray"][k], "m_gas_kg_s": b["m_gas"][k]}
        m = plant.step(u, dist, dt_s)
    nz = noise
    cols.update({
        "T_dsh_in": b["T_dsh_in"] + nz * 0.2 * rng.standard_normal(n),
        "T_spray": b["T_spray"] + nz * 0.2 * rng.standard_normal(n),
        "m_steam": b["m_steam"] + nz * 0.1 * rng.standard_normal(n),
        "T_gt": b["T_gt"] + nz * 0.3 * rng.standard_normal(n),
        "P_gt": P,
        "T_sp": sp,
    })
    return _pack(cols, dt_s)


def scenario_ticks(name: str, hours: float, seed: int = 0):
    """Ticks of a named scenario (pipeline.scenarios: the high-fidelity plant under the DCS)
    as the historian received them (faults applied: bad -> NaN + Q_BAD, collector gap ->
    NaN + Q_STALE), without the export's compression. Also returns the SimResult."""
    from pipeline.historian.types import Q_BAD, Q_STALE
    from pipeline.scenarios import simulate_scenario
    from pipeline.scenarios.export import historian_view

    res = simulate_scenario(name, hours=hours, seed=seed)
    view = historian_view(res)
    sig = tuple(s for s in SIGNALS if s in view.values)
    values = np.column_stack([view.values[s] for s in sig])
    quality = np.full(values.shape, Q_GOOD, dtype=np.int8)
    for j, s in enumerate(sig):
        quality[view.state[s] > 0, j] = Q_BAD
        values[view.state[s] > 0, j] = np.nan
    quality[~view.present] = Q_STALE
    values[~view.present] = np.nan
    return sig, res.t_ns, values, quality, res
