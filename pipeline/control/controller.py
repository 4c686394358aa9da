"""Spray controllers around the PI + FF law: ``baseline``, ``ff``, ``proposed``.

One pure step per plant tick, ``step(cfg, state, inputs) -> (state, CommandOut)``:

* ``ff``: the law of :mod:`pipeline.control.law` with the fixed gains of the config.
* ``proposed``: the same law with the PINN's gains of this tick (``inputs.gains``), plus
  leak compensation: the leak estimate ``f_hat`` (kg/s, from the estimator) is subtracted from
  the demand, since the leak already sprays that much (the paper does not do this).
* ``baseline``: the plant's present fixed-gain PI, no feedforward, no leak compensation
  (:mod:`pipeline.control.baseline`).

Modes (DESIGN section 3): ``active`` and ``twin`` drive the valve, so the integral is
back-calculated toward our own output. ``shadow`` only advises beside the DCS: the integral is
back-calculated toward the DCS's actual output ``u_dcs`` with time constant ``track_tau_s``,
so the advice stays near what the plant is really doing, and a switch to ``active`` starts
exactly from ``u_dcs`` (bumpless).

For ``ff`` and ``proposed`` the law sees T_sh_out through a first-order filter of
``pv_tau_s`` and T_gt through one of ``ff_tau_s`` (measurement noise would otherwise move the
valve every tick); the published ``e_c`` is the unfiltered error. The PI acts through
a gap (``gap_c``, ``gap_gain``; :mod:`pipeline.control.law`): inside it, where the
measurement noise lives, its gains are reduced, so noise does not stroke the valve tick
after tick. With the valve shut and the outlet below setpoint the integral holds at most
zero demand at the setpoint (``shut_hold``).
``proposed`` low-passes the leak estimate (``leak_tau_s``) before subtracting it: a leak
is a slow fault, while the estimate jumps for a tick or two whenever the valve moves.

Oscillation guard (``osc_guard``, ff and proposed; Hagglund's load-disturbance detection
turned to sustained cycles): the filtered error's half-cycles are cut at its crossings of
``+-osc_band_c``; a half-cycle whose integrated absolute error reaches ``osc_iae_c_s`` is
large, and ``osc_half_cycles`` large ones in a row are a sustained oscillation, not a load
change (a ramp or a leak gives one or two). Each detection multiplies Kp and Ki by
``osc_factor`` (not below ``osc_min``), and the multiplier recovers toward 1 with
``osc_recover_s``. Gains adapted on one operating point (the PINN's) can exceed what the
loop takes at another one (a leak moving the valve to a steeper part of its installed
characteristic): the guard turns the resulting limit cycle back into a damped loop.

Watchdog: a tick whose inputs are missing, non-finite or implausible, or that arrives out of
order or after a gap longer than ``max_gap_s``, freezes the output at its last value (the
integral is not updated) and says why; the step returns a ``control.frozen`` event on entry and
``control.resumed`` on exit, for the service to publish. Resuming, starting and switching
re-initialise the integral so the demand continues from the held output (bumpless).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from pipeline.control.baseline import (
    BaselineConfig,
    BaselineState,
    baseline_config,
    baseline_start,
    baseline_step,
)
from pipeline.control.law import (
    Characterizer,
    LawLimits,
    LawOut,
    LawState,
    PiffGains,
    bumpless_integral,
    clip,
    demand,
    law_step,
)
from pipeline.messages import ControlCommand
from pipeline.signals import is_usable

ControllerKind = Literal["proposed", "baseline", "ff"]
Mode = Literal["shadow", "active", "twin"]
CONTROLLER_KINDS: tuple[str, ...] = ("proposed", "baseline", "ff")
MODES: tuple[str, ...] = ("shadow", "active", "twin")


@dataclass(frozen=True)
class ControllerConfig:
    """Configuration of one controller. Units in the comments; ``None``/inf sentinels named."""

    controller: ControllerKind = "proposed"  # proposed | ff | baseline
    kp: float = 0.45  # fixed proportional gain of ``ff`` [(kg/s)/degC]
    ki: float = 0.006  # fixed integral gain of ``ff`` [(kg/s)/(degC s)]
    kff: float = 0.12  # fixed feedforward gain of ``ff`` on T_gt - t_gt0_c [(kg/s)/degC]
    t_gt0_c: float = 600.0  # GT exhaust reference temperature of the feedforward [degC]
    setpoint_c: float | None = None  # fixed SH outlet setpoint [degC]; None = the sample's T_sp
    u_max_kg_s: float = 10.0  # spray valve limit [kg/s]
    rate_kg_s2: float = 0.5  # output rate limit [kg/s per s]; math.inf = none
    tt_s: float = 10.0  # anti-windup back-calculation time constant [s]
    cutoff_c: float = 3.0  # u = 0 when e <= -cutoff_c [degC]; 0 = the paper's rule; inf = never
    pv_tau_s: float = 3.0  # first-order filter on T_sh_out before the law (ff, proposed) [s];
    #                        0 = none
    ff_tau_s: float = 15.0  # first-order filter on T_gt before the feedforward [s]; 0 = none
    gap_c: float = 0.5  # half-width of the proportional gap (ff, proposed) [degC]; 0 = none
    gap_gain: float = 0.25  # fraction of Kp inside the gap [-], in [0, 1]; 1 = no gap
    shut_hold: bool = True  # ff, proposed: valve shut and outlet below setpoint: the
    #                         integral holds at most zero demand at the setpoint (law)
    shut_ff_tau_s: float = 600.0  # the shut hold's feedforward reference: T_gt through a
    #                         filter this slow [s], so a load ramp's rise of the
    #                         feedforward still opens the valve ahead of the heat (10 min:
    #                         longer than the 3-10 min ramps, far shorter than the hours a
    #                         shut band lasts)
    leak_tau_s: float = 60.0  # proposed: first-order filter on the leak estimate [s]; 0 = none
    leak_comp: bool = True  # proposed: subtract the leak estimate from the demand
    osc_guard: bool = True  # ff, proposed: detune Kp, Ki on a sustained oscillation
    osc_band_c: float = 0.5  # half-cycles are cut at crossings of +-this [degC] (the gap)
    osc_iae_c_s: float = 30.0  # a half-cycle this large in IAE counts [degC s]: 1 degC
    #                           over half of the SH loop's ~90 s ultimate period, 2/pi 1 45
    osc_half_cycles: int = 4  # large half-cycles in a row that make an oscillation [-]
    osc_factor: float = 0.7  # gain multiplier per detection [-]
    osc_min: float = 0.3  # lowest multiplier [-]
    osc_recover_s: float = 1800.0  # recovery of the multiplier toward 1 [s]
    leak_max_kg_s: float = 5.0  # leak estimates above this are implausible (watchdog) [kg/s]
    track_tau_s: float = 30.0  # shadow: integral tracks the DCS's output with this tau [s];
    #                            0 = exact tracking; math.inf = free-running advice
    max_gap_s: float | None = None  # a tick later than this after the previous one freezes
    #                                 [s]; None = max_gap_ticks periods
    period_s: float = 1.0  # the run's tick, used as dt on the first tick [s]
    max_gap_ticks: float = 5.0  # the watchdog's default limit, in periods [-]
    gains_period_s: float = 1.0  # the tick the feedback gains (fixed or the PINN's) are for [s]
    loop_delay_s: float = 20.0  # the loop's dead time plus its closed-loop time constant,
    #                             as the gains were designed for [s]. At a longer tick T a
    #                             sampled loop acts up to a tick later: Kp and Ki are scaled
    #                             by (loop_delay_s + gains_period_s) / (loop_delay_s + T)
    #                             (SIMC's Kc ~ 1 / (tau_c + theta), theta grown by T); 1 at
    #                             gains_period_s. math.inf = never scaled. 20 s: about 10 s
    #                             of dead time and tau_c = theta; chosen on tuning seeds 0-1
    #                             of leak-persistent at 5-60 s (benchmarks/periods.py)
    t_min_c: float = 200.0  # plausible temperature range of T_sh_out and the setpoint [degC]
    t_max_c: float = 800.0  # (outside it the input counts as bad) [degC]
    t_gt_max_c: float = 1100.0  # plausible T_gt above t_min_c [degC]: a GT exhaust is below
    #                             700, a boiler furnace (a heat-input proxy) up to ~1000
    kp_max: float = 5.0  # proposed: received gains must lie in [0, *_max], else bad input
    ki_max: float = 0.5  # [(kg/s)/(degC s)]
    kff_max: float = 2.0  # [(kg/s)/degC]
    valve_demand: tuple[float, ...] | None = None  # ff, proposed: the plant's installed
    #                         valve curve (demand breakpoints [kg/s]) for the output
    #                         characterizer (law.Characterizer); None = none (c(u) = u).
    #                         The controller service sets it from the run's model
    valve_flow: tuple[float, ...] | None = None  # the curve's flow at them [kg/s]
    valve_slope_ref: float = 1.5  # the valve slope the characterizer lets through [-]:
    #                              the gains were made for a slope of about 1 (the PINN's
    #                              training valve gives 9.5 kg/s at 10 kg/s of demand, the
    #                              fixed gains a linear valve); steeper parts are brought
    #                              back to this. 1.5 on tuning seeds: 1.0 fixed seed 95 but
    #                              raised the 6 MW/min overshoot median of seeds 0-19
    #                              1.22 -> 1.57 degC (valves 1-1.5x steep lost the ramp
    #                              response they had); 2.0 left seed 95 cycling (RMSE* 3.7)
    valve_max_gain: float = 10.0  # the characterizer's largest dc/du [-]
    baseline: BaselineConfig = field(default_factory=BaselineConfig)  # the DCS cascade PI
    #                                                     (pipeline.plant.dcs), for baseline

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLER_KINDS:
            raise ValueError(f"unknown controller {self.controller!r}")
        if not self.gap_limit_s > 0 or not self.period_s > 0:
            raise ValueError("max_gap_s and period_s must be > 0")
        if not self.track_tau_s >= 0 or not self.pv_tau_s >= 0 or not self.ff_tau_s >= 0 \
                or not self.leak_tau_s >= 0 or not self.shut_ff_tau_s >= 0:
            raise ValueError("track_tau_s, pv_tau_s, ff_tau_s, leak_tau_s and shut_ff_tau_s "
                             "must be >= 0")
        self.limits  # noqa: B018 - validates the law's limits
        for name in ("valve_demand", "valve_flow"):
            x = getattr(self, name)
            if x is not None and not isinstance(x, tuple):
                object.__setattr__(self, name, tuple(float(v) for v in x))
        if (self.valve_demand is None) != (self.valve_flow is None):
            raise ValueError("valve_demand and valve_flow go together")
        self.characterizer  # noqa: B018 - validates the valve curve

    @functools.cached_property
    def characterizer(self) -> Characterizer | None:
        """The law's output characterizer from ``valve_demand``/``valve_flow``; None when
        there is no curve or no part of it is steeper than ``valve_slope_ref``."""
        if self.valve_demand is None or self.valve_flow is None \
                or self.controller == "baseline":
            return None
        ch = Characterizer.of_curve(self.valve_demand, self.valve_flow, self.u_max_kg_s,
                                    self.valve_slope_ref, self.valve_max_gain)
        return None if ch.is_identity else ch

    @property
    def sampling_scale(self) -> float:
        """Factor on Kp and Ki for the run's tick (``loop_delay_s``); 1 at or below
        ``gains_period_s``."""
        if self.period_s <= self.gains_period_s or math.isinf(self.loop_delay_s):
            return 1.0
        return (self.loop_delay_s + self.gains_period_s) / (self.loop_delay_s + self.period_s)

    @property
    def gap_limit_s(self) -> float:
        """The watchdog's limit: ``max_gap_s``, or ``max_gap_ticks`` periods of the run."""
        return self.max_gap_s if self.max_gap_s is not None else \
            self.max_gap_ticks * self.period_s

    @property
    def limits(self) -> LawLimits:
        return LawLimits(
            u_max_kg_s=self.u_max_kg_s,
            rate_kg_s2=self.rate_kg_s2,
            tt_s=self.tt_s,
            cutoff_c=self.cutoff_c,
            gap_c=self.gap_c,
            gap_gain=self.gap_gain,
            shut_hold=self.shut_hold,
        )

    @property
    def fixed_gains(self) -> PiffGains:
        return PiffGains(kp=self.kp, ki=self.ki, kff=self.kff)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ControllerConfig:
        """Build from a TOML table; unknown keys are an error (ValueError). A ``baseline``
        sub-table configures the DCS cascade PI (:class:`pipeline.plant.dcs.CascadePIConfig`)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown controller option(s): {', '.join(unknown)}")
        kw: dict[str, Any] = dict(data)
        if "baseline" in kw:
            kw["baseline"] = baseline_config(kw["baseline"])
        return cls(**kw)


@dataclass(frozen=True)
class ControllerInputs:
    """One tick's inputs. A value is ``None`` when missing or when its quality is not usable
    (:func:`pipeline.signals.is_usable`); :func:`inputs_from_sample` does that mapping."""

    t_ns: int  # tick time, UTC ns
    T_sh_out_c: float | None  # SH outlet temperature, the controlled variable [degC]
    T_sp_c: float | None = None  # setpoint [degC] (ignored when the config fixes one)
    T_gt_c: float | None = None  # GT exhaust temperature [degC] (ff, proposed)
    T_dsh_out_c: float | None = None  # DSH outlet temperature [degC] (baseline cascade)
    u_dcs_kg_s: float | None = None  # the DCS's spray demand on this tick [kg/s] (shadow)
    leak_kg_s: float | None = None  # leak estimate f_hat [kg/s] (proposed)
    gains: PiffGains | None = None  # the PINN's gains of this tick (proposed)
    mode: Mode = "shadow"


def inputs_from_sample(
    t_ns: int,
    values: Mapping[str, float | None],
    quality: Mapping[str, str],
    mode: Mode = "shadow",
    leak_kg_s: float | None = None,
    gains: PiffGains | None = None,
) -> ControllerInputs:
    """ControllerInputs from a PlantSample's ``values``/``quality`` (canonical signals)."""

    def get(name: str) -> float | None:
        v = values.get(name)
        return None if v is None or not is_usable(quality.get(name, "good")) else float(v)

    return ControllerInputs(
        t_ns=t_ns,
        T_sh_out_c=get("T_sh_out"),
        T_sp_c=get("T_sp"),
        T_gt_c=get("T_gt"),
        T_dsh_out_c=get("T_dsh_out"),
        u_dcs_kg_s=get("u_cmd"),
        leak_kg_s=leak_kg_s,
        gains=gains,
        mode=mode,
    )


