"""Advisory outputs for the HMI: our own OPC UA server with the controller's advisory, the
gains and the leak state as read-only variables (issue 17, ``[services.opcua_out]``).

A DCS or an HMI that speaks OPC UA can display what the shadow pipeline proposes without
anything of ours writing to the DCS: this is a server of our own, and every variable on it
is read-only (AccessLevel CurrentRead; a write is refused with BadNotWritable). Layout,
``<ns>`` being the namespace ``urn:hrsg:advisory`` (index 2 on a fresh server):

| variable (``ns=<ns>;s=<unit>.<name>``) | from | type |
|---|---|---|
| ``advisory.u_kg_s``, ``.p``, ``.i``, ``.ff``, ``.dcs_u_kg_s`` | ControlCommand | Double (kg/s) |
| ``advisory.e_c`` | ControlCommand | Double (degC) |
| ``advisory.saturated``, ``.frozen`` | ControlCommand | Boolean |
| ``advisory.mode``, ``.controller`` | ControlCommand | String |
| ``gains.kp``, ``.ki``, ``.kff`` | Gains | Double |
| ``gains.adapting``, ``.frozen`` | Gains | Boolean |
| ``leak.state``, ``.cause`` | LeakStatus | String (normal, suspected, confirmed; ...) |
| ``leak.leak_kg_s``, ``.residual_kg_s``, ``.statistic`` | LeakStatus | Double |
| ``leak.latched`` | LeakStatus | Boolean |
| ``status.t`` | the last sample | DateTime (plant time) |
| ``status.seq`` | the last sample | Int64 |

under ``Objects/HRSG/<unit>/{advisory,gains,leak,status}`` (browse names ``<ns>:<name>``).
Each value carries the plant time of its tick as source timestamp. StatusCodes: Good;
``UncertainLastUsableValue`` while the controller or the gains are frozen (their watchdog
holds the output); ``BadWaitingForInitialData`` before the first value.

Options (``[services.opcua_out]``, typed: :class:`OpcuaOutOptions`): ``endpoint`` (default
``opc.tcp://127.0.0.1:4841/``), ``security`` (one or a list: ``None``,
``Basic256Sha256,Sign``, ``Basic256Sha256,SignAndEncrypt``), ``certificate``,
``private_key``, ``trust`` (folder of client certificates accepted), ``users`` (file of
``name:password`` lines; anonymous refused then). Relative paths are relative to the site
file. One declaration (``Stage("opcua_out", ...)``, services.runtime.topology): it takes
part in a run with a ``[services.opcua_out]`` table, reads ``sample``, ``command``,
``gains`` and ``leak``, publishes no stream.
"""

from __future__ import annotations

import contextlib
import logging
import math
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, ClassVar

import msgspec

from pipeline.errors import InputError
from pipeline.messages import ControlCommand, Gains, LeakStatus, PlantSample
from pipeline.opcua import status as sc
from pipeline.opcua.config import parse_security
from services.runtime.config import RunConfig
from services.runtime.loader import Options, options
from services.runtime.stream import StreamService
from services.transport import keys
from services.transport.bus import Bus, Subscription
from services.transport.clock import Clock
from services.transport.opcua import LoopThread, Users, quiet_asyncua, secure_server

log = logging.getLogger(__name__)

NAME = "opcua_out"
NAMESPACE = "urn:hrsg:advisory"
APP_URI = "urn:hrsg:advisory:server"

# (group, name, message field, OPC UA type) of every variable
ADVISORY = (("u_kg_s", "Double"), ("p", "Double"), ("i", "Double"), ("ff", "Double"),
            ("dcs_u_kg_s", "Double"), ("e_c", "Double"), ("saturated", "Boolean"),
            ("frozen", "Boolean"), ("mode", "String"), ("controller", "String"))
GAINS = (("kp", "Double"), ("ki", "Double"), ("kff", "Double"), ("adapting", "Boolean"),
         ("frozen", "Boolean"))
LEAK = (("state", "String"), ("cause", "String"), ("leak_kg_s", "Double"),
        ("residual_kg_s", "Double"), ("statistic", "Double"), ("latched", "Boolean"))
STATUS = (("t", "DateTime"), ("seq", "Int64"))
LAYOUT: dict[str, tuple[tuple[str, str], ...]] = {
    "advisory": ADVISORY, "gains": GAINS, "leak": LEAK, "status": STATUS}


