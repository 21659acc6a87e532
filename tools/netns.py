"""Hosts for tests: Linux network namespaces joined by veth pairs (a CIM, a station, a radio link).

Each namespace has its own loopback, so every host's router listens on
127.0.0.1 like on a real CIM, and the link between hosts is a real interface
that can be cut (``ip link set ... down``) and whose bytes can be counted.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess

_serial = itertools.count()


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def unavailable_reason() -> str | None:
    """Why network namespaces cannot be made here, or None when they can."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"d2s2p{os.getpid() % 100000}"
    try:
        _ip("netns", "add", probe)
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"cannot create a network namespace: {getattr(exc, 'stderr', '') or exc}".strip()
    _ip("netns", "del", probe)
    return None


class Hosts:
    """Namespaces made by one test; ``close`` removes them (and with them their veth ends)."""

    def __init__(self):
        self.tag = f"{os.getpid() % 100000}x{next(_serial)}"
        self.names: list[str] = []
        self._links = 0

    def host(self, name: str) -> str:
        ns = f"d2s2-{self.tag}-{name}"
        _ip("netns", "add", ns)
        self.names.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def link(self, a: str, b: str) -> tuple[str, str, str, str]:
        """A veth pair between namespaces a and b; returns (if_a, addr_a, if_b, addr_b)."""
        index = self._links
        self._links += 1
        if_a, if_b = f"v{self.tag}{index}a"[:15], f"v{self.tag}{index}b"[:15]
        addr_a, addr_b = f"10.{77 + index}.0.1", f"10.{77 + index}.0.2"
        _ip("link", "add", if_a, "netns", a, "type", "veth", "peer", "name", if_b, "netns", b)
        for ns, ifname, addr in ((a, if_a, addr_a), (b, if_b, addr_b)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", ifname)
            _ip("-n", ns, "link", "set", ifname, "up")
        return if_a, addr_a, if_b, addr_b

    def set_link(self, ns: str, ifname: str, up: bool) -> None:
        _ip("-n", ns, "link", "set", ifname, "up" if up else "down")

    def tx_bytes(self, ns: str, ifname: str) -> int:
        out = subprocess.run(["ip", "netns", "exec", ns, "cat", f"/sys/class/net/{ifname}/statistics/tx_bytes"],
                             check=True, capture_output=True, text=True, timeout=10).stdout
        return int(out)

    @staticmethod
    def run_in(ns: str, args: list[str]) -> list[str]:
        return ["ip", "netns", "exec", ns, *args]

    def close(self) -> None:
        for ns in reversed(self.names):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        self.names.clear()

