"""The process runner (``--processes``): one ``hrsg serve NAME`` child per service.

The parent holds a Zenoh router session on a free loopback port; each child opens a peer
session connected to it, builds its one service from the run's configuration (JSON, the
same :class:`~services.runtime.config.RunConfig`) and runs it with the threads runner.
``hrsg up`` starts its children the same way (:func:`child_command`), under the supervisor.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from services.runtime.config import RunConfig, to_json
from services.runtime.stop import StopControl
from services.transport.zenoh_options import ZenohOptions, free_tcp_port

log = logging.getLogger(__name__)


@dataclass
class ProcessesOutcome:
    results: list[dict[str, Any]]
    errors: dict[str, str]
    returncodes: dict[str, int]
    wall_s: float
    error_types: dict[str, str] = field(default_factory=dict)  # name -> exception class


def child_command(name: str, spec: Path, result: Path, quiet: bool, verbose: int) -> list[str]:
    """``hrsg serve NAME --spec RUN.json --result OUT.json``, through the serve module's own
    entry point (it skips importing every other command)."""
    cmd = [sys.executable, "-m", "hrsg.commands.serve"]
    if quiet:
        cmd.append("-q")
    cmd += ["-v"] * verbose
    return [*cmd, name, "--spec", str(spec), "--result", str(result)]


PROCESSES_BLOCK_CLOSE_S = 120.0  # run_in_processes: Zenoh's wait_before_close [s]


def run_in_processes(
    cfg: RunConfig, *, stop: StopControl | None = None, quiet: bool = False, verbose: int = 0,
    timeout_s: float | None = None,
) -> ProcessesOutcome:
    """Run each service of ``cfg.services`` as its own ``hrsg serve NAME`` process.

    The parent holds a Zenoh *router* session on a free loopback port (plus the user's
    ``--listen`` endpoints, so an outside client sees every stream); each child opens a peer
    session connected to it. Children wait for each other's tokens (startup barrier)
    before the replay starts. A stop request is forwarded as SIGTERM (the children are in
    their own process group, so a terminal Ctrl-C reaches them once, through us); a child
    that fails stops the others cleanly.
    """
    stop = stop or StopControl()
    t0 = time.monotonic()
    hub_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    z = cfg.zenoh
    # A batch run: a link blocked by a slow child must hold its producers back, not close
    # (Zenoh's 5 s default closed links of a 24 h run, and what was queued on them was lost)
    block_s = z.block_close_s if z.block_close_s is not None else PROCESSES_BLOCK_CLOSE_S
    hub_opts = ZenohOptions(config_file=z.config_file, connect=z.connect, mode="router",
                            listen=(hub_ep, *(z.listen or ())), block_close_s=block_s)
    from services.transport.zenoh_bus import ZenohBus

    hub = ZenohBus.open(hub_opts)
    child_cfg = replace(cfg, processes=True,
                        zenoh=ZenohOptions(mode="peer", connect=(hub_ep,),
                                           listen=("tcp/127.0.0.1:0",), block_close_s=block_s))
    procs: dict[str, subprocess.Popen[bytes]] = {}
    results: list[dict[str, Any]] = []
    errors: dict[str, str] = {}
    codes: dict[str, int] = {}
    types: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="hrsg-run-") as tmp:
        spec = Path(tmp) / "run.json"
        spec.write_bytes(to_json(child_cfg))
        try:
            for name in cfg.services:
                procs[name] = subprocess.Popen(
                    child_command(name, spec, Path(tmp) / f"{name}.result.json", quiet,
                                  verbose),
                    start_new_session=True,
                )
            log.info("spawned %s", ", ".join(procs))
            codes = _supervise(procs, stop, timeout_s)
            log.info("children exited after %.2f s: %s", time.monotonic() - t0, codes)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()
            hub.close()
        for name in cfg.services:
            path = Path(tmp) / f"{name}.result.json"
            if path.exists():
                data = json.loads(path.read_bytes())
                results.append(data.get("result", {"name": name}))
                if data.get("error"):
                    errors[name] = data["error"]
                    types[name] = data.get("error_type") or ""
            else:
                results.append({"name": name, "status": "error"})
                errors.setdefault(name, f"exited with status {codes.get(name)}")
    return ProcessesOutcome(results, errors, codes, time.monotonic() - t0, types)


def _supervise(procs: dict[str, subprocess.Popen[bytes]], stop: StopControl,
               timeout_s: float | None) -> dict[str, int]:
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    forwarded = 0  # SIGTERMs sent to the children
    codes: dict[str, int] = {}
    while len(codes) < len(procs):
        for name, p in procs.items():
            if name not in codes and p.poll() is not None:
                codes[name] = p.returncode
                if p.returncode != 0:
                    stop.soft.set()  # one failed: the others finish cleanly
        want = 2 if stop.force.is_set() else (1 if stop.soft.is_set() else 0)
        if deadline is not None and time.monotonic() > deadline:
            want = 2
        while forwarded < want:
            forwarded += 1
            for name, p in procs.items():
                if name not in codes and p.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        p.send_signal(signal.SIGTERM)
        time.sleep(0.02)
    return codes
