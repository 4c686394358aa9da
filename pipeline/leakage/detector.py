"""Spray-valve leak detector: valve residual, CUSUM, cause, ISA-18.2 alarm (one tick per step).

Per tick ``k`` (flows kg/s, temperatures degC)::

    v_k   = lag(u_cmd)                         demand after the identified valve lag
    r_k   = m_spray_k - valve(v_k)             flow residual: leak + meter offset + noise
    z_k   = clip(dz(r_k, a_k), -c, c)          spikes bounded, c = max(clip_sigmas sigma, delta)
    S+_k  = min(cap h, max(0, S+_{k-1} + z_k - nu))     leak side (more water than the valve)
    S-_k  = min(cap h, max(0, S-_{k-1} - z_k - nu))     meter reading low (never a leak)

``nu = delta / 2`` and ``h`` from the target false-alarm rate (:mod:`pipeline.leakage.cusum`,
with the residual's long-run std identified by :func:`fit_valve_curve`). The raw condition is
``S+ >= h``, held until ``S+ < (1 - deadband) h`` (deadband); its start (onset) is the last
tick at which ``S+`` left zero. A single clipped spike must not cross: where ``c - nu >= h``
(quiet residuals give an ``h`` well below ``delta / 2``) the clip is ``nu + h / 2`` instead.

**Beyond the fitted range.** The curve is a measurement only over the demand it was fitted
on (``valve_range``); beyond it, it is a straight extrapolation of its end segment, and a real
characteristic bends (the simulated plant's valve gains 5 % per 10 % of travel above 3 kg/s,
more near its seat). There the CUSUMs allow for that error, ``dz(r, a) = sign(r) max(|r| -
a, 0)`` with ``a_k = extrapolation_gain_error x |valve(v_k) - valve(range end)|``: the flow
extrapolated times a relative gain error (0 inside the range), so a leak there must exceed
``nu + a_k`` to accumulate.

**Cause.** Water that really enters the DSH cools the steam as the mixing balance says; a
meter offset does not. From the DSH balance at equilibrium (DESIGN 5,
``0 = (d2 + w)(d4 - x2) - w (d4 - d5 + h_evap_c)``) the water the temperatures imply is::

    w_T = d2 (d4 - x2) / (x2 - d5 + h_evap_c),      r_T = w_T - valve(v)

The balance has its own error (model, sensors), so ``r_T`` is compared with its *reference*:
an exponentially weighted mean (time constant ``thermal_ref_s``) over the ticks at which the
flow residual says "no extra water" (``|EWMA_20s(r)| <= nu / 3``, no deviation open, meter
healthy). The reference stops learning as soon as a leak, even a slowly growing one, shows
in ``r``. During a deviation, over the post window (the last ``thermal_window_s`` of ticks
from ``thermal_settle_s`` after the onset, skipping the DSH and sensor lags)::

    D_r = mean_post(r)                   the flow residual's reference is 0 (the valve curve)
    D_T = mean_post(r_T) - ref_T
    Z   = (D_T - D_r / 2) / se,          se^2 = var_post / n_eff + var(ref_T)

``Z >= thermal_z``: leak (the temperatures saw the extra water); ``Z <= -thermal_z``: meter
offset; either decision is kept for the episode. Still undecided ``thermal_window_s`` after
the onset: *unresolved* (reported as a presumed leak) while the test goes on with the
sliding window, so a leak that grows is decided once it is large enough.
``n_eff = n (1 - rho) / (1 + rho)`` with the window's lag-1 autocorrelation. A scale
error of the balance (e.g. ``h_evap_c`` off by 40 %) moves ``D_T`` by that factor, not across
the ``D_r / 2`` line. Without ``T_dsh_out`` (the real Xin'an data) the cause cannot be told:
the deviation stays *suspected* (cause ``leak``, ``cause_resolved`` false) unless
``confirm_unresolved``. A negative deviation (``S-``) is a meter offset, never a leak.

**Cause on the energy balance** (issue 15). Where ``m_steam``, ``T_dsh_in``, ``T_dsh_out``,
``T_spray`` and ``p_steam`` are measured (``energy_balance``), the IAPWS-IF97 balance
(:mod:`pipeline.leakage.energy`) decides instead: ``e_k = m_spray - w_E`` per tick; over the
same post window ``D_E = mean(e) - ref_E`` (the meter against the water: an offset) and
``D_W = D_r - D_E`` (the water beyond the valve: a leak)::

    Z = (D_W - D_r / 2) / se,   se^2 = var(r - e) / n_eff + var(ref_E) + sys^2,
    sys = balance_sys_kg_s + balance_sys_frac * w_E

``Z >= thermal_z``, or ``D_W >= thermal_z se`` and ``D_W >= nu`` (a leak beside an offset):
leak; ``Z <= -thermal_z``: meter offset. ``ref_E`` is ``balance_ref_kg_s`` (identified over
the fit window, :func:`pipeline.identify.window.identify`, which also removes an offset
present from the start before fitting the valve, so that it shows here), else learnt on
clean ticks like ``ref_T``. A decided cause is followed on the last ``balance_upgrade_s``: a
meter offset turns into a leak once ``D_W`` there is significant and ``>= nu``; a leak
reports an offset beside it (``|D_E| >= max(thermal_z se_E, nu)``) and is sized without it.

**The meter's zero.** A meter offset held ``rezero_after_s`` is taken out of the reading
(:func:`_rezero`): positive ones once the temperatures decided them, negative ones when they
make the meter likelier than the valve (:func:`_water_unchanged`). The residual, its history
and the CUSUMs are then on the corrected meter, so a later leak shows even where it only
brings the raw reading back to the curve; the offset stays the standing finding
(``suspected``, ``meter_offset``) and is reported beside whatever comes.

**Meter fault.** A bad-quality, stale or missing ``m_spray``, or one frozen (unchanged within
``frozen_tol_kg_s`` for ``frozen_window_s`` and ``frozen_min_ticks`` while the valve flow
moved by ``frozen_move_kg_s`` or more, or for ``frozen_steady_s`` whatever the valve did; a
reading at the low-flow cutoff with the valve shut is not frozen), is cause
``meter_fault``. The valve's movement is the evidence: an exception-reporting historian
records a steady flow only when it leaves the deadband, and between two equal records the
resampled reading is constant for as long as the flow stays steady (on a 24 h normal day
exported that way, 42 false "frozen" faults without it). In a fault the CUSUMs are reset
and held, no leak alarm can activate, and the fault clears after ``fault_clear_s`` of
healthy readings. ``on_delay_s >= frozen_window_s``, and ``frozen_move_kg_s`` below the
drift, let a frozen meter be caught before a residual it causes could confirm (with the
valve steady it causes none).

**Magnitude.** The median ``m`` of ``r`` over the ticks since the onset, at most the last
``magnitude_window_s`` (robust to spikes, follows a leak that grows), variance
``(1.2533 sigma_lr)^2 / n``; when the estimator's ``f`` comes with the tick, the two combine
by inverse variance, the estimator's variance widened by ``estimator_bias_kg_s^2``.

**Alarm.** :mod:`pipeline.leakage.alarm` (on/off-delay, latching until acknowledged,
shelving). State ``confirmed`` while the leak alarm is annunciated; ``suspected`` while a
deviation is open but not confirmed (on-delay, cause pending or unresolved, meter offset);
else ``normal``.

The state object is updated in place and returned (it holds ring buffers); one state per
detector. The Zenoh service wraps this as ``state = init(cfg)`` then
``state, out = step(cfg, state, s.t_ns, s.values, s.quality, est.leak_kg_s,
est.var["leak_kg_s"])``, publishing ``out.message(seq)`` and ``out.events``; the leak/ack
queryable calls :func:`acknowledge`, :func:`shelve`, :func:`unshelve`.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import ConfigError, InputError
from pipeline.estimator.model import lag_step, valve_flow
from pipeline.leakage import alarm as isa
from pipeline.leakage import cusum
from pipeline.leakage.energy import SteamProperties, spray_water
from pipeline.leakage.valvefamily import ExtrapolationBand
from pipeline.leakage.valvefit import ValveFit
from pipeline.messages import Event, LeakCause, LeakState, LeakStatus, Severity
from pipeline.plant.model import PaperParams
from pipeline.plant.valve import ValveCurve
from pipeline.signals import usable_value

NS = 1_000_000_000
SOURCE = "leakage"


@dataclass(frozen=True)
class LeakConfig:
    """Detector settings. Valve and residual scales come from :func:`fit_valve_curve`
    (:meth:`from_fit`); ``params`` from :mod:`pipeline.identify`."""

    valve: ValveCurve = field(default_factory=ValveCurve)  # demand -> valve flow [kg/s]
    valve_lag_s: float = 0.0  # first-order valve lag [s]
    sigma_kg_s: float = 0.05  # residual std per tick in normal operation [kg/s]
    sigma_lr_kg_s: float = 0.0  # long-run residual std per tick [kg/s]; 0 = sigma_kg_s
    period_s: float = 1.0  # nominal tick period, for rates per day [s]
    min_leak_kg_s: float = 0.3  # design leak delta: drift nu = delta / 2 [kg/s]
    false_alarms_per_day: float = 0.01  # target raw CUSUM crossings per day, normal op [1/d]
    clip_sigmas: float = 4.0  # CUSUM increments clipped at max(this sigma, delta) [-]
    cap_factor: float = 1.5  # statistic capped at cap_factor h so alarms clear promptly [-]
    deadband_frac: float = 0.3  # condition clears below (1 - deadband) h [-]
    alarm: isa.AlarmConfig = field(default_factory=isa.AlarmConfig)  # ISA-18.2 timing
    frozen_window_s: float = 10.0  # meter unchanged this long is frozen [s]
    frozen_min_ticks: int = 3  # ... and for at least this many ticks [-]
    frozen_tol_kg_s: float = 1e-9  # "unchanged": |change| <= this [kg/s]
    frozen_move_kg_s: float = 0.1  # ... while the valve flow moved by at least this [kg/s]
    #                               (below the drift nu = min_leak_kg_s / 2: a frozen meter
    #                               is caught before the residual it causes accumulates)
    frozen_steady_s: float = 45.0  # ... or unchanged this long whatever the valve did [s]
    #                                (longer than the 30 s a replay interpolates across at most
    #                                by default, max_gap_s: a reading constant between two
    #                                equal records of an export is no evidence of a freeze)
    meter_cutoff_kg_s: float | None = None  # meter low-flow cutoff [kg/s]; None = none
    fault_clear_s: float = 10.0  # healthy readings this long before a meter fault clears [s]
    params: PaperParams = field(default_factory=PaperParams)  # mixing balance (h_evap_c, d4)
    T_spray_default_c: float = 150.0  # d5 when T_spray is not measured [degC]
    thermal_use_d4_model: bool = True  # without T_dsh_in, use d4 = d4_0 + g4 (T_gt - T_gt0)
    thermal_ref_s: float = 600.0  # time constant of the clean-operation reference of r_T [s]
    thermal_clean_tau_s: float = 20.0  # EWMA of r that decides "clean" (|.| <= nu / 3) [s]
    thermal_settle_s: float = 10.0  # skipped after the onset (DSH and sensor lags) [s]
    thermal_min_ticks: int = 10  # samples needed in the post window and the reference [-],
    #                              at most thermal_min_s of them (and at least 3)
    thermal_min_s: float = 10.0  # ... so a coarse tick needs no more time than 1 s ticks [s]
    thermal_z: float = 3.0  # decision level of Z (about 0.13 % one-sided error) [-]
    thermal_window_s: float = 300.0  # post window length; undecided by then: unresolved [s]
    thermal_min_denominator_c: float = 20.0  # x2 - d5 + h_evap_c below this: unusable [degC]
    confirm_unresolved: bool = False  # confirm a leak when temperatures cannot tell [-]
    magnitude_window_s: float = 300.0  # Huber running-mean window [s]
    estimator_bias_kg_s: float = 0.05  # model-error allowance on the estimator's f [kg/s]
    valve_range: tuple[float, float] | None = None  # demand range the curve was fitted on
    extrapolation_gain_error: float = 0.05  # valve flow error allowed beyond valve_range,
    # per unit of flow extrapolated (relative gain error of the straight extrapolation) [-]
    valve_band: ExtrapolationBand | None = None  # 1-sigma error of the valve curve by demand
    #                                             (the installed characteristic's spread
    #                                             beyond the data, valvefamily) [kg/s]
    band_sigmas: float = 2.0  # flow error allowed beyond the data: this many band sigmas [-]
    buffer_s: float = 900.0  # residual history kept for onset windows [s]
    # Extensions (issue 15): the meter against the DSH energy balance (IAPWS-IF97)
    energy_balance: bool = True  # judge the cause on it where m_steam, T_dsh_in, T_dsh_out,
    #                              T_spray and p_steam are measured [-]
    balance_ref_kg_s: float | None = None  # m_spray - w_E of a healthy meter: the balance's
    #                                        own level, identified on the fit window; None:
    #                                        learnt on clean ticks as the thermal reference
    balance_sys_kg_s: float = 0.02  # the balance's error about its reference over a window,
    balance_sys_frac: float = 0.01  # ... plus this share of the water it implies [kg/s, -]
    #                                 (tuning seeds 0-39: 300 s means of m - w_E - offset
    #                                 within +-0.035 kg/s at up to 2 kg/s, -0.10 at 6.4 kg/s)
    balance_upgrade_s: float = 120.0  # a decided cause is followed on this recent window [s]
    rezero_after_s: float | None = 600.0  # a meter offset held this long after its onset
    #   (positive: decided by the temperatures; negative: _water_unchanged) becomes the
    #   meter's zero: the residual is taken on the corrected meter from then on, so a leak
    #   that comes later shows whatever the offset's sign; the offset stays a standing
    #   finding on every tick (docs/estimator-leak.md). None: never [s]

    def __post_init__(self) -> None:
        for name in ("sigma_kg_s", "period_s", "min_leak_kg_s", "false_alarms_per_day",
                     "clip_sigmas", "buffer_s", "magnitude_window_s", "thermal_z"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"leakage: {name} must be > 0")
        if not 0.0 <= self.deadband_frac < 1.0:
            raise ConfigError("leakage: deadband_frac must lie in [0, 1)")
        if self.cap_factor < 1.0 + self.deadband_frac:
            raise ConfigError("leakage: cap_factor must be >= 1 + deadband_frac")
        if self.sigma_lr_kg_s < 0 or self.valve_lag_s < 0:
            raise ConfigError("leakage: sigma_lr_kg_s and valve_lag_s must be >= 0")
        if self.buffer_s < max(self.thermal_window_s, self.magnitude_window_s) + self.period_s:
            raise ConfigError("leakage: buffer_s must cover the thermal and magnitude windows")
        if not (self.thermal_ref_s > 0 and self.thermal_clean_tau_s > 0):
            raise ConfigError("leakage: thermal_ref_s and thermal_clean_tau_s must be > 0")
        if not (self.frozen_move_kg_s >= 0 and self.frozen_steady_s >= self.frozen_window_s):
            raise ConfigError("leakage: frozen_move_kg_s must be >= 0 and frozen_steady_s "
                              ">= frozen_window_s")
        if self.rezero_after_s is not None and not self.rezero_after_s > 0:
            raise ConfigError("leakage: rezero_after_s must be > 0 (or None: never)")
        if not self.extrapolation_gain_error >= 0:
            raise ConfigError("leakage: extrapolation_gain_error must be >= 0")
        if self.valve_range is not None and not self.valve_range[0] <= self.valve_range[1]:
            raise ConfigError("leakage: valve_range must be (low, high) with low <= high")

    @classmethod
    def from_fit(cls, fit: ValveFit, *, standing_flow_is_fault: bool = True,
                 period_s: float = 1.0, **overrides: object) -> LeakConfig:
        """Config from an identified valve. ``standing_flow_is_fault``: the flow extrapolated
        to a shut valve counts as a leak/offset (use ``fit.curve``); False when the fitting
        window is declared leak-free (use ``fit.observed_curve()``). A standing flow that
        is only a long extrapolation (``fit.zero_flow_credible`` False) is never judged a
        fault: the observed curve is used."""
        judge = standing_flow_is_fault and fit.zero_flow_credible
        valve = fit.curve if judge else fit.observed_curve()
        kw: dict[str, object] = {
            "valve": valve,
            "valve_lag_s": fit.lag_s,
            "sigma_kg_s": max(fit.residual_std_kg_s, 1e-6),
            "sigma_lr_kg_s": max(fit.residual_lr_std_kg_s, fit.residual_std_kg_s, 1e-6),
            "period_s": period_s,
            "valve_range": (fit.demand_min, fit.demand_max),
            "valve_band": fit.band,
        }
        kw.update(overrides)
        return cls(**kw)  # type: ignore[arg-type]

    @property
    def nu(self) -> float:
        """CUSUM drift [kg/s]."""
        return 0.5 * self.min_leak_kg_s

    @property
    def thermal_needed(self) -> int:
        """Samples the cause test needs: ``thermal_min_ticks``, but no more than
        ``thermal_min_s`` of ticks, and at least 3 (at 1 s: 10; at 30 s or 60 s: 3)."""
        return max(3, min(self.thermal_min_ticks, round(self.thermal_min_s / self.period_s)))

    @property
    def sigma_lr(self) -> float:
        return self.sigma_lr_kg_s if self.sigma_lr_kg_s > 0 else self.sigma_kg_s

    def threshold(self) -> float:
        """CUSUM threshold h [kg/s] for the target false-alarm rate."""
        arl0 = cusum.arl0_ticks(self.false_alarms_per_day, self.period_s)
        return cusum.threshold(arl0, self.nu, self.sigma_kg_s, self.sigma_lr)


def _stats(x: NDArray[np.float64]) -> tuple[float, float, float]:
    """(mean, variance, n_eff) of a window; ``n_eff = n (1 - rho) / (1 + rho)``, rho the
    lag-1 autocorrelation clipped to [0, 0.95]."""
    n = len(x)
    mu = float(np.mean(x))
    if n < 3:
        return mu, 0.0, float(n)
    d = x - mu
    var = float(d @ d) / (n - 1)
    if var <= 0.0:
        return mu, 0.0, float(n)
    rho = float(d[1:] @ d[:-1]) / ((n - 1) * var)
    rho = min(max(rho, 0.0), 0.95)
    return mu, var, n * (1.0 - rho) / (1.0 + rho)


Cause = Literal["pending", "leak", "meter_offset", "unresolved"]


@dataclass(slots=True)
class _Episode:
    """An open deviation of the residual, from its CUSUM onset until it clears."""

    side: int  # +1: S+ (more water than the valve), -1: S- (meter reads low)
    onset_k: int  # tick index of the onset
    onset_t_ns: int
    ref_T: float | None  # clean-operation reference of r_T when the episode opened [kg/s]
    ref_var: float  # its variance [(kg/s)^2]
    last_k: int  # last tick folded into the magnitude
    cause: Cause = "pending"
    mag: float = 0.0  # median of r since the onset, over magnitude_window_s [kg/s]
    n_mag: int = 0  # samples in that median
    win: list[float] | None = None  # the finite r of ticks [win_a, win_b), sorted
    win_a: int = 0
    win_b: int = 0
    offset_E: float = 0.0  # meter offset beside a leak, against the energy balance [kg/s]
    ref_E: float | None = None  # reference of m - w_E when the episode opened; None: none
    ref_E_var: float = 0.0  # its variance [(kg/s)^2]
    confirmed_offset: bool = False  # the temperatures saw the water unchanged: a meter
    #                                 offset, not the valve (re-zeroed after rezero_after_s)


@dataclass(slots=True)
class DetectorState:
    """All memory of the detector (mutable, updated in place by :func:`step`)."""

    h: float  # CUSUM threshold [kg/s]
    nu: float  # drift [kg/s]
    clip: float  # increment clip [kg/s]
    n_buf: int  # ring-buffer length [ticks]
    r_buf: NDArray[np.float64]  # flow residual history (NaN = none)
    rT_buf: NDArray[np.float64]  # thermal residual history (NaN = none)
    started: bool = False
    t_ns: int = 0
    k: int = -1  # tick index of the last tick
    u: float | None = None  # last usable demand
    v_lag: float = 0.0  # lagged demand
    s_hi: float = 0.0
    s_lo: float = 0.0
    onset_hi: tuple[int, int] = (0, 0)  # (tick, t_ns) where S+ last left zero
    onset_lo: tuple[int, int] = (0, 0)
    raw_hi: bool = False
    raw_lo: bool = False
    episode: _Episode | None = None
    last_cause: LeakCause = "none"  # cause of the last leak alarm (kept while latched)
    r_fast: float | None = None  # EWMA of r over thermal_clean_tau_s [kg/s]
    ref_T: float = 0.0  # clean-operation reference of r_T (EWMA) [kg/s]
    ref_T2: float = 0.0  # EWMA of r_T^2, for its spread [(kg/s)^2]
    ref_n: int = 0  # clean ticks seen by the reference
    last_m: float | None = None  # last meter reading
    changed_t_ns: int = 0  # last time the meter reading changed
    unchanged_ticks: int = 0
    qv_lo: float = math.inf  # valve flow range since the meter reading last changed [kg/s]
    qv_hi: float = -math.inf
    fault: str | None = None  # present meter fault: missing, bad_quality, stale, ... frozen
    healthy_since_ns: int | None = None
    alarm: isa.AlarmState = field(default_factory=isa.AlarmState)
    prev_state: LeakState = "normal"
    prev_cause: LeakCause = "none"
    q_range: tuple[float, float] | None = None  # valve flow at the ends of valve_range
    e_buf: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))  # meter minus
    #                                energy-balance water history (NaN = none; n_buf long)
    props: SteamProperties | None = None  # IAPWS-IF97 tables of the energy balance
    ref_E: float = 0.0  # clean-operation reference of m - w_E (EWMA) [kg/s]
    ref_E2: float = 0.0  # EWMA of its square [(kg/s)^2]
    ref_E_n: int = 0  # clean ticks seen by it
    w_E: float = 0.0  # EWMA of the balance's water over thermal_window_s [kg/s]
    zero: float = 0.0  # the meter's zero: confirmed offsets taken out of the reading [kg/s]
    zero_onset_t_ns: int | None = None  # onset of the offset that set it


@dataclass(frozen=True, slots=True)
class LeakOut:
    """Per-tick detector output: LeakStatus fields plus transition events."""

    status: LeakStatus
    events: tuple[Event, ...]

    def message(self, seq: int = 0) -> LeakStatus:
        """The ``hrsg/<unit>/leak`` message (``seq`` set)."""
        s = self.status
        s.seq = seq
        return s


def init(cfg: LeakConfig, h: float | None = None) -> DetectorState:
    """A detector waiting for its first tick. The CUSUM threshold is derived here
    (``cfg.threshold()``), unless ``h`` [kg/s] gives the value it has for this ``cfg``
    (computed elsewhere at start-up: the shell's start-up worker)."""
    n_buf = math.ceil(cfg.buffer_s / cfg.period_s) + 1
    if h is None:
        h = cfg.threshold()
    clip = max(cfg.clip_sigmas * cfg.sigma_kg_s, cfg.min_leak_kg_s)
    if clip - cfg.nu >= h:  # one clipped spike would cross on its own (h small: quiet data)
        clip = cfg.nu + 0.5 * h
    return DetectorState(
        h=h,
        nu=cfg.nu,
        clip=clip,
        n_buf=n_buf,
        r_buf=np.full(n_buf, np.nan),
        rT_buf=np.full(n_buf, np.nan),
        e_buf=np.full(n_buf, np.nan),
        props=SteamProperties() if cfg.energy_balance else None,
        q_range=None if cfg.valve_range is None else (
            valve_flow(cfg.valve, cfg.valve_range[0]), valve_flow(cfg.valve, cfg.valve_range[1])),
    )


def thermal_water(cfg: LeakConfig, values: Mapping[str, float | None],
                  quality: Mapping[str, str]) -> float | None:
    """Water flow implied by the DSH mixing balance, ``d2 (d4 - x2) / (x2 - d5 + h_evap_c)``
    [kg/s], or None when T_dsh_out, m_steam or the DSH inlet temperature is unusable."""
    x2 = usable_value(values, quality, "T_dsh_out")
    d2 = usable_value(values, quality, "m_steam")
    if x2 is None or d2 is None:
        return None
    d4 = usable_value(values, quality, "T_dsh_in")
    if d4 is None:
        T_gt = usable_value(values, quality, "T_gt")
        if T_gt is None or not cfg.thermal_use_d4_model:
            return None
        p = cfg.params
        d4 = p.d4_0 + p.g4 * (T_gt - p.T_gt0)
    d5 = usable_value(values, quality, "T_spray")
    if d5 is None:
        d5 = cfg.T_spray_default_c
    den = x2 - d5 + cfg.params.h_evap_c
    if den < cfg.thermal_min_denominator_c:
        return None
    return d2 * (d4 - x2) / den


ENERGY_SIGNALS = ("m_steam", "T_dsh_in", "T_dsh_out", "T_spray", "p_steam")


def balance_water(st: DetectorState, values: Mapping[str, float | None],
                  quality: Mapping[str, str]) -> float | None:
    """Water into the DSH from its IAPWS-IF97 energy balance
    (:func:`pipeline.leakage.energy.spray_water`) [kg/s], or None where one of
    :data:`ENERGY_SIGNALS` is unusable or the balance undefined (or not asked for)."""
    if st.props is None:
        return None
    x = [usable_value(values, quality, s) for s in ENERGY_SIGNALS]
    if any(v is None for v in x):
        return None
    m, t_in, t_out, t_w, p = (float(v) for v in x)  # type: ignore[arg-type]
    return spray_water(st.props, m, t_in, t_out, t_w, p)


def _window(buf: NDArray[np.float64], st: DetectorState, a: int, b: int) -> NDArray[np.float64]:
    """History ticks [a, b) still in the ring buffer."""
    a = max(a, st.k - st.n_buf + 1, 0)
    if b <= a:
        return np.empty(0)
    n = st.n_buf
    i, j = a % n, b % n
    if i < j or j == 0:
        return buf[i : j or n]  # one contiguous slice (a view)
    return np.concatenate((buf[i:], buf[:j]))


def _open_episode(cfg: LeakConfig, st: DetectorState, side: int) -> _Episode:
    onset_k, onset_t = st.onset_hi if side > 0 else st.onset_lo
    ref: float | None = None
    ref_var = 0.0
    if st.ref_n >= cfg.thermal_needed:
        ref = st.ref_T
        spread = max(st.ref_T2 - st.ref_T * st.ref_T, 0.0)
        # variance of an EWMA of n_ref = 2 tau / T effective samples (before correlation)
        ref_var = spread / max(1.0, 2.0 * cfg.thermal_ref_s / cfg.period_s)
    ref_E: float | None = None
    ref_E_var = 0.0
    if cfg.balance_ref_kg_s is not None:
        ref_E = cfg.balance_ref_kg_s  # identified over hours: its variance is negligible
    elif st.ref_E_n >= cfg.thermal_needed:
        ref_E = st.ref_E
        ref_E_var = max(st.ref_E2 - st.ref_E * st.ref_E, 0.0) / max(
            1.0, 2.0 * cfg.thermal_ref_s / cfg.period_s)
    ep = _Episode(side, onset_k, onset_t, ref, ref_var, st.k, ref_E=ref_E,
                  ref_E_var=ref_E_var)
    since = _window(st.r_buf, st, onset_k, st.k + 1)
    since = since[np.isfinite(since)]
    if len(since):
        ep.mag = float(np.median(since))
        ep.n_mag = len(since)
    return ep


def _magnitude(st: DetectorState, ep: _Episode, a: int, b: int) -> None:
    """``ep.mag`` = the median of the finite residuals of ticks [a, b) still in the ring
    buffer (``np.median``'s value: the middle one, or the mean of the two middle ones), and
    ``ep.n_mag`` their count; both unchanged when there is none.

    The window slides a tick at a time, so it is kept sorted (``ep.win``): the ticks that
    leave it are removed and those that enter inserted, by bisection, instead of a median
    of the whole window every tick. Rebuilt from the buffer when it does not overlap the
    last one or the buffer has since overwritten a tick of it."""
    a = max(a, st.k - st.n_buf + 1, 0)
    srt = ep.win
    buf, n = st.r_buf, st.n_buf
    if (srt is None or a < ep.win_a or a > ep.win_b or b < ep.win_b
            or ep.win_a <= st.k - n):
        w = _window(buf, st, a, b)
        srt = sorted(w[np.isfinite(w)].tolist())
    else:
        for i in range(ep.win_a, a):
            x = float(buf[i % n])
            if math.isfinite(x):
                del srt[bisect.bisect_left(srt, x)]
        for i in range(ep.win_b, b):
            x = float(buf[i % n])
            if math.isfinite(x):
                bisect.insort(srt, x)
    ep.win, ep.win_a, ep.win_b = srt, a, max(a, b)
    m = len(srt)
    if m:
        h = m // 2
        ep.mag = srt[h] if m % 2 else (srt[h - 1] + srt[h]) / 2.0
        ep.n_mag = m


def _post_start(cfg: LeakConfig, st: DetectorState, ep: _Episode) -> int:
    """First tick of the post window: ``thermal_settle_s`` after the onset, at most
    ``thermal_window_s`` back from now."""
    settle = round(cfg.thermal_settle_s / cfg.period_s)
    n_win = max(1, round(cfg.thermal_window_s / cfg.period_s))
    return max(ep.onset_k + settle, st.k - n_win + 1)


def _resolve(cfg: LeakConfig, st: DetectorState, ep: _Episode) -> tuple[Cause, float | None]:
    """Leak vs meter offset from the energy balance where it is measured, else from the
    thermal residual (module docstring): (cause, D_W or D_T)."""
    if ep.side < 0:  # a meter offset by the sign rule (_water_unchanged: is it the meter?)
        return "meter_offset", None
    a = _post_start(cfg, st, ep)
    r = _window(st.r_buf, st, a, st.k + 1)
    if ep.ref_E is not None:
        got = _resolve_energy(cfg, st, ep, r, a)
        if got is not None:
            return got
    t = _window(st.rT_buf, st, a, st.k + 1)
    both = np.isfinite(r) & np.isfinite(t)
    if np.count_nonzero(both) < cfg.thermal_needed:
        return ep.cause, None
    ts = t[both]
    ref = ep.ref_T if ep.ref_T is not None else 0.0
    if ep.cause in ("leak", "meter_offset"):  # decided: only the reported D_T
        return ep.cause, float(ts.sum()) / len(ts) - ref  # np.mean's value, without its cost
    rs = r[both]
    d_r = float(np.mean(rs))
    mu_T, var_T, n_eff = _stats(ts)
    d_T = mu_T - ref
    se = max(math.sqrt(var_T / max(n_eff, 1.0) + ep.ref_var * len(ts) / max(n_eff, 1.0)),
             1e-9)
    z = (d_T - 0.5 * d_r) / se
    if d_r > 0 and z >= cfg.thermal_z:
        return "leak", d_T
    if z <= -cfg.thermal_z:
        ep.confirmed_offset = True
        return "meter_offset", d_T
    return "pending", d_T


def _water_unchanged(cfg: LeakConfig, st: DetectorState, ep: _Episode) -> bool:
    """A negative deviation (the meter reads less than the valve passes) that is more
    likely the meter's than the valve's, over the last ``thermal_window_s``: the water the
    temperatures imply against the valve, ``D`` (``D_W`` by the energy balance, else
    ``D_T``), lies nearer 0 than the flow residual ``D_r``: ``Z = (D - D_r / 2) / se >= 0``.
    A valve that really passes less (its curve changed: spray pressure, a partial blockage)
    cools the steam less, so ``D`` follows ``D_r``. A confirmation as strict as the positive
    side's (``|Z| >= thermal_z``) is out of reach for offsets near the balance's own error
    (0.02 kg/s + 1 % of the water); taking a valve change as the meter's zero costs little
    (what comes later is still judged on the temperatures). No temperatures: False."""
    a = _post_start(cfg, st, ep)
    r = _window(st.r_buf, st, a, st.k + 1)
    if ep.ref_E is not None:
        e = _window(st.e_buf, st, a, st.k + 1)
        both = np.isfinite(r) & np.isfinite(e)
        if np.count_nonzero(both) >= cfg.thermal_needed:
            rs = r[both]
            d_w, se = _balance_water(cfg, st, ep, rs, e[both])
            return (d_w - 0.5 * float(np.mean(rs))) / se >= 0.0
    t = _window(st.rT_buf, st, a, st.k + 1)
    both = np.isfinite(r) & np.isfinite(t)
    if np.count_nonzero(both) < cfg.thermal_needed or ep.ref_T is None:
        return False
    mu_T, var_T, n_eff = _stats(t[both])
    se = max(math.sqrt(var_T / max(n_eff, 1.0) + ep.ref_var * int(both.sum()) /
                       max(n_eff, 1.0)), 1e-9)
    return (mu_T - ep.ref_T - 0.5 * float(np.mean(r[both]))) / se >= 0.0


def _rezero(st: DetectorState, ep: _Episode) -> float:
    """Take a confirmed meter offset (``ep.mag``) into the meter's zero: the residual
    history is corrected with it and the CUSUMs restart, so what comes later is judged on
    the corrected meter. A zero that comes back within the drift of none (the meter
    mended) is none. Returns the new zero."""
    d = ep.mag
    st.zero += d
    if abs(st.zero) < st.nu:
        st.zero = 0.0
    st.zero_onset_t_ns = ep.onset_t_ns if st.zero != 0.0 else None
    st.r_buf -= d  # NaN stays NaN
    if len(st.e_buf):
        st.e_buf -= d
    if st.r_fast is not None:
        st.r_fast -= d
    st.s_hi = st.s_lo = 0.0
    st.raw_hi = st.raw_lo = False
    st.episode = None
    return st.zero


def _balance_sys(cfg: LeakConfig, st: DetectorState) -> float:
    """The energy balance's systematic error at the water it sees now [kg/s]."""
    return cfg.balance_sys_kg_s + cfg.balance_sys_frac * abs(st.w_E)


def _balance_water(cfg: LeakConfig, st: DetectorState, ep: _Episode, rs: NDArray[np.float64],
                   es: NDArray[np.float64]) -> tuple[float, float]:
    """The water the energy balance sees against the valve over a window, ``D_W = D_r -
    D_E`` with ``D_E = mean(e) - ref_E`` (the meter cancels in ``r - e``), and its standard
    error, the balance's systematic error included. ``rs``, ``es``: the flow and balance
    residuals on the window's ticks that have both."""
    ref = ep.ref_E if ep.ref_E is not None else 0.0
    mu_w, var_w, n_w = _stats(rs - es)
    sys = _balance_sys(cfg, st)
    se = max(math.sqrt(var_w / max(n_w, 1.0) + ep.ref_E_var + sys * sys), 1e-9)
    return mu_w + ref, se


def _resolve_energy(cfg: LeakConfig, st: DetectorState, ep: _Episode,
                    r: NDArray[np.float64], a: int) -> tuple[Cause, float | None] | None:
    """The cause from the meter against the energy balance (module docstring): None when
    the window holds too few ticks with both residuals. A decided meter offset turns into
    a leak when the water the balance sees over the last ``balance_upgrade_s`` exceeds the
    valve by the drift (a leak on a meter with an offset); a decided leak keeps following
    the meter against the balance (``ep.offset_E``: an offset beside the leak)."""
    if ep.cause in ("leak", "meter_offset"):
        n_up = max(1, round(cfg.balance_upgrade_s / cfg.period_s))
        a = max(a, st.k - n_up + 1)
        r = _window(st.r_buf, st, a, st.k + 1)
    e = _window(st.e_buf, st, a, st.k + 1)
    both = np.isfinite(r) & np.isfinite(e)
    if np.count_nonzero(both) < cfg.thermal_needed:
        return None if ep.cause not in ("leak", "meter_offset") else (ep.cause, None)
    rs, es = r[both], e[both]
    d_r = float(np.mean(rs))
    d_w, se = _balance_water(cfg, st, ep, rs, es)
    water = d_w >= cfg.thermal_z * se and d_w >= st.nu  # significant water beyond the valve
    if ep.cause in ("leak", "meter_offset"):
        d_e = d_r - d_w
        _, var_e, n_e = _stats(es)
        sys = _balance_sys(cfg, st)
        se_e = math.sqrt(var_e / max(n_e, 1.0) + ep.ref_E_var + sys * sys)
        if ep.cause == "meter_offset" and ep.side > 0 and water:
            ep.offset_E = d_e  # the meter's offset the leak came on
            return "leak", d_w
        if ep.cause == "leak":
            ep.offset_E = d_e if abs(d_e) >= max(cfg.thermal_z * se_e, st.nu) else 0.0
        return ep.cause, d_w
    z = (d_w - 0.5 * d_r) / se
    if d_r > 0 and (z >= cfg.thermal_z or water):
        return "leak", d_w
    if z <= -cfg.thermal_z:
        ep.confirmed_offset = True
        return "meter_offset", d_w
    return "pending", d_w


def _event(t_ns: int, kind: str, severity: Severity, text: str, shelved: bool,
           **data: object) -> Event:
    if shelved and severity in ("warning", "alarm", "critical"):
        severity = "info"  # shelved: recorded, not annunciated
        data["shelved"] = True
    return Event(t_ns=t_ns, source=SOURCE, kind=kind, severity=severity, text=text,
                 data=dict(data))


def _ew_moments(m1: float, m2: float, n: int, x: float, b: float) -> tuple[float, float]:
    """An exponentially weighted mean and mean square after ``x`` (weight ``b``); the first
    sample (``n == 0``) sets both."""
    if n == 0:
        return x, x * x
    return m1 + b * (x - m1), m2 + b * (x * x - m2)


def step(
    cfg: LeakConfig,
    st: DetectorState,
    t_ns: int,
    values: Mapping[str, float | None],
    quality: Mapping[str, str],
    est_leak_kg_s: float | None = None,
    est_leak_var: float | None = None,
) -> tuple[DetectorState, LeakOut]:
    """Process one tick (module docstring). ``est_leak_kg_s``/``est_leak_var``: the
    estimator's ``f`` and its variance for the same tick, when joined.

    Raises :class:`InputError` when ``t_ns`` is not after the previous tick.
    """
    if st.started and t_ns <= st.t_ns:
        raise InputError(f"leakage: tick t_ns {t_ns} is not after the previous {st.t_ns}")
    dt_s = (t_ns - st.t_ns) * 1e-9 if st.started else 0.0
    st.k += 1
    k = st.k
    events: list[Event] = []
    shelved = st.alarm.shelved(t_ns)

    # Demand and valve flow.
    u = usable_value(values, quality, "u_cmd")
    if u is not None:
        st.v_lag = u if st.u is None else lag_step(st.v_lag, u, dt_s, cfg.valve_lag_s)
        st.u = u
    elif st.u is not None:
        st.v_lag = lag_step(st.v_lag, st.u, dt_s, cfg.valve_lag_s)
    q_v = valve_flow(cfg.valve, st.v_lag) if st.u is not None else None

    # Meter health: bad/stale/missing quality, frozen reading.
    raw_m = values.get("m_spray")
    m = usable_value(values, quality, "m_spray")
    fault_now: str | None = None
    if m is None:
        qm = quality.get("m_spray", "good")
        fault_now = ("missing" if raw_m is None or qm in ("good", "substituted")
                     else "bad_quality" if qm == "bad" else qm)
    else:
        if st.last_m is None or abs(m - st.last_m) > cfg.frozen_tol_kg_s:
            st.changed_t_ns = t_ns
            st.unchanged_ticks = 0
            st.last_m = m
            st.qv_lo, st.qv_hi = math.inf, -math.inf
        else:
            st.unchanged_ticks += 1
        if q_v is not None:
            st.qv_lo, st.qv_hi = min(st.qv_lo, q_v), max(st.qv_hi, q_v)
        cut = cfg.meter_cutoff_kg_s
        at_cutoff = cut is not None and m <= cut and (q_v is None or q_v <= cut)
        still = t_ns - st.changed_t_ns
        if (st.unchanged_ticks >= cfg.frozen_min_ticks and not at_cutoff
                and still >= cfg.frozen_window_s * NS
                and (st.qv_hi - st.qv_lo >= cfg.frozen_move_kg_s
                     or still >= cfg.frozen_steady_s * NS)):
            fault_now = "frozen"
    if fault_now is not None:
        st.healthy_since_ns = None
        if st.fault is None:
            st.fault = fault_now
            st.s_hi = st.s_lo = 0.0
            st.raw_hi = st.raw_lo = False
            st.episode = None
            events.append(_event(t_ns, "leak.meter_fault", "warning",
                                 f"spray flow meter fault ({fault_now}): leak detection held",
                                 shelved, reason=fault_now))
        else:
            st.fault = fault_now
    elif st.fault is not None:
        if st.healthy_since_ns is None:
            st.healthy_since_ns = t_ns
        if t_ns - st.healthy_since_ns >= cfg.fault_clear_s * NS:
            events.append(_event(t_ns, "leak.meter_ok", "info",
                                 "spray flow meter healthy again: leak detection resumed",
                                 shelved, reason=st.fault))
            st.fault = None
            st.healthy_since_ns = None

    # Residuals.
    if m is not None:
        m -= st.zero  # the meter's zero (confirmed offsets, _rezero)
    r = m - q_v if (m is not None and q_v is not None) else None
    w_T = thermal_water(cfg, values, quality)
    r_T = w_T - q_v if (w_T is not None and q_v is not None) else None
    w_E = balance_water(st, values, quality) if len(st.e_buf) == st.n_buf else None
    e_E = m - w_E if (m is not None and w_E is not None and st.fault is None) else None
    if w_E is not None:
        g = 1.0 - math.exp(-max(dt_s, cfg.period_s) / cfg.thermal_window_s)
        st.w_E = w_E if st.k == 0 or st.w_E == 0.0 else st.w_E + g * (w_E - st.w_E)
    i = k % st.n_buf
    st.r_buf[i] = math.nan if (r is None or st.fault is not None) else r
    st.rT_buf[i] = math.nan if r_T is None else r_T
    st.e_buf[i] = math.nan if e_E is None else e_E

    # Clean-operation reference of the thermal residual (module docstring).
    if r is not None and st.fault is None:
        a = 1.0 - math.exp(-max(dt_s, cfg.period_s) / cfg.thermal_clean_tau_s)
        st.r_fast = r if st.r_fast is None else st.r_fast + a * (r - st.r_fast)
        clean = (st.episode is None and not st.raw_hi and not st.raw_lo
                 and abs(st.r_fast) <= st.nu / 3.0)
        if clean and (r_T is not None or e_E is not None):
            b = 1.0 - math.exp(-max(dt_s, cfg.period_s) / cfg.thermal_ref_s)
            if r_T is not None:
                st.ref_T, st.ref_T2 = _ew_moments(st.ref_T, st.ref_T2, st.ref_n, r_T, b)
                st.ref_n += 1
            if e_E is not None:
                st.ref_E, st.ref_E2 = _ew_moments(st.ref_E, st.ref_E2, st.ref_E_n, e_E, b)
                st.ref_E_n += 1

    # CUSUMs with hysteresis (held while the meter is faulted or the demand unknown).
    h = st.h
    if r is not None and st.fault is None:
        z = r
        if st.q_range is not None and q_v is not None:  # beyond the fitted range: the
            a = cfg.extrapolation_gain_error * max(q_v - st.q_range[1],  # curve's own error
                                                   st.q_range[0] - q_v, 0.0)
            if cfg.valve_band is not None:  # the installed characteristic's spread there
                a = max(a, cfg.band_sigmas * cfg.valve_band.sigma_at(st.v_lag))
            z = math.copysign(max(abs(r) - a, 0.0), r)
        z = min(max(z, -st.clip), st.clip)
        cap = cfg.cap_factor * h
        if st.s_hi == 0.0:
            st.onset_hi = (k, t_ns)
        if st.s_lo == 0.0:
            st.onset_lo = (k, t_ns)
        st.s_hi = min(max(0.0, st.s_hi + z - st.nu), cap)
        st.s_lo = min(max(0.0, st.s_lo - z - st.nu), cap)
        off = (1.0 - cfg.deadband_frac) * h
        st.raw_hi = st.s_hi >= h or (st.raw_hi and st.s_hi >= off)
        st.raw_lo = st.s_lo >= h or (st.raw_lo and st.s_lo >= off)

    # Episode: open on a raw deviation, follow the cause and the magnitude.
    ep = st.episode
    if ep is None and st.fault is None and (st.raw_hi or st.raw_lo):
        ep = st.episode = _open_episode(cfg, st, 1 if st.raw_hi else -1)
    thermal_leak: float | None = None
    if ep is not None:
        settle = round(cfg.thermal_settle_s / cfg.period_s)
        max_post = round(cfg.thermal_window_s / cfg.period_s)
        if k > ep.last_k:  # this tick is not yet in the magnitude (opened on an earlier tick)
            ep.last_k = k
            n_win = max(1, round(cfg.magnitude_window_s / cfg.period_s))
            # median of the residual since the onset, over the last window
            _magnitude(st, ep, max(ep.onset_k, k - n_win + 1), k + 1)
        cause, thermal_leak = _resolve(cfg, st, ep)
        if cause == "pending" and ((thermal_leak is None and r_T is None
                                    and k - ep.onset_k >= settle) or k - ep.onset_k > max_post):
            cause = "unresolved"  # no usable temperatures after the onset, or no decision yet
        if (ep.cause in ("pending", "unresolved") and cause != "pending") or (
                ep.cause == "meter_offset" and cause == "leak"):
            ep.cause = cause
        if (cfg.rezero_after_s is not None and ep.cause == "meter_offset"
                and ep.n_mag > 0 and not st.alarm.active
                and t_ns - ep.onset_t_ns >= cfg.rezero_after_s * NS
                and (ep.confirmed_offset if ep.side > 0 else _water_unchanged(cfg, st, ep))):
            d = ep.mag
            zero = _rezero(st, ep)
            ep = None
            events.append(_event(
                t_ns, "leak.meter_rezero", "info",
                f"spray flow meter offset {d:+.2f} kg/s held for {cfg.rezero_after_s:.0f} s, "
                f"the temperatures seeing the water unchanged: taken as the meter's zero "
                f"({zero:+.2f} kg/s in all); leak detection goes on on the corrected meter",
                shelved, offset_kg_s=d, zero_kg_s=zero))

    # Alarm: the leak condition is S+ raw; activation needs the cause to be a leak.
    ep_cause = ep.cause if ep is not None else None
    is_leak = ep is not None and ep.side > 0 and (
        ep_cause == "leak" or (ep_cause == "unresolved" and cfg.confirm_unresolved))
    condition = st.raw_hi and st.fault is None and ep is not None and ep.side > 0
    if st.fault is not None:
        trans = isa.update(cfg.alarm, st.alarm, t_ns, st.alarm.active, permit=False)
    else:
        trans = isa.update(cfg.alarm, st.alarm, t_ns, condition and ep_cause != "meter_offset",
                           permit=is_leak)

    # Magnitude.
    leak = 0.0
    offset: float | None = None
    if ep is not None:
        mag = ep.mag
        if ep.cause == "meter_offset" or ep.side < 0:
            offset = mag
        elif ep.offset_E != 0.0:  # a leak beside a meter offset: the water part
            offset = ep.offset_E
            leak = max(mag - ep.offset_E, 0.0)
        elif est_leak_kg_s is not None and est_leak_var is not None and math.isfinite(
                est_leak_kg_s) and ep.n_mag > 0:
            var_r = (1.2533 * cfg.sigma_lr) ** 2 / ep.n_mag  # variance of a median
            var_e = max(est_leak_var, 0.0) + cfg.estimator_bias_kg_s**2
            leak = max((mag / var_r + est_leak_kg_s / var_e) / (1.0 / var_r + 1.0 / var_e), 0.0)
        else:
            leak = max(mag, 0.0)
    if st.zero != 0.0:  # a zero taken out: the meter's offset in all, beside the residual
        offset = st.zero + (offset if offset is not None else 0.0)
    if st.alarm.annunciated and is_leak:
        st.last_cause = "leak"

    # Close the episode once the deviation has cleared and no alarm is active.
    if ep is not None and not st.raw_hi and not st.raw_lo and not st.alarm.active:
        st.episode = None

    # State and cause.
    cause_out: LeakCause
    if st.fault is not None:
        cause_out = "meter_fault"
    elif ep is not None:
        cause_out = ("meter_offset" if (ep.side < 0 or ep.cause == "meter_offset") else
                     "unresolved" if ep.cause == "unresolved" else "leak")
    elif st.alarm.annunciated:
        cause_out = st.last_cause
    elif st.zero != 0.0:  # the standing finding of a re-zeroed meter
        cause_out = "meter_offset"
    else:
        cause_out = "none"
    state_out: LeakState
    if st.alarm.annunciated:
        state_out = "confirmed"
    elif (ep is not None or st.zero != 0.0) and st.fault is None:
        state_out = "suspected"
    else:
        state_out = "normal"

    # Transition events.
    mag_txt = offset if offset is not None else leak
    for tr in trans:
        if tr == "activated":
            events.append(_event(t_ns, "leak.confirmed", "alarm",
                                 f"spray valve leak confirmed: {leak:.2f} kg/s", shelved,
                                 leak_kg_s=leak, onset_t_ns=ep.onset_t_ns if ep else None))
        elif tr == "returned":
            events.append(_event(t_ns, "leak.returned", "info",
                                 "leak condition cleared; alarm latched until acknowledged",
                                 shelved))
        elif tr == "cleared":
            events.append(_event(t_ns, "leak.cleared", "info", "leak alarm back to normal",
                                 shelved))
        elif tr == "unshelved":
            events.append(_event(t_ns, "leak.unshelved", "info", "leak alarm shelving expired",
                                 False))
    if state_out != st.prev_state or cause_out != st.prev_cause:
        if state_out == "suspected" and cause_out == "meter_offset" and (
                st.prev_cause != "meter_offset"):
            events.append(_event(t_ns, "leak.meter_offset", "warning",
                                 f"spray flow meter offset suspected: {mag_txt:+.2f} kg/s",
                                 shelved, offset_kg_s=mag_txt))
        elif state_out == "suspected" and cause_out == "unresolved" and (
                st.prev_cause != "unresolved"):
            events.append(_event(
                t_ns, "leak.unresolved", "warning",
                f"{mag_txt:.2f} kg/s of spray flow the valve does not explain: a leak, a "
                f"positioner zero error or a meter offset; the temperatures cannot tell "
                f"(a DSH outlet temperature would show whether it is water, the valve's "
                f"position feedback whether the valve is shut)", shelved, leak_kg_s=mag_txt,
                candidates=["leak", "positioner_zero", "meter_offset"],
                resolve_by=["T_dsh_out", "valve position feedback"]))
        elif state_out == "suspected" and st.prev_state == "normal":
            events.append(_event(t_ns, "leak.suspected", "warning",
                                 f"spray valve leak suspected: {mag_txt:.2f} kg/s", shelved,
                                 leak_kg_s=mag_txt))
        elif state_out == "normal" and st.prev_state == "suspected" and st.fault is None:
            events.append(_event(t_ns, "leak.normal", "info", "spray flow residual normal",
                                 shelved))
    st.prev_state = state_out
    st.prev_cause = cause_out
    st.started = True
    st.t_ns = t_ns

    stat = max(st.s_hi, st.s_lo)
    cands, resolve = _candidates(cfg, values, quality, ep, cause_out)
    leak_se = None
    if ep is not None and ep.side > 0 and cause_out in ("leak", "unresolved"):
        band = cfg.valve_band.sigma_at(st.v_lag) if cfg.valve_band is not None else 0.0
        leak_se = math.hypot(band, 1.2533 * cfg.sigma_lr / math.sqrt(max(ep.n_mag, 1)))
    status = LeakStatus(
        t_ns=t_ns,
        residual_kg_s=r,
        leak_kg_s=float(leak),
        statistic=stat,
        state=state_out,
        cause=cause_out,
        threshold=h,
        latched=st.alarm.latched,
        acknowledged=st.alarm.acked and st.alarm.active,
        shelved=st.alarm.shelved(t_ns),
        meter_offset_kg_s=offset,
        onset_t_ns=ep.onset_t_ns if ep is not None else st.zero_onset_t_ns,
        thermal_leak_kg_s=thermal_leak,
        cause_resolved=(ep.cause in ("leak", "meter_offset") if ep is not None
                        else st.zero != 0.0),
        fault=st.fault,
        raw_active=st.raw_hi or st.raw_lo,
        leak_se_kg_s=leak_se,
        candidates=cands,
        resolve_by=resolve,
    )
    return st, LeakOut(status, tuple(events))


def _candidates(cfg: LeakConfig, values: Mapping[str, float | None],
                quality: Mapping[str, str], ep: _Episode | None, cause: str
                ) -> tuple[list[str] | None, list[str] | None]:
    """What a positive deviation may be, and what would tell: water the temperatures did not
    see is a meter offset, water they saw a leak through the seat or a positioner whose zero
    is off (the valve not quite shut at zero demand), which only the valve's position
    feedback (or a stroke test) tells apart."""
    if ep is None or ep.side <= 0 or cause not in ("leak", "unresolved"):
        return None, None
    if cause == "unresolved" or ep.cause != "leak":
        need = [s for s in ("T_dsh_out", "T_dsh_in", "T_spray")
                if usable_value(values, quality, s) is None]
        if not need:
            need = ["T_dsh_out"]
        return (["leak", "positioner_zero", "meter_offset"],
                [*need, "valve position feedback"])
    return ["leak", "positioner_zero"], ["valve position feedback"]


def acknowledge(cfg: LeakConfig, st: DetectorState, t_ns: int
                ) -> tuple[DetectorState, list[Event]]:
    """Operator acknowledgement of the leak alarm (the leak/ack queryable)."""
    ev = [_event(t_ns, f"leak.{kind}", "info",
                 "leak alarm acknowledged" if kind == "acknowledged" else
                 "leak alarm back to normal", False) for kind in isa.acknowledge(st.alarm)]
    return st, ev


def shelve(cfg: LeakConfig, st: DetectorState, t_ns: int, until_t_ns: int
           ) -> tuple[DetectorState, list[Event]]:
    """Shelve the leak alarm until ``until_t_ns`` (at most ``alarm.max_shelve_s``)."""
    kinds = isa.shelve(cfg.alarm, st.alarm, t_ns, until_t_ns)
    ev = [_event(t_ns, "leak.shelved", "info", "leak alarm shelved", False,
                 until_t_ns=st.alarm.shelved_until_ns) for _ in kinds]
    return st, ev


def unshelve(cfg: LeakConfig, st: DetectorState, t_ns: int
             ) -> tuple[DetectorState, list[Event]]:
    """End shelving now."""
    ev = [_event(t_ns, "leak.unshelved", "info", "leak alarm unshelved", False)
          for _ in isa.unshelve(st.alarm)]
    return st, ev
