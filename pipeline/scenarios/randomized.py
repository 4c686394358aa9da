"""Random plants for the unseen-plant evaluation: ``case(seed) -> Case``, ``simulate(case)``.

A :class:`Case` is one whole random unit and run, frozen and fully described: the
high-fidelity plant's parameters (:class:`~pipeline.plant.hifi.HifiParams`), the GT map that
feeds it, the valve's installed characteristic and operating band, the load profile, the
faults (leak, meter offset) and how the historian archived it. Same seed, same case, on any
machine; ``simulate(case)`` runs it in closed loop with the plant's DCS
(:func:`pipeline.scenarios.sim.run`), and ``export.write_export(result, FILE,
archive=case.archive())`` writes it as ``hrsg simulate`` does.

```python
from pipeline.scenarios.randomized import case, simulate
c = case(10004)                 # kind "leak-large", fully described: c.describe()
result = simulate(c)            # SimResult; truth has leak_kg_s and meter_offset_kg_s
```

**Seeds.** Below 1,000: tuning seeds (tune the detector and controller on these). From
10,000: reporting seeds, never tuned on (``benchmarks/unseen.py`` reports on these by
default). 1,000-9,999: reserved, refused by the benchmark. Streams are keyed by
``"unseen-case"`` (:func:`~pipeline.scenarios.sim.stream_seed`), apart from every named
scenario's.

**Kinds**, by ``seed % 10`` so that any ten consecutive seeds hold each kind
(:data:`KIND_CYCLE`): ``leak-large`` (leak 0.35-0.7 kg/s, 2 in 10), ``leak-small``
(0.15-0.35 kg/s, 2 in 10), ``healthy`` (no fault, 6-10 h, 3 in 10), ``meter-offset`` (the
flow meter reads 0.25-0.4 kg/s off, either sign, no leak; 2 in 10), ``leak-offset`` (a leak
of 0.1-0.7 kg/s and an offset, onsets independent; 1 in 10).

**What varies** (uniform in the range unless said; factors on the default plant):

- UA gas side, UA steam side, tube metal heat capacity: x0.6-1.4 each;
- DSH mixing mass, DSH-SH transport mass (the transport delay): x0.6-1.4 each;
- actuator lag and stroking speed; thermocouple lags (SH, DSH) and flow meter lag;
  noise of T_sh_out, T_dsh_out, p_steam: x0.6-1.4 each;
- spray flow meter noise: 0.02-0.1 kg/s (1 sigma);
- steam pressure (the property tables; the GT map's pressure follows): 60, 70, ..., 140
  bar; spray water 15, 25 or 40 bar above it (levels, so that a process reuses its tables);
- final SH segments: 2-5;
- GT exhaust flow and its slope per MW (the plant's and the GT map's alike): x0.8-1.2 and
  x0.6-1.4; exhaust gas cp x0.9-1.1 (exhaust gas is 1.0-1.25 kJ/kg/K); convection
  exponents: gas 0.45-0.75, steam 0.6-0.9 (forced convection);
- valve: family linear, equal-percentage (rangeability 20-50) or quick-opening
  (``1-(1-x)^q``, q 2-3); capacity at full demand 6-14 kg/s; installed authority 0.25-1;
  seat dead zone 0-3 % of travel (:func:`valve_curve`);
- operating band at the base load: shut (1 in 4: the outlet 1.5-6 degC below the setpoint
  with no spray), narrow (load held, AGC wander 0.2-0.6 MW: the demand in a band a few
  0.1 kg/s wide hour after hour), wide (load following every 30-90 min, AGC 0.6-1.2 MW);
  base load 115-165 MW, demand held there 0.8-5.5 kg/s (not shut);
- load ramps: at least one up-ramp of 15-30 MW per case, at 6 MW/min in half the cases,
  else 3, 4 or 5; other moves 3-6 MW/min;
- leak onset, stratified so that any ten seeds hold both: inside the first 6 h (``hrsg
  replay``'s default identification window, 0.25-5.5 h) for the first leak of each size
  (``seed % 10`` = 0, 2), after it (6.25-8 h) for the second (4, 6), either at random for
  the leak with an offset (7); a 0-60 s rise;
- offset onset: ``meter-offset`` at 3 from the start (2 in 5) or inside the window, at 9
  after it; the leak with an offset's either; a step;
- run length: healthy 6-10 h; others the last onset + 1-2 h, at least 3 h;
- export: period 1, 2, 3, 5, 10, 15, 20 or 30 s; archive compressed, exception or
  sampled; heartbeat 30, 60, 120 or 300 s.

Fixed, with the reason: the DCS demand range (0-10 kg/s, the tag map's full scale), the
setpoint (517 degC, so 523 degC is the high-high limit), the reference flows at which the
UAs hold and the GT map's reference load (only their products with the varied UAs and
flows count), and the boundary values a plant uses when given none (the simulation and the
twin always give them).

The band, the load and the faults are drawn first (stream 0), the plant after them (stream
4), so the documented shares hold whatever the plant draws that are refused.

**The operating point.** The exhaust cooling ahead of the final SH
(``gas_duct_loss_c``: other heating surfaces, a bypass; negative = duct firing) is solved
so that the plant needs the case's demand at its base load (or sits the case's margin below
the setpoint with the valve shut): different heat inputs are what put real valves at
different openings. A plant whose solution lies outside -60..150 degC is drawn again.

**A plant a cascade PI can run.** Each draw is probed, noise-free, under the DCS's
default cascade PI (:mod:`pipeline.plant.dcs`): +20 MW at 6 MW/min, 13 min held, back at
6 MW/min, 13 min held.
It is drawn again (``Case.attempts`` counts the draws) when the DSH outlet comes within
10 degC of saturation, the SH outlet rises more than 15 degC above the setpoint, the valve
sits fully open for more than a minute, or the loop still swings over the last 8 min of
either hold (around a quadratic trend, which slow settling follows: demand peak to peak
above 0.2 kg/s, or outlet above 1 degC) or ends it more than 3 degC off the setpoint with
the valve open.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.plant import dcs, gt
from pipeline.plant.hifi import HifiParams, HifiPlant
from pipeline.plant.valve import ValveCurve
from pipeline.scenarios.catalog import T_SP_C, Move, agc_noise, load_profile, local_start_ns
from pipeline.scenarios.export import Archive
from pipeline.scenarios.sim import Progress, run, stream_seed
from pipeline.scenarios.spec import ScenarioSpec, SimResult

NAME = "unseen-case"  # stream key of every random case (stream_seed)
TUNING_SEEDS = range(0, 1000)  # tune on these
FIRST_REPORTING_SEED = 10_000  # report on seeds from here; 1,000-9,999 reserved
KINDS = ("leak-large", "leak-small", "healthy", "meter-offset", "leak-offset")
KIND_CYCLE = ("leak-large", "healthy", "leak-small", "meter-offset", "leak-large", "healthy",
              "leak-small", "leak-offset", "healthy", "meter-offset")  # kind of seed % 10
EARLY_POSITIONS = (0, 2, 3)  # seed % 10: the fault starts inside the identification window
LATE_POSITIONS = (4, 6, 9)  # ... after it (7, leak + offset: either, at random)
VALVE_FAMILIES = ("linear", "equal-percentage", "quick-opening")
BANDS = ("shut", "narrow", "wide")
PERIODS_S = (1.0, 2.0, 3.0, 5.0, 10.0, 15.0, 20.0, 30.0)
ARCHIVE_MODES = ("compressed", "exception", "sampled")
HEARTBEATS_S = (30.0, 60.0, 120.0, 300.0)
ID_WINDOW_H = 6.0  # hrsg replay's default identification window [h]
MAX_ATTEMPTS = 200  # draws before giving up (never reached on the seeds tried)

# (field, low factor, high factor) on the default plant.
FACTORS: tuple[tuple[str, float, float], ...] = (
    ("ua_gas_kw_k", 0.6, 1.4), ("ua_steam_kw_k", 0.6, 1.4), ("metal_kj_k", 0.6, 1.4),
    ("dsh_steam_kg", 0.6, 1.4), ("pipe_steam_kg", 0.6, 1.4),
    ("valve_tau_s", 0.6, 1.4), ("valve_rate_kg_s2", 0.6, 1.4),
    ("tc_sh_tau_s", 0.6, 1.4), ("tc_dsh_tau_s", 0.6, 1.4), ("meter_tau_s", 0.6, 1.4),
    ("noise_T_sh_c", 0.6, 1.4), ("noise_T_dsh_c", 0.6, 1.4), ("noise_p_bar", 0.6, 1.4),
    ("gas_ref_kg_s", 0.8, 1.2), ("gas_flow_per_mw", 0.6, 1.4),
    ("cp_gas_kj_kg_k", 0.9, 1.1),
)
# (field, low, high) absolute.
ABSOLUTE: tuple[tuple[str, float, float], ...] = (
    ("noise_spray_kg_s", 0.02, 0.1), ("gas_exponent", 0.45, 0.75),
    ("steam_exponent", 0.6, 0.9),
)
SEGMENTS = (2, 5)  # final SH segments, inclusive
# Steam pressure [bar] and spray water pressure over it [bar]: a few levels, so that the
# property tables (0.1-0.3 s to build) are shared between cases of a process.
STEAM_PRESSURES_BAR = (60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0, 130.0, 140.0)
SPRAY_OVERPRESSURE_BAR = (15.0, 25.0, 40.0)
VALVE_CAPACITY_KG_S = (6.0, 14.0)  # flow at full demand
VALVE_AUTHORITY = (0.25, 1.0)  # installed: valve share of the line's pressure drop
VALVE_DEAD_ZONE = (0.0, 0.03)  # seat dead zone, fraction of travel
EQ_RANGEABILITY = (20.0, 50.0)
QO_EXPONENT = (2.0, 3.0)
BASE_LOAD_MW = (115.0, 165.0)
DEMAND_KG_S = (0.8, 5.5)  # demand held at the base load (narrow, wide)
SHUT_MARGIN_C = (1.5, 6.0)  # shut: outlet this far below the setpoint with no spray
DUCT_LOSS_C = (-60.0, 150.0)  # the solved exhaust cooling must lie here
LEAK_KG_S = {"leak-large": (0.35, 0.7), "leak-small": (0.15, 0.35), "leak-offset": (0.1, 0.7)}
OFFSET_KG_S = (0.25, 0.4)
EARLY_ONSET_H = (0.25, 5.5)  # inside the identification window
LATE_ONSET_H = (6.25, 8.0)
HEALTHY_H = (6.0, 10.0)


def kind_of(seed: int) -> str:
    """The case kind of ``seed`` (:data:`KIND_CYCLE`)."""
    return KIND_CYCLE[seed % len(KIND_CYCLE)]


def valve_curve(family: str, capacity_kg_s: float, shape: float, authority: float,
                dead_zone: float, u_max_kg_s: float = 10.0, points: int = 24) -> ValveCurve:
    """An installed valve characteristic as a :class:`ValveCurve` (demand kg/s -> flow kg/s).

    Travel ``x = clip((u / u_max - dead_zone) / (1 - dead_zone), 0, 1)``; inherent
    characteristic ``f(x)``: linear ``x``; equal-percentage ``(R^x - 1) / (R - 1)``
    (``shape`` = rangeability R); quick-opening ``1 - (1 - x)^q`` (``shape`` = q).
    Installed in a line that takes ``1 - authority`` of the pressure drop at full flow:
    ``flow = capacity f / sqrt(authority + (1 - authority) f^2)`` (flow through the origin,
    ``capacity`` at full demand). ``points`` breakpoints after the dead zone.
    """
    if family not in VALVE_FAMILIES:
        raise ValueError(f"unknown valve family {family!r}; valid: {', '.join(VALVE_FAMILIES)}")
    x = np.linspace(0.0, 1.0, points + 1)
    if family == "linear":
        f = x
    elif family == "equal-percentage":
        f = (shape**x - 1.0) / (shape - 1.0)
    else:
        f = 1.0 - (1.0 - x) ** shape
    q = capacity_kg_s * f / np.sqrt(authority + (1.0 - authority) * f * f)
    d = (dead_zone + (1.0 - dead_zone) * x) * u_max_kg_s
    if dead_zone > 0:
        d = np.concatenate(([0.0], d))
        q = np.concatenate(([0.0], q))
    q = np.maximum.accumulate(np.round(q, 6))
    return ValveCurve(tuple(float(v) for v in d), tuple(float(v) for v in q))


@dataclass(frozen=True)
class Case:
    """One random unit and run (module docstring); every choice is a field."""

    seed: int  # the seed it was drawn from
    kind: str  # one of KINDS
    hours: float  # run length [h]
    plant: HifiParams  # the high-fidelity plant (operating point solved in)
    gt: gt.GTParams  # GT/HRSG map feeding it (exhaust flow and pressure as the plant's)
    valve_family: str  # linear | equal-percentage | quick-opening
    valve_capacity_kg_s: float  # flow at full demand [kg/s]
    valve_shape: float  # rangeability (equal-percentage), exponent q (quick-opening); 1
    valve_authority: float  # installed authority [-]
    valve_dead_zone: float  # seat dead zone [fraction of travel]
    band: str  # operating band at the base load: shut | narrow | wide
    base_load_mw: float  # load held (narrow, shut) or started from (wide) [MW]
    demand_kg_s: float  # spray demand the plant needs at the base load [kg/s]; 0 when shut
    shut_margin_c: float  # shut: SH outlet below the setpoint with no spray [degC]; else 0
    agc_mw: float  # AGC load wander, 1 sigma [MW]
    moves: tuple[Move, ...]  # load moves (start s, target MW, rate MW/min), in order
    leak_kg_s: float  # leak size [kg/s]; 0 when none
    leak_onset_s: float | None  # leak starts here [s from the start]; None when none
    leak_rise_s: float  # leak rises linearly over this [s]
    offset_kg_s: float  # flow meter offset [kg/s] (reading minus true flow); 0 when none
    offset_onset_s: float | None  # the offset starts here [s]; None when none
    period_s: float  # export sampling interval [s]
    archive_mode: str  # compressed | exception | sampled
    heartbeat_s: float  # longest time between archived points of a tag [s]
    start_ns: int  # UTC ns of the first tick
    attempts: int = 1  # draws until a plant the cascade PI can run
    notes: dict[str, float] = field(default_factory=dict)  # also written in the tag map

    @property
    def n(self) -> int:
        """Ticks of the 1 s simulation."""
        return max(2, round(self.hours * 3600.0))

    def archive(self) -> Archive:
        """How the historian stored the run (``write_export(archive=...)``)."""
        return Archive(mode=self.archive_mode, period_s=self.period_s,
                       heartbeat_s=self.heartbeat_s)

    def up_ramps(self) -> list[tuple[float, float, float, float]]:
        """Load increases of the profile (:func:`up_ramps`)."""
        return up_ramps(self.base_load_mw, self.moves)

    def spec(self) -> ScenarioSpec:
        """The input profiles on the 1 s tick grid."""
        n = self.n
        rng = np.random.default_rng(stream_seed(NAME, self.seed, 3))
        P = load_profile(n, self.base_load_mw, list(self.moves)) + agc_noise(rng, n,
                                                                            self.agc_mw)
        t = np.arange(n, dtype=np.float64)
        leak = np.zeros(n)
        if self.leak_onset_s is not None:
            rise = max(self.leak_rise_s, 1e-9)
            leak = self.leak_kg_s * np.clip((t - self.leak_onset_s) / rise, 0.0, 1.0)
        offset = np.zeros(n)
        if self.offset_onset_s is not None:
            offset = np.where(t >= self.offset_onset_s, self.offset_kg_s, 0.0)
        return ScenarioSpec(
            name=NAME, seed=self.seed, hours=self.hours, start_ns=self.start_ns,
            period_s=1.0, P_gt=P, T_sp=np.full(n, T_SP_C), leak_kg_s=leak,
            description=self.describe(), notes=dict(self.notes), meter_offset_kg_s=offset,
        )

    def describe(self) -> str:
        """One line: what the case is."""
        fault = []
        if self.leak_onset_s is not None:
            fault.append(f"leak {self.leak_kg_s:.2f} kg/s at {self.leak_onset_s / 3600:.2f} h")
        if self.offset_onset_s is not None:
            fault.append(f"meter offset {self.offset_kg_s:+.2f} kg/s at "
                         f"{self.offset_onset_s / 3600:.2f} h")
        band = (f"shut ({self.shut_margin_c:.1f} degC below setpoint)" if self.band == "shut"
                else f"{self.band} band at {self.demand_kg_s:.2f} kg/s")
        rates = ", ".join(f"{r:g}" for _, _, r, _ in self.up_ramps())
        return (f"case {self.seed} {self.kind}: {self.hours:.2f} h; "
                f"{'; '.join(fault) or 'no fault'}; {self.valve_family} valve "
                f"{self.valve_capacity_kg_s:.1f} kg/s, {band}, {self.base_load_mw:.0f} MW, "
                f"up-ramps at {rates} MW/min; transport {self.plant.pipe_steam_kg:.0f} kg; "
                f"meter noise {self.plant.noise_spray_kg_s:.3f} kg/s; export "
                f"{self.period_s:g} s {self.archive_mode} (heartbeat {self.heartbeat_s:g} s)")

    def as_dict(self) -> dict[str, Any]:
        """JSON-able: every field, the plant and GT parameters and the valve curve."""
        d = asdict(self)
        d["moves"] = [list(m) for m in self.moves]
        return d


def up_ramps(base_load_mw: float, moves: tuple[Move, ...]
             ) -> list[tuple[float, float, float, float]]:
    """Load increases of ``catalog.load_profile(n, base_load_mw, moves)`` (AGC wander
    aside): (start s, end s, rate MW/min, size MW); a move cut short by the next one ends
    there."""
    out: list[tuple[float, float, float, float]] = []
    level = base_load_mw
    ordered = sorted(moves)
    for j, (t0, target, rate) in enumerate(ordered):
        t_next = ordered[j + 1][0] if j + 1 < len(ordered) else math.inf
        dur = abs(target - level) / rate * 60.0
        reached = target if t0 + dur <= t_next else level + math.copysign(
            rate / 60.0 * (t_next - t0), target - level)
        if reached > level:
            out.append((t0, min(t0 + dur, t_next), rate, reached - level))
        level = reached
    return out


# ---------------------------------------------------------------------------------------
# Drawing


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


@dataclass(frozen=True)
class _Valve:
    family: str
    capacity: float
    shape: float
    authority: float
    dead_zone: float


def _draw_plant(rng: np.random.Generator) -> tuple[HifiParams, _Valve]:
    base = HifiParams()
    ch: dict[str, Any] = {}
    for name, lo, hi in FACTORS:
        ch[name] = float(getattr(base, name)) * float(rng.uniform(lo, hi))
    for name, lo, hi in ABSOLUTE:
        ch[name] = float(rng.uniform(lo, hi))
    ch["n_segments"] = int(rng.integers(SEGMENTS[0], SEGMENTS[1] + 1))
    ch["p_steam_bar"] = float(rng.choice(STEAM_PRESSURES_BAR))
    ch["p_spray_bar"] = ch["p_steam_bar"] + float(rng.choice(SPRAY_OVERPRESSURE_BAR))
    family = str(rng.choice(VALVE_FAMILIES))
    shape = (_u(rng, EQ_RANGEABILITY) if family == "equal-percentage" else
             _u(rng, QO_EXPONENT) if family == "quick-opening" else 1.0)
    v = _Valve(family, _u(rng, VALVE_CAPACITY_KG_S), shape, _u(rng, VALVE_AUTHORITY),
               _u(rng, VALVE_DEAD_ZONE))
    ch["valve"] = valve_curve(family, v.capacity, shape, v.authority, v.dead_zone,
                              base.u_max_kg_s)
    return replace(base, **ch), v


def _gt_for(p: HifiParams) -> gt.GTParams:
    """The GT map that feeds ``p``: the exhaust flow the plant derives from the load in the
    twin (``gas_ref + gas_flow_per_mw (P - P0)``) is the one the simulation gave it."""
    return gt.GTParams(P0_mw=p.P0_mw, m_gas0_kg_s=p.gas_ref_kg_s,
                       k_gas_kg_s_per_mw=p.gas_flow_per_mw, p0_bar=p.p_steam_bar)


def _boundary(gp: gt.GTParams, P_mw: float) -> dict[str, float]:
    o = gt.outputs(gp, gt.initial_state(gp, P_mw), P_mw)
    return {"T_gt": o.T_gt_c, "m_gas_kg_s": o.m_gas_kg_s, "m_steam": o.m_steam_kg_s,
            "T_dsh_in": o.T_dsh_in_c, "T_spray": o.T_spray_c, "p_steam": o.p_steam_bar,
            "P_gt": o.P_gt_mw}


def _solve_duct_loss(p: HifiParams, gp: gt.GTParams, P_mw: float, u_kg_s: float,
                     target_c: float) -> float | None:
    """``gas_duct_loss_c`` at which the steady SH outlet with demand ``u_kg_s`` at load
    ``P_mw`` is ``target_c`` (bisection: the outlet falls as the loss grows); None when the
    bracket -150..250 degC holds no solution."""
    first = {**_boundary(gp, P_mw), "u_cmd": u_kg_s}
    plant = HifiPlant(p.with_(noise_scale=0.0))

    def outlet(loss: float) -> float:
        plant.params = p.with_(noise_scale=0.0, gas_duct_loss_c=loss)
        plant.reset(first)
        return plant.x1

    lo, hi = -150.0, 250.0
    if outlet(lo) < target_c or outlet(hi) > target_c:
        return None
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if outlet(mid) > target_c:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _probe_ok(p: HifiParams, gp: gt.GTParams, P_mw: float) -> bool:
    """The cascade PI runs the plant (module docstring): 2 min held, +20 MW at 6 MW/min,
    held 13 min, back at 6 MW/min, held 13 min; noise-free."""
    P_up = min(P_mw + 20.0, gp.P_max_mw)
    t_up, t_down, n = 120.0, 120.0 + 200.0 + 780.0, 2080
    P = load_profile(n, P_mw, [(t_up, P_up, 6.0), (t_down, P_mw, 6.0)])
    spec = ScenarioSpec(name="unseen-probe", seed=0, hours=n / 3600.0, start_ns=0,
                        period_s=1.0, P_gt=P, T_sp=np.full(n, T_SP_C), leak_kg_s=np.zeros(n))
    quiet = p.with_(noise_scale=0.0)
    r = run(spec, plant_params=quiet, gt_params=gp, dcs_cfg=dcs.CascadePIConfig())
    x1, x2, u = r.truth["T_sh_out"], r.truth["T_dsh_out"], r.truth["u_cmd_kg_s"]
    t_sat = HifiPlant(quiet).tables.T_sat_c
    if not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        return False
    if float(np.min(x2)) < t_sat + 10.0 or float(np.max(x1 - T_SP_C)) > 15.0:
        return False
    if int(np.sum(u >= quiet.u_max_kg_s - 1e-9)) > 60:
        return False
    t = np.arange(480, dtype=np.float64) / 480.0
    for end in (t_down, n):  # the last 8 min of each hold after a move
        sl = slice(int(end) - 480, int(end))
        # Settling slowly is what a conservative cascade does; swinging is not: what is
        # left around a quadratic trend must be small, and the outlet back near setpoint
        # (when the valve can reach it).
        for y, lim in ((u[sl], 0.2), (x1[sl], 1.0)):
            resid = y - np.polyval(np.polyfit(t, y, 2), t)
            if float(np.ptp(resid)) > lim:
                return False
        if float(u[int(end) - 1]) > 1e-6 and abs(float(x1[int(end) - 1]) - T_SP_C) > 3.0:
            return False
    return True


def _moves(rng: np.random.Generator, band: str, P0: float, T_s: float
           ) -> tuple[tuple[Move, ...], float]:
    """Load moves and the AGC wander of a case (module docstring)."""
    main_rate = 6.0 if rng.uniform() < 0.5 else float(rng.choice([3.0, 4.0, 5.0]))
    other = [3.0, 4.0, 5.0, 6.0]
    moves: list[Move] = []
    if band == "wide":
        t = _u(rng, (1200.0, 3600.0))
        level = P0
        first = True
        while t < T_s - 600.0:
            if first:
                target, rate = min(level + _u(rng, (15.0, 30.0)), 200.0), main_rate
                first = False
            else:
                target = float(np.clip(P0 + rng.uniform(-25.0, 25.0), 100.0, 200.0))
                rate = float(rng.choice(other))
            moves.append((t, target, rate))
            t += abs(target - level) / rate * 60.0 + _u(rng, (1800.0, 5400.0))
            level = target
        return tuple(moves), _u(rng, (0.6, 1.2))
    # narrow and shut: the load held at P0 but for one or two excursions (up, then back)
    k = 1 if T_s < 5 * 3600.0 or rng.uniform() < 0.5 else 2
    t = _u(rng, (1200.0, 3600.0))
    for j in range(k):
        dP = _u(rng, (15.0, 30.0))
        rate = main_rate if j == 0 else float(rng.choice(other))
        target = min(P0 + dP, 200.0)
        hold = _u(rng, (1200.0, 5400.0))
        back = t + dP / rate * 60.0 + hold
        back_rate = float(rng.choice(other))
        moves.append((t, target, rate))
        if back < T_s:  # (a return after the end would change nothing)
            moves.append((back, P0, back_rate))
        t = back + dP / 3.0 * 60.0 + _u(rng, (3600.0, 7200.0))
        if t > T_s - 1800.0:
            break
    return tuple(moves), _u(rng, (0.2, 0.6))


def _onset_h(rng: np.random.Generator) -> float:
    return _u(rng, EARLY_ONSET_H) if rng.uniform() < 0.5 else _u(rng, LATE_ONSET_H)


def case(seed: int) -> Case:
    """The random case of ``seed`` (module docstring); deterministic."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    kind = kind_of(seed)
    pos = seed % len(KIND_CYCLE)
    # The case's choices come from stream 0, the plant draws from stream 4: what the case
    # is (band, load, faults, profile) does not depend on how many plants were drawn.
    rng = np.random.default_rng(stream_seed(NAME, seed, 0))
    band = str(rng.choice(BANDS, p=[0.25, 0.45, 0.30]))
    P0 = _u(rng, BASE_LOAD_MW)
    if band == "shut":
        demand, margin = 0.0, _u(rng, SHUT_MARGIN_C)
    else:
        demand, margin = _u(rng, DEMAND_KG_S), 0.0
    prng = np.random.default_rng(stream_seed(NAME, seed, 4))
    attempt = 0
    while attempt < MAX_ATTEMPTS:
        attempt += 1
        plant, valve = _draw_plant(prng)
        gp = _gt_for(plant)
        loss = _solve_duct_loss(plant, gp, P0, demand, T_SP_C - margin)
        if loss is None or not DUCT_LOSS_C[0] <= loss <= DUCT_LOSS_C[1]:
            continue
        plant = plant.with_(gas_duct_loss_c=loss)
        if _probe_ok(plant, gp, P0):
            break
    else:  # pragma: no cover - never on the seeds tried
        raise RuntimeError(f"case {seed}: no runnable plant in {MAX_ATTEMPTS} draws")
    # Faults, stratified over each ten seeds (module docstring), and the length.
    leak_kg_s, leak_on, rise = 0.0, None, 0.0
    off_kg_s, off_on = 0.0, None
    if kind in LEAK_KG_S:
        leak_kg_s = _u(rng, LEAK_KG_S[kind])
        when = _u(rng, EARLY_ONSET_H) if pos in EARLY_POSITIONS else (
            _u(rng, LATE_ONSET_H) if pos in LATE_POSITIONS else _onset_h(rng))
        leak_on = when * 3600.0
        rise = _u(rng, (0.0, 60.0))
    if kind in ("meter-offset", "leak-offset"):
        off_kg_s = _u(rng, OFFSET_KG_S) * float(rng.choice([-1.0, 1.0]))
        if pos in EARLY_POSITIONS:
            off_on = 0.0 if rng.uniform() < 0.4 else _u(rng, EARLY_ONSET_H) * 3600.0
        elif pos in LATE_POSITIONS:
            off_on = _u(rng, LATE_ONSET_H) * 3600.0
        else:
            off_on = _onset_h(rng) * 3600.0
    if kind == "healthy":
        hours = _u(rng, HEALTHY_H)
    else:
        last = max(x for x in (leak_on, off_on) if x is not None) / 3600.0
        hours = max(3.0, last + _u(rng, (1.0, 2.0)))
    hours = round(hours * 3600.0) / 3600.0
    moves, agc = _moves(rng, band, P0, hours * 3600.0)
    period = float(rng.choice(PERIODS_S))
    mode = str(rng.choice(ARCHIVE_MODES))
    heartbeat = float(rng.choice(HEARTBEATS_S))
    start = local_start_ns(2025, int(rng.integers(1, 13)), int(rng.integers(1, 29)),
                           int(rng.integers(0, 24)))
    notes = {"base_load_mw": P0, "demand_kg_s": demand, "gas_duct_loss_c": loss,
             "leak_kg_s": leak_kg_s, "meter_offset_kg_s": off_kg_s, "attempts": attempt}
    if leak_on is not None:
        notes["leak_onset_s"] = leak_on
    if off_on is not None:
        notes["meter_offset_onset_s"] = off_on
    return Case(
        seed=seed, kind=kind, hours=hours, plant=plant, gt=gp, valve_family=valve.family,
        valve_capacity_kg_s=valve.capacity, valve_shape=valve.shape,
        valve_authority=valve.authority, valve_dead_zone=valve.dead_zone, band=band,
        base_load_mw=P0, demand_kg_s=demand, shut_margin_c=margin, agc_mw=agc, moves=moves,
        leak_kg_s=leak_kg_s, leak_onset_s=leak_on, leak_rise_s=rise, offset_kg_s=off_kg_s,
        offset_onset_s=off_on, period_s=period, archive_mode=mode, heartbeat_s=heartbeat,
        start_ns=start, attempts=attempt, notes=notes,
    )


def simulate(c: Case, progress: Progress | None = None) -> SimResult:
    """The case in closed loop with the plant's DCS (default cascade PI tuning)."""
    return run(c.spec(), plant_params=c.plant, gt_params=c.gt, progress=progress)


def band_of(c: Case, result: SimResult) -> tuple[float, float]:
    """The valve's band in normal operation: the 5th-95th percentile of the DCS demand
    [kg/s] over the 1 s ticks before the first fault at which the load is within 3 MW of
    the base load (all ticks before the first fault when there are none)."""
    u: NDArray[np.float64] = result.truth["u_cmd_kg_s"]
    onsets = [x for x in (c.leak_onset_s, c.offset_onset_s) if x is not None and x > 0]
    k = max(1, min(len(u), int(min(onsets)))) if onsets else len(u)
    near = np.abs(result.spec.P_gt[:k] - c.base_load_mw) <= 3.0
    sel = u[:k][near] if near.sum() >= 60 else u[:k]
    lo, hi = np.percentile(sel, [5.0, 95.0])
    return float(lo), float(hi)
