"""What the OPC UA parts share: an asyncio loop in a thread, certificates, status names,
our servers' security and accounts.

Used by the OPC UA source (``services.stages.opcua``), the advisory server
(``services.stages.opcua_out``) and the simulated DCS (``services.ops.dcs_sim``); asyncua
is imported inside the functions, so importing this module costs nothing.

asyncua is asyncio; our services are driven by a runner that calls ``poll()`` from their
own thread (services.runtime). Each OPC UA service therefore runs one event loop in a
helper thread (:class:`LoopThread`) and talks to it through thread-safe queues and
``run_coroutine_threadsafe``; nothing else of the service touches asyncio.

Certificates: :func:`make_certificate` writes an application instance certificate (DER)
and its key (PEM) as OPC 10000-6 6.2.2 wants them (subject alternative names: the
application URI and the host name; key usage for signing and encryption; the extended key
usage of a client or a server), self-signed, with asyncua's own generator. ``python -m
services.transport.opcua DIR --uri urn:NAME --role client|server`` does it from a shell
(docs/deployment.md, "OPC UA").
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import logging
import socket
import sys
import threading
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

from pipeline.errors import InputError, UsageError

log = logging.getLogger(__name__)

T = TypeVar("T")

# asyncua logs every reconnect attempt and service fault at WARNING/ERROR with tracebacks;
# our services report those as one-line events, so its loggers are quietened.
_NOISY = ("asyncua", "asyncuagds")


def quiet_asyncua(level: int = logging.CRITICAL) -> None:
    for name in _NOISY:
        logging.getLogger(name).setLevel(level)


class LoopThread:
    """An asyncio event loop running in a daemon thread (``name``).

    :meth:`shared` hands out one loop for every OPC UA client of a process (50 sources in
    one process share one loop thread, not 50), started on first use and stopped when the
    last user :meth:`release` s it."""

    _shared: LoopThread | None = None
    _users = 0
    _lock = threading.Lock()

    @classmethod
    def shared(cls) -> LoopThread:
        with cls._lock:
            if cls._shared is None or cls._shared.loop.is_closed():
                cls._shared = cls("opcua-loop").start()
            cls._users += 1
            return cls._shared

    @classmethod
    def release(cls) -> None:
        with cls._lock:
            cls._users -= 1
            if cls._users <= 0 and cls._shared is not None:
                loop, cls._shared, cls._users = cls._shared, None, 0
                loop.stop()

    def __init__(self, name: str) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = False

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def start(self) -> LoopThread:
        if not self._started:
            self._started = True
            self._thread.start()
        return self

    @property
    def started(self) -> bool:
        return self._started

    def submit(self, coro: Coroutine[Any, Any, T]) -> concurrent.futures.Future[T]:
        """Schedule ``coro`` on the loop; a future for its result."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def run(self, coro: Coroutine[Any, Any, T], timeout_s: float) -> T:
        """Run ``coro`` on the loop and wait for it (TimeoutError after ``timeout_s``)."""
        fut = self.submit(coro)
        try:
            return fut.result(timeout_s)
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise TimeoutError(f"no answer within {timeout_s:g} s") from None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Cancel every task, stop the loop, join the thread."""
        if not self._started or self.loop.is_closed():
            return

        async def _cancel_all() -> None:
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.gather(*tasks, return_exceptions=True), 2.0)

        with contextlib.suppress(Exception):
            self.run(_cancel_all(), timeout_s)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout_s)
        if not self._thread.is_alive():
            self.loop.close()


def status_name(code: int) -> str:
    """``0x800A0000`` -> ``BadTimeout`` (asyncua's table; hex for an unknown code)."""
    from asyncua.ua import status_codes

    try:
        return str(status_codes.get_name_and_doc(int(code) & 0xFFFF0000)[0])
    except Exception:  # an unknown code
        return f"0x{int(code):08X}"


class Users:
    """asyncua user manager of our servers: ``name:password`` lines of ``path``; anonymous
    logins only without a file."""

    def __init__(self, path: str | None) -> None:
        self.accounts: dict[str, str] | None = None
        if path is not None:
            try:
                text = Path(path).read_text(encoding="utf-8")
            except OSError as exc:
                raise InputError(f"cannot read it ({exc.strerror})", file=path) from None
            self.accounts = {}
            for i, line in enumerate(text.splitlines(), start=1):
                if not line.strip() or line.lstrip().startswith("#"):
                    continue
                name, sep, pw = line.partition(":")
                if not sep or not name.strip():
                    raise InputError("expected name:password", file=path, line=i)
                self.accounts[name.strip()] = pw

    def get_user(self, iserver: Any, username: str | None = None, password: str | None = None,
                 certificate: Any = None) -> Any:
        from asyncua.crypto.permission_rules import User, UserRole

        if self.accounts is None:
            return User(role=UserRole.User)
        if username is not None and self.accounts.get(username) == password:
            return User(role=UserRole.User, name=username)
        return None


async def secure_server(srv: Any, security: tuple[str, ...], certificate: str | None,
                        private_key: str | None, trust: str | None, users: str | None) -> None:
    """Endpoints, certificate, identity tokens and client trust of one of our servers
    (``srv``: an ``asyncua.Server`` after ``init()``): ``security`` lists the endpoints
    offered (``None``, ``Basic256Sha256,Sign``, ``Basic256Sha256,SignAndEncrypt``);
    ``trust``: only client certificates in that folder; ``users``: anonymous refused."""
    from asyncua import ua

    from pipeline.opcua.config import parse_security

    policies = []
    for text in security:
        sec = parse_security(text)
        policies.append(ua.SecurityPolicyType.NoSecurity if sec.policy == "None" else
                        getattr(ua.SecurityPolicyType, f"Basic256Sha256_{sec.mode}"))
    if any(p != ua.SecurityPolicyType.NoSecurity for p in policies):
        if certificate is None or private_key is None:
            raise UsageError("Basic256Sha256 needs a certificate and a private key")
        await srv.load_certificate(certificate)
        await srv.load_private_key(private_key)
    srv.set_security_policy(policies)
    tokens: list[type] = [ua.UserNameIdentityToken]
    if users is None:
        tokens.insert(0, ua.AnonymousIdentityToken)
    srv.set_identity_tokens(tokens)
    if trust is not None:
        from asyncua.crypto.truststore import TrustStore
        from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

        ts = TrustStore([Path(trust)], [])
        await ts.load()
        srv.set_certificate_validator(CertificateValidator(
            CertificateValidatorOptions.TRUSTED_VALIDATION
            | CertificateValidatorOptions.PEER_CLIENT, ts))


def make_certificate(folder: Path, name: str, uri: str, role: str,
                     host: str | None = None, days: int = 365) -> tuple[Path, Path]:
    """Write ``folder/NAME.der`` (certificate) and ``folder/NAME.pem`` (private key) for an
    OPC UA application with URI ``uri``; ``role`` client or server. Returns both paths."""
    from asyncua.crypto import cert_gen
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    if role not in ("client", "server"):
        raise ValueError("role must be client or server")
    folder.mkdir(parents=True, exist_ok=True)
    key = cert_gen.generate_private_key()
    host = host or socket.gethostname()
    names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(uri), x509.DNSName(host)]
    if host != "localhost":
        names.append(x509.DNSName("localhost"))
    use = ExtendedKeyUsageOID.CLIENT_AUTH if role == "client" else \
        ExtendedKeyUsageOID.SERVER_AUTH
    cert = cert_gen.generate_self_signed_app_certificate(key, name, {}, names, [use], days=days)
    der, pem = folder / f"{name}.der", folder / f"{name}.pem"
    der.write_bytes(cert.public_bytes(Encoding.DER))
    pem.write_bytes(cert_gen.dump_private_key_as_pem(key))
    pem.chmod(0o600)
    return der, pem


def certificate_uri(path: str) -> str | None:
    """The application URI (subject alternative name) of a certificate file (DER or PEM)."""
    from cryptography import x509

    data = Path(path).read_bytes()
    cert = x509.load_pem_x509_certificate(data) if data.lstrip().startswith(b"-----") \
        else x509.load_der_x509_certificate(data)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        return None
    uris = san.value.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.transport.opcua",
                                description="make an OPC UA application certificate and key")
    p.add_argument("folder", type=Path)
    p.add_argument("--name", default="hrsg-client", help="file stem and common name")
    p.add_argument("--uri", default="urn:hrsg:client", help="application URI")
    p.add_argument("--role", choices=("client", "server"), default="client")
    p.add_argument("--host", default=None, help="host name (default: this host's)")
    p.add_argument("--days", type=int, default=365)
    a = p.parse_args(argv)
    der, pem = make_certificate(a.folder, a.name, a.uri, a.role, a.host, a.days)
    print(f"{der}\n{pem}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
