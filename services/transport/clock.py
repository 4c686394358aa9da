"""Clocks, injected into services so tests drive time (idea of rosbag2's PlayerClock).

- :class:`WallClock`: the real steady clock (``time.monotonic_ns``), wall time and sleep.
- :class:`ManualClock`: time moves only when a test advances it, or when a service sleeps
  (``sleep`` advances the clock at once and records the call), so paced replays run in
  microseconds and are checked exactly.
- :class:`PlayerClock`: maps simulated (plant) time to the steady clock at a rate, with
  pause, resume, rate change and jump, all re-anchoring the mapping:

      steady_ns(t_sim) = ref_steady_ns + (t_sim - ref_sim_ns) / rate
      sim_ns(now)      = ref_sim_ns + (now - ref_steady_ns) * rate     (ref_sim_ns if paused)
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def monotonic_ns(self) -> int: ...  # steady clock for pacing and timers [ns]
    def wall_ns(self) -> int: ...  # UTC wall clock [ns], health data only
    def sleep(self, seconds: float) -> None: ...


class WallClock:
    """The machine's clocks."""

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def wall_ns(self) -> int:
        return time.time_ns()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class ManualClock:
    """A clock that moves only when told. ``sleep(s)`` advances it by ``s`` immediately."""

    def __init__(self, start_ns: int = 0, wall_start_ns: int = 1_700_000_000_000_000_000) -> None:
        self._lock = threading.Lock()
        self._t_ns = start_ns  # steady time [ns]
        self._wall0_ns = wall_start_ns - start_ns  # wall = steady + this
        self.sleeps: list[float] = []  # every sleep requested [s]

    def monotonic_ns(self) -> int:
        with self._lock:
            return self._t_ns

    def wall_ns(self) -> int:
        with self._lock:
            return self._t_ns + self._wall0_ns

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._t_ns += round(seconds * 1e9)

    def sleep(self, seconds: float) -> None:
        with self._lock:
            self.sleeps.append(seconds)
            if seconds > 0:
                self._t_ns += round(seconds * 1e9)


class PlayerClock:
    """Simulated time played against a steady clock at ``rate`` (1 = real time)."""

    def __init__(self, clock: Clock, rate: float = 1.0) -> None:
        if not rate > 0:
            raise ValueError(f"rate must be > 0, not {rate}")
        self._clock = clock
        self._rate = float(rate)  # simulated seconds per steady second
        self._ref_sim_ns = 0  # simulated time at the anchor [ns]
        self._ref_steady_ns = clock.monotonic_ns()  # steady time at the anchor [ns]
        self._paused = False

    @property
    def rate(self) -> float:
        return self._rate

    @property
    def paused(self) -> bool:
        return self._paused

    def start(self, sim_ns: int) -> None:
        """Anchor: simulated time ``sim_ns`` is now."""
        self._ref_sim_ns = sim_ns
        self._ref_steady_ns = self._clock.monotonic_ns()

    def now_sim_ns(self) -> int:
        if self._paused:
            return self._ref_sim_ns
        dt = self._clock.monotonic_ns() - self._ref_steady_ns
        return self._ref_sim_ns + round(dt * self._rate)

    def steady_ns(self, sim_ns: int) -> int:
        """Steady time at which simulated time ``sim_ns`` is due (as if not paused)."""
        return self._ref_steady_ns + round((sim_ns - self._ref_sim_ns) / self._rate)

    def wait_s(self, sim_ns: int) -> float:
        """Seconds of steady time until ``sim_ns`` is due; <= 0 when due; inf when paused."""
        if self._paused:
            return float("inf")
        return (self.steady_ns(sim_ns) - self._clock.monotonic_ns()) / 1e9

    def set_rate(self, rate: float) -> None:
        if not rate > 0:
            raise ValueError(f"rate must be > 0, not {rate}")
        self._reanchor()
        self._rate = float(rate)

    def pause(self) -> None:
        if not self._paused:
            self._reanchor()
            self._paused = True

    def resume(self) -> None:
        if self._paused:
            self._ref_steady_ns = self._clock.monotonic_ns()
            self._paused = False

    def jump(self, sim_ns: int) -> None:
        """Simulated time becomes ``sim_ns`` now (seek)."""
        self._ref_sim_ns = sim_ns
        self._ref_steady_ns = self._clock.monotonic_ns()

    def _reanchor(self) -> None:
        self._ref_sim_ns = self.now_sim_ns()
        self._ref_steady_ns = self._clock.monotonic_ns()