@dataclass(frozen=True)
class ControlEvent:
    """Something the service should publish as an Event (kinds ``control.*``)."""

    kind: str  # control.frozen | control.resumed | control.mode
    severity: Literal["info", "warning"]
    text: str  # one human-readable line
    data: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CommandOut:
    """The command of one tick: the ControlCommand fields (less ``seq``) plus diagnostics."""

    t_ns: int
    u_kg_s: float  # spray demand [kg/s], in [0, u_max]
    p: float  # proportional term [kg/s]
    i: float  # integral term [kg/s]
    ff: float  # feedforward term [kg/s]
    saturated: bool  # the valve range clipped the demand
    mode: Mode
    controller: ControllerKind
    e_c: float | None  # T_sh_out - setpoint [degC]
    dcs_u_kg_s: float | None  # the DCS's demand on this tick [kg/s]
    leak_comp_kg_s: float  # leak subtracted from the demand [kg/s]
    frozen: bool  # watchdog: output held
    reason: str | None = None  # why frozen
    gated: bool = False  # the paper's cut-off (e <= -cutoff) forced the demand to 0
    rate_limited: bool = False  # the rate limit changed the output
    gains: PiffGains | None = None  # gains of the law on this tick (None for the cascade)
    events: tuple[ControlEvent, ...] = ()
    level_kg_s: float | None = None  # c(u) of the output characterizer; None: none (the
    #                                  terms are in demand units)

    def message(self, seq: int) -> ControlCommand:
        """The bus message (``hrsg/<unit>/command``)."""
        return ControlCommand(
            t_ns=self.t_ns,
            u_kg_s=self.u_kg_s,
            p=self.p,
            i=self.i,
            ff=self.ff,
            saturated=self.saturated,
            mode=self.mode,
            controller=self.controller,
            seq=seq,
            e_c=self.e_c,
            dcs_u_kg_s=self.dcs_u_kg_s,
            leak_comp_kg_s=self.leak_comp_kg_s,
            frozen=self.frozen,
            reason=self.reason,
            gated=self.gated,
            rate_limited=self.rate_limited,
            kp=self.gains.kp if self.gains else None,
            ki=self.gains.ki if self.gains else None,
            kff=self.gains.kff if self.gains else None,
            level_kg_s=self.level_kg_s,
        )


