"""What the supervisor does when a child fails (pure): its options, the backoff, the plan of
a restart.

- Backoff: ``delay = min(backoff_max_s, backoff_initial_s * factor**(n-1))`` where ``n``
  counts failures since the child last ran ``stable_after_s`` without failing; after
  ``max_restarts`` such failures in a row the supervisor gives up and stops the run.
- A restarted **sample source** resumes after the last sample the supervisor saw
  (``RunConfig.resume``: that tick's ``t_ns``, ``seq + 1``, and the raw stream's next
  ``seq``, see :class:`services.ops.losses.RawCursor`); a restarted **recorder** writes a
  new file ``OUT.rN.mcap`` (the killed one keeps what it had flushed); every other service
  picks up the streams where they are.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import msgspec

from pipeline.errors import ConfigError
from services.runtime.config import ResumePoint, RunConfig

SUPERVISOR = "supervisor"  # Event.source, health key chunk, [services.supervisor]


class SupervisorOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True,
                        kw_only=True):
    """``[services.supervisor]`` of the site TOML (and ``hrsg up`` flags)."""

    only: tuple[str, ...] = ()  # services this supervisor runs; () = every service of the site
    backoff_initial_s: float = 0.5  # delay before the first restart [s]
    backoff_factor: float = 2.0  # each further consecutive failure multiplies it
    backoff_max_s: float = 30.0  # longest delay between restarts [s]
    stable_after_s: float = 30.0  # a child up this long has its failure count reset [s]
    max_restarts: int = 10  # consecutive failures before giving up (the run stops)
    heartbeat_timeout_s: float = 10.0  # alive but silent this long: hung, SIGKILL [s]
    stall_timeout_s: float = 120.0  # ... but while no sample moves (backpressure), this long
    startup_grace_s: float = 60.0  # a (re)started child has this long to get past the startup
    #                                barrier (its second heartbeat) [s]
    stop_timeout_s: float = 30.0  # after SIGTERM, wait this long before SIGKILL [s]
    watch: tuple[str, ...] | None = None  # streams whose seq gaps are counted; None = the
    #                                        watched streams of the run (the topology's)
    poll_s: float = 0.02  # main loop period [s]

    def __post_init__(self) -> None:
        if self.backoff_initial_s < 0 or self.backoff_max_s < self.backoff_initial_s:
            raise ConfigError("need 0 <= backoff_initial_s <= "
                              "backoff_max_s")
        if self.backoff_factor < 1:
            raise ConfigError("backoff_factor must be >= 1")
        if self.max_restarts < 0 or self.heartbeat_timeout_s <= 0:
            raise ConfigError("max_restarts >= 0 and "
                              "heartbeat_timeout_s > 0 required")


def supervisor_options(cfg: RunConfig, only: tuple[str, ...] | list[str] = ()
                       ) -> SupervisorOptions:
    """Options from ``[services.supervisor]``; ``only`` (command line) wins."""
    from services.runtime.loader import options

    opts = options(cfg, SUPERVISOR, SupervisorOptions)
    if only:
        opts = msgspec.structs.replace(opts, only=tuple(only))
    unknown = [n for n in opts.only if n not in cfg.services]
    if unknown:
        raise ConfigError(f"--only: {', '.join(unknown)} not part of this configuration (it "
                          f"runs: {', '.join(cfg.services) or 'nothing'})")
    return opts


def backoff_s(opts: SupervisorOptions, failures: int) -> float:
    """Delay before restart number ``failures`` (1 = first) of a run of failures [s]:
    ``min(backoff_max_s, backoff_initial_s * backoff_factor ** (failures - 1))``."""
    if failures <= 0:
        return 0.0
    return float(min(opts.backoff_max_s,
                     opts.backoff_initial_s * opts.backoff_factor ** (failures - 1)))


def restart_config(cfg: RunConfig, name: str, attempt: int, last_sample: tuple[int, int] | None,
                   next_raw_seq: int = 0, sources: frozenset[str] | set[str] = frozenset()
                   ) -> RunConfig:
    """The run configuration of restart number ``attempt`` of service ``name``: a source
    (one of ``sources``) resumes after the last sample seen ``(t_ns, seq)``; the recorder
    writes ``OUT.rN.mcap``; any other service runs as configured (module docstring)."""
    if name in sources and last_sample is not None:
        t_ns, seq = last_sample
        cfg = replace(cfg, resume=ResumePoint(service=name, after_t_ns=t_ns, next_seq=seq + 1,
                                              next_raw_seq=next_raw_seq))
    if name == "recorder" and cfg.record is not None:
        out = Path(cfg.record.out)
        new = out.with_name(f"{out.stem}.r{attempt}{out.suffix or '.mcap'}")
        cfg = replace(cfg, record=replace(cfg.record, out=str(new)))
    return cfg
