"""PlayerClock on a manual clock: the pacing equation, pause, rate change, jump."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.transport.clock import ManualClock, PlayerClock

S = 1_000_000_000


@given(st.floats(0.01, 1000.0), st.integers(0, 10**6))
def test_due_time_is_sim_offset_over_rate(rate: float, offset_s: int) -> None:
    clock = ManualClock(start_ns=5 * S)
    pc = PlayerClock(clock, rate)
    pc.start(1_000 * S)
    # steady(t) = ref_steady + (t - ref_sim) / rate
    assert pc.wait_s(1_000 * S + offset_s * S) == pytest.approx(offset_s / rate, rel=1e-9,
                                                                 abs=2e-9)
    clock.advance(offset_s / rate)
    assert abs(pc.now_sim_ns() - (1_000 + offset_s) * S) <= rate * 2 + 1


def test_pause_resume_rate_and_jump() -> None:
    clock = ManualClock()
    pc = PlayerClock(clock, 2.0)
    pc.start(100 * S)
    clock.advance(10)  # 10 s at 2x: 20 s simulated
    assert pc.now_sim_ns() == 120 * S
    pc.pause()
    clock.advance(50)
    assert pc.now_sim_ns() == 120 * S and pc.wait_s(121 * S) == float("inf")
    pc.resume()
    assert pc.wait_s(121 * S) == pytest.approx(0.5)
    pc.set_rate(10.0)
    clock.advance(1)
    assert pc.now_sim_ns() == 130 * S
    pc.jump(500 * S)
    assert pc.now_sim_ns() == 500 * S and pc.wait_s(510 * S) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        pc.set_rate(0)


def test_manual_clock_sleep_advances_and_records() -> None:
    clock = ManualClock(start_ns=0, wall_start_ns=7 * S)
    clock.sleep(0.25)
    clock.sleep(-1)
    assert clock.monotonic_ns() == S // 4 and clock.wall_ns() == 7 * S + S // 4
    assert clock.sleeps == [0.25, -1]
