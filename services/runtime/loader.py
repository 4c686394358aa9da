"""One loader for every typed options struct of the shell, in the style of frequenz-sdk's
``load_config(cls, config)``.

Every table of a site file (``[replay]``, ``[record]``, ``[zenoh]``, ``[services.NAME]``)
and every ``RunConfig.services_cfg[NAME]`` is turned into a frozen, typed object by
:func:`load_config`: unknown keys are refused, types are checked (TOML's own: an integer
where a number is asked is fine, a string is not), and a struct's own ``__post_init__``
checks ranges. An error names the file, the line and the key::

    site.toml:12: [services.estimator] reject_summary_s: Expected `float`, got `str`

:func:`check_run` loads every table of a run at once, so ``hrsg up``, ``hrsg replay`` and
``hrsg serve`` refuse a typo before any service starts (not later, in one child process).
Options of a stage are declared with it (``Stage.options``); the tables that belong to no
stage are :data:`TABLES`.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import msgspec

from pipeline.errors import ConfigError
from services.runtime.topology import load_object, topology_of

if TYPE_CHECKING:
    from services.runtime.config import RunConfig

T = TypeVar("T")

# [services.NAME] tables that belong to no stage: NAME -> "module:Struct"
TABLES = {
    "model": "services.stages.model:ModelOptions",
    "supervisor": "services.ops.supervisor:SupervisorOptions",
}


class Options(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base of the stages' options structs: ``[services.NAME] enabled = false`` leaves the
    stage out of a run (services.runtime.topology); unknown keys are refused.
    ``site_paths`` names the options that are file paths: in a site file, relative to
    its folder (:func:`site_relative`)."""

    site_paths: ClassVar[tuple[str, ...]] = ()  # options holding paths (site-relative)
    enabled: bool = True  # take part in runs that want this stage


def site_relative(tables: Mapping[str, dict[str, Any]], extra: Mapping[str, str],
                  base: Path) -> dict[str, dict[str, Any]]:
    """``[services.NAME]`` tables of a site file with the paths their options struct
    declares (``Options.site_paths``) made relative to the file's folder ``base``;
    tables of unknown services are left for :func:`check_run` to refuse."""
    from services.runtime.config import RunConfig

    topo = topology_of(RunConfig(extra=dict(extra)))
    known = set(topo.names())
    out: dict[str, dict[str, Any]] = {}
    for name, table in tables.items():
        spec = topo.stage(name).options if name in known else None
        paths: tuple[str, ...] = ()
        if spec is not None:
            paths = getattr(load_object(spec, f"[services.{name}] options"), "site_paths", ())
        t = dict(table)
        for k in paths:
            v = t.get(k)
            if isinstance(v, str) and v and not Path(v).is_absolute():
                t[k] = str(base / v)
        out[name] = t
    return out


def load_config(cls: type[T], table: Mapping[str, Any] | None, section: str, *,
                file: str | None = None) -> T:
    """``table`` (a TOML table, or None for an empty one) as a ``cls``: a msgspec Struct
    (``forbid_unknown_fields``) or a dataclass. ConfigError naming ``[section] key`` and,
    with ``file``, the line where that key is set."""
    data = {} if table is None else table
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{section}] must be a table", file=file,
                          line=locate(file, section, None))
    if dataclasses.is_dataclass(cls):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(k for k in data if k not in known)
        if unknown:
            raise _error(f"unknown option {unknown[0]!r}", section, [unknown[0]], file)
    try:
        return msgspec.convert(dict(data), type=cls)
    except msgspec.ValidationError as exc:
        text = str(exc)
        path = _path_of(text)
        placed = re.match(r"^\[([^\]]+)\] ([^:\s]+): ", text)
        if placed:  # a check of the struct's own that names its table and key already
            raise ConfigError(text, file=file,
                              line=locate(file, placed.group(1), placed.group(2))) from None
        m = re.search(r"unknown field `([^`]+)`", text)
        if m:
            path = [*path, m.group(1)]
            text = f"unknown option {m.group(1)!r}"
        else:
            text = re.sub(r" - at `\$[^`]*`$", "", text)
        raise _error(text, section, path, file) from None


def options(cfg: RunConfig, name: str, cls: type[T]) -> T:
    """``[services.NAME]`` of ``cfg``'s run as a ``cls`` (:func:`load_config`)."""
    return load_config(cls, cfg.services_cfg.get(name), f"services.{name}",
                       file=cfg.config_file)


