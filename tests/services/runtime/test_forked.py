"""services.runtime.forked: a function run in a forked worker beside this process's own work."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from pipeline.errors import ConfigError, InputError
from services.runtime.forked import can_fork, run_beside

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")


def test_the_value_comes_from_another_process_and_meanwhile_runs_here() -> None:
    here = os.getpid()
    ran: list[int] = []
    got = run_beside(lambda say: (os.getpid(), sum(range(1000))),
                     meanwhile=lambda: ran.append(os.getpid()))
    assert got[0] != here and got[1] == 499500
    assert ran == [here]


def test_progress_lines_arrive_in_order() -> None:
    def work(say):  # type: ignore[no-untyped-def]
        for k in range(5):
            say(f"line {k}")
        return "done"

    lines: list[str] = []
    assert run_beside(work, progress=lines.append) == "done"
    assert lines == [f"line {k}" for k in range(5)]


def test_the_two_overlap_in_time() -> None:
    def work(say):  # type: ignore[no-untyped-def]
        time.sleep(0.4)
        return 1

    t0 = time.perf_counter()
    run_beside(work, meanwhile=lambda: time.sleep(0.4))
    assert time.perf_counter() - t0 < 0.75  # 0.8 s one after the other


def test_an_input_error_crosses_with_its_file_line_and_tag() -> None:
    def work(say):  # type: ignore[no-untyped-def]
        raise InputError("bad value", file="plant.csv", line=12, tag="TI-101")

    with pytest.raises(InputError) as ei:
        run_beside(work)
    e = ei.value
    assert (e.file, e.line, e.tag, e.reason) == ("plant.csv", 12, "TI-101", "bad value")
    assert str(e) == "plant.csv:12: tag TI-101: bad value"
    with pytest.raises(ConfigError, match="nope"):
        run_beside(lambda say: (_ for _ in ()).throw(ConfigError("nope")))


class _UnpicklableError(Exception):
    def __init__(self, a: int, b: int) -> None:  # two arguments: pickle cannot rebuild it
        super().__init__(f"{a}-{b}")

    def __reduce__(self):  # type: ignore[no-untyped-def]
        raise TypeError("no pickling")


def test_an_unpicklable_error_or_value_becomes_a_runtime_error_with_the_traceback() -> None:
    def work(say):  # type: ignore[no-untyped-def]
        raise _UnpicklableError(1, 2)

    with pytest.raises(RuntimeError, match=r"(?s)worker process failed.*_UnpicklableError: 1-2"):
        run_beside(work)
    with pytest.raises(RuntimeError, match="unpicklable result"):
        run_beside(lambda say: (lambda: None))


def test_a_worker_that_dies_without_answering_is_replaced_by_running_here() -> None:
    parent = os.getpid()

    def work(say):  # type: ignore[no-untyped-def]
        if os.getpid() != parent:
            os._exit(3)  # the worker dies
        return "ran here"

    assert run_beside(work) == "ran here"


def test_a_failing_meanwhile_kills_and_reaps_the_worker(tmp_path: Path) -> None:
    pid_file = tmp_path / "pid"

    def work(say):  # type: ignore[no-untyped-def]
        pid_file.write_text(str(os.getpid()))
        time.sleep(60)

    def meanwhile() -> None:
        for _ in range(200):
            if pid_file.exists() and pid_file.read_text():
                break
            time.sleep(0.01)
        raise KeyboardInterrupt

    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        run_beside(work, meanwhile=meanwhile)
    assert time.perf_counter() - t0 < 10
    pid = int(pid_file.read_text())
    assert not Path(f"/proc/{pid}").exists()  # killed and waited for: no zombie left


def test_can_fork_only_without_other_python_threads() -> None:
    import threading

    ev = threading.Event()
    t = threading.Thread(target=ev.wait)
    t.start()
    try:
        assert not can_fork()
    finally:
        ev.set()
        t.join()
