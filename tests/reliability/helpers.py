"""Helpers of the reliability suite: site files, `hrsg up` processes, their children, and
what the recordings hold (read with the project's MCAP reader, damage tolerated)."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import psutil

from pipeline.messages import Event
from services.runtime import registry
from services.runtime.config import load_site_config
from services.storage.mcap_store import iter_messages
from services.transport import keys

REPO = Path(__file__).resolve().parents[2]
HRSG = [sys.executable, "-m", "hrsg.cli"]


class _Head(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0
    seq: int = -1


_head = msgspec.json.Decoder(_Head)
_event = msgspec.json.Decoder(Event)


def write_site(path: Path, body: str) -> Path:
    path.write_text(body)
    return path


def site_services(site: Path) -> tuple[str, ...]:
    """The services `hrsg up` will run for this site (whatever is registered now)."""
    return registry.selected(load_site_config(str(site)))


def spawn_up(site: Path, *extra: str, env: dict[str, str] | None = None
             ) -> subprocess.Popen[str]:
    return subprocess.Popen([*HRSG, "-q", "up", "--config", str(site), *extra], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def child_pid(up: subprocess.Popen[str], name: str) -> int | None:
    """Pid of the `hrsg serve NAME` child of an `hrsg up` process, if running."""
    try:
        kids = psutil.Process(up.pid).children(recursive=False)
    except psutil.NoSuchProcess:
        return None
    for k in kids:
        try:
            cmd = k.cmdline()
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            continue
        if "hrsg.commands.serve" in cmd and name in cmd and k.status() != "zombie":
            return k.pid
    return None


def wait_child(up: subprocess.Popen[str], name: str, not_pid: int | None = None,
               timeout_s: float = 30.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pid = child_pid(up, name)
        if pid is not None and pid != not_pid:
            return pid
        if up.poll() is not None:
            raise AssertionError(f"hrsg up exited ({up.returncode}): {up.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"no (new) child for {name} within {timeout_s} s")


@dataclass
class Recorded:
    """Messages of one or more MCAP files, by topic, in file order."""

    by_topic: dict[str, list[bytes]] = field(default_factory=dict)

    @classmethod
    def read(cls, paths: Iterable[Path]) -> Recorded:
        r = cls()
        for p in paths:
            for m in iter_messages(p, partial_ok=True):
                r.by_topic.setdefault(m.topic, []).append(m.payload)
        return r

    def heads(self, stream: str, unit: str = "u1") -> list[tuple[int, int]]:
        key = f"{keys.prefix(unit)}/{stream}"
        return [(h.t_ns, h.seq) for h in map(_head.decode, self.by_topic.get(key, []))]

    def events(self, unit: str = "u1") -> list[Event]:
        return [_event.decode(p) for p in self.by_topic.get(keys.event(unit), [])]

    def events_of(self, kind: str, unit: str = "u1") -> list[Event]:
        return [e for e in self.events(unit) if e.kind == kind]


def finish(up: subprocess.Popen[str], timeout_s: float) -> tuple[int, str]:
    try:
        _, err = up.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        up.kill()
        _, err = up.communicate()
        raise AssertionError(f"hrsg up did not finish within {timeout_s} s:\n{err}") from None
    return up.returncode, err


def recordings(out: Path) -> list[Path]:
    """OUT.mcap and the files of restarted recorders (OUT.r1.mcap, ...), in order."""
    rest = sorted(out.parent.glob(f"{out.stem}.r*{out.suffix}"),
                  key=lambda p: int(p.stem.rsplit(".r", 1)[1]))
    return [out, *rest] if out.exists() else rest


def data(e: Event) -> dict[str, Any]:
    return dict(e.data)