@dataclass(frozen=True)
class ControllerState:
    """Memory between ticks."""

    law: LawState = field(default_factory=LawState)  # integral term and last output
    t_ns: int | None = None  # last tick accepted in time order
    mode: Mode | None = None  # mode of the last good tick
    started: bool = False  # the law has been initialised from a good tick
    frozen: bool = False
    reason: str | None = None
    last: LawOut | None = None  # terms of the last good tick (repeated while frozen)
    baseline: BaselineState | None = None  # baseline: the DCS PI's state
    T_f: float | None = None  # filtered T_sh_out [degC] (ff, proposed)
    T_gt_f: float | None = None  # filtered T_gt [degC] (ff, proposed)
    leak_f: float | None = None  # filtered leak estimate [kg/s] (proposed)
    T_gt_s: float | None = None  # T_gt through shut_ff_tau_s, the shut hold's ff reference
    osc_sign: int = 0  # oscillation guard: side of the band the error was last on (-1, 0, 1)
    osc_iae: float = 0.0  # IAE of the present half-cycle [degC s]
    osc_count: int = 0  # large half-cycles in a row
    osc_m: float = 1.0  # gain multiplier on Kp, Ki [-]


def _lowpass(y: float | None, x: float, dt_s: float, tau_s: float) -> float:
    """First-order filter, exact for x held over dt: y + (x - y)(1 - exp(-dt/tau));
    y None (a restart) or tau 0 gives x."""
    if y is None or tau_s <= 0.0:
        return x
    return y + (x - y) * -math.expm1(-dt_s / tau_s)


