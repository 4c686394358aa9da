"""Run configuration: frozen, typed, every field commented with its unit.

A :class:`RunConfig` is resolved once (from the command line by ``hrsg replay``, or from a
site TOML by ``hrsg serve``), recorded in the MCAP metadata, and handed to every service;
``--processes`` passes it to each child as JSON (:func:`to_json` / :func:`from_json`).
Services read their own options from ``RunConfig.services_cfg[NAME]`` (a TOML table
``[services.NAME]`` of the site file) through the typed loader
(:func:`services.runtime.loader.options`), and the shared fields (controller, mode,
plant); the run state the shell resolves is apart: ``model`` and ``resume``.
"""

from __future__ import annotations

import re
import tomllib
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import msgspec

from pipeline.errors import ConfigError, UsageError
from services.transport.zenoh_options import ZenohOptions


@dataclass(frozen=True)
class ReplayOptions:
    """What the replay service plays and how (``hrsg replay`` options)."""

    file: str  # historian export (long/wide CSV, Parquet) or an MCAP recorded by hrsg
    tags: str | None = None  # tag map TOML; None = FILE.tags.toml beside FILE, or the default
    speed: float = 1.0  # simulated seconds per wall second (1 = real time); ignored with afap
    afap: bool = False  # as fast as the subscribers take it (no pacing)
    start: str | None = None  # first tick: ISO time or offset from the file start ("+10m")
    end: str | None = None  # last tick (inclusive): ISO time or offset ("+2h"); None = end
    loop: bool = False  # start over at the end; seq keeps counting, t_ns shifted by the span
    raw: bool = True  # publish the raw stream (every used input row)
    batch_ticks: int = 4096  # ticks per TickBatch read from the historian reader
    progress: bool = True  # progress bar on stderr (off with -q)
    max_events_per_pass: int = 200  # gap/stale events per pass before one summary event
    paused: bool = False  # start paused: wait for resume/step on replay/control
    first_seq: int = 0  # seq of the first sample published (a restarted replay continues)
    first_raw_seq: int = 0  # seq of the first raw row published (likewise) [-]

    def __post_init__(self) -> None:
        if self.first_seq < 0 or self.first_raw_seq < 0:
            raise ConfigError("first_seq and first_raw_seq must be >= 0")


@dataclass(frozen=True)
class RecordOptions:
    """Where and how the recorder writes MCAP (``--record`` and friends)."""

    out: str  # OUT.mcap; with splitting, OUT-0000.mcap, OUT-0001.mcap, ...
    split_size_mb: float | None = None  # start a new file past this size [MB = 1e6 bytes]
    split_duration_s: float | None = None  # ... or past this much recorded (plant) time [s]
    flush_period_s: float = 1.0  # close the open chunk at least this often (wall clock) [s]
    chunk_size_bytes: int = 4 * 1024 * 1024  # close a chunk when it grows past this [bytes]
    compression: str = "zstd"  # zstd | lz4 | none
    manifest: bool = True  # write OUT.mcap.manifest.json on finish
    drain_timeout_s: float = 10.0  # after a stop request, wait this long for service.end [s]


class ResumePoint(msgspec.Struct, frozen=True):
    """Where a restarted sample source continues: just after the last sample the
    supervisor saw, its numbering continued (services.ops.restart)."""

    service: str  # the source restarted (replay, tail, ...)
    after_t_ns: int  # t_ns of the last sample seen; the first tick published is later [ns]
    next_seq: int  # seq of the first sample published
    next_raw_seq: int = 0  # seq of the first raw row published


