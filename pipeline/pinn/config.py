"""Configuration of the PINN gain adapter (network, loss, online adaptation). No torch here.

Every field is commented with its unit. The model parameters the PINN's physics uses are a
:class:`pipeline.plant.model.PaperParams` (``params``), by default the paper's; ``hrsg fit``
identifies better ones for a plant.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from pipeline.plant.model import PaperParams

N_FEATURES = 8  # network inputs (pipeline.pinn.features)
N_CORRECTION = 5  # learned model-correction parameters (pipeline.pinn.model)


@dataclass(frozen=True)
class PinnConfig:
    """PINN gain adapter. Units in the comments; sentinels named."""

    # --- network: inputs -> 3 x 12 tanh -> (Kp, Ki, Kff) squashed into [lo, hi] --------------
    hidden: int = 12  # units per hidden layer [-]
    layers: int = 3  # hidden layers [-]
    kp_range: tuple[float, float] = (0.1, 1.2)  # safe range of Kp [(kg/s)/degC]
    ki_range: tuple[float, float] = (0.001, 0.02)  # safe range of Ki [(kg/s)/(degC s)]
    kff_range: tuple[float, float] = (0.0, 0.3)  # safe range of Kff [(kg/s)/degC]
    kp0: float = 0.45  # gains of the untrained network (output biases) [(kg/s)/degC]
    ki0: float = 0.006  # [(kg/s)/(degC s)]
    kff0: float = 0.12  # [(kg/s)/degC]
    weight_bound: float = 1.0  # every parameter projected to |theta| <= this [-] (paper: 1)
    # --- features (pipeline.pinn.features): normalisation scales ----------------------------
    delay_s: float = 30.0  # "delayed" inputs are taken this long before the current tick [s]
    resid_avg_s: float = 10.0  # model residual features are averaged over this long [s]
    scale_T_gt_c: float = 20.0  # T_gt - t_gt0_c [degC]
    scale_dT_gt_c: float = 5.0  # T_gt change over delay_s [degC]
    scale_e_c: float = 5.0  # SH error and its change over delay_s [degC]
    scale_du_kg_s: float = 2.0  # spray change over delay_s [kg/s]
    scale_resid_c: float = 0.2  # one-tick model residual per second of tick [degC/s]
    # --- the law the network tunes (should equal the controller's config) -------------------
    t_gt0_c: float = 600.0  # feedforward reference [degC]
    u_max_kg_s: float = 10.0  # spray limit [kg/s]
    rate_kg_s2: float = 0.5  # output rate limit [kg/s per s]
    tt_s: float = 10.0  # anti-windup back-calculation time constant [s]
    cutoff_c: float = 3.0  # u = 0 when e <= -cutoff_c [degC]; math.inf = never
    leak_comp: bool = True  # the law subtracts the leak estimate
    setpoint_c: float | None = None  # fixed setpoint [degC]; None = the tick's T_sp
    # --- physics: the paper's model with a learned correction -------------------------------
    params: PaperParams = field(default_factory=PaperParams)  # model parameters
    valve_demand: tuple[float, ...] = (0.0, 10.0)  # valve curve: demand breakpoints [kg/s]
    valve_flow: tuple[float, ...] = (0.0, 10.0)  # valve curve: flow at them [kg/s]
    spray_delay_s: float = 0.0  # transport + actuator delay of the spray's effect [s]
    physics_horizon_s: float = 16.0  # the physics residual predicts this far ahead [s]
    #                                  (a power of two in ticks is cheapest)
    corr_heat: float = 500.0  # heat-pickup bias per unit of correction [kg/s degC]
    corr_dsh_c: float = 20.0  # DSH mixing bias per unit of correction [degC]
    T_spray_default_c: float = 165.0  # spray water temperature when not measured [degC]
    # --- loss = tracking + mu * physics ------------------------------------------------------
    mu: float = 1.0  # weight of the physics residual [-]
    horizon_steps: int = 8  # closed-loop rollout steps [-]
    rollout_dt_s: float = 15.0  # rollout step [s] (exact integration, any step is stable)
    du_weight: float = 0.05  # weight of the spray-move penalty in the tracking loss [-]
    gain_weight: float = 0.01  # pull of the gains toward (kp0, ki0, kff0), normalised [-]
    # --- online adaptation -------------------------------------------------------------------
    period_s: float = 1.0  # tick [s]
    window_s: float = 400.0  # sliding window of history the loss is evaluated on [s]
    window_stride_s: float = 30.0  # spacing of the rollout windows inside it [s]
    adapt_every: int = 60  # one Adam step every this many ticks [-]; 0 = never adapt
    lr: float = 2e-3  # Adam learning rate (online) [-]
    grad_clip: float = 1.0  # gradient-norm clip [-]
    gain_tau_s: float = 120.0  # low-pass on the published gains [s]; 0 = none. Slower than
    #                            the loop (~100 s), so the scheduling cannot close a fast
    #                            nonlinear loop (20 s gave a 0.8 degC limit cycle at low load)
    seed: int = 0  # initial weights (torch.Generator) [-]

    def __post_init__(self) -> None:
        for name in ("kp_range", "ki_range", "kff_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
                raise ValueError(f"{name} must be 0 <= lo < hi, got {(lo, hi)}")
        for name, lo_hi, v in (
            ("kp0", self.kp_range, self.kp0),
            ("ki0", self.ki_range, self.ki0),
            ("kff0", self.kff_range, self.kff0),
        ):
            if not lo_hi[0] <= v <= lo_hi[1]:
                raise ValueError(f"{name} = {v} outside its range {lo_hi}")
        if self.hidden < 1 or self.layers < 1 or self.horizon_steps < 1:
            raise ValueError("hidden, layers and horizon_steps must be >= 1")
        if not self.weight_bound > 0 or not self.period_s > 0 or not self.rollout_dt_s > 0:
            raise ValueError("weight_bound, period_s and rollout_dt_s must be > 0")
        if len(self.valve_demand) != len(self.valve_flow) or len(self.valve_demand) < 2:
            raise ValueError("valve curve needs two or more (demand, flow) points")
        if self.window_ticks < self.min_window_ticks:
            raise ValueError(
                f"window_s = {self.window_s} s is shorter than one rollout plus the delays "
                f"({self.min_window_ticks * self.period_s:g} s)"
            )

    # --- derived sizes, in ticks ---------------------------------------------------------------
    @property
    def delay_ticks(self) -> int:
        return max(1, round(self.delay_s / self.period_s))

    @property
    def physics_ticks(self) -> int:
        return max(1, round(self.physics_horizon_s / self.period_s))

    @property
    def resid_ticks(self) -> int:
        return max(1, round(self.resid_avg_s / self.period_s))

    @property
    def stride_ticks(self) -> int:
        """Ticks per rollout step."""
        return max(1, round(self.rollout_dt_s / self.period_s))

    @property
    def spray_delay_ticks(self) -> int:
        return max(0, round(self.spray_delay_s / self.period_s))

    @property
    def spray_delay_steps(self) -> int:
        """The spray delay in rollout steps."""
        return max(0, round(self.spray_delay_s / (self.stride_ticks * self.period_s)))

    @property
    def window_ticks(self) -> int:
        return max(2, round(self.window_s / self.period_s))

    @property
    def window_stride_ticks(self) -> int:
        return max(1, round(self.window_stride_s / self.period_s))

    @property
    def rollout_ticks(self) -> int:
        """Ticks one rollout covers."""
        return self.horizon_steps * self.stride_ticks

    @property
    def lead_ticks(self) -> int:
        """History a rollout window needs before its start (features and spray delay)."""
        return max(self.delay_ticks + self.resid_ticks,
                   self.spray_delay_steps * self.stride_ticks)

    @property
    def first_start(self) -> int:
        """Earliest row a rollout window may start at: its lead-in, plus the spray delay so
        that the water of every row it spans follows from demands inside the series."""
        return self.lead_ticks + self.spray_delay_ticks

    @property
    def min_window_ticks(self) -> int:
        return self.first_start + self.rollout_ticks + 1

    @property
    def n_weights(self) -> int:
        """Parameters of the network plus the model correction."""
        n_in, h = N_FEATURES, self.hidden
        return (n_in * h + h) + (self.layers - 1) * (h * h + h) + (h * 3 + 3) + N_CORRECTION

    # --- TOML round trip -----------------------------------------------------------------------
    def as_dict(self) -> dict[str, Any]:
        """Plain data (for checkpoints and TOML): tuples as lists, params as a table."""
        d = asdict(self)
        d["params"] = self.params.as_dict()
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PinnConfig:
        """Inverse of :meth:`as_dict`; unknown keys are an error (ValueError)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown PINN option(s): {', '.join(unknown)}")
        kw: dict[str, Any] = {}
        for k, v in data.items():
            if k == "params":
                kw[k] = v if isinstance(v, PaperParams) else PaperParams.from_dict(dict(v))
            elif isinstance(v, list):
                kw[k] = tuple(float(x) for x in v)
            else:
                kw[k] = v
        return cls(**kw)


def for_period(cfg: PinnConfig, period_s: float) -> PinnConfig:
    """``cfg`` at another tick period, its times kept: one Adam step as often in seconds
    (``adapt_every`` ticks rescaled), and the history window widened where one rollout and
    its lead-in no longer fit in it. Every other size is already in seconds."""
    if not period_s > 0:
        raise ValueError(f"period_s must be > 0, got {period_s}")
    if period_s == cfg.period_s:
        return cfg
    from dataclasses import replace

    every = cfg.adapt_every
    if every > 0:
        every = max(1, round(every * cfg.period_s / period_s))
    probe = replace(cfg, period_s=period_s, adapt_every=every, window_s=1e12)
    need = (probe.min_window_ticks + 1) * period_s  # one rollout and its lead-in, in seconds
    return replace(probe, window_s=max(cfg.window_s, need))