def _osc_guard(cfg: ControllerConfig, state: ControllerState, e: float, dt_s: float
               ) -> tuple[int, float, int, float]:
    """The oscillation guard's (sign, iae, count, multiplier) after this tick's error."""
    sign, iae, count, m = state.osc_sign, state.osc_iae, state.osc_count, state.osc_m
    m = m + (1.0 - m) * -math.expm1(-dt_s / cfg.osc_recover_s)
    iae += abs(e) * dt_s
    side = 1 if e > cfg.osc_band_c else -1 if e < -cfg.osc_band_c else 0
    if side != 0 and side != sign:
        if sign != 0:  # a half-cycle ended
            count = count + 1 if iae >= cfg.osc_iae_c_s else 0
            if count >= cfg.osc_half_cycles:
                m, count = max(cfg.osc_min, m * cfg.osc_factor), 0
        sign, iae = side, 0.0
    return sign, iae, count, m


def initial_state(cfg: ControllerConfig) -> ControllerState:
    """The state before the first tick (the law initialises on the first good tick)."""
    del cfg
    return ControllerState()


def _bad(x: float | None) -> bool:
    return x is None or not math.isfinite(x)


def check_inputs(cfg: ControllerConfig, inp: ControllerInputs) -> str | None:
    """Why this tick's inputs cannot drive the law, or None when they can."""

    def temp_bad(x: float | None) -> bool:
        return _bad(x) or not cfg.t_min_c <= x <= cfg.t_max_c  # type: ignore[operator]

    if temp_bad(inp.T_sh_out_c):
        return "T_sh_out bad or missing"
    if cfg.setpoint_c is None and temp_bad(inp.T_sp_c):
        return "T_sp bad or missing"
    if cfg.controller in ("ff", "proposed") and (
            _bad(inp.T_gt_c) or not cfg.t_min_c <= inp.T_gt_c <= cfg.t_gt_max_c):  # type: ignore[operator]
        return "T_gt bad or missing"
    if cfg.controller == "baseline" and (_bad(inp.T_dsh_out_c)
                                         or not 0.0 < inp.T_dsh_out_c < cfg.t_max_c):  # type: ignore[operator]
        return "T_dsh_out bad or missing"
    if cfg.controller == "proposed":
        g = inp.gains
        if (
            g is None
            or not g.is_finite()
            or not 0.0 <= g.kp <= cfg.kp_max
            or not 0.0 <= g.ki <= cfg.ki_max
            or not 0.0 <= g.kff <= cfg.kff_max
        ):
            return "gains bad or missing"
        if cfg.leak_comp and (
            _bad(inp.leak_kg_s) or not -0.5 <= inp.leak_kg_s <= cfg.leak_max_kg_s  # type: ignore[operator]
        ):
            return "leak estimate bad or missing"
    return None


