"""A TCP relay on loopback that counts the bytes it forwards (what really crossed TCP between two processes)."""

from __future__ import annotations

import socket
import threading


class CountingRelay:
    """Listens on a free 127.0.0.1 port and forwards every connection to ``target_port``, counting the bytes that
    pass in each direction. Use in a ``with`` block (closing stops it and its connections)."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self.forward = self.backward = 0  # bytes client -> target, target -> client
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        threading.Thread(target=self._accept, name="relay-accept", daemon=True).start()

    def __enter__(self) -> CountingRelay:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for s in [self._server, *self._socks]:
            try:
                s.close()
            except OSError:
                pass

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._server.accept()
            except OSError:
                return  # closed
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:  # the target is not listening yet: refuse this one, the client dials again
                client.close()
                continue
            self._socks += [client, upstream]
            threading.Thread(target=self._pump, args=(client, upstream, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, forward: bool) -> None:
        try:
            while data := src.recv(1 << 16):
                with self._lock:
                    if forward:
                        self.forward += len(data)
                    else:
                        self.backward += len(data)
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
