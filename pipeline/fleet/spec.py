"""The fleet file (``hrsg fleet run FLEET.toml``, DESIGN section 6) as typed, frozen objects.

::

    [fleet]
    split = "1d"                  # one task per unit and period (a duration)
    warmup = "30m"                # replayed before each task's period, outputs discarded
    run = ["shadow", "twin:proposed", "twin:baseline"]   # what each task runs (then analyze)
    start = "2024-01-01T00:00:00Z"   # optional: first instant to cover (default: the data's)
    end = "2024-03-01T00:00:00Z"     # optional: end of the cover, exclusive (default: data's)
    fit_hours = 6.0               # optional: identification window from the slice start [h]
    pinn_model = "model.pt"       # optional: PINN checkpoint of the gains (default: shipped)
    retries = 2                   # optional: attempts after a task's first failure
    reports = true                # optional: one HTML report per task

    [[units]]
    name = "u1"
    files = ["u1/*.csv"]          # relative to the fleet file; globs allowed
    tags = "u1/unit1.tags.toml"   # optional: default FILE.tags.toml beside each file
    model = "u1/unit1.model.toml" # optional: the unit's reference model
    plant = "u1/unit1.model.toml" # optional: the twin's plant (default: high-fidelity)

Loading refuses unknown keys and wrong types with a one-line :class:`ConfigError` naming the
file, the line and the key. Paths are resolved relative to the fleet file's folder; globs are
expanded (sorted) at load time, and a unit whose patterns match no file is an error.
"""

from __future__ import annotations

import glob
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError

NS = 1_000_000_000
RUN_KINDS = ("shadow", "twin")  # what a run entry starts with
CONTROLLERS = ("proposed", "baseline", "ff")
DEFAULT_RUNS = ("shadow", "twin:proposed", "twin:baseline")
_DURATION = re.compile(r"^\s*((?:\d+(?:\.\d*)?\s*[dhms]\s*)+)$")
_DURATION_PART = re.compile(r"(\d+(?:\.\d*)?)\s*([dhms])")
_UNIT_S = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0}
_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")  # a unit name is one key chunk of hrsg/<unit>/...

FLEET_KEYS = ("split", "warmup", "run", "start", "end", "fit_hours", "pinn_model", "retries",
              "reports")
UNIT_KEYS = ("name", "files", "tags", "model", "plant")


@dataclass(frozen=True)
class RunKind:
    """One entry of ``[fleet] run``: ``shadow[:controller]`` or ``twin:controller``."""

    mode: str  # shadow | twin
    controller: str  # proposed | baseline | ff

    @property
    def label(self) -> str:
        """``shadow`` (proposed in shadow mode), ``shadow_baseline``, ``twin_proposed``..."""
        if self.mode == "shadow" and self.controller == "proposed":
            return "shadow"
        return f"{self.mode}_{self.controller}"

    @property
    def text(self) -> str:
        """As written in the fleet file (canonical form)."""
        if self.mode == "shadow" and self.controller == "proposed":
            return "shadow"
        return f"{self.mode}:{self.controller}"


@dataclass(frozen=True)
class UnitSpec:
    """One ``[[units]]`` entry, paths resolved."""

    name: str  # unit name: the <unit> of every key, and the folder under DIR/tasks/
    files: tuple[str, ...]  # historian exports (globs expanded, sorted, absolute)
    tags: str | None  # tag map; None = FILE.tags.toml beside each file
    model: str | None  # the unit's reference model (hrsg fit); None = identified per task
    plant: str | None  # the twin's plant: a model file or module:Class; None = hifi
    line: int | None = None  # line of its [[units]] header in the fleet file


