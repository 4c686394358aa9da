"""A userspace TCP relay for loopback tests that can *blackhole* the link: it stops
forwarding in both directions without closing anything (packets dropped, not refused, as
a dead switch or a firewall that drops does), so a client sees nothing at all; new
connections are accepted and then hang the same way. :meth:`restore` forwards again."""

from __future__ import annotations

import contextlib
import socket
import threading


class BlackholeRelay:
    """``127.0.0.1:listen_port`` -> ``127.0.0.1:target_port``."""

    def __init__(self, listen_port: int, target_port: int) -> None:
        self.target = ("127.0.0.1", target_port)
        self._srv = socket.create_server(("127.0.0.1", listen_port))
        self._srv.settimeout(0.1)
        self._flow = threading.Event()
        self._flow.set()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self.accepted = 0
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
            with self._lock:
                self._socks.append(c)
                self.accepted += 1
            threading.Thread(target=self._open, args=(c,), daemon=True).start()

    def _open(self, c: socket.socket) -> None:
        while not self._flow.wait(0.1):  # blackholed: the connection hangs, unanswered
            if self._stop.is_set():
                return
        try:
            t = socket.create_connection(self.target, timeout=2.0)
        except OSError:
            c.close()
            return
        with self._lock:
            self._socks.append(t)
        for a, b in ((c, t), (t, c)):
            threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        src.settimeout(0.1)
        try:
            while not self._stop.is_set():
                if not self._flow.is_set():  # drop nothing, deliver nothing: just wait
                    self._flow.wait(0.1)
                    continue
                try:
                    data = src.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def blackhole(self) -> None:
        self._flow.clear()

    def restore(self) -> None:
        self._flow.set()

    def close(self) -> None:
        self._stop.set()
        self._flow.set()
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            with contextlib.suppress(OSError):
                s.close()
        self._srv.close()
        self._thread.join(2.0)