def step(
    cfg: ControllerConfig, state: ControllerState, inp: ControllerInputs
) -> tuple[ControllerState, CommandOut]:
    """One tick: watchdog, then the selected law. See the module docstring."""
    events: list[ControlEvent] = []
    dt_s = cfg.period_s if state.t_ns is None else (inp.t_ns - state.t_ns) / 1e9
    reason = None
    if dt_s <= 0.0:
        reason = f"tick out of order ({dt_s:g} s after the previous)"
    elif dt_s > cfg.gap_limit_s:
        reason = f"stale: {dt_s:g} s since the previous tick"
    if reason is None:
        reason = check_inputs(cfg, inp)
    u_dcs = None if _bad(inp.u_dcs_kg_s) else clip(inp.u_dcs_kg_s, 0.0, cfg.u_max_kg_s)  # type: ignore[arg-type]

    if reason is not None:
        if not state.frozen:
            events.append(ControlEvent("control.frozen", "warning", f"output held: {reason}",
                                       {"reason": reason}))
        t_keep = state.t_ns if dt_s <= 0.0 else inp.t_ns
        new = replace(state, t_ns=t_keep, frozen=True, reason=reason)
        return new, _held(cfg, state, inp, reason, u_dcs, tuple(events))

    if state.frozen:
        events.append(ControlEvent("control.resumed", "info",
                                   f"inputs good again after: {state.reason}",
                                   {"after": state.reason}))
    sp = cfg.setpoint_c if cfg.setpoint_c is not None else inp.T_sp_c
    assert sp is not None and inp.T_sh_out_c is not None
    e = inp.T_sh_out_c - sp
    if cfg.controller == "baseline":
        return _baseline(cfg, state, inp, e, dt_s, u_dcs, events)

    gains = cfg.fixed_gains if cfg.controller == "ff" else inp.gains
    assert gains is not None and inp.T_gt_c is not None
    scale = cfg.sampling_scale
    if scale != 1.0:  # a coarse tick: the feedback gains as a sampled loop can take them
        gains = PiffGains(kp=gains.kp * scale, ki=gains.ki * scale, kff=gains.kff)
    restart = not state.started or state.frozen
    # Measurement filters (first order, exact): the law sees T_f and T_gt_f.
    T_f = _lowpass(None if restart else state.T_f, inp.T_sh_out_c, dt_s, cfg.pv_tau_s)
    T_gt_f = _lowpass(None if restart else state.T_gt_f, inp.T_gt_c, dt_s, cfg.ff_tau_s)
    T_gt_s = _lowpass(None if restart else state.T_gt_s, T_gt_f, dt_s, cfg.shut_ff_tau_s)
    ff_ref = gains.kff * (T_gt_s - cfg.t_gt0_c)
    e_raw = e
    e = T_f - sp
    osc = (state.osc_sign, state.osc_iae, state.osc_count, state.osc_m)
    if cfg.osc_guard:
        osc = _osc_guard(cfg, state, e, dt_s)
        if osc[3] != 1.0:
            gains = PiffGains(kp=gains.kp * osc[3], ki=gains.ki * osc[3], kff=gains.kff)
    dgt = T_gt_f - cfg.t_gt0_c
    leak = 0.0
    leak_f = None
    if cfg.controller == "proposed" and cfg.leak_comp:
        leak_f = _lowpass(None if restart else state.leak_f,
                          max(0.0, float(inp.leak_kg_s)), dt_s, cfg.leak_tau_s)  # type: ignore[arg-type]
        leak = leak_f

    law = state.law
    char = cfg.characterizer
    switched = state.mode == "shadow" and inp.mode != "shadow"
    if state.mode is not None and state.mode != inp.mode:
        events.append(ControlEvent("control.mode", "info", f"mode {state.mode} -> {inp.mode}",
                                   {"from": state.mode, "to": inp.mode}))
    if not state.started or state.frozen or switched:
        # Bumpless (re)start: continue from the DCS's output when we follow or take over
        # from it, else from the held output.
        if u_dcs is not None and (inp.mode == "shadow" or switched or not state.started):
            u0 = u_dcs
        elif state.started:
            u0 = law.u_kg_s
        else:
            v0 = demand(gains, e, dgt, 0.0, leak, cfg.limits)
            u0 = clip(v0 if char is None else char.demand_of(max(v0, 0.0)), 0.0,
                      cfg.u_max_kg_s)
        c0 = u0 if char is None else char.level_of(u0)
        law = LawState(i_kg_s=bumpless_integral(gains, e, dgt, leak, c0, cfg.limits),
                       u_kg_s=u0)

    if inp.mode == "shadow" and u_dcs is not None and math.isfinite(cfg.track_tau_s):
        law, out = law_step(cfg.limits, gains, law, e, dgt, leak, dt_s, u_dcs, cfg.track_tau_s,
                            ff_ref_kg_s=ff_ref, char=char)
    else:
        law, out = law_step(cfg.limits, gains, law, e, dgt, leak, dt_s, ff_ref_kg_s=ff_ref,
                            char=char)
    new = ControllerState(law=law, t_ns=inp.t_ns, mode=inp.mode, started=True, last=out,
                          baseline=state.baseline, T_f=T_f, T_gt_f=T_gt_f, leak_f=leak_f,
                          T_gt_s=T_gt_s, osc_sign=osc[0], osc_iae=osc[1], osc_count=osc[2],
                          osc_m=osc[3])
    return new, CommandOut(
        t_ns=inp.t_ns,
        u_kg_s=out.u_kg_s,
        p=out.p_kg_s,
        i=out.i_kg_s,
        ff=out.ff_kg_s,
        saturated=out.saturated,
        mode=inp.mode,
        controller=cfg.controller,
        e_c=e_raw,
        dcs_u_kg_s=u_dcs,
        leak_comp_kg_s=out.leak_comp_kg_s,
        frozen=False,
        gated=out.gated,
        rate_limited=out.rate_limited,
        gains=gains,
        events=tuple(events),
        level_kg_s=None if char is None else char.level_of(out.u_kg_s),
    )