@dataclass(frozen=True)
class FleetSpec:
    """The whole fleet file."""

    path: str  # the fleet file
    split_ns: int  # task period [ns]; periods are whole multiples of it since 1970 UTC
    warmup_ns: int  # replayed before each period, outputs discarded [ns]
    runs: tuple[RunKind, ...]  # what each task runs, in order
    units: tuple[UnitSpec, ...]
    start_ns: int | None = None  # first instant covered [UTC ns]; None = the data's first
    end_ns: int | None = None  # end of the cover, exclusive [UTC ns]; None = data's last + 1
    fit_hours: float = 6.0  # identification window from the slice start [h]
    pinn_model: str | None = None  # PINN checkpoint; None = the shipped one
    retries: int = 2  # further attempts of a task that failed unexpectedly
    reports: bool = True  # one HTML report per task


def parse_duration(text: str, *, what: str = "duration", file: str | None = None,
                   line: int | None = None) -> int:
    """``"1d"``, ``"30m"``, ``"1h30m"``, ``"90s"`` -> nanoseconds (> 0 unless ``"0s"``)."""
    m = _DURATION.match(text) if isinstance(text, str) else None
    if m is None:
        raise ConfigError(f"{what}: {text!r} is not a duration such as 1d, 6h, 30m, 90s",
                          file=file, line=line)
    total = sum(float(v) * _UNIT_S[u] for v, u in _DURATION_PART.findall(m.group(1)))
    return round(total * NS)


def format_duration(ns: int) -> str:
    """Nanoseconds -> the shortest ``1d``/``6h``/``30m``/``90s`` spelling."""
    s = ns / NS
    for unit, size in (("d", 86400), ("h", 3600), ("m", 60)):
        if s >= size and s % size == 0:
            return f"{int(s // size)}{unit}"
    return f"{s:g}s"


def parse_time(text: str, *, what: str, file: str | None = None,
               line: int | None = None) -> int:
    """An ISO-8601 time (UTC unless it carries an offset; a date alone is its midnight UTC)
    -> UTC ns."""
    try:
        dt = datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not an ISO time such as "
                          "2024-01-01T00:00:00Z", file=file, line=line) from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    delta = dt - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86400 + delta.seconds) * NS + delta.microseconds * 1000


def parse_run(text: str, *, file: str | None = None, line: int | None = None) -> RunKind:
    """``shadow``, ``shadow:baseline``, ``twin:proposed``, ..."""
    if not isinstance(text, str):
        raise ConfigError(f"fleet.run: entries must be strings, not {text!r}", file=file,
                          line=line)
    mode, _, ctrl = text.strip().partition(":")
    if mode not in RUN_KINDS:
        raise ConfigError(f"fleet.run: {text!r}: expected shadow[:CONTROLLER] or "
                          "twin:CONTROLLER", file=file, line=line)
    ctrl = ctrl or ("proposed" if mode == "shadow" else "")
    if ctrl not in CONTROLLERS:
        raise ConfigError(f"fleet.run: {text!r}: the controller must be one of "
                          f"{', '.join(CONTROLLERS)}", file=file, line=line)
    return RunKind(mode, ctrl)


# ---------------------------------------------------------------------------------------
# Where a key is (tomllib gives no positions): the line of its table, then of the key


def _header_lines(text: str) -> list[tuple[int, str]]:
    out = []
    for i, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if s.startswith("["):
            out.append((i, s.split("#", 1)[0].strip()))
    return out


def _table_line(text: str, header: str, index: int = 0) -> int | None:
    """Line of the ``index``-th ``header`` (``[fleet]``, ``[[units]]``)."""
    hits = [i for i, h in _header_lines(text) if h.replace(" ", "") == header]
    return hits[index] if index < len(hits) else None


def _key_line(text: str, table_line: int | None, key: str) -> int | None:
    """Line of ``key = ...`` in the table whose header is on ``table_line`` (None: the
    top level, before any table); the table's line when the key is not found."""
    lines = text.splitlines()
    pat = re.compile(rf"^\s*[\"']?{re.escape(key)}[\"']?\s*=")
    for i in range(0 if table_line is None else table_line, len(lines)):
        if lines[i].strip().startswith("["):
            break
        if pat.match(lines[i]):
            return i + 1
    return table_line


# ---------------------------------------------------------------------------------------
# Loading


def _str(v: Any, key: str, file: str, line: int | None) -> str:
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(f"{key} must be a non-empty string, not {v!r}", file=file, line=line)
    return v


