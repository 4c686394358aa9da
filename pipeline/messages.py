"""Message types on the bus (DESIGN section 3), as msgspec structs.

Each type's JSON encoding is the payload published on its key expression and recorded in
MCAP. ``schemas/*.json`` is generated from these types (``python -m schemas.generate``) and a
test keeps the two equal. Fields marked *required* are the contract of DESIGN section 3;
the rest are extensions (optional for readers, always written by us).

Conventions: ``t_ns`` is UTC nanoseconds of the plant sample the message derives from
(event time, never wall time); ``seq`` counts messages of one stream from 0, contiguous;
JSON has no NaN, so missing numbers are ``null``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, TypeVar

import msgspec

Quality = Literal["good", "bad", "questionable", "substituted", "stale"]
LeakState = Literal["normal", "suspected", "confirmed"]
LeakCause = Literal["none", "leak", "meter_offset", "meter_fault", "unresolved"]
Mode = Literal["shadow", "active", "twin"]
ControllerKind = Literal["proposed", "baseline", "ff"]
Severity = Literal["debug", "info", "warning", "alarm", "critical"]


class _Msg(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    """Base: keyword-only, unknown fields ignored on decode (other tools may add fields)."""


class RawPoint(_Msg):
    """One historian row as read (``hrsg/<unit>/raw``)."""

    t_ns: int  # required: row timestamp, UTC ns
    tag: str  # required: plant tag as in the export
    signal: str  # required: canonical signal the tag maps to
    value: float | None  # required: value in canonical units; null for bad/digital states
    status: str  # required: status/quality text as exported ("Good", "I/O Timeout", ...)
    seq: int = 0  # position in the raw stream, contiguous from 0
    line: int = 0  # 1-based line (CSV) or row (Parquet) in the input file; 0 when unknown
    raw_value: float | None = None  # value before unit conversion
    text: str | None = None  # digital-state text when the value was not a number


class PlantSample(_Msg):
    """One resampled tick (``hrsg/<unit>/sample``)."""

    t_ns: int  # required
    seq: int  # required: tick number from the start of the replay, contiguous
    values: dict[str, float | None]  # required: canonical signal -> value (null when unknown)
    quality: dict[str, Quality]  # required: canonical signal -> quality
    source: str = "replay"  # replay | plant | tail | live


class StateEstimate(_Msg):
    """Kalman-filter state estimate (``hrsg/<unit>/estimate``)."""

    t_ns: int  # required
    x1: float  # required: SH outlet temperature estimate, degC
    x2: float  # required: DSH outlet temperature estimate, degC
    leak_kg_s: float  # required: leak estimate f >= 0, kg/s
    var: dict[str, float]  # required: posterior variances, keys x1, x2, leak_kg_s
    nis: float | None  # required: normalised innovation squared of the update; null if none
    seq: int = 0
    nis_dof: int = 0  # measurements used in the update (chi-square degrees of freedom)
    innovation: dict[str, float] = msgspec.field(default_factory=dict)  # measured - predicted
    rejected: list[str] = msgspec.field(default_factory=list)  # measurements gated out
    skipped: list[str] = msgspec.field(default_factory=list)  # measurements bad/stale/missing
    inflated: list[str] = msgspec.field(default_factory=list)  # accepted after persistent
    # rejection, their state variance inflated (a step change, e.g. a leak starting)
    reinitialised: bool = False  # the filter (re)started from the measurements on this tick


class LeakStatus(_Msg):
    """Spray-valve leakage detector output (``hrsg/<unit>/leak``)."""

    t_ns: int  # required
    residual_kg_s: float | None  # required: m_spray - valve_flow(u_cmd), kg/s
    leak_kg_s: float  # required: leak magnitude estimate, kg/s
    statistic: float  # required: CUSUM/GLR decision statistic
    state: LeakState  # required
    cause: LeakCause  # required
    seq: int = 0
    threshold: float = 0.0  # decision threshold of ``statistic``
    latched: bool = False  # alarm latched, waiting for acknowledgement
    acknowledged: bool = False
    shelved: bool = False
    meter_offset_kg_s: float | None = None  # flow-meter offset estimate when cause says so
    onset_t_ns: int | None = None  # estimated start of the present deviation (CUSUM), UTC ns
    thermal_leak_kg_s: float | None = None  # extra water implied by the DSH mixing balance
    cause_resolved: bool = False  # temperatures told leak from meter offset
    fault: str | None = None  # meter fault reason: bad_quality, missing, frozen
    raw_active: bool = False  # alarm condition before on/off delays and latching
    # Extensions (issue 15):
    leak_se_kg_s: float | None = None  # standard error of leak_kg_s: the valve curve's
    #                                    extrapolation band at the demand, and the noise
    candidates: list[str] | None = None  # what the deviation may be (cause unresolved or
    #                                      water unconfirmed): leak, positioner_zero,
    #                                      meter_offset
    resolve_by: list[str] | None = None  # measurements that would tell the candidates apart


class Gains(_Msg):
    """PINN-adapted controller gains (``hrsg/<unit>/gains``)."""

    t_ns: int  # required
    kp: float  # required: proportional gain, (kg/s)/degC
    ki: float  # required: integral gain, (kg/s)/(degC s)
    kff: float  # required: feedforward gain on T_gt - T_gt0, (kg/s)/degC
    loss: float | None  # required: last adaptation loss; null before the first step
    weight_norm: float  # required: L2 norm of the network's weights
    weight_max_abs: float  # required: largest |weight| (bounded by 1)
    adapting: bool  # required: an adaptation step ran on this tick's window
    seq: int = 0
    tracking_loss: float | None = None
    physics_loss: float | None = None
    lyapunov_v: float | None = None  # V = e^2/2 + |theta - theta0|^2/2
    frozen: bool = False  # inputs bad (gains held) or nothing valid to learn from
    reason: str | None = None  # why frozen, null when not
    steps: int = 0  # adaptation steps since the start


class ControlCommand(_Msg):
    """Controller output (``hrsg/<unit>/command``); advisory unless mode is active."""

    t_ns: int  # required
    u_kg_s: float  # required: spray demand, kg/s, in [0, u_max]
    p: float  # required: proportional term, kg/s
    i: float  # required: integral term, kg/s
    ff: float  # required: feedforward term, kg/s
    saturated: bool  # required
    mode: Mode  # required
    controller: ControllerKind  # required
    seq: int = 0
    e_c: float | None = None  # control error T_sh_out - setpoint, degC
    dcs_u_kg_s: float | None = None  # what the DCS commanded on this tick (shadow compare)
    leak_comp_kg_s: float = 0.0  # leak subtracted from the demand
    frozen: bool = False  # watchdog: inputs stale or bad, output held
    reason: str | None = None  # why frozen (watchdog), null when not
    gated: bool = False  # the law's cut-off (e <= -cutoff) forced the demand to 0
    rate_limited: bool = False  # the output rate limit changed the demand
    kp: float | None = None  # gains used on this tick: (kg/s)/degC
    ki: float | None = None  # (kg/s)/(degC s)
    kff: float | None = None  # (kg/s)/degC
    # The output characterizer's level c(u_kg_s) where one maps the law's level to the
    # valve demand (a valve steeper than the gains', docs/control-pinn.md): p, i, ff and
    # leak_comp_kg_s are then in units of this level (kg/s of the gains' valve), not of
    # demand. null: no characterizer, the terms are in demand units.
    level_kg_s: float | None = None


class Event(_Msg):
    """Something worth a line in the timeline (``hrsg/<unit>/event``)."""

    t_ns: int  # required: event time (plant time of the tick it concerns)
    source: str  # required: service name
    kind: str  # required: short machine-readable kind, e.g. "leak.confirmed"
    severity: Severity  # required
    text: str  # required: one human-readable line
    seq: int = 0
    data: dict[str, Any] = msgspec.field(default_factory=dict)


class Heartbeat(_Msg):
    """Service health (``hrsg/<unit>/health/<service>``), beside its liveliness token."""

    service: str  # required
    status: str  # required: starting | running | stalled | stopping | error
    processed: int  # required: messages processed since start
    dropped: int  # required: messages counted as lost or rejected
    t_ns: int = 0  # event time of the last processed tick
    seq: int = 0
    wall_ns: int = 0  # wall clock when sent (health only; not part of reproducible data)
    pid: int = 0
    detail: dict[str, Any] = msgspec.field(default_factory=dict)


MESSAGE_TYPES: tuple[type[_Msg], ...] = (
    RawPoint,
    PlantSample,
    StateEstimate,
    LeakStatus,
    Gains,
    ControlCommand,
    Event,
    Heartbeat,
)

M = TypeVar("M", bound=_Msg)

_encoder = msgspec.json.Encoder()
_decoders: dict[type[Any], msgspec.json.Decoder[Any]] = {
    t: msgspec.json.Decoder(t) for t in MESSAGE_TYPES
}


# JSON bytes of a message (the bus payload): the encoder's own method, no Python frame
# between (once per message on every stream).
encode: Callable[[_Msg], bytes] = _encoder.encode


def decode(data: bytes | memoryview, type_: type[M]) -> M:
    """Decode JSON bytes into ``type_``; raises ``msgspec.ValidationError``/``DecodeError``."""
    result: M = _decoders[type_].decode(data)
    return result
