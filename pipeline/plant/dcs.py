"""The plant's present DCS spray controller: cascade PI, the baseline (no feedforward).

Master (outer) loop on the SH outlet temperature sets the DSH-outlet temperature setpoint;
slave (inner) loop on the DSH outlet temperature sets the spray demand::

    e1 = T_sh_out - T_sp                                   (hot -> positive)
    I1 <- I1 - Ki1 e1 dt,    Ki1 = Kp1 / Ti1
    sp2 = clip(I1 - Kp1 e1, sp2_min, sp2_max)              DSH-outlet setpoint, degC
    e2 = T_dsh_out - sp2
    I2 <- clip(I2 + Ki2 e2 dt, u_min, u_max),  Ki2 = Kp2 / Ti2   (conditional integration)
    u  = clip(Kp2 e2 + I2, u_min, u_max)                  spray demand, kg/s

Anti-windup, as DCS cascades do it:

* slave: the integrator stops when the output is at a limit and the error pushes further
  into it, and is kept inside ``[u_min, u_max]``;
* master: while the slave is saturated (valve shut, or fully open) and the SH outlet error
  asks for more of the same (colder than the setpoint with the valve shut, hotter with it
  fully open), the master tracks the slave's measurement (``sp2 = T_dsh_out``, I1
  back-calculated) and the slave integrator sits on its limit, so the demand stays exactly
  at the limit (no chatter from measurement noise) and the loop comes off it without a bump
  once the SH outlet crosses the setpoint; at the setpoint limits ``I1`` is back-calculated.

A bad (NaN) measurement holds the last demand, as a DCS does on bad quality.

Gains are conservative and fixed, as plants tune them; on the high-fidelity plant a +25 MW
GT ramp makes the SH outlet overshoot about 5.6 degC at 6 MW/min and 4.4 degC at 3 MW/min
(DESIGN section 1: the field saw about 6 degC).

Step API: ``state = initial_state(cfg, T_sh_out, T_dsh_out, u_kg_s, T_sp)``;
``state, out = step(cfg, state, inputs)``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class CascadePIConfig:
    """Cascade PI tuning and limits."""

    kp_master: float = 0.6  # DSH-outlet setpoint change per degC of SH-outlet error [-]
    ti_master_s: float = 240.0  # master integral time [s]
    kp_slave: float = 0.05  # spray demand per degC of DSH-outlet error [kg/s/degC]
    ti_slave_s: float = 15.0  # slave integral time [s]
    u_min_kg_s: float = 0.0  # spray demand low limit [kg/s]
    u_max_kg_s: float = 10.0  # spray demand high limit [kg/s]
    sp2_min_c: float = 330.0  # lowest DSH-outlet setpoint (saturation + margin) [degC]
    sp2_max_c: float = 560.0  # highest DSH-outlet setpoint [degC]
    T_sp_c: float = 517.0  # SH outlet setpoint used when the input carries none [degC]

    def with_(self, **changes: float) -> CascadePIConfig:
        """A copy with some fields changed."""
        return replace(self, **changes)


@dataclass(frozen=True)
class CascadePIState:
    """Controller memory between ticks."""

    i_master_c: float  # master integrator, in degC of DSH-outlet setpoint
    i_slave_kg_s: float  # slave integrator, in kg/s of spray demand
    u_kg_s: float  # last spray demand [kg/s]
    sp2_c: float  # last DSH-outlet setpoint [degC]
    saturated_low: bool  # last demand at u_min
    saturated_high: bool  # last demand at u_max


@dataclass(frozen=True)
class CascadePIInputs:
    """Measurements of one tick; NaN = bad quality."""

    T_sh_out: float  # SH outlet temperature [degC]
    T_dsh_out: float  # DSH outlet temperature [degC]
    T_sp: float | None = None  # SH outlet setpoint [degC]; None = cfg.T_sp_c
    dt_s: float = 1.0  # time since the previous tick [s]


@dataclass(frozen=True)
class CascadePIOutput:
    """Demand and its terms (``u = p + i``), with the master's terms."""

    u_kg_s: float  # spray demand [kg/s]
    p: float  # slave proportional term Kp2 e2 [kg/s]
    i: float  # slave integral term I2 [kg/s]
    ff: float  # feedforward term; always 0 (the baseline has none) [kg/s]
    saturated: bool  # demand at a limit
    T_dsh_sp: float  # DSH-outlet setpoint from the master [degC]
    master_p: float  # master proportional term -Kp1 e1 [degC]
    master_i: float  # master integrator I1 [degC]
    e_master: float  # T_sh_out - T_sp [degC]
    e_slave: float  # T_dsh_out - sp2 [degC]
    tracking: bool  # master tracking the slave's measurement (slave saturated)
    held: bool  # a bad measurement: last demand held


