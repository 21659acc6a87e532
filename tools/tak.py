"""A local TAK server (taky, the test extra) and a TAK client that reads what it relays.

Used by the TAK tests and the station benchmark::

    write_taky_config(root, port)      # cleartext; pki=... for TLS with client certificates
    python -m taky.cot -c root/taky.conf
    client = TakClient(port)           # events as they arrive: client.events, client.wait(...)
"""

from __future__ import annotations

import socket
import ssl
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from tools.procs import wait_for


def write_taky_config(root: Path, port: int, pki: Path | None = None) -> Path:
    """taky's config for 127.0.0.1:``port`` in ``root`` (cleartext, or TLS with the client
    certificates of ``pki``: ca.pem, station.pem, station.key as config/tls/make-certs.sh makes them)."""
    root.mkdir(parents=True, exist_ok=True)
    ssl_section = "enabled = false\n" if pki is None else (
        f"enabled = true\nclient_cert_required = true\nca = {pki / 'ca.pem'}\ncert = {pki / 'station.pem'}\n"
        f"key = {pki / 'station.key'}\ncert_db = {root / 'cert-db.txt'}\n")
    conf = root / "taky.conf"
    conf.write_text(f"[taky]\nhostname = localhost\nnode_id = D2S2\nbind_ip = 127.0.0.1\n"
                    f"root_dir = {root}\n[cot_server]\nport = {port}\n[ssl]\n{ssl_section}")
    return conf


def _connect(host: str, port: int, timeout_s: float) -> socket.socket:
    """Connect, retrying while refused: taky says it listens a moment before its socket does."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return socket.create_connection((host, port), timeout=timeout_s)
        except ConnectionRefusedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


class TakClient:
    """A TAK client: a socket (TLS optional) reading the CoT the server relays, event by event,
    each kept with the time it arrived (``arrivals``, time.time_ns())."""

    def __init__(self, port: int, context: ssl.SSLContext | None = None, host: str = "127.0.0.1",
                 connect_timeout_s: float = 10.0):
        sock = _connect(host, port, connect_timeout_s)
        self.sock = context.wrap_socket(sock, server_hostname=host) if context else sock
        self.sock.settimeout(0.5)
        self.events: list[ET.Element] = []
        self.arrivals: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        parser = ET.XMLPullParser(events=("start", "end"))
        parser.feed(b"<stream>")   # the server sends events back to back, without declarations
        depth = 0
        while not self._stop.is_set():
            try:
                chunk = self.sock.recv(65536)
            except (socket.timeout, ssl.SSLWantReadError):
                continue
            except OSError:
                return
            if not chunk:
                return
            parser.feed(chunk)
            now = time.time_ns()
            for kind, element in parser.read_events():
                depth += 1 if kind == "start" else -1
                if kind == "end" and depth == 1 and element.tag == "event":
                    self.events.append(element)
                    self.arrivals.append(now)

    def first(self, predicate) -> tuple[ET.Element, int] | None:
        """The first event that ``predicate`` accepts, with its arrival time."""
        for event, t in zip(list(self.events), list(self.arrivals)):
            if predicate(event):
                return event, t
        return None

    def wait(self, predicate, timeout: float, what: str) -> ET.Element:
        return wait_for(lambda: (self.first(predicate) or (None,))[0], timeout, what=what)

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(2)
