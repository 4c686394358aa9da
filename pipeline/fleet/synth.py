"""A simulated fleet: units with their own plant parameters, leaks and meter offsets, as
historian exports (the benchmark's and the tests' data; ``hrsg simulate``'s writer).

Each :class:`SynthUnit` is the high-fidelity plant with its valve gain, metal heat capacity
and gas-side conductance scaled, under the plant's DCS, following a daily load pattern
(night, morning ramp, midday dip, evening peak; seeded), with an optional true leak (from
some hour on) and an optional spray-meter offset (the meter reads this much more than
flows: the temperatures do not see it). :func:`write_unit` writes one export per UTC day
(``<name>/<name>-YYYYMMDD.csv`` with its tag map and truth file), as a historian archive
would hold them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.plant.hifi import HifiParams
from pipeline.scenarios.catalog import PERIOD_S, T_SP_C, agc_noise, load_profile
from pipeline.scenarios.export import write_export
from pipeline.scenarios.sim import run, stream_seed
from pipeline.scenarios.spec import ScenarioSpec, SimResult

NS = 1_000_000_000
DAY_NS = 86_400 * NS
START_NS = 1_740_960_000 * NS  # 2025-03-03T00:00:00Z: a UTC midnight, no DST change near


@dataclass(frozen=True)
class SynthUnit:
    """One simulated unit: how it differs from the nominal plant, and its faults."""

    name: str
    seed: int = 0  # load pattern and noise
    valve_gain: float = 1.0  # installed valve flow, x nominal [-]
    metal_scale: float = 1.0  # SH metal heat capacity, x nominal [-]
    ua_gas_scale: float = 1.0  # gas-to-metal conductance, x nominal [-]
    leak_kg_s: float = 0.0  # true leak through the shut valve [kg/s]
    leak_from_h: float = 0.0  # ... from this hour of the run on [h]
    meter_offset_kg_s: float = 0.0  # spray-meter reading above the true flow [kg/s]

    def params(self) -> HifiParams:
        p = HifiParams()
        v = p.valve
        return p.with_(valve=type(v)(v.demand, tuple(self.valve_gain * q for q in v.flow)),
                       metal_kj_k=p.metal_kj_k * self.metal_scale,
                       ua_gas_kw_k=p.ua_gas_kw_k * self.ua_gas_scale)


# The benchmark's fleet: 8 units, each its own plant; three leak, two read an offset.
BENCH_FLEET: tuple[SynthUnit, ...] = (
    SynthUnit("u1", seed=1),
    SynthUnit("u2", seed=2, valve_gain=0.9, leak_kg_s=0.6, leak_from_h=0.0),
    SynthUnit("u3", seed=3, valve_gain=0.8, metal_scale=1.15),
    SynthUnit("u4", seed=4, meter_offset_kg_s=0.45, ua_gas_scale=1.05),
    SynthUnit("u5", seed=5, leak_kg_s=1.0, leak_from_h=30.0, metal_scale=0.9),
    SynthUnit("u6", seed=6, valve_gain=1.15, metal_scale=1.25),
    SynthUnit("u7", seed=7, meter_offset_kg_s=0.35, ua_gas_scale=0.92),
    SynthUnit("u8", seed=8, leak_kg_s=0.5, leak_from_h=50.0, valve_gain=1.05),
)


def load_pattern(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) GT load [MW]: a daily pattern repeated (seeded levels and ramp rates)."""
    h = 3600.0
    night = rng.uniform(100.0, 112.0)
    day = rng.uniform(150.0, 165.0)
    peak = rng.uniform(170.0, 182.0)
    moves: list[tuple[float, float, float]] = []
    for d in range(max(1, math.ceil(n * PERIOD_S / 86400.0))):
        t0 = d * 24 * h
        rate = float(rng.choice([3.0, 4.0, 5.0, 6.0]))
        moves += [(t0 + 5.0 * h + rng.uniform(-0.3, 0.3) * h, day, rate),
                  (t0 + 12.0 * h + rng.uniform(-0.3, 0.3) * h, day - rng.uniform(5, 15), rate),
                  (t0 + 13.5 * h, day, rate),
                  (t0 + 17.5 * h + rng.uniform(-0.5, 0.5) * h, peak, rate),
                  (t0 + 21.5 * h + rng.uniform(-0.3, 0.3) * h, night, rate)]
    P = load_profile(n, night, moves) + agc_noise(rng, n, 0.8)
    out: np.ndarray = np.asarray(P, dtype=np.float64)
    return out