class OpcuaOutOptions(Options, frozen=True):
    """``[services.opcua_out]`` of a site TOML (module docstring)."""

    site_paths: ClassVar[tuple[str, ...]] = ("certificate", "private_key", "trust", "users")

    endpoint: str = "opc.tcp://127.0.0.1:4841/"  # where our server listens
    security: str | tuple[str, ...] = ("None",)  # endpoint(s) offered
    certificate: str | None = None  # server certificate (DER/PEM), for Basic256Sha256
    private_key: str | None = None  # its key (PEM)
    trust: str | None = None  # folder of trusted client certificates; None = any
    users: str | None = None  # name:password lines; None = anonymous allowed

    def __post_init__(self) -> None:
        secs = [parse_security(s) for s in self.offered]  # ValueError: one line
        if any(s.policy != "None" for s in secs) and not (self.certificate and self.private_key):
            raise ValueError("Basic256Sha256 needs certificate and private_key")

    @property
    def offered(self) -> tuple[str, ...]:
        """The endpoints' security, as a tuple."""
        return (self.security,) if isinstance(self.security, str) else tuple(self.security)

    def check(self, cfg: RunConfig) -> None:
        """The files it names exist (with the site file, before anything starts)."""
        for k in ("certificate", "private_key", "users"):
            v = getattr(self, k)
            if v is not None and not Path(v).is_file():
                raise InputError(f"[services.opcua_out] {k}: no such file", file=v)
        if self.trust is not None and not Path(self.trust).is_dir():
            raise InputError("[services.opcua_out] trust: no such folder", file=self.trust)

    @classmethod
    def from_run(cls, cfg: RunConfig) -> OpcuaOutOptions:
        opts = options(cfg, NAME, cls)
        opts.check(cfg)
        return opts


def node_id(unit: str, group: str, name: str) -> str:
    """The string identifier of a variable: ``u1.advisory.u_kg_s``."""
    return f"{unit}.{group}.{name}"


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def _dt(t_ns: int) -> datetime:
    return _EPOCH + timedelta(microseconds=t_ns // 1000)


class AdvisoryServer:
    """The asyncua server (runs on a LoopThread)."""

    def __init__(self, opts: OpcuaOutOptions, unit: str) -> None:
        self.opts = opts
        self.unit = unit
        self.server: Any = None
        self.nodes: dict[tuple[str, str], Any] = {}
        self.types: dict[tuple[str, str], str] = {}
        self.ns = 2
        self.writes = 0

    async def start(self) -> None:
        from asyncua import Server, ua

        o = self.opts
        srv = Server(user_manager=Users(o.users))
        await srv.init()
        srv.set_endpoint(o.endpoint)
        srv.set_server_name(f"hrsg advisory ({self.unit})")
        await srv.set_application_uri(APP_URI)
        await secure_server(srv, o.offered, o.certificate, o.private_key, o.trust, o.users)
        self.ns = await srv.register_namespace(NAMESPACE)
        root = await srv.nodes.objects.add_object(ua.NodeId("HRSG", self.ns),
                                                  ua.QualifiedName("HRSG", self.ns))
        unit = await root.add_object(ua.NodeId(self.unit, self.ns),
                                     ua.QualifiedName(self.unit, self.ns))
        waiting = ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData)
        for group, names in LAYOUT.items():
            g = await unit.add_object(ua.NodeId(f"{self.unit}.{group}", self.ns),
                                      ua.QualifiedName(group, self.ns))
            for name, typ in names:
                vt = getattr(ua.VariantType, typ)
                init = {"Double": 0.0, "Boolean": False, "String": "", "Int64": 0,
                        "DateTime": _EPOCH}[typ]
                v = await g.add_variable(ua.NodeId(node_id(self.unit, group, name), self.ns),
                                         ua.QualifiedName(name, self.ns), ua.Variant(init, vt))
                await srv.write_attribute_value(v.nodeid, ua.DataValue(
                    ua.Variant(init, vt), waiting))
                self.nodes[(group, name)] = v
                self.types[(group, name)] = typ
        try:
            await srv.start()
        except OSError as exc:
            raise InputError(f"[services.opcua_out] cannot listen on {o.endpoint}: "
                             f"{exc.strerror or exc}") from None
        self.server = srv

    async def write(self, group: str, values: dict[str, Any], t_ns: int, status: int) -> None:
        from asyncua import ua

        now = datetime.now(UTC)
        src = _dt(t_ns)
        for name, typ in LAYOUT[group]:
            if name not in values:
                continue
            x = values[name]
            code = status
            if typ == "Double" and (x is None or (isinstance(x, float) and math.isnan(x))):
                x, code = 0.0, sc.BAD_NO_DATA
            elif typ == "Double":
                x = float(x)
            elif typ == "Boolean":
                x = bool(x)
            elif typ == "String":
                x = str(x)
            dv = ua.DataValue(ua.Variant(x, getattr(ua.VariantType, typ)), ua.StatusCode(code),
                              SourceTimestamp=src, ServerTimestamp=now)
            await self.server.write_attribute_value(self.nodes[(group, name)].nodeid, dv)
            self.writes += 1

    async def stop(self) -> None:
        if self.server is not None:
            with contextlib.suppress(Exception):
                await self.server.stop()


