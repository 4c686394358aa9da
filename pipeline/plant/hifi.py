"""High-fidelity final superheater + desuperheater plant, for simulation and the twin.

Signal path, one tick of ``dt_s`` with the inputs held (all lags integrated exactly)::

    u_cmd ─► actuator (lag tau_v, rate limit) ─► installed characteristic ValveCurve
          ─► valve flow q_v ─┐
                   leak f ───┴─► water w = q_v + f (both pass the spray flow meter)
    DSH (mixing volume M_dsh, IAPWS-IF97 enthalpies: the water is heated, evaporated
    and superheated):
        M_dsh dh2/dt = m h_s(T_dsh_in) + w h_w(T_spray) - (m + w) h2,   x2 = T(h2)
    transport DSH -> final SH inlet: plug flow through M_pipe kg of steam
        (delay = M_pipe / (m + w), about 12 s at nominal flow)
    final SH, N segments in counterflow, gas -> metal -> steam:
        gas side   Q_g,i = C_g (T_g,i - Tm_i)(1 - exp(-NTU_g,i)),  C_g = m_gas cp_g
        steam side T_o,i = Tm_i - (Tm_i - T_i,i) exp(-NTU_s,i),     Q_s,i = (m + w)(h_o - h_i)
        metal      C_m,i dTm_i/dt = Q_g,i - Q_s,i
        UA_g ~ m_gas^0.6, UA_s ~ (m + w)^0.8 (forced-convection scaling)
    x1 = T(h_out), the SH outlet; thermocouples: first-order lags; flow meter: lag.

Measured (returned by :meth:`HifiPlant.step`): ``T_sh_out``, ``T_dsh_out``, ``m_spray``
(= meter(q_v + f) + b + noise: the leak passes the meter; b the meter's own offset, a
calibration or zero error, 0 unless the disturbances say otherwise), ``u_cmd`` (the demand
received), and ``p_steam``. Noise is white Gaussian from a seeded ``numpy.random.Generator``.

The plant follows DESIGN section 4's external-plant protocol: built with no arguments,
``reset(first) -> measured``, ``step(u_kg_s, disturbances, dt_s) -> measured``, dicts by
canonical signal name. ``disturbances`` may carry ``T_gt``, ``m_steam``, ``T_dsh_in``,
``T_spray``, ``P_gt`` (canonical) and ``leak_kg_s`` (the true leak), ``meter_offset_kg_s``
(the true offset of the spray flow meter: what it reads above the water that passes it),
``m_gas_kg_s`` (exhaust flow); a missing or NaN entry holds its previous value.
:attr:`HifiPlant.truth` gives the true states.

Defaults (65 kg/s, 100 bar, 600 degC exhaust, 423 degC DSH inlet, 165 degC spray water) put
the SH outlet at 517 degC with about 2.5 kg/s of spray demand; the measured response to
+1 kg/s of demand is about -7 degC, a first-order-plus-dead-time fit giving a time constant
of about 93 s and 23 s of dead time; 0.5 kg/s of leak with the valve shut cools the outlet
by 3.4-3.8 degC.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.plant.steam import SteamTables, steam_tables
from pipeline.plant.valve import ValveCurve

# Installed characteristic of the spray valve: demand (kg/s of the DCS's linear scale, i.e.
# 10 % travel per kg/s) -> flow (kg/s). Equal-percentage trim on a line whose pressure drop
# falls with flow gives the usual S shape: a 2 % dead zone at the seat, low gain below 20 %,
# highest gain mid-travel, flattening near fully open; 10 kg/s at 100 %.
DEFAULT_VALVE = ValveCurve(
    demand=(0.0, 0.2, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0),
    flow=(0.0, 0.0, 0.55, 1.4, 2.4, 3.45, 4.55, 5.65, 6.7, 7.7, 8.9, 10.0),
)


@dataclass(frozen=True)
class HifiParams:
    """Every parameter of the high-fidelity plant; units in the names or comments."""

    # Steam properties
    p_steam_bar: float = 100.0  # HP steam pressure of the property tables [bar]
    p_spray_bar: float = 125.0  # spray-water pressure (feed-pump side) [bar]
    # Final superheater (gas -> metal -> steam), counterflow
    n_segments: int = 3  # lumps along the tubes [-]
    ua_gas_kw_k: float = 260.0  # total gas-to-metal conductance at gas_ref [kW/K]
    ua_steam_kw_k: float = 700.0  # total metal-to-steam conductance at steam_ref [kW/K]
    metal_kj_k: float = 30000.0  # total tube metal heat capacity (~55 t of steel) [kJ/K]
    cp_gas_kj_kg_k: float = 1.12  # exhaust gas heat capacity [kJ/(kg K)]
    gas_ref_kg_s: float = 480.0  # exhaust flow at which ua_gas_kw_k holds [kg/s]
    steam_ref_kg_s: float = 67.5  # steam flow at which ua_steam_kw_k holds [kg/s]
    gas_exponent: float = 0.6  # UA_g ~ m_gas ** gas_exponent [-]
    steam_exponent: float = 0.8  # UA_s ~ m_steam ** steam_exponent [-]
    gas_duct_loss_c: float = 0.0  # exhaust cooling ahead of the final SH [degC]
    # Exhaust flow when the disturbances carry none: m_gas = ref + k (P_gt - P0)
    gas_flow_per_mw: float = 1.2  # [kg/s per MW]
    P0_mw: float = 150.0  # load at which the exhaust flow is gas_ref_kg_s [MW]
    # Desuperheater and piping
    dsh_steam_kg: float = 150.0  # steam in the DSH mixing volume [kg] (tau ~2 s)
    pipe_steam_kg: float = 800.0  # steam between DSH outlet and final SH inlet [kg]
    # Spray valve
    valve: ValveCurve = DEFAULT_VALVE  # installed characteristic, demand kg/s -> flow kg/s
    valve_tau_s: float = 3.0  # actuator (positioner) lag [s]
    valve_rate_kg_s2: float = 0.5  # actuator stroking speed [demand kg/s per s] (20 s stroke)
    u_max_kg_s: float = 10.0  # demand range [0, u_max] [kg/s]
    # Sensors
    tc_sh_tau_s: float = 10.0  # SH outlet thermocouple (in thermowell) lag [s]
    tc_dsh_tau_s: float = 6.0  # DSH outlet thermocouple lag [s]
    meter_tau_s: float = 1.0  # spray flow meter (DP transmitter damping) lag [s]
    noise_T_sh_c: float = 0.15  # SH outlet measurement noise, 1 sigma [degC]
    noise_T_dsh_c: float = 0.3  # DSH outlet measurement noise, 1 sigma [degC]
    noise_spray_kg_s: float = 0.03  # spray flow measurement noise, 1 sigma [kg/s]
    noise_p_bar: float = 0.1  # steam pressure measurement noise, 1 sigma [bar]
    noise_scale: float = 1.0  # multiplies every noise sigma; 0 = noise-free [-]
    seed: int = 0  # measurement-noise seed (numpy Generator) [-]
    # Boundary conditions used when reset() is given none
    T_gt0_c: float = 600.0  # GT exhaust temperature [degC]
    m_steam0_kg_s: float = 65.0  # steam flow into the DSH [kg/s]
    T_dsh_in0_c: float = 423.0  # DSH inlet temperature [degC]
    T_spray0_c: float = 165.0  # spray-water temperature [degC]

    def with_(self, **changes: object) -> HifiParams:
        """A copy with some fields changed."""
        return replace(self, **changes)  # type: ignore[arg-type]


@dataclass(frozen=True)
class PlantTruth:
    """True (noise- and lag-free) state of the plant after the last step."""

    T_sh_out: float  # SH outlet steam temperature x1 [degC]
    T_dsh_out: float  # DSH outlet steam temperature x2 [degC]
    T_sh_in: float  # final SH inlet (after the transport delay) [degC]
    T_metal: tuple[float, ...]  # final SH metal temperature per segment, steam inlet first [degC]
    valve_pos_kg_s: float  # actuator position in demand units [kg/s]
    valve_flow_kg_s: float  # flow through the valve from its opening, leak excluded [kg/s]
    leak_kg_s: float  # true leak [kg/s]
    spray_kg_s: float  # total water into the DSH, valve flow + leak [kg/s]
    u_cmd_kg_s: float  # last demand received [kg/s]
    T_gt: float  # GT exhaust temperature [degC]
    m_gas_kg_s: float  # exhaust gas flow [kg/s]
    m_steam: float  # steam flow into the DSH [kg/s]
    T_dsh_in: float  # DSH inlet temperature [degC]
    T_spray: float  # spray-water temperature [degC]
    q_gas_kw: float  # heat from gas to metal, final SH [kW]
    q_steam_kw: float  # heat from metal to steam, final SH [kW]
    meter_offset_kg_s: float = 0.0  # spray flow meter offset: reading minus true flow [kg/s]


@dataclass
class _Noise:
    """Block-drawn standard normals, consumed one by one (cheap per tick)."""

    rng: np.random.Generator
    buf: list[float] = field(default_factory=list)
    i: int = 0

    def next(self) -> float:
        if self.i >= len(self.buf):
            self.buf = self.rng.standard_normal(4096).tolist()
            self.i = 0
        v = self.buf[self.i]
        self.i += 1
        return v


_DIST_KEYS = ("T_gt", "m_steam", "T_dsh_in", "T_spray", "P_gt", "m_gas_kg_s", "leak_kg_s")


class HifiPlant:
    """The high-fidelity plant (module docstring). ``HifiPlant()`` uses the defaults.

    reset(first) -> measured; step(u_kg_s, disturbances, dt_s) -> measured; truth.

    Plain attributes, read-only for callers (what :attr:`truth` packs, without building
    it; the scenario runner reads them every tick): ``x1``, ``x2`` true SH and DSH outlet
    temperatures [degC]; ``leak``, ``q_valve``, ``w`` leak, valve flow and total water
    [kg/s]; ``valve_pos``, ``u_cmd`` actuator position and last demand [kg/s];
    ``meter_offset`` the spray flow meter's offset [kg/s].
    """

    def __init__(self, params: HifiParams | None = None, seed: int | None = None,
                 tables: SteamTables | None = None) -> None:
        p = params or HifiParams()
        if seed is not None:
            p = p.with_(seed=seed)
        if p.n_segments < 1:
            raise ValueError("n_segments must be >= 1")
        self.params = p
        if tables is None or (tables.p_bar, tables.p_water_bar) != (p.p_steam_bar,
                                                                   p.p_spray_bar):
            tables = steam_tables(p.p_steam_bar, p.p_spray_bar)  # ``tables``: built elsewhere
        self.tables: SteamTables = tables
        self._vd = [float(v) for v in p.valve.demand]
        self._vq = [float(v) for v in p.valve.flow]
        self._h_sat = self.tables.h_steam(self.tables.T_sat_c)
        self.reset({})

    # ------------------------------------------------------------------ helpers
    def valve_flow(self, pos: float) -> float:
        """Installed characteristic at actuator position ``pos`` (kg/s of demand) -> kg/s."""
        d, q = self._vd, self._vq
        if pos <= d[0]:
            return q[0]
        n = len(d)
        for i in range(1, n):
            if pos <= d[i]:
                return q[i - 1] + (q[i] - q[i - 1]) * (pos - d[i - 1]) / (d[i] - d[i - 1])
        s = (q[-1] - q[-2]) / (d[-1] - d[-2])
        return q[-1] + s * (pos - d[-1])

    def _T(self, h: float) -> float:
        """Steam temperature at the plant pressure; saturation when wet."""
        if h <= self._h_sat:
            return self.tables.T_sat_c
        return self.tables.T_steam(h)

    def _gas_flow(self, dist: Mapping[str, float]) -> float | None:
        v = dist.get("m_gas_kg_s")
        if v is not None and v == v:
            return float(v)
        P = dist.get("P_gt")
        if P is not None and P == P:
            return self.params.gas_ref_kg_s + self.params.gas_flow_per_mw * (
                float(P) - self.params.P0_mw
            )
        return None

    def _take(self, dist: Mapping[str, float]) -> None:
        """Update held boundary conditions from a disturbance dict (missing/NaN: hold)."""
        v = dist.get("T_gt")
        if v is not None and v == v:
            self.T_gt = float(v)
        v = dist.get("m_steam")
        if v is not None and v == v and v > 1.0:
            self.m_steam = float(v)
        v = dist.get("T_dsh_in")
        if v is not None and v == v:
            self.T_dsh_in = float(v)
        v = dist.get("T_spray")
        if v is not None and v == v:
            self.T_spray = float(v)
        v = dist.get("p_steam")
        if v is not None and v == v:
            self.p_steam = float(v)
        v = dist.get("leak_kg_s")
        if v is not None and v == v:
            self.leak = max(float(v), 0.0)
        v = dist.get("meter_offset_kg_s")
        if v is not None and v == v:
            self.meter_offset = float(v)
        g = self._gas_flow(dist)
        if g is not None and g > 1.0:
            self.m_gas = g

    # ------------------------------------------------------------------ protocol
    def reset(self, first: Mapping[str, float]) -> dict[str, float]:
        """Start at the steady state of the first tick's values (DESIGN section 4).

        ``first`` may carry the disturbances (see module docstring), ``u_cmd`` (the spray
        demand held before the start, kg/s), ``leak_kg_s`` and ``meter_offset_kg_s``;
        anything missing takes the nominal value (no leak, no offset). Noise restarts from
        the seed, so a reset run repeats exactly.
        """
        p = self.params
        self.T_gt = p.T_gt0_c
        self.m_steam = p.m_steam0_kg_s
        self.T_dsh_in = p.T_dsh_in0_c
        self.T_spray = p.T_spray0_c
        self.p_steam = p.p_steam_bar
        self.m_gas = p.gas_ref_kg_s
        self.leak = 0.0
        self.meter_offset = 0.0  # spray flow meter offset [kg/s] (a sensor fault)
        self._take(first)
        u0 = first.get("u_cmd", 0.0)
        u0 = 0.0 if u0 is None or u0 != u0 else min(max(float(u0), 0.0), p.u_max_kg_s)
        self.u_cmd = u0
        self.valve_pos = u0
        self.q_valve = self.valve_flow(u0)
        w = self.q_valve + self.leak
        self.w = w
        m_out = self.m_steam + w
        t = self.tables
        self.h2 = (self.m_steam * t.h_steam(self.T_dsh_in) + w * t.h_water(self.T_spray)) / m_out
        # Delay line: cumulative mass through the pipe and the enthalpy leaving the DSH.
        self._cap = 512
        self._cum = [0.0] * self._cap
        self._hq = [self.h2] * self._cap
        for k in range(self._cap):
            self._cum[k] = (k - self._cap + 1) * m_out  # 1 s of flow apart, ending at 0
        self._head = self._cap - 1
        self._mass = 0.0
        self.h_sh_in = self.h2
        n = p.n_segments
        self.Tm = [self._T(self.h2) + 40.0] * n
        self.q_g = 0.0
        self.q_s = 0.0
        self.h_out = self.h2
        for _ in range(400):  # steady state of the SH: repeated exact steps of huge dt
            old = list(self.Tm)
            self._sh(self.h_sh_in, m_out, None)
            if max(abs(a - b) for a, b in zip(old, self.Tm, strict=True)) < 1e-9:
                break
        self.x1 = self._T(self.h_out)
        self.x2 = self._T(self.h2)
        self.tc_sh = self.x1
        self.tc_dsh = self.x2
        self.meter = w
        self._noise = _Noise(np.random.default_rng(p.seed))
        return self._measure()

    def step(
        self, u_kg_s: float, disturbances: Mapping[str, float], dt_s: float
    ) -> dict[str, float]:
        """Advance ``dt_s`` seconds with demand ``u_kg_s`` and the disturbances held;
        returns the measured signals at the end of the step. A step longer than
        ``MAX_STEP_S`` (a coarse export's tick in the twin) is integrated in equal substeps
        no longer than that, the demand and disturbances held over it (zero-order hold), so
        the plant's dynamics do not depend on the controller's sampling period."""
        self._take(disturbances)
        u = float(u_kg_s)
        if u != u:
            u = self.u_cmd  # NaN demand: hold
        self.u_cmd = u
        n = max(1, math.ceil(dt_s / self.MAX_STEP_S - 1e-9))
        for _ in range(n):
            self._advance(u, dt_s / n)
        return self._measure()

    MAX_STEP_S = 1.0  # longest internal integration step [s] (the scenarios' own tick)

    def _advance(self, u: float, dt_s: float) -> None:
        """One integration step of ``dt_s`` with demand ``u`` and the disturbances held."""
        p = self.params
        t = self.tables
        exp = math.exp
        # Actuator: first-order lag toward the clamped demand, rate limited.
        target = min(max(u, 0.0), p.u_max_kg_s)
        move = (target - self.valve_pos) * (1.0 - exp(-dt_s / p.valve_tau_s))
        lim = p.valve_rate_kg_s2 * dt_s
        move = min(max(move, -lim), lim)
        self.valve_pos += move
        self.q_valve = self.valve_flow(self.valve_pos)
        w = self.q_valve + self.leak  # the leak passes the valve seat, uncommanded
        self.w = w
        m = self.m_steam
        m_out = m + w
        # DSH mixing volume: enthalpy balance (water heated, evaporated, superheated).
        h2_eq = (m * t.h_steam(self.T_dsh_in) + w * t.h_water(self.T_spray)) / m_out
        self.h2 = h2_eq + (self.h2 - h2_eq) * exp(-dt_s * m_out / p.dsh_steam_kg)
        # Transport delay: plug flow through pipe_steam_kg of steam.
        self._mass += m_out * dt_s
        cap = self._cap
        self._head = (self._head + 1) % cap
        self._cum[self._head] = self._mass
        self._hq[self._head] = self.h2
        self.h_sh_in = self._delayed(self._mass - p.pipe_steam_kg)
        # Final SH.
        self._sh(self.h_sh_in, m_out, dt_s)
        self.x1 = self._T(self.h_out)
        self.x2 = self._T(self.h2)
        # Sensors.
        self.tc_sh += (self.x1 - self.tc_sh) * (1.0 - exp(-dt_s / p.tc_sh_tau_s))
        self.tc_dsh += (self.x2 - self.tc_dsh) * (1.0 - exp(-dt_s / p.tc_dsh_tau_s))
        self.meter += (w - self.meter) * (1.0 - exp(-dt_s / p.meter_tau_s))

    # ------------------------------------------------------------------ internals
    def _delayed(self, target_mass: float) -> float:
        """Enthalpy that left the DSH when the cumulative mass was ``target_mass``."""
        cum, hq, cap = self._cum, self._hq, self._cap
        j = self._head
        for _ in range(cap - 1):
            i = j - 1 if j > 0 else cap - 1
            if cum[i] <= target_mass:
                c0, c1 = cum[i], cum[j]
                if c1 <= c0:
                    return hq[j]
                a = (target_mass - c0) / (c1 - c0)
                if a > 1.0:
                    a = 1.0
                return hq[i] + a * (hq[j] - hq[i])
            j = i
        return hq[(self._head + 1) % cap]  # older than the buffer: oldest value

    def _sh(self, h_in: float, m_out: float, dt_s: float | None) -> None:
        """One step of the final SH segments; ``dt_s`` None = jump to the equilibrium."""
        p = self.params
        t = self.tables
        exp = math.exp
        n = p.n_segments
        C_g = self.m_gas * p.cp_gas_kj_kg_k
        ua_g = p.ua_gas_kw_k * (self.m_gas / p.gas_ref_kg_s) ** p.gas_exponent / n
        ua_s = p.ua_steam_kw_k * (m_out / p.steam_ref_kg_s) ** p.steam_exponent / n
        eff_g = 1.0 - exp(-ua_g / C_g)
        Tm = self.Tm
        # Gas sweep, counterflow: the hottest gas meets the steam-outlet segment first.
        T_gas = self.T_gt - p.gas_duct_loss_c
        q_g = [0.0] * n
        for i in range(n - 1, -1, -1):
            q = C_g * (T_gas - Tm[i]) * eff_g
            q_g[i] = q
            T_gas -= q / C_g
        # Steam sweep, inlet to outlet.
        h = h_in
        C_m = p.metal_kj_k / n
        a_g = C_g * eff_g
        q_g_sum = 0.0
        q_s_sum = 0.0
        for i in range(n):
            T_in = self._T(h)
            cp = t.cp_steam(T_in) if h > self._h_sat else 10.0
            C_s = m_out * cp
            eff_s = 1.0 - exp(-ua_s / C_s)
            T_o = Tm[i] - (Tm[i] - T_in) * (1.0 - eff_s)
            if T_o > t.T_sat_c + 0.5:
                h_o = t.h_steam(T_o)
            else:  # still wet: the heat goes into evaporation at constant temperature
                h_o = h + C_s * eff_s * (Tm[i] - T_in) / m_out
            q_s = m_out * (h_o - h)
            # Metal: C dTm/dt = Q_g - Q_s, integrated with the linearised conductance.
            k = a_g + C_s * eff_s
            frac = 1.0 if dt_s is None else 1.0 - exp(-dt_s * k / C_m)
            Tm[i] += (q_g[i] - q_s) / k * frac
            q_g_sum += q_g[i]
            q_s_sum += q_s
            h = h_o
        self.h_out = h
        self.q_g = q_g_sum
        self.q_s = q_s_sum
        self.T_gas_out = T_gas

    def _measure(self) -> dict[str, float]:
        p = self.params
        s = p.noise_scale
        nz = self._noise
        if s:
            return {
                "T_sh_out": self.tc_sh + s * p.noise_T_sh_c * nz.next(),
                "T_dsh_out": self.tc_dsh + s * p.noise_T_dsh_c * nz.next(),
                "m_spray": self.meter + self.meter_offset + s * p.noise_spray_kg_s * nz.next(),
                "u_cmd": self.u_cmd,
                "p_steam": self.p_steam + s * p.noise_p_bar * nz.next(),
            }
        return {
            "T_sh_out": self.tc_sh,
            "T_dsh_out": self.tc_dsh,
            "m_spray": self.meter + self.meter_offset,
            "u_cmd": self.u_cmd,
            "p_steam": self.p_steam,
        }

    @property
    def truth(self) -> PlantTruth:
        """True states after the last step (or reset)."""
        return PlantTruth(
            T_sh_out=self.x1,
            T_dsh_out=self.x2,
            T_sh_in=self._T(self.h_sh_in),
            T_metal=tuple(self.Tm),
            valve_pos_kg_s=self.valve_pos,
            valve_flow_kg_s=self.q_valve,
            leak_kg_s=self.leak,
            spray_kg_s=self.w,
            u_cmd_kg_s=self.u_cmd,
            T_gt=self.T_gt,
            m_gas_kg_s=self.m_gas,
            m_steam=self.m_steam,
            T_dsh_in=self.T_dsh_in,
            T_spray=self.T_spray,
            q_gas_kw=self.q_g,
            q_steam_kw=self.q_s,
            meter_offset_kg_s=self.meter_offset,
        )
