"""The high-fidelity plant's parameter file: one :class:`HifiParams` as TOML.

``hrsg replay FILE --mode twin --plant FILE.plant.toml`` runs :class:`HifiPlant` with these
parameters (``services.plant.load_plant``); ``benchmarks/unseen.py`` writes one beside each
random plant's export, so the twin runs the very plant the export was simulated on.

Layout (units in the comments the writer emits, from :class:`HifiParams`)::

    format = "hrsg-plant"        # fixed: tells it from a fitted model (format = "hrsg-model")
    version = 1                  # file layout version
    [meta]                       # optional, free: where the plant comes from (strings, numbers)
    [hifi]                       # HifiParams fields but the valve; a missing one: its default
    p_steam_bar = 100.0          # HP steam pressure of the property tables [bar]
    ...
    [hifi.valve]                 # installed characteristic (ValveCurve), optional
    demand = [0.0, 0.2, ...]     # DCS demand breakpoints [kg/s], strictly increasing
    flow = [0.0, 0.0, ...]       # valve flow at those breakpoints [kg/s], non-decreasing

Floats are written with ``repr``: a file read back gives the same :class:`HifiParams`, bit
for bit. An unknown key, a wrong type or a value the plant cannot run with is a
:class:`~pipeline.errors.ConfigError` naming the file, line and key.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError
from pipeline.plant.hifi import HifiParams
from pipeline.plant.valve import ValveCurve

FORMAT = "hrsg-plant"
VERSION = 1
_INT_FIELDS = frozenset({"n_segments", "seed"})
_FIELDS = tuple(f.name for f in dataclasses.fields(HifiParams) if f.name != "valve")


def _comments() -> dict[str, str]:
    """Each HifiParams field's own comment (its unit), read from the class source."""
    try:
        src = inspect.getsource(HifiParams)
    except (OSError, TypeError):  # no source (frozen build): files without comments
        return {}
    out: dict[str, str] = {}
    for m in re.finditer(r"^\s+(\w+): [^=\n]+= [^#\n]*#\s*(.+)$", src, re.MULTILINE):
        out[m.group(1)] = m.group(2).strip()
    return out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else
                                                                        "-inf"))
    s = str(v)
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", " ") + '"'


def dumps(params: HifiParams, meta: Mapping[str, Any] | None = None) -> str:
    """The file's text for ``params`` (module docstring layout); ``meta``: strings and
    numbers to record where the plant comes from."""
    notes = _comments()
    lines = ["# High-fidelity plant parameters (pipeline.plant.hifi.HifiParams):",
             "#   hrsg replay FILE --mode twin --plant THIS_FILE",
             f"format = {_toml_value(FORMAT)}", f"version = {VERSION}"]
    if meta:
        lines += ["", "[meta]"]
        for k, v in meta.items():
            lines.append(f"{k} = {_toml_value(v)}")
    lines += ["", "[hifi]"]
    for name in _FIELDS:
        v = getattr(params, name)
        text = f"{name} = {_toml_value(float(v) if name not in _INT_FIELDS else int(v))}"
        c = notes.get(name)
        lines.append(f"{text:<40s} # {c}" if c else text)
    lines += ["", "[hifi.valve]  # installed characteristic: DCS demand [kg/s] -> flow [kg/s]",
              "demand = [" + ", ".join(_toml_value(float(x)) for x in params.valve.demand) + "]",
              "flow = [" + ", ".join(_toml_value(float(x)) for x in params.valve.flow) + "]"]
    return "\n".join(lines) + "\n"


def write(path: str | Path, params: HifiParams, meta: Mapping[str, Any] | None = None) -> None:
    """Write :func:`dumps` to ``path``."""
    Path(path).write_text(dumps(params, meta), encoding="utf-8", newline="")


def _line(text: str, table: str | None, key: str | None) -> int | None:
    """Best-effort 1-based line of ``key`` in ``[table]`` (or of the table's header)."""
    current: str | None = None
    header: int | None = None
    for i, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        m = re.match(r"^\[\s*([^\]]+?)\s*\]", s)
        if m:
            current = m.group(1).replace(" ", "")
            if current == table:
                header = i
                if key is None:
                    return i
            continue
        if key is not None and current == table and re.match(rf"^{re.escape(key)}\s*=", s):
            return i
    return header


def loads(text: str, file: str | None = None) -> HifiParams:
    """The :class:`HifiParams` of a plant file's text (``file`` names it in errors)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not a TOML plant file: {exc}", file=file) from None

    def err(reason: str, table: str | None, key: str | None) -> ConfigError:
        where = ".".join(p for p in (table, key) if p)
        return ConfigError(f"{where}: {reason}" if where else reason, file=file,
                           line=_line(text, table, key))

    if doc.get("format") != FORMAT:
        raise err(f'not a plant file: it needs format = "{FORMAT}" (a model from hrsg fit '
                  'says "hrsg-model")', None, "format")
    if doc.get("version", VERSION) != VERSION:
        raise err(f"unsupported version {doc.get('version')!r} (this reads {VERSION})", None,
                  "version")
    unknown = sorted(set(doc) - {"format", "version", "meta", "hifi"})
    if unknown:
        raise err("unknown key (known: format, version, meta, hifi)", None, unknown[0])
    hifi = doc.get("hifi", {})
    if not isinstance(hifi, dict):
        raise err("must be a table", None, "hifi")
    changes: dict[str, Any] = {}
    for key, v in hifi.items():
        if key == "valve":
            continue
        if key not in _FIELDS:
            raise err(f"unknown parameter (known: {', '.join(_FIELDS)}, valve)", "hifi", key)
        if key in _INT_FIELDS:
            if isinstance(v, bool) or not isinstance(v, int):
                raise err("must be an integer", "hifi", key)
        else:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise err("must be a number", "hifi", key)
            v = float(v)
            if not math.isfinite(v):
                raise err("must be finite", "hifi", key)
        changes[key] = v
    if changes.get("n_segments", 1) < 1:
        raise err("must be >= 1", "hifi", "n_segments")
    valve = hifi.get("valve")
    if valve is not None:
        if not isinstance(valve, dict) or set(valve) != {"demand", "flow"}:
            raise err("must be a table with exactly demand = [...] and flow = [...]", "hifi",
                      "valve")
        arrays: dict[str, tuple[float, ...]] = {}
        for k in ("demand", "flow"):
            a = valve[k]
            if not isinstance(a, list) or not all(
                    isinstance(x, int | float) and not isinstance(x, bool) for x in a):
                raise err("must be a list of numbers", "hifi.valve", k)
            arrays[k] = tuple(float(x) for x in a)
        try:
            changes["valve"] = ValveCurve(arrays["demand"], arrays["flow"])
        except ValueError as exc:
            raise err(str(exc), "hifi.valve", None) from None
    return dataclasses.replace(HifiParams(), **changes)


def load(path: str | Path) -> HifiParams:
    """:func:`loads` of the file ``path``; ConfigError when unreadable or invalid."""
    p = str(path)
    try:
        text = Path(p).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read the plant file: {exc}", file=p) from None
    return loads(text, file=p)


def is_plant_file(path: str | Path) -> bool:
    """True when ``path`` is a TOML file that says ``format = "hrsg-plant"`` (the check
    ``--plant`` makes before reading it as a fitted model instead)."""
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return False
    return doc.get("format") == FORMAT