def _held(
    cfg: ControllerConfig,
    state: ControllerState,
    inp: ControllerInputs,
    reason: str,
    u_dcs: float | None,
    events: tuple[ControlEvent, ...],
) -> CommandOut:
    """The frozen command: the last output and terms, flagged."""
    last = state.last
    e = None
    sp = cfg.setpoint_c if cfg.setpoint_c is not None else inp.T_sp_c
    if not _bad(inp.T_sh_out_c) and not _bad(sp):
        e = inp.T_sh_out_c - sp  # type: ignore[operator]
    u = state.law.u_kg_s if state.started else (u_dcs if u_dcs is not None else 0.0)
    return CommandOut(
        t_ns=inp.t_ns,
        u_kg_s=u,
        p=last.p_kg_s if last else 0.0,
        i=last.i_kg_s if last else 0.0,
        ff=last.ff_kg_s if last else 0.0,
        saturated=last.saturated if last else False,
        mode=inp.mode,
        controller=cfg.controller,
        e_c=e,
        dcs_u_kg_s=u_dcs,
        leak_comp_kg_s=last.leak_comp_kg_s if last else 0.0,
        frozen=True,
        reason=reason,
        events=events,
        level_kg_s=None if cfg.characterizer is None else cfg.characterizer.level_of(u),
    )


