"""The Supervisor on a manual clock and an in-memory bus, with scripted children.

Children come from a :class:`FakeLauncher` (the supervisor's launcher port): each is a
script of what the process does on the manual clock (beat, stall, publish samples, exit
with a status). Only public API: ``open(bus)``, ``run(stop)``, the outcome, the events on
the bus, the specs the launcher was given.
"""

from __future__ import annotations

import itertools
import json
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import pytest

from pipeline.messages import Event, Heartbeat, PlantSample, encode
from services.ops.restart import SupervisorOptions
from services.ops.supervisor import Supervisor
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig, from_json
from services.runtime.stop import StopControl
from services.transport import keys
from services.transport.bus import InMemoryBus, Publisher, Token
from services.transport.clock import ManualClock

SEC = 1_000_000_000
T0 = 1_714_521_600 * SEC


@dataclass
class Script:
    """What one child process does, from its start (seconds on the manual clock)."""

    exit_after_s: float | None = None  # exits by itself then (None: runs until stopped)
    returncode: int = 1  # ... with this status
    beats_until_s: float | None = None  # loop heartbeats stop then (None: never)
    stalled_after_s: float | None = None  # from then on only "stalled" heartbeats (Pulse)
    samples: int = 0  # publishes samples seq first_seq.. one per second (a source)
    error: str | None = None  # what its result file says


class FakeChild:
    """A child process on the manual clock: token, heartbeats, samples, exit."""

    def __init__(self, name: str, pid: int, script: Script, bus: InMemoryBus,
                 clock: ManualClock, spec: Path, result: Path) -> None:
        self.name, self.pid, self.script, self.clock = name, pid, script, clock
        self.spec = from_json(spec.read_bytes())
        self.result = result
        self.t0 = clock.monotonic_ns() / 1e9
        self.rc: int | None = None
        self.signals: list[int] = []
        self._bus = bus
        self._token: Token | None = bus.declare_token(keys.health("u1", name))
        self._hb: Publisher = bus.health_publisher(keys.health("u1", name))
        self._smp: Publisher = bus.publisher(keys.sample())
        self._next_beat = 0.0
        self._published = 0
        self._hb_seq = 0

    def _age(self) -> float:
        return self.clock.monotonic_ns() / 1e9 - self.t0

    def _exit(self, rc: int) -> None:
        self.rc = rc
        if self._token is not None:
            self._token.close()
            self._token = None
        self.result.write_text(json.dumps({"result": {"name": self.name},
                                           "error": self.script.error}))

    def poll(self) -> int | None:
        if self.rc is not None:
            return self.rc
        s, age = self.script, self._age()
        if s.exit_after_s is not None and age >= s.exit_after_s:
            self._exit(s.returncode)
            return self.rc
        if age >= self._next_beat:  # once a second, as a service's loop does
            self._next_beat = age + 1.0
            status = None
            if s.stalled_after_s is not None and age >= s.stalled_after_s:
                status = "stalled"
            elif s.beats_until_s is None or age < s.beats_until_s:
                status = "running"
            if status is not None:
                self._hb.put(encode(Heartbeat(service=self.name, status=status, processed=0,
                                              dropped=0, pid=self.pid, seq=self._hb_seq)))
                self._hb_seq += 1
            first = self.spec.resume.next_seq if self.spec.resume is not None else 0
            if self._published < s.samples:
                seq = first + self._published
                self._smp.put(encode(PlantSample(t_ns=T0 + seq * SEC, seq=seq, values={},
                                                 quality={})))
                self._published += 1
        return None

    def terminate(self) -> None:
        self.signals.append(signal.SIGTERM)
        if self.rc is None:
            self._exit(0)

    def kill(self) -> None:
        self.signals.append(signal.SIGKILL)
        if self.rc is None:
            self._exit(-signal.SIGKILL)

    def stopped(self) -> bool:
        return False

    def wait(self) -> int:
        assert self.rc is not None
        return self.rc


