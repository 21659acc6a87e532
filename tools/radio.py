"""A "radio" between two routers on one host, that counts what crosses it.

The station router listens on a unix socket; :class:`Relay` listens on
another and forwards every connection to it, byte for byte, counting each
direction. The CIM router connects to the relay over ``unixsock-stream``, so
its radio rules (written for that link protocol only, see
:func:`radio_config`) throttle that link and never the CIM's own services on
loopback TCP: the same split as two hosts, without network namespaces.
"""

from __future__ import annotations

import json
import re
import socket
import threading
from pathlib import Path

from tools.stack import ROOT

PROTOCOL = "unixsock-stream"


class Relay:
    """Forwards ``listen_path`` to ``target_path`` (unix stream sockets), counting bytes each way."""

    def __init__(self, listen_path: Path, target_path: Path):
        self.listen_path, self.target_path = Path(listen_path), Path(target_path)
        self.listen_path.unlink(missing_ok=True)
        self.up_bytes = 0       # toward the target (CIM -> station)
        self.down_bytes = 0     # back
        self._lock = threading.Lock()
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._server.bind(str(self.listen_path))
        self._server.listen(4)
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"{PROTOCOL}/{self.listen_path}"

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            target = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                target.connect(str(self.target_path))
            except OSError:
                conn.close()
                continue
            threading.Thread(target=self._pump, args=(conn, target, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(target, conn, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, up: bool) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
                with self._lock:
                    if up:
                        self.up_bytes += len(data)
                    else:
                        self.down_bytes += len(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return self.up_bytes, self.down_bytes

    def close(self) -> None:
        self._stop.set()
        self._server.close()
        self.listen_path.unlink(missing_ok=True)


def radio_config(out: Path, source: Path = ROOT / "config" / "router-cim.json5") -> Path:
    """The CIM router config with its radio rules (downsampling, QoS) on the relay's link protocol only
    (the stack gives the router a free port with ``--listen``, in place of the config's 7447)."""
    text = source.read_text()
    text = re.sub(r"^(\s*)flows: \[\"egress\"\],", rf'\1link_protocols: ["{PROTOCOL}"],\n\1flows: ["egress"],',
                  text, flags=re.M)
    out.write_text(text)
    return out


def station_config(out: Path, source: Path = ROOT / "config" / "router-station.json5") -> Path:
    """The station router config with its rules on the relay's link protocol only; give it
    ``--listen`` the socket the relay forwards to (:func:`socket_endpoint`) and its own port."""
    text = source.read_text()
    text = re.sub(r"^(\s*)flows: \[\"egress\"\],", rf'\1link_protocols: ["{PROTOCOL}"],\n\1flows: ["egress"],',
                  text, flags=re.M)
    out.write_text(text)
    return out


def socket_endpoint(sock: Path) -> str:
    """The Zenoh endpoint of a unix socket of the relay."""
    return f"{PROTOCOL}/{sock}"