def _baseline(
    cfg: ControllerConfig,
    state: ControllerState,
    inp: ControllerInputs,
    e: float,
    dt_s: float,
    u_dcs: float | None,
    events: list[ControlEvent],
) -> tuple[ControllerState, CommandOut]:
    """The baseline: the plant's DCS cascade PI (pipeline.control.baseline); in shadow mode
    its slave integrator tracks the real DCS's output."""
    assert inp.T_sh_out_c is not None and inp.T_dsh_out_c is not None
    sp = inp.T_sh_out_c - e
    b = state.baseline
    switched = state.mode == "shadow" and inp.mode != "shadow"
    if state.mode is not None and state.mode != inp.mode:
        events.append(ControlEvent("control.mode", "info", f"mode {state.mode} -> {inp.mode}",
                                   {"from": state.mode, "to": inp.mode}))
    if b is None or state.frozen or switched:
        held = b.u_kg_s if b is not None else 0.0
        follow = u_dcs is not None and (b is None or switched or inp.mode == "shadow")
        u0 = u_dcs if follow and u_dcs is not None else held
        b = baseline_start(cfg.baseline, inp.T_sh_out_c, inp.T_dsh_out_c, u0, sp)
    track = u_dcs if inp.mode == "shadow" and math.isfinite(cfg.track_tau_s) else None
    b, o = baseline_step(cfg.baseline, b, inp.T_sh_out_c, inp.T_dsh_out_c, sp, dt_s, track,
                         cfg.track_tau_s)
    out = LawOut(u_kg_s=o.u_kg_s, p_kg_s=o.p, i_kg_s=o.i, ff_kg_s=0.0, leak_comp_kg_s=0.0,
                 v_kg_s=o.p + o.i, saturated=o.saturated, gated=False, rate_limited=False)
    new = ControllerState(law=LawState(i_kg_s=o.i, u_kg_s=o.u_kg_s), t_ns=inp.t_ns,
                          mode=inp.mode, started=True, last=out, baseline=b)
    return new, CommandOut(
        t_ns=inp.t_ns,
        u_kg_s=o.u_kg_s,
        p=o.p,
        i=o.i,
        ff=0.0,
        saturated=o.saturated,
        mode=inp.mode,
        controller="baseline",
        e_c=e,
        dcs_u_kg_s=u_dcs,
        leak_comp_kg_s=0.0,
        frozen=False,
        events=tuple(events),
    )
