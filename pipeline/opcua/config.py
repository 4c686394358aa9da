"""``[source] format = "opcua"`` of a tag map (DESIGN section 6) and per-signal node refs.

```toml
[source]
format = "opcua"
endpoint = "opc.tcp://dcs-opc.plant.local:4840/"
security = "Basic256Sha256,SignAndEncrypt"   # None | Basic256Sha256,Sign | ...,SignAndEncrypt
certificate = "pki/hrsg-client.der"          # our application certificate (DER or PEM)
private_key = "pki/hrsg-client.pem"          # its private key (PEM)
server_certificate = "pki/trusted/dcs.der"   # optional: trust exactly this server certificate
trust_dir = "pki/trusted"                    # optional: trust server certificates in here
user = "hrsg-reader"                         # optional: user name (read-only account)
password_file = "/etc/hrsg/opcua.pw"         # optional: password in a file (first line)
password_env = "HRSG_OPCUA_PASSWORD"         # optional: ... or in an environment variable
sampling_interval_ms = 250.0                 # server-side sampling of each item [ms]
publishing_interval_ms = 100.0               # how often the server sends changes [ms]
period_s = 1.0                               # the tick, as for every source
max_gap_s = 30.0

[signals.T_sh_out]
node = "ns=2;s=10HAH50CT001"                 # a NodeId, or a browse path from Root:
# node = "/0:Objects/2:DCS/2:10HAH50CT001"
unit = "degC"                                # unit, scale, offset, full_scale_kg_s as usual
```

Paths are relative to the tag map's folder. A password is never written in the tag map
itself (it is recorded in the MCAP); a ``user`` without ``password_file`` or
``password_env`` logs in with an empty password.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

POLICIES = ("None", "Basic256Sha256")
MODES = ("None", "Sign", "SignAndEncrypt")
TRIGGERS = ("status_value", "status_value_timestamp")

# Keys of [source] that only an OPC UA tag map has.
SOURCE_KEYS = frozenset({
    "endpoint", "security", "certificate", "private_key", "server_certificate", "trust_dir",
    "password",  # known only to be refused with the reason (never in a tag map)
    "user", "password_file", "password_env", "sampling_interval_ms",
    "publishing_interval_ms", "queue_size", "trigger", "max_items_per_subscription",
    "timeout_s", "history", "history_page_size",
})
SIGNAL_KEYS = frozenset({"node"})

_NODEID = re.compile(
    r"^(?:(?:ns=\d+|nsu=[^;]+);)?(?:i=\d+|s=.+|g=[0-9a-fA-F-]{36}|b=[A-Za-z0-9+/=]+)$")
_QNAME = re.compile(r"^\d+:[^/]+$")

ErrorFn = Callable[[str, str], Exception]  # (reason, key) -> the exception to raise


@dataclass(frozen=True)
class NodeRef:
    """Where a signal lives on the server: a NodeId string, or a browse path from Root."""

    text: str  # as written in the tag map
    browse_path: tuple[str, ...] = ()  # ("0:Objects", "2:DCS", "2:10HAH50CT001"); () = NodeId

    @property
    def is_path(self) -> bool:
        return bool(self.browse_path)


def parse_node(text: str) -> NodeRef:
    """A ``node`` value: ``ns=2;s=10HAH50CT001`` (``i=``, ``s=``, ``g=``, ``b=``; ``ns=``
    or ``nsu=``) or a browse path ``/0:Objects/2:DCS/2:TAG`` (qualified names
    ``ns:Name`` from Root). Raises ValueError with the reason."""
    t = text.strip()
    if t.startswith("/"):
        parts = tuple(p for p in t.split("/") if p)
        if not parts or not all(_QNAME.match(p) for p in parts):
            raise ValueError(f"browse path {text!r}: every element must be NS:Name, e.g. "
                             "/0:Objects/2:DCS/2:10HAH50CT001")
        return NodeRef(t, parts)
    if not _NODEID.match(t):
        raise ValueError(f"{text!r} is neither a NodeId (ns=2;s=NAME, ns=2;i=123) nor a "
                         "browse path (/0:Objects/2:NAME)")
    return NodeRef(t)


@dataclass(frozen=True)
class Security:
    """Security of the secure channel."""

    policy: str = "None"  # None | Basic256Sha256
    mode: str = "None"  # None | Sign | SignAndEncrypt

    @property
    def text(self) -> str:
        return "None" if self.policy == "None" else f"{self.policy},{self.mode}"


def parse_security(text: str) -> Security:
    """``None``, ``Basic256Sha256,Sign``, ``Basic256Sha256,SignAndEncrypt`` (a space or
    ``-`` may stand for the comma). Raises ValueError."""
    parts = [p for p in re.split(r"[,\s\-/]+", text.strip()) if p]
    if [p.lower() for p in parts] in (["none"], ["none", "none"]):
        return Security()
    if len(parts) == 2:
        pol = {p.lower(): p for p in POLICIES}.get(parts[0].lower())
        mode = {m.lower(): m for m in MODES}.get(parts[1].lower())
        if pol == "Basic256Sha256" and mode in ("Sign", "SignAndEncrypt"):
            return Security(pol, mode)
    raise ValueError(f"{text!r}: expected None, Basic256Sha256,Sign or "
                     "Basic256Sha256,SignAndEncrypt")


@dataclass(frozen=True)
class OpcuaSourceOptions:
    """The OPC UA part of ``[source]`` (module docstring). Times as written, units in names."""

    endpoint: str  # opc.tcp://HOST:PORT/PATH
    security: Security = Security()
    certificate: str | None = None  # our application certificate (absolute path)
    private_key: str | None = None  # its key (absolute path)
    server_certificate: str | None = None  # trust exactly this server certificate
    trust_dir: str | None = None  # trust the server certificates in this folder
    user: str | None = None  # user name; None = anonymous
    password_file: str | None = None  # password: first line of this file
    password_env: str | None = None  # ... or this environment variable
    sampling_interval_ms: float = 250.0  # requested sampling interval per item [ms]
    publishing_interval_ms: float = 100.0  # requested publishing interval [ms]
    queue_size: int = 100  # server-side queue per monitored item [values]
    trigger: str = "status_value_timestamp"  # a new source timestamp is a change too
    max_items_per_subscription: int = 500  # more items: several subscriptions [items]
    timeout_s: float = 4.0  # each request's answer within this [s]
    history: str = "auto"  # auto: back-fill where the server keeps history; off: never
    history_page_size: int = 1000  # values per node and HistoryRead request [values]


def _num(raw: dict[str, Any], key: str, default: float, err: ErrorFn, *,
         minimum: float = 0.0, integer: bool = False) -> Any:
    v = raw.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
            or v <= minimum or (integer and int(v) != v):
        kind = "an integer" if integer else "a number"
        raise err(f"must be {kind} > {minimum:g}, got {v!r}", key)
    return int(v) if integer else float(v)


def _path(raw: dict[str, Any], key: str, base: Path | None, err: ErrorFn) -> str | None:
    v = raw.get(key)
    if v is None:
        return None
    if not isinstance(v, str) or not v.strip():
        raise err(f"must be a path, got {v!r}", key)
    p = Path(v)
    if not p.is_absolute() and base is not None:
        p = base / p
    return str(p)


def parse_source(raw: dict[str, Any], base: Path | None, err: ErrorFn) -> OpcuaSourceOptions:
    """The OPC UA keys of a ``[source]`` table (``format = "opcua"``); ``base`` is the tag
    map's folder (relative paths); ``err(reason, key)`` builds the error to raise (the tag
    map parser's, with file and line)."""
    ep = raw.get("endpoint")
    if not isinstance(ep, str) or not re.match(r"^opc\.tcp://[^/\s]+(/.*)?$", ep.strip()):
        raise err(f"needs endpoint = \"opc.tcp://HOST:PORT/\", got {ep!r}", "endpoint")
    try:
        sec = parse_security(str(raw.get("security", "None")))
    except ValueError as exc:
        raise err(str(exc), "security") from None
    cert = _path(raw, "certificate", base, err)
    key = _path(raw, "private_key", base, err)
    if sec.policy != "None" and (cert is None or key is None):
        raise err(f"security {sec.text} needs certificate and private_key (our application "
                  "certificate and its key)", "security")
    for k in ("user", "password_env"):
        if k in raw and (not isinstance(raw[k], str) or not raw[k].strip()):
            raise err(f"must be a non-empty string, got {raw[k]!r}", k)
    if "password" in raw:
        raise err("a password never goes in the tag map: use password_file or password_env",
                  "password")
    trigger = str(raw.get("trigger", "status_value_timestamp"))
    if trigger not in TRIGGERS:
        raise err(f"must be one of {', '.join(TRIGGERS)}", "trigger")
    history = str(raw.get("history", "auto"))
    if history not in ("auto", "off"):
        raise err("must be auto or off", "history")
    return OpcuaSourceOptions(
        endpoint=ep.strip(), security=sec, certificate=cert, private_key=key,
        server_certificate=_path(raw, "server_certificate", base, err),
        trust_dir=_path(raw, "trust_dir", base, err),
        user=raw.get("user"), password_file=_path(raw, "password_file", base, err),
        password_env=raw.get("password_env"),
        sampling_interval_ms=_num(raw, "sampling_interval_ms", 250.0, err, minimum=-1.0),
        publishing_interval_ms=_num(raw, "publishing_interval_ms", 100.0, err),
        queue_size=_num(raw, "queue_size", 100, err, integer=True),
        trigger=trigger,
        max_items_per_subscription=_num(raw, "max_items_per_subscription", 500, err,
                                        integer=True),
        timeout_s=_num(raw, "timeout_s", 4.0, err), history=history,
        history_page_size=_num(raw, "history_page_size", 1000, err, integer=True),
    )
