"""ISA-18.2 alarm state machine: on/off delays, latching, acknowledgement, shelving."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.leakage.alarm import AlarmConfig, AlarmState, acknowledge, shelve, unshelve, update

S = 1_000_000_000
CFG = AlarmConfig(on_delay_s=5.0, off_delay_s=10.0, latching=True, max_shelve_s=3600.0)


def _run(cfg: AlarmConfig, st: AlarmState, conds: list[bool], t0: int = 0,
         permit: bool = True) -> list[tuple[int, str]]:
    out = []
    for i, c in enumerate(conds):
        out += [(t0 + i, kind) for kind in update(cfg, st, (t0 + i) * S, c, permit)]
    return out


def test_on_delay_filters_short_conditions() -> None:
    st = AlarmState()
    assert _run(CFG, st, [True] * 5 + [False]) == []  # 4 s present < 5 s on-delay
    assert not st.active
    tr = _run(CFG, st, [True] * 7, t0=10)
    assert tr == [(15, "activated")]  # present since t=10, active at t=15


def test_off_delay_then_latched_until_acknowledged() -> None:
    st = AlarmState()
    _run(CFG, st, [True] * 6)
    assert st.active and not st.acked and st.annunciated
    # Condition gone for 9 s, back, gone again: the off-delay restarts.
    tr = _run(CFG, st, [False] * 9 + [True] + [False] * 11, t0=6)
    assert tr == [(26, "returned")]
    assert st.latched and st.annunciated and not st.active
    assert acknowledge(st) == ["acknowledged", "cleared"]
    assert not st.annunciated
    assert acknowledge(st) == []


def test_acknowledged_active_alarm_clears_on_return() -> None:
    st = AlarmState()
    _run(CFG, st, [True] * 6)
    assert acknowledge(st) == ["acknowledged"]
    assert st.active and st.acked
    tr = _run(CFG, st, [False] * 11, t0=6)
    assert tr == [(16, "cleared")]
    assert not st.annunciated


def test_non_latching_alarm_resets_on_return() -> None:
    cfg = AlarmConfig(on_delay_s=0.0, off_delay_s=0.0, latching=False)
    st = AlarmState()
    assert _run(cfg, st, [True, False]) == [(0, "activated"), (1, "cleared")]
    assert not st.annunciated


def test_permit_withholds_activation_but_not_the_on_delay() -> None:
    st = AlarmState()
    assert _run(CFG, st, [True] * 8, permit=False) == []
    assert _run(CFG, st, [True], t0=8, permit=True) == [(8, "activated")]


def test_shelving_is_time_limited_and_expires() -> None:
    st = AlarmState()
    assert shelve(CFG, st, 0, 10 * 3600 * S) == ["shelved"]
    assert st.shelved_until_ns == 3600 * S  # capped at max_shelve_s
    assert st.shelved(100 * S) and not st.shelved(3600 * S)
    assert update(CFG, st, 3600 * S, False) == ["unshelved"]
    assert shelve(CFG, st, 10 * S, 5 * S) == []  # in the past: refused
    shelve(CFG, st, 0, 100 * S)
    assert unshelve(st) == ["unshelved"] and unshelve(st) == []


@settings(max_examples=150, deadline=None)
@given(conds=st.lists(st.booleans(), min_size=1, max_size=80),
       acks=st.lists(st.integers(0, 79), max_size=5))
def test_isa_invariants(conds: list[bool], acks: list[int]) -> None:
    st = AlarmState()
    run_on = run_off = 0
    for i, c in enumerate(conds):
        was_active = st.active
        kinds = update(CFG, st, i * S, c)
        run_on = run_on + 1 if c else 0
        run_off = 0 if c else run_off + 1
        if "activated" in kinds:
            assert c and run_on - 1 >= CFG.on_delay_s and not was_active
        if "returned" in kinds or "cleared" in kinds:
            assert not c and run_off - 1 >= CFG.off_delay_s and was_active
        if st.active:
            assert st.annunciated
        if i in acks:
            acknowledge(st)
            assert st.acked and st.annunciated == st.active
        # Latching: inactive but unacknowledged stays annunciated.
        if not st.active and not st.acked:
            assert st.latched and st.annunciated