class PreparedValve(msgspec.Struct, frozen=True):
    """A ``pipeline.leakage.ValveFit`` in JSON form (``zero_flow_se_kg_s`` None = inf)."""

    demand: tuple[float, ...]  # valve curve: demand [kg/s] ...
    flow: tuple[float, ...]  # ... and flow through the valve [kg/s]
    zero_flow_kg_s: float  # flow at a shut valve [kg/s]
    zero_flow_se_kg_s: float | None  # its standard error [kg/s]; None: unknown (inf)
    lag_s: float  # valve lag [s]
    residual_std_kg_s: float  # residual scale about the curve [kg/s]
    residual_lr_std_kg_s: float  # long-run residual scale [kg/s]
    n_used: int  # samples of the fit
    demand_min: float  # demand range seen [kg/s]
    demand_max: float
    extrapolated: bool  # the curve's zero end lies outside the demand seen
    knots: tuple[float, ...]  # curve knots [kg/s]
    # Extensions (issue 15): the installed characteristic beyond the data
    family: str = "piecewise"  # chosen characteristic (pipeline.leakage.valvefamily)
    band_demand: tuple[float, ...] = ()  # extrapolation band: demand [kg/s] ...
    band_sigma: tuple[float, ...] = ()  # ... and the curve's 1-sigma flow error there [kg/s]
    full_scale: float | None = None  # demand at full travel [kg/s]
    shows_standing_flow: bool | None = None  # the data show the standing flow
    admissible: tuple[str, ...] = ()  # characteristics the data cannot tell apart
    unjudged_zero_flow: tuple[float, float] | None = None  # (q0, se) set aside: a valve
    #                                                        through the origin fits too
    unjudged_origin: tuple[str, float] | None = None  # that valve and its scale ratio


class PreparedModel(msgspec.Struct, frozen=True):
    """The run's model (services.stages.model.RunModel) in JSON form, resolved once before
    the services start, so threads, --processes children and restarts share it and the
    MCAP's ``config`` metadata records it."""

    toml: str  # the model file's text (pipeline.identify.model_to_toml)
    source: str  # fit | file | prior
    origin: str  # the file identified from, or the model file
    period_s: float  # tick period of the data [s]
    noise: dict[str, float]  # measurement noise std per measured signal [signal units]
    window: tuple[int, int, int] | None  # (first t_ns, last t_ns, ticks) of the data used
    warnings: tuple[str, ...] = ()  # what was assumed or could not be identified
    standing_flow_is_fault: bool = True  # [services.model] standing_flow_is_fault
    valve_fit: PreparedValve | None = None  # valve statistics; None: unknown
    balance_ref_kg_s: float | None = None  # m_spray - energy-balance water of the meter
    #                                        as corrected; None: not measured (issue 15)
    meter_offset_kg_s: float = 0.0  # meter offset found over the identification window


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs, shared by every service of the run.

    Options (what a user sets) and run state (what the shell resolved) are apart:
    ``services_cfg`` holds the ``[services.NAME]`` tables as given, each loaded into its
    typed struct by :func:`services.runtime.loader.options`; ``model`` and ``resume``
    are what the start-up and the supervisor decided.
    """

    unit: str = "u1"  # <unit> chunk of every key
    replay: ReplayOptions | None = None  # None: no replay service in this run
    record: RecordOptions | None = None  # None: no recorder
    controller: str = "proposed"  # proposed | baseline | ff (controller service)
    mode: str = "shadow"  # pipeline mode: shadow | twin
    plant: str | None = None  # module:Class of an external plant (twin mode)
    processes: bool = False  # one OS process per service instead of one thread each
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)  # session options
    services: tuple[str, ...] = ()  # names of the services of this run (resolved)
    select: tuple[str, ...] = ()  # --services: run only these; () = what the run wants
    heartbeat_period_s: float = 1.0  # Heartbeat period of every service (wall clock) [s]
    startup_timeout_s: float = 30.0  # startup barrier: wait this long for every token [s]
    run_id: str = ""  # unique id of the run (MCAP metadata)
    command_line: tuple[str, ...] = ()  # argv of the command, for the audit record
    input_sha256: str | None = None  # SHA-256 of the replayed file
    tagmap_text: str | None = None  # tag map TOML text as used (audit record)
    tagmap_path: str | None = None
    services_cfg: dict[str, dict[str, Any]] = field(default_factory=dict)  # [services.NAME]
    extra: dict[str, str] = field(default_factory=dict)  # [services.extra] NAME = "mod:attr"
    config_file: str | None = None  # the site file it was read from (error lines)
    model: PreparedModel | None = None  # the run's model, prepared before the services start
    resume: ResumePoint | None = None  # a restarted source: where it continues
    period_s: float | None = None  # tick period of the run's sample stream [s] (the input's
    # own: the tag map's period_s, or an MCAP's sample spacing); None = not known yet, see
    # run_period_s

    def __post_init__(self) -> None:
        # services_cfg["extra"] of earlier releases is the extra field now
        sc = self.services_cfg
        if isinstance(sc.get("extra"), Mapping):
            object.__setattr__(self, "extra", {**{str(k): str(v) for k, v in
                                                  sc["extra"].items()}, **self.extra})
            object.__setattr__(self, "services_cfg",
                               {k: v for k, v in sc.items() if k != "extra"})


def run_period_s(cfg: RunConfig) -> float:
    """The run's tick period [s]: ``cfg.period_s``, else the ``period_s`` of the tag map
    its live source reads (a source stage that declares ``tagmap``: the tail, OPC UA),
    else 1 s. Every service sizes its watchdogs, windows and horizons on it; none
    assumes 1 s."""
    if cfg.period_s is not None:
        return cfg.period_s
    from services.runtime.topology import live_tagmap

    tm = live_tagmap(cfg)
    return 1.0 if tm is None else float(tm.source.period_s)


def new_run_id() -> str:
    return uuid.uuid4().hex


def to_json(cfg: RunConfig) -> bytes:
    return msgspec.json.encode(cfg)


def from_json(data: bytes) -> RunConfig:
    try:
        return msgspec.json.decode(data, type=RunConfig)
    except msgspec.DecodeError as exc:
        raise ConfigError(f"invalid run configuration: {exc}") from None


def to_dict(cfg: RunConfig) -> dict[str, Any]:
    result: dict[str, Any] = msgspec.to_builtins(cfg)
    return result


def with_services(cfg: RunConfig, names: tuple[str, ...]) -> RunConfig:
    return replace(cfg, services=names)


# ---------------------------------------------------------------------------------------
# Site configuration (hrsg serve SERVICE --config site.toml)

_SITE_EXAMPLE = """
unit = "u1"
[zenoh]            # connect = ["tcp/10.0.0.5:7447"], listen = [...], mode = "peer",
                   # config_file = "zenoh/host.json5" (relative to this file's folder)
