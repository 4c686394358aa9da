"""A small TCP proxy for loopback tests: forwards a local port to another, and can cut
every connection (and refuse new ones) for a while, as a broken link would."""

from __future__ import annotations

import contextlib
import socket
import threading


class CuttableProxy:
    """``127.0.0.1:listen_port`` -> ``127.0.0.1:target_port``; :meth:`cut` drops the link."""

    def __init__(self, listen_port: int, target_port: int) -> None:
        self.target = ("127.0.0.1", target_port)
        self._srv = socket.create_server(("127.0.0.1", listen_port))
        self._srv.settimeout(0.1)
        self._up = threading.Event()
        self._up.set()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._conns: list[socket.socket] = []
        self.accepted = 0
        self.cuts = 0
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                c, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if not self._up.is_set():
                c.close()  # link down: refused
                continue
            try:
                t = socket.create_connection(self.target, timeout=2.0)
            except OSError:
                c.close()
                continue
            t.settimeout(None)
            with self._lock:
                self._conns += [c, t]
                self.accepted += 1
            for a, b in ((c, t), (t, c)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        """Drop every connection now and refuse new ones until :meth:`restore`."""
        self._up.clear()
        self.cuts += 1
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def restore(self) -> None:
        self._up.set()

    def close(self) -> None:
        self._stop.set()
        self.cut()
        self._srv.close()
        self._thread.join(2.0)
