"""How the supervisor starts its children: a port, so it is tested without processes.

:class:`SubprocessLauncher` starts ``python -m hrsg.commands.serve NAME --spec RUN.json
--result OUT.json`` in a session of its own (the same child as ``--processes``); a test
gives the supervisor a launcher of in-memory children instead, on a manual clock.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from services.runtime.processes import child_command


class ChildProcess(Protocol):
    """A started child, as the supervisor sees it."""

    pid: int

    def poll(self) -> int | None: ...  # exit status once it has exited (-N: signal N)
    def terminate(self) -> None: ...  # ask it to stop cleanly (SIGTERM)
    def kill(self) -> None: ...  # stop it now (SIGKILL to its process group)
    def stopped(self) -> bool: ...  # stopped (SIGSTOP, a debugger): certainly not working
    def wait(self) -> int: ...


class Launcher(Protocol):
    def start(self, name: str, spec: Path, result: Path) -> ChildProcess:
        """Start service ``name`` from the run configuration ``spec`` (JSON); it writes
        its result (and error) to ``result``."""
        ...


class _Popen:
    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self._proc = proc
        self.pid = proc.pid

    def poll(self) -> int | None:
        return self._proc.poll()

    def terminate(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self._proc.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self._proc.pid, signal.SIGKILL)

    def stopped(self) -> bool:
        try:
            import psutil

            return bool(psutil.Process(self.pid).status() == psutil.STATUS_STOPPED)
        except Exception:  # gone, or psutil unavailable: not known to be stopped
            return False

    def wait(self) -> int:
        return self._proc.wait()


class SubprocessLauncher:
    """Children as OS processes, each in a session (process group) of its own."""

    def __init__(self, quiet: bool = True, verbose: int = 0,
                 command: Callable[[str, Path, Path], list[str]] | None = None) -> None:
        self._command = command or (lambda name, spec, result: child_command(
            name, spec, result, quiet, verbose))

    def start(self, name: str, spec: Path, result: Path) -> ChildProcess:
        return _Popen(subprocess.Popen(self._command(name, spec, result),
                                       start_new_session=True))