[replay]           # file = "...", tags = "...", speed = 1.0, afap, start, end, loop
[record]           # out = "runs/site.mcap", split_size_mb, split_duration_s, flush_period_s
[services.NAME]    # options of a later service
"""


def load_site_config(path: str) -> RunConfig:
    """A RunConfig from a site TOML file (tables: zenoh, replay, record, services.NAME).

    Every table is loaded into its typed struct here (:func:`services.runtime.loader.
    load_config`: unknown keys refused, the file, line and key in the error); the
    ``[services.NAME]`` tables are checked against their stages by
    :func:`services.runtime.loader.check_run` (``hrsg up``, ``hrsg serve``)."""
    from services.runtime.loader import load_config, locate, site_relative

    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}", file=path) from None
    known = {"unit", "zenoh", "replay", "record", "services", "controller", "mode", "plant",
             "heartbeat_period_s", "startup_timeout_s"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"unknown keys {unknown}; expected a layout like:{_SITE_EXAMPLE}",
                          file=path, line=locate(path, "", unknown[0]))
    base = Path(path).parent  # relative paths of the site file are relative to its folder
    z = dict(data.get("zenoh") or {})
    if isinstance(z.get("config_file"), str) and z["config_file"]:
        z["config_file"] = str(base / z["config_file"])
    zenoh_opts = load_config(ZenohOptions, z, "zenoh", file=path)
    rp = data.get("replay")
    rc = data.get("record")
    sv = data.get("services") or {}
    if isinstance(rp, dict) and "file" in rp:
        rp = dict(rp, file=str(base / rp["file"]))
        if rp.get("tags"):
            rp["tags"] = str(base / rp["tags"])
    if isinstance(rc, dict) and "out" in rc:
        rc = dict(rc, out=str(base / rc["out"]))
    if not isinstance(sv, dict):
        raise ConfigError("[services] must be a table of [services.NAME] tables", file=path)
    tables = {k: v for k, v in sv.items() if k != "extra"}
    bad = sorted(k for k, v in tables.items() if not isinstance(v, dict))
    if bad:
        raise ConfigError(f"[services] {bad[0]}: expected a table [services.{bad[0]}]",
                          file=path, line=locate(path, "services", bad[0]))
    extra = load_config(dict[str, str], sv.get("extra"), "services.extra", file=path)
    tables = site_relative(tables, extra, base)  # paths the stages' options declare
    top = load_config(_SiteTop, {k: data[k] for k in known - {"zenoh", "replay", "record",
                                                              "services"} if k in data},
                      "", file=path)
    return RunConfig(
        unit=top.unit,
        replay=None if rp is None else load_config(ReplayOptions, rp, "replay", file=path),
        record=None if rc is None else load_config(RecordOptions, rc, "record", file=path),
        controller=top.controller,
        mode=top.mode,
        plant=top.plant,
        zenoh=zenoh_opts,
        heartbeat_period_s=top.heartbeat_period_s,
        startup_timeout_s=top.startup_timeout_s,
        services_cfg={k: dict(v) for k, v in tables.items()},
        extra=extra,
        config_file=path,
        run_id=new_run_id(),
    )


class _SiteTop(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The top-level keys of a site file."""

    unit: str = "u1"  # <unit> chunk of every key
    controller: str = "proposed"  # proposed | baseline | ff
    mode: str = "shadow"  # shadow | twin
    plant: str | None = None  # module:Class of an external plant (twin)
    heartbeat_period_s: float = 1.0  # [s]
    startup_timeout_s: float = 30.0  # [s]