def initial_state(
    cfg: CascadePIConfig, T_sh_out: float, T_dsh_out: float, u_kg_s: float, T_sp: float | None
) -> CascadePIState:
    """Bumpless start: the loop as if it had been steady at demand ``u_kg_s``."""
    sp = cfg.T_sp_c if T_sp is None else T_sp
    u = min(max(u_kg_s, cfg.u_min_kg_s), cfg.u_max_kg_s)
    return CascadePIState(
        i_master_c=T_dsh_out + cfg.kp_master * (T_sh_out - sp),
        i_slave_kg_s=u,
        u_kg_s=u,
        sp2_c=T_dsh_out,
        saturated_low=u <= cfg.u_min_kg_s,
        saturated_high=u >= cfg.u_max_kg_s,
    )


def step(
    cfg: CascadePIConfig, s: CascadePIState, x: CascadePIInputs
) -> tuple[CascadePIState, CascadePIOutput]:
    """One controller execution (module docstring equations)."""
    sp = cfg.T_sp_c if x.T_sp is None or x.T_sp != x.T_sp else x.T_sp
    if x.T_sh_out != x.T_sh_out or x.T_dsh_out != x.T_dsh_out:
        return s, CascadePIOutput(
            u_kg_s=s.u_kg_s, p=0.0, i=s.i_slave_kg_s, ff=0.0,
            saturated=s.saturated_low or s.saturated_high, T_dsh_sp=s.sp2_c, master_p=0.0,
            master_i=s.i_master_c, e_master=float("nan"), e_slave=float("nan"),
            tracking=False, held=True,
        )
    dt = x.dt_s
    # Master: SH outlet -> DSH-outlet setpoint (reverse acting: hotter -> colder setpoint).
    e1 = x.T_sh_out - sp
    i1 = s.i_master_c - cfg.kp_master / cfg.ti_master_s * e1 * dt
    sp2 = i1 - cfg.kp_master * e1
    # Slave saturated and the master asking for more of the impossible: track.
    track_low = s.saturated_low and e1 < 0.0
    track_high = s.saturated_high and e1 > 0.0
    tracking = track_low or track_high
    if tracking:
        sp2 = x.T_dsh_out
    sp2 = min(max(sp2, cfg.sp2_min_c), cfg.sp2_max_c)
    if tracking or sp2 != i1 - cfg.kp_master * e1:
        i1 = sp2 + cfg.kp_master * e1  # back-calculate to the value actually used
    # Slave: DSH outlet -> spray demand (direct acting: hotter -> more spray).
    e2 = x.T_dsh_out - sp2
    p = cfg.kp_slave * e2
    i2 = s.i_slave_kg_s
    if track_low:
        i2 = cfg.u_min_kg_s  # held at the limit it sits on
    elif track_high:
        i2 = cfg.u_max_kg_s
    raw = p + i2
    if tracking:
        pass
    elif not ((raw >= cfg.u_max_kg_s and e2 > 0.0) or (raw <= cfg.u_min_kg_s and e2 < 0.0)):
        i2 = i2 + cfg.kp_slave / cfg.ti_slave_s * e2 * dt
        i2 = min(max(i2, cfg.u_min_kg_s), cfg.u_max_kg_s)
    u = min(max(p + i2, cfg.u_min_kg_s), cfg.u_max_kg_s)
    low = u <= cfg.u_min_kg_s
    high = u >= cfg.u_max_kg_s
    new = CascadePIState(i1, i2, u, sp2, low, high)
    return new, CascadePIOutput(
        u_kg_s=u, p=p, i=i2, ff=0.0, saturated=low or high, T_dsh_sp=sp2,
        master_p=-cfg.kp_master * e1, master_i=i1, e_master=e1, e_slave=e2,
        tracking=tracking, held=False,
    )
