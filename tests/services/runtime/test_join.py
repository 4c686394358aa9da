"""The t_ns join (services.runtime.stream.TickJoin): the result depends only on the streams'
contents, never on how their messages interleave on arrival."""

from __future__ import annotations

from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from services.runtime.stream import TickJoin


def reference(prim: list[int], sec: dict[str, list[int]]) -> list[tuple[int, dict[str, Any]]]:
    """By definition: each primary tick gets the secondary message with the same t_ns."""
    return [(t, {s: (t if t in set(ts) else None) for s, ts in sec.items()}) for t in prim]


@st.composite
def streams_and_order(draw: st.DrawFn) -> tuple[list[int], dict[str, list[int]], list[str]]:
    ticks = sorted(draw(st.sets(st.integers(0, 60), min_size=1, max_size=25)))
    names = draw(st.lists(st.sampled_from(["gains", "estimate", "leak"]), unique=True,
                          max_size=3))
    sec: dict[str, list[int]] = {}
    for s in names:
        # A producer skips some ticks and may publish for ticks the primary never had.
        keep = sorted(set(draw(st.lists(st.sampled_from(ticks), max_size=len(ticks))))
                      | set(draw(st.lists(st.integers(61, 70), max_size=2))))
        sec[s] = keep
    # An arbitrary interleaving that keeps each stream in its own order.
    tokens = ["primary"] * len(ticks) + [s for s in names for _ in sec[s]]
    order = draw(st.permutations(tokens))
    return ticks, sec, list(order)


@settings(max_examples=300, deadline=None)
@given(streams_and_order())
def test_join_is_independent_of_arrival_order(case: tuple[list[int], dict[str, list[int]],
                                                          list[str]]) -> None:
    ticks, sec, order = case
    j = TickJoin(tuple(sec))
    pos = {s: 0 for s in sec}
    ip = 0
    out: list[tuple[int, dict[str, Any]]] = []
    orphans: list[tuple[str, int]] = []

    def drain() -> None:
        while True:
            ready = j.head_ready()
            r = j.pop()
            assert ready == (r is not None)  # head_ready says whether pop would give
            if r is None:
                break
            t, item, got, orph = r
            assert item == ("p", t)
            out.append((t, {s: None if m is None else m[1] for s, m in got.items()}))
            orphans.extend((s, ts) for s, ts, _ in orph)

    for tok in order:
        if tok == "primary":
            j.push_primary(ticks[ip], ("p", ticks[ip]))
            ip += 1
        else:
            t = sec[tok][pos[tok]]
            pos[tok] += 1
            j.push(tok, t, (tok, t))
        drain()
    for s in sec:  # the producers end (service.end): the rest resolves
        j.end(s)
    drain()
    assert out == reference(ticks, sec)
    assert j.pending == 0
    # Secondary messages for ticks the primary never had come back as orphans, once each
    # (those after the last primary tick stay queued: no tick asked for them).
    expect = sorted((s, t) for s, ts in sec.items() for t in ts
                    if t not in set(ticks) and t < ticks[-1])
    assert sorted(orphans) == expect


def test_waits_until_every_stream_has_answered() -> None:
    j = TickJoin(("gains", "estimate"))
    j.push_primary(10, "s10")
    j.push("gains", 10, "g10")
    assert j.pop() is None  # estimate(10) may still come
    j.push("estimate", 11, "e11")  # the estimator skipped 10
    t, item, got, orphans = j.pop()  # type: ignore[misc]
    assert (t, item, got, orphans) == (10, "s10", {"gains": "g10", "estimate": None}, [])
    j.push_primary(11, "s11")
    assert j.pop() is None  # gains(11) not yet
    j.end("gains")  # the gains service ended (or its token went): none from now on
    assert j.pop() == (11, "s11", {"gains": None, "estimate": "e11"}, [])


def test_no_streams_passes_samples_straight_through() -> None:
    j = TickJoin(())
    for t in (1, 2, 3):
        j.push_primary(t, t)
    assert [j.pop()[0] for _ in range(3)] == [1, 2, 3]  # type: ignore[index]
    assert j.pop() is None