# ---------------------------------------------------------------------------------------
# Time specifications (--start / --end)

_OFFSET = re.compile(r"^\+((?:\d+(?:\.\d*)?[dhms]?)+)$")
_OFFSET_PART = re.compile(r"(\d+(?:\.\d*)?)([dhms]?)")
_UNIT_S = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0, "": 1.0}


@dataclass(frozen=True)
class TimeSpec:
    """A point in plant time: absolute UTC ns, or an offset from the first tick."""

    text: str  # as given
    offset_ns: int | None = None  # "+10m" -> 600e9
    absolute_ns: int | None = None  # ISO time -> UTC ns

    def resolve(self, first_t_ns: int) -> int:
        if self.offset_ns is not None:
            return first_t_ns + self.offset_ns
        assert self.absolute_ns is not None
        return self.absolute_ns


def parse_time_spec(text: str, timezone: str = "UTC") -> TimeSpec:
    """``+90s``, ``+10m``, ``+1h30m``, ``+2d``, ``+3600`` (seconds), or an ISO-8601 time.

    An ISO time without a UTC offset is read in ``timezone`` (the tag map's plant zone).
    """
    s = text.strip()
    m = _OFFSET.match(s)
    if m:
        total = sum(float(v) * _UNIT_S[u] for v, u in _OFFSET_PART.findall(m.group(1)))
        return TimeSpec(text, offset_ns=round(total * 1e9))
    try:
        dt = datetime.fromisoformat(s.replace("Z", "+00:00"))
    except ValueError:
        raise UsageError(
            f"time {text!r}: expected an ISO time (2024-05-01T12:00:00Z) or an offset "
            "from the file start (+90s, +10m, +2h, +1d)"
        ) from None
    if dt.tzinfo is None:
        try:
            dt = dt.replace(tzinfo=ZoneInfo(timezone))
        except ZoneInfoNotFoundError:
            raise UsageError(f"unknown time zone {timezone!r}") from None
    delta = dt - datetime(1970, 1, 1, tzinfo=ZoneInfo("UTC"))
    ns = (delta.days * 86400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000
    return TimeSpec(text, absolute_ns=ns)


def format_t_ns(t_ns: int) -> str:
    """UTC ISO time of ``t_ns`` (seconds resolution), for messages and the progress bar."""
    dt = datetime(1970, 1, 1) + timedelta(microseconds=t_ns // 1000)
    return dt.strftime("%Y-%m-%dT%H:%M:%SZ")
