"""How to open a Zenoh session, without Zenoh: the options every command maps its flags to.

Kept apart from :mod:`services.transport.zenoh_bus` so that a run configuration (and every
service that reads one) can be built, validated and tested on the in-memory bus without
loading the native Zenoh binding.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)  # loopback, ephemeral port
MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohOptions:
    """How to open a session. Every field maps to a command-line option."""

    config_file: str | None = None  # --zenoh-config FILE.json5; flags below override it
    connect: tuple[str, ...] = ()  # --connect endpoints, e.g. "tcp/127.0.0.1:7447"
    listen: tuple[str, ...] | None = None  # --listen endpoints; None = DEFAULT_LISTEN (peer,
    #                                        router) or none (client), unless the file sets it
    mode: str | None = None  # --mode peer|client|router; None = peer (or the file's)
    multicast_scouting: bool = False  # UDP multicast discovery; off unless a file enables it
    block_close_s: float | None = None  # a link whose queue stays full this long (reliable,
    #  BLOCK publishers) is closed, and what was queued is lost: Zenoh's wait_before_close;
    #  None = Zenoh's default (5 s), or the file's


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (for loopback tests and the process runner)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port