def _resolve(base: Path, p: str) -> str:
    q = Path(p).expanduser()
    return str(q if q.is_absolute() else (base / q))


def _plant(base: Path, spec: str) -> str:
    """A plant spec: module:Class stays as written; a path is resolved."""
    if spec in ("", "hifi"):
        return "hifi"
    if ":" in spec and Path(spec).suffix != ".toml":
        return spec
    return _resolve(base, spec)


def _unit(t: Mapping[str, Any], i: int, base: Path, file: str, text: str) -> UnitSpec:
    hl = _table_line(text, "[[units]]", i)
    unknown = sorted(set(t) - set(UNIT_KEYS))
    if unknown:
        raise ConfigError(f"units[{i}]: unknown key {unknown[0]!r} (known: "
                          f"{', '.join(UNIT_KEYS)})", file=file,
                          line=_key_line(text, hl, unknown[0]))
    if "name" not in t:
        raise ConfigError(f"units[{i}]: name is required", file=file, line=hl)
    name = _str(t["name"], f"units[{i}].name", file, _key_line(text, hl, "name"))
    if not _NAME.match(name):
        raise ConfigError(f"units[{i}].name {name!r}: letters, digits, '_', '.', '-' only "
                          "(it is a key chunk hrsg/<unit>/...)", file=file,
                          line=_key_line(text, hl, "name"))
    where = f"unit {name}"
    fl = _key_line(text, hl, "files")
    pats = t.get("files")
    if isinstance(pats, str):
        pats = [pats]
    if not isinstance(pats, list) or not pats or not all(isinstance(p, str) for p in pats):
        raise ConfigError(f"{where}: files must be a non-empty list of paths or globs",
                          file=file, line=fl if "files" in t else hl)
    files: dict[str, None] = {}
    for p in pats:
        full = _resolve(base, p)
        hits = sorted(glob.glob(full)) if glob.has_magic(full) else (
            [full] if Path(full).exists() else [])
        if not hits:
            raise ConfigError(f"{where}: files {p!r} matches no file", file=file, line=fl)
        for h in hits:
            if Path(h).is_file() and not h.endswith((".tags.toml", ".truth.csv",
                                                      ".manifest.json")):
                files.setdefault(str(Path(h).resolve()), None)
    if not files:
        raise ConfigError(f"{where}: files {pats!r} matches no historian file", file=file,
                          line=fl)
    opt: dict[str, str | None] = {}
    for key in ("tags", "model", "plant"):
        v = t.get(key)
        if v is None:
            opt[key] = None
            continue
        kl = _key_line(text, hl, key)
        s = _str(v, f"{where}: {key}", file, kl)
        if key == "plant":
            opt[key] = _plant(base, s)
            continue
        path = _resolve(base, s)
        if not Path(path).is_file():
            raise ConfigError(f"{where}: {key} file {s!r} not found", file=file, line=kl)
        opt[key] = str(Path(path).resolve())
    return UnitSpec(name=name, files=tuple(files), tags=opt["tags"], model=opt["model"],
                    plant=opt["plant"], line=hl)


