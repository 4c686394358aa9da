"""The local engine's retries: a worker that dies is replaced and its call tried again; a
call that raises every time ends as a failed outcome with a one-line error."""

from __future__ import annotations

from pathlib import Path

from services.fleet.engines import Call, LocalEngine, Outcome


def test_a_dead_worker_is_replaced_and_its_call_retried(tmp_path: Path) -> None:
    """Two runs of one engine: a worker dying breaks the pool, and every call in it at that
    moment is lost with it (it counts an attempt), so the failing calls run apart from it."""
    eng = LocalEngine(jobs=2, retries=1)
    got: dict[str, Outcome] = {}
    try:
        eng.run([Call("crash", "tests.fleet.crashy:die_once", (str(tmp_path / "m"), 7))],
                lambda c, o: got.__setitem__(c.id, o))
        eng.run([Call(f"raise{i}", "tests.fleet.crashy:always_raises", (i,))
                 for i in range(2)], lambda c, o: got.__setitem__(c.id, o))
    finally:
        eng.close()
    assert set(got) == {"crash", "raise0", "raise1"}
    assert got["crash"].ok and got["crash"].value == 7 and got["crash"].attempts == 2
    for i in range(2):
        o = got[f"raise{i}"]
        assert not o.ok and o.attempts == 2  # the first try and one retry
        assert o.error == f"RuntimeError: task {i} cannot work"  # one line
