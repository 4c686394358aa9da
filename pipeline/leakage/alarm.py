"""Alarm state machine in the manner of ANSI/ISA-18.2 (alarm management), pure.

States (ISA-18.2 figure "alarm state transition diagram")::

    NORMAL ──condition held on_delay──► UNACK (active, unacknowledged)
    UNACK ──acknowledge──► ACKED (active, acknowledged)
    UNACK ──condition absent off_delay──► RTN_UNACK (latched: still annunciated)
    ACKED ──condition absent off_delay──► NORMAL
    RTN_UNACK ──acknowledge──► NORMAL          (non-latching alarms skip RTN_UNACK)
    any ──shelve(until)──► shelved: annunciation suppressed until ``until`` (time-limited,
                            at most ``max_shelve_s``), the condition still tracked

On-delay: the condition must be present continuously for ``on_delay_s`` (and activation
*permitted*, see :func:`update`) before the alarm activates; off-delay: it must be absent
continuously for ``off_delay_s`` before the alarm returns. The deadband lives with the
condition (the detector's hysteresis on its statistic).
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.errors import ConfigError

NS = 1_000_000_000


@dataclass(frozen=True)
class AlarmConfig:
    """Alarm timing and latching."""

    on_delay_s: float = 15.0  # condition present this long before the alarm activates [s]
    off_delay_s: float = 30.0  # condition absent this long before the alarm returns [s]
    latching: bool = True  # after return to normal, stay annunciated until acknowledged
    max_shelve_s: float = 8 * 3600.0  # longest shelving an operator may ask for [s]

    def __post_init__(self) -> None:
        if self.on_delay_s < 0 or self.off_delay_s < 0 or self.max_shelve_s <= 0:
            raise ConfigError("alarm: delays must be >= 0 and max_shelve_s > 0")


@dataclass(slots=True)
class AlarmState:
    """Alarm memory (mutable; owned by one detector state)."""

    active: bool = False  # alarm condition after on/off delays
    acked: bool = True  # False while an activation waits for acknowledgement
    cond_since_ns: int | None = None  # condition continuously present since [UTC ns]
    clear_since_ns: int | None = None  # condition continuously absent since, while active
    shelved_until_ns: int | None = None  # annunciation suppressed until [UTC ns]

    @property
    def annunciated(self) -> bool:
        """Shown to the operator (before shelving): active, or returned but not acknowledged."""
        return self.active or not self.acked

    @property
    def latched(self) -> bool:
        """Returned to normal but held until acknowledged (RTN_UNACK)."""
        return not self.active and not self.acked

    def shelved(self, t_ns: int) -> bool:
        return self.shelved_until_ns is not None and t_ns < self.shelved_until_ns


def update(cfg: AlarmConfig, st: AlarmState, t_ns: int, condition: bool, permit: bool = True
           ) -> list[str]:
    """Advance the alarm to ``t_ns`` with the raw ``condition``; returns transition kinds
    among ``activated``, ``returned`` (latched, waiting for ack), ``cleared``, ``unshelved``.

    ``permit``: activation allowed now (the detector withholds it until the cause is known);
    the on-delay runs on ``condition`` alone, so a late permit activates at once.
    """
    out: list[str] = []
    if st.shelved_until_ns is not None and t_ns >= st.shelved_until_ns:
        st.shelved_until_ns = None
        out.append("unshelved")
    if condition:
        st.clear_since_ns = None
        if st.cond_since_ns is None:
            st.cond_since_ns = t_ns
        if not st.active and permit and t_ns - st.cond_since_ns >= cfg.on_delay_s * NS:
            st.active = True
            st.acked = False
            out.append("activated")
    else:
        st.cond_since_ns = None
        if st.active:
            if st.clear_since_ns is None:
                st.clear_since_ns = t_ns
            if t_ns - st.clear_since_ns >= cfg.off_delay_s * NS:
                st.active = False
                st.clear_since_ns = None
                if not cfg.latching:
                    st.acked = True
                out.append("cleared" if st.acked else "returned")
    return out


def acknowledge(st: AlarmState) -> list[str]:
    """Operator acknowledgement: ``acknowledged``, plus ``cleared`` when it was latched."""
    if st.acked:
        return []
    st.acked = True
    return ["acknowledged"] if st.active else ["acknowledged", "cleared"]


def shelve(cfg: AlarmConfig, st: AlarmState, t_ns: int, until_t_ns: int) -> list[str]:
    """Suppress annunciation until ``until_t_ns`` (capped at ``t_ns + max_shelve_s``)."""
    until = min(int(until_t_ns), t_ns + int(cfg.max_shelve_s * NS))
    if until <= t_ns:
        return []
    st.shelved_until_ns = until
    return ["shelved"]


def unshelve(st: AlarmState) -> list[str]:
    if st.shelved_until_ns is None:
        return []
    st.shelved_until_ns = None
    return ["unshelved"]