def parse_fleet(text: str, path: str) -> FleetSpec:
    """A :class:`FleetSpec` from the fleet file's text (``path`` names it in errors and
    anchors its relative paths)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise ConfigError(f"not valid TOML: {exc}", file=path,
                          line=int(m.group(1)) if m else None) from None
    unknown = sorted(set(data) - {"fleet", "units"})
    if unknown:
        raise ConfigError(f"unknown table or key {unknown[0]!r} (expected [fleet] and "
                          "[[units]])", file=path, line=_key_line(text, None, unknown[0])
                          or _table_line(text, f"[{unknown[0]}]"))
    f = data.get("fleet", {})
    fl = _table_line(text, "[fleet]")
    if not isinstance(f, dict):
        raise ConfigError("[fleet] must be a table", file=path, line=fl)
    bad = sorted(set(f) - set(FLEET_KEYS))
    if bad:
        raise ConfigError(f"fleet: unknown key {bad[0]!r} (known: {', '.join(FLEET_KEYS)})",
                          file=path, line=_key_line(text, fl, bad[0]))

    def line(key: str) -> int | None:
        return _key_line(text, fl, key)

    split = parse_duration(f.get("split", "1d"), what="fleet.split", file=path,
                           line=line("split"))
    if split < NS:
        raise ConfigError("fleet.split must be at least 1s", file=path, line=line("split"))
    warmup = parse_duration(f.get("warmup", "30m"), what="fleet.warmup", file=path,
                            line=line("warmup")) if f.get("warmup", "30m") not in ("0", 0) else 0
    runs_t = f.get("run", list(DEFAULT_RUNS))
    if not isinstance(runs_t, list) or not runs_t:
        raise ConfigError("fleet.run must be a non-empty list such as [\"shadow\", "
                          "\"twin:proposed\"]", file=path, line=line("run"))
    runs = tuple(parse_run(r, file=path, line=line("run")) for r in runs_t)
    if len({r.label for r in runs}) != len(runs):
        raise ConfigError("fleet.run lists the same run twice", file=path, line=line("run"))
    start = None if f.get("start") is None else parse_time(
        f["start"], what="fleet.start", file=path, line=line("start"))
    end = None if f.get("end") is None else parse_time(
        f["end"], what="fleet.end", file=path, line=line("end"))
    if start is not None and end is not None and end <= start:
        raise ConfigError("fleet.end must be after fleet.start", file=path, line=line("end"))
    fit = f.get("fit_hours", 6.0)
    if isinstance(fit, bool) or not isinstance(fit, int | float) or not fit > 0:
        raise ConfigError(f"fleet.fit_hours must be a positive number of hours, not {fit!r}",
                          file=path, line=line("fit_hours"))
    retries = f.get("retries", 2)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ConfigError(f"fleet.retries must be an integer >= 0, not {retries!r}", file=path,
                          line=line("retries"))
    reports = f.get("reports", True)
    if not isinstance(reports, bool):
        raise ConfigError("fleet.reports must be true or false", file=path,
                          line=line("reports"))
    base = Path(path).resolve().parent
    pinn = None
    if f.get("pinn_model") is not None:
        pinn = _resolve(base, _str(f["pinn_model"], "fleet.pinn_model", path,
                                   line("pinn_model")))
        if not Path(pinn).is_file():
            raise ConfigError(f"fleet.pinn_model {f['pinn_model']!r} not found", file=path,
                              line=line("pinn_model"))
    units_t = data.get("units", [])
    if not isinstance(units_t, list) or not units_t:
        raise ConfigError("no [[units]]: list at least one unit", file=path)
    units = tuple(_unit(u, i, base, path, text) if isinstance(u, dict) else _not_table(i, path)
                  for i, u in enumerate(units_t))
    seen: set[str] = set()
    for u in units:
        if u.name in seen:
            raise ConfigError(f"unit {u.name!r} is listed twice", file=path, line=u.line)
        seen.add(u.name)
    return FleetSpec(path=str(Path(path).resolve()), split_ns=split, warmup_ns=warmup,
                     runs=runs, units=units, start_ns=start, end_ns=end, fit_hours=float(fit),
                     pinn_model=pinn, retries=retries, reports=reports)


def _not_table(i: int, path: str) -> UnitSpec:
    raise ConfigError(f"units[{i}] must be a table ([[units]])", file=path)


def load_fleet(path: str | Path) -> FleetSpec:
    """Read and parse a fleet file; :class:`ConfigError` (file, line, key) on any mistake."""
    p = Path(path)
    if not p.exists():
        raise ConfigError("no such fleet file", file=str(p))
    if p.is_dir():
        raise ConfigError("is a directory, not a fleet file", file=str(p))
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError("not UTF-8 text", file=str(p)) from None
    return parse_fleet(text, str(p))


def run_labels(runs: Sequence[RunKind]) -> tuple[str, ...]:
    return tuple(r.label for r in runs)