@dataclass
class FakeLauncher:
    """Starts :class:`FakeChild` processes, each from the next script of its service."""

    bus: InMemoryBus
    clock: ManualClock
    scripts: dict[str, list[Script]]
    started: list[FakeChild] = field(default_factory=list)

    def start(self, name: str, spec: Path, result: Path) -> FakeChild:
        todo = self.scripts[name]
        script = todo.pop(0) if len(todo) > 1 else todo[0]
        child = FakeChild(name, 1000 + len(self.started), script, self.bus, self.clock, spec,
                          result)
        self.started.append(child)
        return child

    def of(self, name: str) -> list[FakeChild]:
        return [c for c in self.started if c.name == name]


def _supervise(scripts: dict[str, list[Script]], stop_when: Callable[[Supervisor], bool]
               | None = None, until_s: float = 600.0, **opts: float
               ) -> tuple[Supervisor, FakeLauncher, list[Event]]:
    cfg = RunConfig(replay=ReplayOptions(file="x.csv"), record=RecordOptions(out="r.mcap"),
                    services=tuple(scripts))
    clock = ManualClock()
    bus = InMemoryBus()
    events = bus.subscribe(keys.event(), capacity=10_000)
    launcher = FakeLauncher(bus, clock, scripts)
    o = SupervisorOptions(**{"poll_s": 0.05, **opts})  # type: ignore[arg-type]
    sup = Supervisor(cfg, o, clock, launcher=launcher)
    sup.open(bus)
    stop = StopControl()
    try:
        sup.start()
        deadline = clock.monotonic_ns() / 1e9 + until_s
        while sup.step(stop, deadline):
            if stop_when is not None and stop_when(sup):
                stop.soft.set()
            clock.sleep(o.poll_s)
        sup.outcome(stop)
    finally:
        sup.close()
    got = []
    while (r := events.try_recv()) is not None:
        got.append(msgspec.json.decode(r.payload, type=Event))
    return sup, launcher, got


def _kinds(events: list[Event], kind: str) -> list[Event]:
    return [e for e in events if e.kind == kind]


def test_a_crashing_child_is_restarted_with_backoff_then_given_up_on() -> None:
    sup, launcher, events = _supervise(
        {"controller": [Script(exit_after_s=0.2, returncode=1, error="boom")],
         "replay": [Script()]},
        max_restarts=3, backoff_initial_s=0.5, backoff_factor=2.0)
    out = sup.outcome(StopControl())
    assert out.gave_up == "controller" and out.children["controller"]["state"] == "gave_up"
    assert out.children["controller"]["restarts"] == 3
    restarts = _kinds(events, "supervisor.restart")
    assert [e.data["backoff_s"] for e in restarts] == [0.5, 1.0, 2.0]
    assert all(e.data["error"] == "boom" and e.data["returncode"] == 1 for e in restarts)
    # each restart came its backoff after the exit, on the supervisor's clock
    starts = [c.t0 for c in launcher.of("controller")]
    gaps = [b - a - 0.2 for a, b in itertools.pairwise(starts)]
    assert gaps == pytest.approx([0.5, 1.0, 2.0], abs=0.06)
    assert len(_kinds(events, "supervisor.giveup")) == 1
    # giving up stops the run: the replay was asked to stop, once, cleanly
    assert launcher.of("replay")[0].signals == [signal.SIGTERM]


def test_a_child_exiting_2_is_bad_input_and_never_restarted() -> None:
    sup, launcher, events = _supervise(
        {"estimator": [Script(exit_after_s=1.0, returncode=2, error="x.toml:3: bad")],
         "replay": [Script()]})
    out = sup.outcome(StopControl())
    assert out.fatal == "estimator: x.toml:3: bad" and len(launcher.of("estimator")) == 1
    assert _kinds(events, "supervisor.restart") == []
    assert len(_kinds(events, "supervisor.fatal")) == 1


