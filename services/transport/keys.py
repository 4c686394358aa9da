"""Every Zenoh key expression of the project, built from the unit name (DESIGN section 3).

Nothing else in the code base spells a key: services, tests and tools call these functions, so
a key changes in one place. Key-expression matching (``*`` one chunk, ``**`` any number of
chunks, ``$*`` inside a chunk) is implemented here too, for the in-memory bus; a test checks
it against ``zenoh.KeyExpr.intersects``.
"""

from __future__ import annotations

import re
from functools import lru_cache

import schemas

ROOT = "hrsg"  # first chunk of every key
ALL = "hrsg/**"  # every stream of every unit: what the recorder subscribes to
DEFAULT_UNIT = "u1"

_BAD_CHUNK = re.compile(r"[/*$?#\s]")


def check_unit(unit: str) -> str:
    """The unit name, checked to be one plain key chunk (no ``/``, wildcards, blanks)."""
    if not unit or _BAD_CHUNK.search(unit):
        raise ValueError(f"unit name {unit!r} must be one key chunk without / * $ ? # or blanks")
    return unit


def check_service(name: str) -> str:
    """A service name, checked to be one plain key chunk."""
    if not name or _BAD_CHUNK.search(name):
        raise ValueError(f"service name {name!r} must be one key chunk")
    return name


def prefix(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>``."""
    return f"{ROOT}/{check_unit(unit)}"


def unit_all(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/**``: every stream of one unit."""
    return f"{prefix(unit)}/**"


def stream(unit: str, name: str) -> str:
    """``hrsg/<unit>/<name>``: the key of a declared stream (services.runtime.topology)."""
    return f"{prefix(unit)}/{check_service(name)}"


def raw(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/raw``: RawPoint, one historian row as read."""
    return f"{prefix(unit)}/raw"


def sample(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/sample``: PlantSample, one resampled tick."""
    return f"{prefix(unit)}/sample"


def disturbance(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/disturbance``: PlantSample, twin mode's historian ticks."""
    return f"{prefix(unit)}/disturbance"


def estimate(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/estimate``: StateEstimate."""
    return f"{prefix(unit)}/estimate"


def leak(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/leak``: LeakStatus."""
    return f"{prefix(unit)}/leak"


def gains(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/gains``: Gains."""
    return f"{prefix(unit)}/gains"


def command(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/command``: ControlCommand."""
    return f"{prefix(unit)}/command"


def event(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/event``: Event."""
    return f"{prefix(unit)}/event"


def health(unit: str, service: str) -> str:
    """``hrsg/<unit>/health/<service>``: liveliness token and Heartbeat of one service."""
    return f"{prefix(unit)}/health/{check_service(service)}"


def health_all(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/health/*``: every service's token or heartbeat."""
    return f"{prefix(unit)}/health/*"


def replay_control(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/replay/control``: queryable (pause, resume, step, seek, rate, status)."""
    return f"{prefix(unit)}/replay/control"


def leak_ack(unit: str = DEFAULT_UNIT) -> str:
    """``hrsg/<unit>/leak/ack``: queryable (acknowledge, shelve, unshelve the leak alarm)."""
    return f"{prefix(unit)}/leak/ack"


def service_of_health(key: str) -> str | None:
    """``hrsg/u1/health/replay`` -> ``replay``; None for any other key."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[2] == "health":
        return parts[3]
    return None


def stream_name(key: str) -> str | None:
    """Stream name of a key: ``hrsg/u1/sample`` -> ``sample``; health keys -> ``health``.

    None for keys outside ``hrsg/<unit>/<stream>`` (they are still recorded, schemaless).
    """
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    if len(parts) == 4 and parts[2] == "health":
        return "health"
    if len(parts) == 3:
        return parts[2]
    return None


def schema_name(key: str) -> str | None:
    """Message type (JSON Schema name) carried on a key, or None when no schema is known."""
    stream = stream_name(key)
    return None if stream is None else schemas.STREAM_SCHEMAS.get(stream)


# ---------------------------------------------------------------------------------------
# Key-expression matching (the subset of Zenoh's rules the project uses)


def _chunk_regex(chunk: str) -> re.Pattern[str]:
    """A chunk with ``$*`` (any substring) as a regex; ``*`` alone is any non-empty chunk."""
    if chunk == "*":
        return re.compile(r".+")
    return re.compile("".join(".*" if p == "$*" else re.escape(p)
                              for p in re.split(r"(\$\*)", chunk) if p))


def _chunks_intersect(a: str, b: str) -> bool:
    if a == b or a == "*" or b == "*":
        return True
    wild_a, wild_b = "$*" in a, "$*" in b
    if wild_a and wild_b:
        # Both have in-chunk wildcards: they intersect when their literal prefix and suffix agree.
        pa, sa = a.split("$*")[0], a.split("$*")[-1]
        pb, sb = b.split("$*")[0], b.split("$*")[-1]
        return (pa.startswith(pb) or pb.startswith(pa)) and (sa.endswith(sb) or sb.endswith(sa))
    if wild_a:
        return _chunk_regex(a).fullmatch(b) is not None
    if wild_b:
        return _chunk_regex(b).fullmatch(a) is not None
    return False


@lru_cache(maxsize=4096)
def intersects(a: str, b: str) -> bool:
    """True when key expressions ``a`` and ``b`` share at least one key (Zenoh semantics).

    ``*`` matches exactly one chunk, ``**`` zero or more chunks, ``$*`` any part of a chunk.
    """
    return _intersect(tuple(a.split("/")), tuple(b.split("/")))


@lru_cache(maxsize=16384)
def _intersect(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a:
        return all(c == "**" for c in b)
    if not b:
        return all(c == "**" for c in a)
    if a[0] == "**":
        # `**` matches nothing, or swallows b's first chunk and may go on.
        return _intersect(a[1:], b) or _intersect(a, b[1:])
    if b[0] == "**":
        return _intersect(a, b[1:]) or _intersect(a[1:], b)
    return _chunks_intersect(a[0], b[0]) and _intersect(a[1:], b[1:])