def check_run(cfg: RunConfig) -> None:
    """Load every options table of ``cfg``'s run, and refuse ``[services.NAME]`` tables of
    services that do not exist: ConfigError (file, line, key) before anything starts."""
    topo = topology_of(cfg)
    known = set(topo.names()) | set(TABLES)
    for name in cfg.services_cfg:
        if name not in known:
            raise ConfigError(f"[services.{name}]: no such service; known: "
                              f"{', '.join(sorted(known))}", file=cfg.config_file,
                              line=locate(cfg.config_file, f"services.{name}", None))
        if cfg.services_cfg[name].get("enabled", True) is False:
            continue  # a stage turned off: it does not run, its other options may be unset
        spec = TABLES.get(name)
        if spec is None:
            st = topo.stage(name)
            spec = st.options
        if spec is not None:
            obj = options(cfg, name, load_object(spec, f"[services.{name}] options"))
            check = getattr(obj, "check", None)
            if callable(check):
                try:
                    check(cfg)
                except ConfigError as exc:
                    if exc.file is not None or cfg.config_file is None:
                        raise
                    raise ConfigError(exc.reason, file=cfg.config_file,
                                      line=locate(cfg.config_file, f"services.{name}",
                                                  None)) from None


# ---------------------------------------------------------------------------------------
# Where a key is set


def _path_of(text: str) -> list[str]:
    """``... - at `$.filter.q_x1``` -> ["filter", "q_x1"] (indices dropped)."""
    m = re.search(r" - at `\$([^`]*)`$", text)
    if not m:
        return []
    return [p for p in re.split(r"\.|\[\d+\]", m.group(1)) if p]


def _error(reason: str, section: str, path: list[str], file: str | None) -> ConfigError:
    sect = ".".join([section, *path[:-1]])
    key = path[-1] if path else None
    where = f"[{sect}] {key}: " if key else f"[{sect}]: "
    return ConfigError(where + reason, file=file, line=locate(file, sect, key))


_HEADER = re.compile(r"^\s*\[\s*([^\]\[]+?)\s*\]\s*(#.*)?$")


def locate(file: str | None, section: str, key: str | None) -> int | None:
    """The line (1-based) of ``key = ...`` in table ``[section]`` of the TOML ``file``, or
    of the table's header when ``key`` is None or not found there; None when unknown (no
    file, or the table is written inline or with dotted keys)."""
    if file is None:
        return None
    try:
        with open(file, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError):
        return None
    header: int | None = None
    current = ""
    keyed = re.compile(rf"^\s*[\"']?{re.escape(key)}[\"']?\s*=") if key else None
    for i, line in enumerate(lines, 1):
        m = _HEADER.match(line)
        if m:
            current = m.group(1).replace('"', "").replace("'", "").replace(" ", "")
            if current == section:
                header = i
            continue
        if current == section and keyed is not None and keyed.match(line):
            return i
    return header


def overrides(cls: type[Any], table: Mapping[str, Any] | None, section: str, *,
              skip: tuple[str, ...] = (), file: str | None = None) -> dict[str, Any]:
    """Keyword overrides of fields of the core's config dataclass ``cls`` from a TOML table
    (``[services.estimator.filter]`` -> ``EstimatorConfig``): each value checked against
    the field's type as :func:`load_config` does; unknown keys and the ``skip`` fields
    (set from the model, not the file) refused."""
    hints = _hints(cls)
    out: dict[str, Any] = {}
    for k, v in (table or {}).items():
        if k not in hints or k in skip:
            raise _error(f"unknown option {k!r}", section, [k], file)
        try:
            out[k] = msgspec.convert(v, type=hints[k])
        except msgspec.ValidationError as exc:
            raise _error(re.sub(r" - at `\$[^`]*`$", "", str(exc)), section, [k],
                         file) from None
    return out


def _hints(cls: type[Any]) -> dict[str, Any]:
    import typing

    names = [f.name for f in dataclasses.fields(cls)]
    try:
        hints = typing.get_type_hints(cls)
    except (NameError, TypeError):  # a forward reference it cannot resolve: any value
        hints = {}
    return {n: hints.get(n, Any) for n in names}