class OpcuaOutService(StreamService):
    """Publishes the latest command, gains, leak status and tick on :class:`AdvisoryServer`."""

    name = NAME

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock,
                 opts: OpcuaOutOptions | None = None) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = opts or OpcuaOutOptions.from_run(cfg)
        self.loop = LoopThread("opcua-out")
        self.server = AdvisoryServer(self.opts, self.unit)
        self._subs: dict[str, Subscription] = {}
        self._latest: dict[str, tuple[dict[str, Any], int, int]] = {}  # group -> last update
        self._inflight: Any = None
        self.updates = 0

    def upstream(self) -> set[str]:
        """The producers of what it shows (the shared thread's order: after them)."""
        return self.topology.upstream(self.name)

    def setup_io(self) -> None:
        quiet_asyncua()
        self.loop.start()
        try:
            self.loop.run(self.server.start(), 30.0)
        except BaseException:
            self.loop.stop()
            raise
        for stream, key in (("sample", keys.sample), ("command", keys.command),
                            ("gains", keys.gains), ("leak", keys.leak)):
            self._subs[stream] = self.bus.subscribe(key(self.unit), capacity=65536)

    def close_io(self) -> None:
        for sub in self._subs.values():
            sub.close()
        self._flush(wait=True)
        with contextlib.suppress(Exception):
            self.loop.run(self.server.stop(), 5.0)
        self.loop.stop()

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(updates=self.updates, writes=self.server.writes,
                 endpoint=self.opts.endpoint)
        return r

    def pump(self) -> bool:
        worked = False
        self.watch()  # replay.end, service.end, liveliness: the end of the run
        for stream, sub in self._subs.items():
            n = 0
            while n < 4096 and (r := sub.try_recv()) is not None:
                n += 1
                worked = True
                self._take(stream, r.key, r.payload)
        self._flush(wait=False)
        return worked

    def _take(self, stream: str, key: str, payload: bytes) -> None:
        try:
            if stream == "sample":
                s = msgspec.json.decode(payload, type=PlantSample)
                self.done_seq = max(self.done_seq, s.seq)
                self.last_t_ns = s.t_ns
                self.processed += 1
                self._latest["status"] = ({"t": _dt(s.t_ns), "seq": s.seq}, s.t_ns, sc.GOOD)
            elif stream == "command":
                c = msgspec.json.decode(payload, type=ControlCommand)
                self._latest["advisory"] = (
                    {k: getattr(c, k) for k, _ in ADVISORY}, c.t_ns,
                    sc.UNCERTAIN_LAST_USABLE_VALUE if c.frozen else sc.GOOD)
            elif stream == "gains":
                g = msgspec.json.decode(payload, type=Gains)
                self._latest["gains"] = ({k: getattr(g, k) for k, _ in GAINS}, g.t_ns,
                                         sc.UNCERTAIN_LAST_USABLE_VALUE if g.frozen else sc.GOOD)
            else:
                m = msgspec.json.decode(payload, type=LeakStatus)
                self._latest["leak"] = ({k: getattr(m, k) for k, _ in LEAK}, m.t_ns, sc.GOOD)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            self.reject(key, f"not a valid message: {exc}")

    def _flush(self, wait: bool) -> None:
        """Hand the latest values to the server; one batch in flight at a time (a fast
        replay only updates the HMI as fast as it can take it)."""
        if self._inflight is not None:
            if not self._inflight.done() and not wait:
                return
            with contextlib.suppress(Exception):
                self._inflight.result(5.0)
            self._inflight = None
        if not self._latest:
            return
        batch, self._latest = self._latest, {}
        self.updates += 1

        async def _write_all() -> None:
            for group, (values, t_ns, status) in batch.items():
                await self.server.write(group, values, t_ns, status)

        self._inflight = self.loop.submit(_write_all())
        if wait:
            with contextlib.suppress(Exception):
                self._inflight.result(5.0)
            self._inflight = None


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> OpcuaOutService:
    """Factory of the stage (services.runtime.topology)."""
    return OpcuaOutService(cfg, bus, clock)


__all__ = ["LAYOUT", "NAMESPACE", "AdvisoryServer", "OpcuaOutOptions", "OpcuaOutService",
           "build", "node_id"]
