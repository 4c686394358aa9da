"""The base of a sample source: a service that publishes ``raw`` and ``sample`` and ends the
stream (the replay, the live tail, an OPC UA source).

A source (``Stage(..., outputs=("raw", "sample"), source=True)`` in the topology):

- publishes per tick its raw rows (``RawPoint``, ``seq`` contiguous over the run) and then
  its ``PlantSample`` (``seq`` contiguous from 0, ``t_ns`` strictly increasing, whole
  periods);
- once it has published its last tick (or on a stop request), calls :meth:`end_stream`:
  ``Event(kind="replay.end", data={"last_seq", "last_t_ns", ...})``, then
  ``service.end``; every service finishes once it has handled ``last_seq``, the recorder
  once every service has ended (services.runtime.liveness);
- when restarted by the supervisor, continues where the supervisor's last seen sample
  left off (:attr:`resume`: the ticks after ``after_t_ns``, numbered from ``next_seq``,
  raw rows from ``next_raw_seq``).
"""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime
from typing import Any

from services.runtime.config import ReplayOptions, ResumePoint, RunConfig
from services.runtime.liveness import REPLAY_END_KIND
from services.runtime.service import Service
from services.transport.bus import Bus
from services.transport.clock import Clock


def iso_after(t_ns: int) -> str:
    """ISO-8601 UTC time 1 us after ``t_ns`` (a replay ``start`` just after that tick)."""
    us = t_ns // 1000 + 1
    dt = datetime.fromtimestamp(us // 1_000_000, tz=UTC).replace(microsecond=us % 1_000_000)
    return dt.isoformat()


def resumed(opts: ReplayOptions, resume: ResumePoint | None, name: str) -> ReplayOptions:
    """The replay's options when it resumes at ``resume`` (it is for ``name``): start
    just after that tick, unpaused, its numbering continued."""
    if resume is None or resume.service != name:
        return opts
    return replace(opts, start=iso_after(resume.after_t_ns), paused=False,
                   first_seq=resume.next_seq, first_raw_seq=resume.next_raw_seq)


class SampleSource(Service):
    """A service that publishes ``raw`` and ``sample`` and ends the stream (module
    docstring). Subclasses implement ``setup``, ``poll`` and ``teardown`` as any service."""

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        r = cfg.resume
        self.resume: ResumePoint | None = r if r is not None and r.service == self.name \
            else None  # where a restarted source continues

    def end_stream(self, t_ns: int, text: str, data: dict[str, Any],
                   finish: dict[str, Any]) -> None:
        """Publish ``replay.end`` (``data`` holds at least ``last_seq``, ``last_t_ns``,
        ``interrupted``), then ``service.end`` (with ``finish``)."""
        self.publish_event(REPLAY_END_KIND, text, t_ns, "info", data)
        self.finish(t_ns, finish)
