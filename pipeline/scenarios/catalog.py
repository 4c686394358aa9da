"""The named scenarios: GT load, setpoint, leak and sensor-fault profiles, seeded.

Each builder turns ``(seed, hours)`` into a :class:`ScenarioSpec`. The seed varies what
should vary between runs (leak size >= 0.3 kg/s and onset, load profile details, noise), so
a detection benchmark can run many seeds of one scenario.

| name | default h | what |
|---|---|---|
| ramp-3mw | 1 | +25 MW GT ramp at 3 MW/min near t = 900 s, healthy valve |
| ramp-6mw | 1 | the same at 6 MW/min |
| leak-persistent | 2 | low load, valve shut, leak from the start; +25 MW at 6 MW/min |
| | | near t = 2000 s opens the valve (the paper's case) |
| leak-onset | 4 | load following, healthy; a leak appears (30-60 s rise) mid-run |
| leak-growing | 8 | load following; a crack opens at 10-30 % of the run and widens |
| | | (accelerating) to 0.6-2 kg/s |
| normal-day | 24 | a day of load following from midnight, no fault |
| sensor-faults | 2 | load following, no leak; bad-quality bursts, a frozen spray flow |
| | | meter (~20 min), spikes, a 5-minute gap |
| meter-offset | 4 | load following, no leak; from 30-60 % of the run the spray flow |
| | | meter reads a constant offset of 0.25-0.4 kg/s, either sign |
| training | 120 | PINN pretraining mix: ramps of 1-10 MW/min both ways, setpoint |
| | | changes, leak episodes |
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable
from dataclasses import dataclass
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.scenarios.sim import stream_seed
from pipeline.scenarios.spec import ScenarioSpec, SensorFault
from pipeline.scenarios.tags import DIGITAL_STATES

PLANT_ZONE = "Europe/Berlin"  # plant-local time zone of the simulated unit (has DST)
T_SP_C = 517.0  # SH outlet setpoint [degC]
PERIOD_S = 1.0  # internal and export tick [s]
MAX_HOURS = 1000.0  # longest run accepted [h]

# A load move: at time t_s start ramping toward target_mw at rate_mw_min.
Move = tuple[float, float, float]


def local_start_ns(year: int, month: int, day: int, hour: int = 0, minute: int = 0) -> int:
    """UTC ns of a plant-local wall-clock time (PLANT_ZONE)."""
    t = _dt.datetime(year, month, day, hour, minute, tzinfo=ZoneInfo(PLANT_ZONE))
    return int(t.timestamp()) * 1_000_000_000


def load_profile(
    n: int, P0: float, moves: list[Move], dt_s: float = PERIOD_S
) -> NDArray[np.float64]:
    """(n,) GT load [MW]: starts at ``P0``; each move ramps from wherever the load is at its
    start time toward its target at its rate, then holds until the next move."""
    t = np.arange(n) * dt_s
    P = np.full(n, P0, dtype=np.float64)
    level = P0
    ordered = sorted(moves)
    for j, (t0, target, rate) in enumerate(ordered):
        t_end = ordered[j + 1][0] if j + 1 < len(ordered) else np.inf
        sel = (t >= t0) & (t < t_end)
        if not sel.any():
            continue
        tau = t[sel] - t0
        step = np.sign(target - level) * np.minimum(rate / 60.0 * tau, abs(target - level))
        P[sel] = level + step
        level = float(P[sel][-1])
    return P


def agc_noise(
    rng: np.random.Generator, n: int, sigma_mw: float, tau_s: float = 300.0
) -> NDArray[np.float64]:
    """Slow load wander around the dispatch (AGC, grid frequency): an AR(1) process with
    standard deviation ``sigma_mw`` and correlation time ``tau_s``."""
    from scipy.signal import lfilter  # imported when used: scipy pulls in argparse

    if sigma_mw <= 0:
        return np.zeros(n)
    a = float(np.exp(-PERIOD_S / tau_s))
    w = rng.standard_normal(n) * sigma_mw * np.sqrt(1.0 - a * a)
    y, _ = lfilter([1.0], [1.0, -a], w, zi=[a * sigma_mw * rng.standard_normal()])
    out: NDArray[np.float64] = np.asarray(y, dtype=np.float64)
    return out


@dataclass(frozen=True)
class _Parts:
    P_gt: NDArray[np.float64]
    T_sp: NDArray[np.float64]
    leak: NDArray[np.float64]
    faults: tuple[SensorFault, ...]
    start_ns: int
    notes: dict[str, float]
    meter_offset: NDArray[np.float64] | None = None  # (n,) flow meter offset [kg/s]


Builder = Callable[[np.random.Generator, int], _Parts]


@dataclass(frozen=True)
class ScenarioInfo:
    name: str
    default_hours: float
    description: str
    build: Builder


def _const(n: int, v: float) -> NDArray[np.float64]:
    return np.full(n, v, dtype=np.float64)


def _ramp(rate: float) -> Builder:
    def build(rng: np.random.Generator, n: int) -> _Parts:
        P0 = rng.uniform(120.0, 128.0)
        t_ramp = 900.0 + rng.uniform(-120.0, 120.0)
        P = load_profile(n, P0, [(t_ramp, P0 + 25.0, rate)]) + agc_noise(rng, n, 0.3)
        notes = {"P0_mw": P0, "ramp_start_s": t_ramp, "ramp_mw": 25.0, "rate_mw_min": rate}
        return _Parts(P, _const(n, T_SP_C), np.zeros(n), (), local_start_ns(2025, 6, 10, 8),
                      notes)
    return build


def _leak_persistent(rng: np.random.Generator, n: int) -> _Parts:
    # Low load: a shut valve leaves the SH outlet below its setpoint, the DCS computes
    # u = 0, and the leak (present from the start) cools the steam uncommanded.
    P0 = rng.uniform(108.0, 115.0)
    f = rng.uniform(0.3, 0.9)
    t_ramp = 2000.0 + rng.uniform(-150.0, 150.0)
    P = load_profile(n, P0, [(t_ramp, P0 + 25.0, 6.0)]) + agc_noise(rng, n, 0.3)
    notes = {"P0_mw": P0, "leak_kg_s": f, "ramp_start_s": t_ramp, "ramp_mw": 25.0,
             "rate_mw_min": 6.0, "leak_onset_s": 0.0}
    return _Parts(P, _const(n, T_SP_C), _const(n, f), (), local_start_ns(2025, 6, 11, 22),
                  notes)


def _following(rng: np.random.Generator, n: int, lo: float, hi: float) -> NDArray[np.float64]:
    """Load following between ``lo`` and ``hi`` MW: a dispatch move every 30-90 min at
    2-6 MW/min, plus AGC wander."""
    P0 = rng.uniform(lo, hi)
    moves: list[Move] = []
    t = rng.uniform(600.0, 1800.0)
    while t < n * PERIOD_S:
        moves.append((t, rng.uniform(lo, hi), float(rng.choice([2.0, 3.0, 4.0, 6.0]))))
        t += rng.uniform(1800.0, 5400.0)
    return load_profile(n, P0, moves) + agc_noise(rng, n, 1.0)


def _leak_onset(rng: np.random.Generator, n: int) -> _Parts:
    P = _following(rng, n, 135.0, 165.0)
    T = n * PERIOD_S
    t_on = rng.uniform(0.35, 0.65) * T
    f = rng.uniform(0.3, 1.2)
    rise = rng.uniform(30.0, 60.0)
    t = np.arange(n) * PERIOD_S
    leak = f * np.clip((t - t_on) / rise, 0.0, 1.0)
    notes = {"leak_kg_s": f, "leak_onset_s": t_on, "leak_rise_s": rise}
    return _Parts(P, _const(n, T_SP_C), leak, (), local_start_ns(2025, 6, 12, 6), notes)


def _leak_growing(rng: np.random.Generator, n: int) -> _Parts:
    P = _following(rng, n, 130.0, 170.0)
    T = n * PERIOD_S
    t_on = rng.uniform(0.1, 0.3) * T
    f_end = rng.uniform(0.6, 2.0)
    t = np.arange(n) * PERIOD_S
    frac = np.clip((t - t_on) / max(T - t_on, 1.0), 0.0, 1.0)
    leak = f_end * frac**1.5  # a crack widening faster as it grows
    notes = {"leak_kg_s": f_end, "leak_onset_s": t_on, "growth_exponent": 1.5}
    return _Parts(P, _const(n, T_SP_C), leak, (), local_start_ns(2025, 6, 13, 0), notes)


def _normal_day(rng: np.random.Generator, n: int) -> _Parts:
    # From local midnight of the autumn DST change: the 02:00-03:00 hour occurs twice in
    # plant-local time, as it does in a real export.
    h = 3600.0
    night = rng.uniform(98.0, 110.0)
    day = rng.uniform(150.0, 165.0)
    peak = rng.uniform(170.0, 185.0)
    late = rng.uniform(100.0, 115.0)

    def rate() -> float:
        return float(rng.choice([3.0, 4.0, 5.0, 6.0]))

    moves: list[Move] = [
        (4.5 * h + rng.uniform(-0.3, 0.3) * h, day, rate()),
        (9.0 * h + rng.uniform(-0.5, 0.5) * h, day + rng.uniform(-8.0, 8.0), rate()),
        (12.0 * h + rng.uniform(-0.3, 0.3) * h, day - rng.uniform(5.0, 15.0), rate()),
        (13.5 * h + rng.uniform(-0.3, 0.3) * h, day, rate()),
        (17.0 * h + rng.uniform(-0.5, 0.5) * h, peak, rate()),
        (20.5 * h + rng.uniform(-0.5, 0.5) * h, day, rate()),
        (22.0 * h + rng.uniform(-0.3, 0.3) * h, late, rate()),
    ]
    P = load_profile(n, night, moves) + agc_noise(rng, n, 1.0)
    notes = {"night_mw": night, "day_mw": day, "peak_mw": peak}
    return _Parts(P, _const(n, T_SP_C), np.zeros(n), (), local_start_ns(2025, 10, 26, 0),
                  notes)


def _sensor_faults(rng: np.random.Generator, n: int) -> _Parts:
    P = _following(rng, n, 135.0, 165.0)
    T = n * PERIOD_S
    faults: list[SensorFault] = []
    # One frozen spray flow meter, ~20 min, Status still Good.
    frozen_s = min(rng.uniform(18.0, 22.0) * 60.0, 0.4 * T)  # shorter only in short runs
    latest = max(0.05 * T, 0.5 * T - frozen_s)  # over before the gap (from 0.55 T)
    t_frozen = rng.uniform(min(0.10 * T, latest), latest)
    faults.append(SensorFault("frozen", ("m_spray",), t_frozen, frozen_s))
    # One 5-minute gap: no rows at all (collector down).
    t_gap = rng.uniform(0.55, 0.65) * T
    faults.append(SensorFault("gap", (), t_gap, 300.0))
    busy = [(t_frozen, t_frozen + frozen_s), (t_gap, t_gap + 300.0)]

    def free(t0: float, t1: float) -> bool:
        return all(t1 + 60.0 < a or t0 > b + 60.0 for a, b in busy)

    # Bad-quality bursts with digital-state text, sometimes several tags (an I/O card).
    candidates = ("T_sh_out", "T_dsh_out", "m_spray", "m_steam", "T_gt", "T_dsh_in", "P_gt")
    bursts = 0
    for _ in range(200):
        if bursts >= 5:
            break
        t0 = rng.uniform(0.03, 0.97) * T
        dur = float(rng.uniform(20.0, 240.0))
        if t0 + dur > T or not free(t0, t0 + dur):
            continue
        k = int(rng.integers(1, 4))
        sigs = tuple(sorted(rng.choice(candidates, size=k, replace=False).tolist()))
        text = str(rng.choice(DIGITAL_STATES))
        faults.append(SensorFault("bad", sigs, t0, dur, text=text))
        busy.append((t0, t0 + dur))
        bursts += 1
    # Spikes: single samples far off (interface glitches), status Good.
    size = {"T_sh_out": 25.0, "T_dsh_out": 30.0, "T_dsh_in": 25.0, "T_gt": 40.0,
            "m_steam": 15.0, "m_spray": 3.0}
    spikes = 0
    for _ in range(200):
        if spikes >= 8:
            break
        t0 = float(np.floor(rng.uniform(0.02, 0.98) * T))
        if not free(t0, t0 + 1.0):
            continue
        sig = str(rng.choice(sorted(size)))
        mag = size[sig] * rng.uniform(0.6, 1.4) * float(rng.choice([-1.0, 1.0]))
        if sig == "m_spray":
            mag = abs(mag)
        faults.append(SensorFault("spike", (sig,), t0, 0.0, magnitude=mag))
        busy.append((t0, t0 + 1.0))
        spikes += 1
    faults.sort(key=lambda f: f.start_s)
    notes = {"frozen_start_s": t_frozen, "frozen_s": frozen_s, "gap_start_s": t_gap,
             "gap_s": 300.0}
    return _Parts(P, _const(n, T_SP_C), np.zeros(n), tuple(faults),
                  local_start_ns(2025, 6, 14, 10), notes)


def _meter_offset(rng: np.random.Generator, n: int) -> _Parts:
    # A healthy plant whose spray flow meter gains a constant offset (a zero shift of the
    # DP transmitter, a re-ranging error): the meter reads b above the water through it.
    P = _following(rng, n, 135.0, 165.0)
    T = n * PERIOD_S
    t_on = rng.uniform(0.3, 0.6) * T
    b = rng.uniform(0.25, 0.4) * float(rng.choice([-1.0, 1.0]))
    t = np.arange(n) * PERIOD_S
    offset = np.where(t >= t_on, b, 0.0)
    notes = {"meter_offset_kg_s": b, "meter_offset_onset_s": t_on}
    return _Parts(P, _const(n, T_SP_C), np.zeros(n), (), local_start_ns(2025, 6, 15, 6),
                  notes, meter_offset=offset)


def _training(rng: np.random.Generator, n: int) -> _Parts:
    T = n * PERIOD_S
    P0 = rng.uniform(110.0, 160.0)
    moves: list[Move] = []
    sp = np.full(n, T_SP_C)
    leak = np.zeros(n)
    t = 0.0
    episodes = 0
    leak_time = 0.0
    while t < T:
        dur = rng.uniform(20.0, 120.0) * 60.0
        moves.append((t + rng.uniform(0.0, 0.3) * dur, rng.uniform(95.0, 185.0),
                      float(rng.choice([1.0, 2.0, 3.0, 6.0, 10.0]))))
        i0 = int(t / PERIOD_S)
        if rng.uniform() < 0.15:  # a setpoint change, held for the episode
            sp[i0:] = float(rng.choice([512.0, 514.0, 515.0, 517.0, 519.0, 520.0]))
        if rng.uniform() < 0.3:  # a leak episode inside this episode
            t0 = t + rng.uniform(0.0, 0.5) * dur
            length = rng.uniform(30.0, 180.0) * 60.0
            f = rng.uniform(0.3, 1.5)
            i_a, i_b = int(t0 / PERIOD_S), min(int((t0 + length) / PERIOD_S), n)
            if i_b > i_a:
                if rng.uniform() < 0.5:
                    leak[i_a:i_b] = np.maximum(leak[i_a:i_b], f)
                else:
                    ramp = f * np.linspace(0.0, 1.0, i_b - i_a) ** 1.5
                    leak[i_a:i_b] = np.maximum(leak[i_a:i_b], ramp)
                leak_time += (i_b - i_a) * PERIOD_S
        t += dur
        episodes += 1
    P = load_profile(n, P0, moves) + agc_noise(rng, n, 1.0)
    notes = {"episodes": float(episodes), "leak_fraction": leak_time / T}
    return _Parts(P, sp, leak, (), local_start_ns(2025, 1, 6, 0), notes)


SCENARIOS: dict[str, ScenarioInfo] = {
    s.name: s
    for s in (
        ScenarioInfo("ramp-3mw", 1.0, "+25 MW GT ramp at 3 MW/min, healthy valve", _ramp(3.0)),
        ScenarioInfo("ramp-6mw", 1.0, "+25 MW GT ramp at 6 MW/min, healthy valve", _ramp(6.0)),
        ScenarioInfo("leak-persistent", 2.0,
                     "leak from the start with the valve shut at low load; +25 MW at "
                     "6 MW/min near t = 2000 s opens it", _leak_persistent),
        ScenarioInfo("leak-onset", 4.0, "load following; a leak appears mid-run", _leak_onset),
        ScenarioInfo("leak-growing", 8.0, "load following; a crack widens over hours",
                     _leak_growing),
        ScenarioInfo("normal-day", 24.0, "24 h of load following from midnight, no fault",
                     _normal_day),
        ScenarioInfo("sensor-faults", 2.0,
                     "bad-quality bursts, frozen flow meter, spikes, a 5-minute gap; no leak",
                     _sensor_faults),
        ScenarioInfo("meter-offset", 4.0,
                     "load following, no leak; the spray flow meter reads a constant offset "
                     "of 0.25-0.4 kg/s (either sign) from 30-60 % of the run", _meter_offset),
        ScenarioInfo("training", 120.0,
                     "ramps of 1-10 MW/min both ways, setpoint changes, leak episodes",
                     _training),
    )
}


def scenario_names() -> tuple[str, ...]:
    return tuple(SCENARIOS)


def build_spec(name: str, hours: float | None = None, seed: int = 0) -> ScenarioSpec:
    """The input profiles of scenario ``name`` (``hours`` None = its default length)."""
    info = SCENARIOS.get(name)
    if info is None:
        raise InputError(
            f"unknown scenario {name!r}; valid: {', '.join(scenario_names())}"
        )
    h = info.default_hours if hours is None else float(hours)
    if not (h > 0.0 and h <= MAX_HOURS):
        raise InputError(f"--hours must be in (0, {MAX_HOURS:g}], got {hours}")
    if seed < 0:
        raise InputError(f"--seed must be >= 0, got {seed}")
    n = max(2, round(h * 3600.0 / PERIOD_S))
    rng = np.random.default_rng(stream_seed(name, seed, 0))
    parts = info.build(rng, n)
    return ScenarioSpec(
        name=name, seed=seed, hours=h, start_ns=parts.start_ns, period_s=PERIOD_S,
        P_gt=parts.P_gt, T_sp=parts.T_sp, leak_kg_s=parts.leak, faults=parts.faults,
        description=info.description, notes={k: float(v) for k, v in parts.notes.items()},
        meter_offset_kg_s=parts.meter_offset,
    )