def unit_spec(u: SynthUnit, hours: float, start_ns: int = START_NS) -> ScenarioSpec:
    n = max(2, round(hours * 3600.0 / PERIOD_S))
    rng = np.random.default_rng(stream_seed("fleet-" + u.name, u.seed, 0))
    P = load_pattern(rng, n)
    t_h = np.arange(n) * PERIOD_S / 3600.0
    leak = np.where(t_h >= u.leak_from_h, u.leak_kg_s, 0.0).astype(np.float64)
    return ScenarioSpec(name="fleet-" + u.name, seed=u.seed, hours=hours, start_ns=start_ns,
                        period_s=PERIOD_S, P_gt=P, T_sp=np.full(n, T_SP_C), leak_kg_s=leak,
                        description=f"simulated fleet unit {u.name}: valve x{u.valve_gain:g}, "
                        f"metal x{u.metal_scale:g}, gas UA x{u.ua_gas_scale:g}, leak "
                        f"{u.leak_kg_s:g} kg/s from {u.leak_from_h:g} h, meter offset "
                        f"{u.meter_offset_kg_s:g} kg/s",
                        notes={"leak_kg_s": u.leak_kg_s, "leak_from_h": u.leak_from_h,
                               "meter_offset_kg_s": u.meter_offset_kg_s})


def simulate_unit(u: SynthUnit, hours: float, start_ns: int = START_NS) -> SimResult:
    """The unit's run under its DCS; the meter offset added to the measured spray flow."""
    res = run(unit_spec(u, hours, start_ns), plant_params=u.params())
    if u.meter_offset_kg_s:
        res.measured["m_spray"] = res.measured["m_spray"] + u.meter_offset_kg_s
    return res


def slice_result(res: SimResult, lo: int, hi: int) -> SimResult:
    """Ticks ``lo:hi`` of a run as a run of their own (for one export per day)."""
    s = res.spec
    spec = replace(s, hours=(hi - lo) * s.period_s / 3600.0, start_ns=int(res.t_ns[lo]),
                   P_gt=s.P_gt[lo:hi], T_sp=s.T_sp[lo:hi], leak_kg_s=s.leak_kg_s[lo:hi])
    return SimResult(spec=spec, t_ns=res.t_ns[lo:hi],
                     truth={k: v[lo:hi] for k, v in res.truth.items()},
                     measured={k: v[lo:hi] for k, v in res.measured.items()},
                     dcs={k: v[lo:hi] for k, v in res.dcs.items()})


def write_unit(u: SynthUnit, hours: float, folder: Path, *, per_day: bool = True,
               start_ns: int = START_NS) -> list[Path]:
    """Simulate ``u`` and write its exports under ``folder/<name>/``: one per UTC day
    (``per_day``) or one for the whole run. Returns the export paths."""
    res = simulate_unit(u, hours, start_ns)
    d = folder / u.name
    d.mkdir(parents=True, exist_ok=True)
    out = []
    if not per_day:
        p = d / f"{u.name}.csv"
        write_export(res, p, truth_every=1)
        return [p]
    day = (res.t_ns // DAY_NS).astype(np.int64)
    for k in np.unique(day).tolist():
        idx = np.flatnonzero(day == k)
        part = slice_result(res, int(idx[0]), int(idx[-1]) + 1)
        stamp = np.datetime64(int(k) * 86400, "s").astype("datetime64[D]").astype(str)
        p = d / f"{u.name}-{stamp.replace('-', '')}.csv"
        write_export(part, p, truth_every=1)
        out.append(p)
    return out


def fleet_toml(units: tuple[SynthUnit, ...] | list[SynthUnit], *, split: str = "1d",
               warmup: str = "30m", runs: tuple[str, ...] = ("shadow", "twin:proposed",
                                                             "twin:baseline"),
               extra: str = "") -> str:
    """A fleet file for the units written by :func:`write_unit` beside it."""
    lines = ["[fleet]", f'split = "{split}"', f'warmup = "{warmup}"',
             "run = [" + ", ".join(f'"{r}"' for r in runs) + "]"]
    if extra:
        lines.append(extra)
    for u in units:
        lines += ["", "[[units]]", f'name = "{u.name}"', f'files = ["{u.name}/*.csv"]']
    return "\n".join(lines) + "\n"
