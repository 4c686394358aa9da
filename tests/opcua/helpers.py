"""Shared by the OPC UA tests: a dcs-sim process on a free port, tag maps, MCAP reading."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from services.ops.dcs_sim import write_tagmap
from services.transport.zenoh_bus import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "recordings" / "site" / "unit1.model.toml"


def endpoint(port: int) -> str:
    return f"opc.tcp://127.0.0.1:{port}/"


def wait_port(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s, contextlib.suppress(OSError):
            s.settimeout(0.2)
            s.connect(("127.0.0.1", port))
            return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on {port} after {timeout_s} s")


def start_sim(port: int, *args: str, log: Path | None = None) -> subprocess.Popen[bytes]:
    """``hrsg serve dcs-sim`` on ``port`` (its own process group), once it listens."""
    out = open(log, "wb") if log is not None else subprocess.DEVNULL  # noqa: SIM115
    p = subprocess.Popen([sys.executable, "-m", "hrsg.commands.serve", "dcs-sim",
                          "--endpoint", endpoint(port), *args], cwd=REPO, stdout=out,
                         stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_port(port, 60.0)
    except TimeoutError:
        p.kill()
        raise
    return p


def stop(p: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout_s: float = 10) -> int:
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, sig)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    return int(p.returncode)


@contextlib.contextmanager
def sim(port: int, *args: str, log: Path | None = None) -> Iterator[subprocess.Popen[bytes]]:
    p = start_sim(port, *args, log=log)
    try:
        yield p
    finally:
        stop(p)


def tagmap(path: Path, port: int, **source: Any) -> Path:
    """The simulator's OPC UA tag map, naming the unit's reference model (``[unit] model``:
    the estimator and the detector take it from there, as a site does)."""
    src = {"sampling_interval_ms": 50.0, "publishing_interval_ms": 50.0, **source}
    write_tagmap(endpoint(port), path, unit_model=MODEL, **src)
    return path


def site(tmp: Path, tags: Path, out_port: int | None = None, record: bool = True,
         opcua: dict[str, Any] | None = None, supervisor: dict[str, Any] | None = None,
         controller: str = "proposed", extra: str = "") -> Path:
    """A site file for ``hrsg up`` with the OPC UA source."""
    o = {"tags": str(tags), "connect_timeout_s": 3.0, "keepalive_timeout_s": 4.0,
         "backoff_max_s": 3.0, "stop_after_idle_s": 2.0, **(opcua or {})}
    lines = ['unit = "u1"', f'controller = "{controller}"', 'mode = "shadow"',
             "startup_timeout_s = 120.0", "heartbeat_period_s = 0.5", "",
             "[services.opcua]"]
    lines += [f"{k} = {_toml(v)}" for k, v in o.items()]
    if out_port is not None:
        lines += ["", "[services.opcua_out]", f'endpoint = "{endpoint(out_port)}"']
    if record:
        lines += ["", "[record]", f'out = "{tmp / "run.mcap"}"', "flush_period_s = 0.5"]
    sup = {"backoff_initial_s": 0.2, "heartbeat_timeout_s": 20.0, **(supervisor or {})}
    lines += ["", "[services.supervisor]"] + [f"{k} = {_toml(v)}" for k, v in sup.items()]
    p = tmp / "site.toml"
    p.write_text("\n".join(lines) + "\n" + extra)
    return p


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return '"' + str(v) + '"'


def up(site_file: Path, timeout_s: float, log: Path | None = None,
       ) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run([sys.executable, "-m", "hrsg.cli", "-q", "up", "--config",
                           str(site_file)], cwd=REPO, capture_output=True, timeout=timeout_s)


def free_port() -> int:
    return free_tcp_port()


def read_mcap(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Every message by topic, with the independent reader (the mcap package's own)."""
    import json

    from mcap.reader import make_reader

    out: dict[str, list[dict[str, Any]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out