def test_a_silent_child_is_killed_as_hung_and_restarted() -> None:
    _, launcher, events = _supervise(
        {"controller": [Script(beats_until_s=3.0), Script()],
         "replay": [Script(samples=1000)]},  # samples keep moving: not a pipeline stall
        stop_when=lambda s: len(s.children["controller"].reasons) > 0
        and s.children["controller"].state == "running", heartbeat_timeout_s=5.0)
    first = launcher.of("controller")[0]
    assert first.signals == [signal.SIGKILL]
    # its last heartbeat at 2 s of its life; killed once silent longer than 5 s
    assert first.rc == -signal.SIGKILL
    restart = _kinds(events, "supervisor.restart")[0]
    assert restart.data["reason"] == "hung" and restart.data["backoff_s"] == 0.5
    assert len(launcher.of("controller")) == 2


def test_a_child_held_in_a_put_is_backpressure_until_stall_timeout_then_hung() -> None:
    # Its loop silent past heartbeat_timeout_s but its pulse beating "stalled": reported
    # once as supervisor.backpressure, not killed; past stall_timeout_s it is hung.
    _, launcher, events = _supervise(
        {"controller": [Script(stalled_after_s=2.5), Script()],
         "replay": [Script(samples=1000)]},
        stop_when=lambda s: len(s.children["controller"].result_paths) > 1,
        heartbeat_timeout_s=5.0,
        stall_timeout_s=30.0)
    back = _kinds(events, "supervisor.backpressure")
    assert len(back) == 1 and back[0].data["service"] == "controller"
    restart = _kinds(events, "supervisor.restart")[0]
    assert restart.data["reason"] == "hung"
    first = launcher.of("controller")[0]
    # killed once silent (no loop beat since 2 s) longer than stall_timeout_s, not before
    killed_at = launcher.of("controller")[1].t0 - first.t0 - 0.5  # minus the backoff
    assert 2.0 + 30.0 < killed_at < 2.0 + 30.0 + 0.2


def test_a_restarted_source_resumes_after_the_last_sample_seen() -> None:
    sup, launcher, events = _supervise(
        {"replay": [Script(samples=10, exit_after_s=12.0, returncode=-9), Script(samples=5)],
         "controller": [Script()]},
        stop_when=lambda s: s.last_sample is not None and s.last_sample[1] >= 14)
    first, second = launcher.of("replay")
    assert first.spec.resume is None
    assert second.spec.resume is not None
    assert (second.spec.resume.after_t_ns, second.spec.resume.next_seq) == (T0 + 9 * SEC, 10)
    assert sup.loss.missing == 0 and sup.last_sample == (T0 + 14 * SEC, 14)
    assert _kinds(events, "supervisor.restart")[0].data["reason"] == "killed by signal 9"


def test_undecodable_messages_on_a_watched_stream_are_counted_and_reported() -> None:
    # A message without a readable seq head cannot be checked for loss: it is counted and
    # reported, never skipped silently; good messages around it are still accounted.
    cfg = RunConfig(replay=ReplayOptions(file="x.csv"), services=("replay", "controller"))
    clock = ManualClock()
    bus = InMemoryBus()
    events = bus.subscribe(keys.event(), capacity=100)
    sup = Supervisor(cfg, SupervisorOptions(), clock,
                     launcher=FakeLauncher(bus, clock, {"replay": [Script()],
                                                        "controller": [Script()]}))
    sup.open(bus)
    try:
        pub = bus.publisher(keys.sample())
        for payload in (b'{"t_ns": 1, "seq": 0}', b"{garbage", b'{"t_ns": "x", "seq": 1}',
                        b'{"t_ns": 4, "seq": 3}'):
            pub.put(payload)
        sup.step(StopControl())
        assert sup.undecodable == 2
        assert sup.loss.missing == 2  # seq 1 and 2 never arrived readable
        got = []
        while (r := events.try_recv()) is not None:
            got.append(msgspec.json.decode(r.payload, type=Event))
        bad = [e for e in got if e.kind == "supervisor.undecodable"]
        assert [e.data["undecodable"] for e in bad] == [1, 2]
        assert all(e.data["key"] == keys.sample() for e in bad)
    finally:
        sup.close()
