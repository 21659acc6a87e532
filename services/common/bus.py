"""Bus options and Zenoh sessions: the one place that builds a ``zenoh.Config``.

Every service is a Zenoh *client* of its host's router, with explicit connect
endpoints and multicast scouting off (it does not cross routers or
containers). Moving a service between the CIM and the station is a change of
``--connect``, nothing else.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import threading
import time
from dataclasses import dataclass, field

import zenoh

from bus_schema import keys

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_PREFIX = "d2s2"
DEFAULT_UNIT = "unit1"


class ConfigError(Exception):
    """A bad configuration: the program stops with this one-line reason."""


@dataclass(frozen=True)
class BusConfig:
    """Where a service connects and under which keys it lives."""

    connect: tuple[str, ...] = (DEFAULT_CONNECT,)
    zenoh_config: str | None = None
    prefix: str = DEFAULT_PREFIX
    unit: str = DEFAULT_UNIT
    extra: dict = field(default_factory=dict)


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line and exit 2 (through ``services.common.cli``)."""

    def error(self, message):
        raise ConfigError(message)


_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")


def check_endpoint(endpoint: str, option: str) -> str:
    """A Zenoh endpoint ``proto/host:port`` (or ``unixsock-stream/path``), else ConfigError."""
    proto, sep, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0]
    if not sep or not addr or proto not in _PROTOCOLS:
        raise ConfigError(f"bad {option} endpoint {endpoint!r} (expected e.g. tcp/127.0.0.1:7447)")
    if proto != "unixsock-stream":
        host, colon, port = addr.rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ConfigError(f"bad {option} endpoint {endpoint!r}: expected {proto}/HOST:PORT")
    return endpoint


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's error as one line: a JSON5 parse error comes as a drawing of the line with a caret
    under the column (``--> 1:8``, ``= expected boolean or null``), said here as words."""
    text = str(exc).split(" at /")[0]
    where = re.search(r"-->\s*(\d+):(\d+)", text)
    what = re.search(r"^\s*=\s*(.+)$", text, re.MULTILINE)
    if where and what:
        return f"line {where.group(1)}, column {where.group(2)}: {what.group(1).strip()}"
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the common bus options (``--connect``, ``--zenoh-config``, ``--prefix``, ``--unit``)."""
    group = parser.add_argument_group("bus")
    group.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"router endpoint, repeatable: the service starts on the first that answers "
                            f"(env D2S2_CONNECT, comma-separated; default {DEFAULT_CONNECT})")
    group.add_argument("--zenoh-config", metavar="FILE.json5",
                       help="Zenoh JSON5 config file applied before the options above: credentials, TLS "
                            "(env D2S2_ZENOH_CONFIG)")
    group.add_argument("--prefix", help=f"key prefix (env D2S2_PREFIX; default {DEFAULT_PREFIX})")
    group.add_argument("--unit", help=f"unit id (env D2S2_UNIT; default {DEFAULT_UNIT})")


def bus_config_from_args(args: argparse.Namespace, environ: dict | None = None) -> BusConfig:
    """Resolve bus options: command line, then environment, then defaults.

    Raises
    ------
    ConfigError
        For an endpoint, prefix or unit that cannot work.
    """
    env = os.environ if environ is None else environ
    connect = args.connect or [e for e in env.get("D2S2_CONNECT", "").split(",") if e.strip()] or [DEFAULT_CONNECT]
    connect = tuple(e.strip() for e in connect)
    for endpoint in connect:
        check_endpoint(endpoint, "--connect")
    prefix = args.prefix or env.get("D2S2_PREFIX") or DEFAULT_PREFIX
    unit = args.unit or env.get("D2S2_UNIT") or DEFAULT_UNIT
    try:
        keys.unit_all(prefix, unit)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    zconf = getattr(args, "zenoh_config", None) or env.get("D2S2_ZENOH_CONFIG") or None
    if zconf and not os.path.isfile(zconf):
        source = "--zenoh-config" if getattr(args, "zenoh_config", None) else "D2S2_ZENOH_CONFIG"
        raise ConfigError(f"{source} {zconf}: no such file")
    return BusConfig(connect=connect, zenoh_config=zconf, prefix=prefix, unit=unit)


def zenoh_config(bus: BusConfig, *, mode: str = "client", listen: tuple[str, ...] = ()) -> zenoh.Config:
    """Build the ``zenoh.Config`` of a session (client) or a router.

    The file from ``--zenoh-config`` is the base; mode, endpoints and
    scouting are then set explicitly so a service never discovers peers by
    multicast.
    """
    try:
        conf = zenoh.Config.from_file(bus.zenoh_config) if bus.zenoh_config else zenoh.Config()
    except zenoh.ZError as exc:
        raise ConfigError(f"config {bus.zenoh_config}: {_zenoh_reason(exc)}") from None
    try:
        conf.insert_json5("mode", json.dumps(mode))
        if bus.connect:
            endpoints = list(bus.connect)
            if mode == "client" and len(endpoints) > 1:
                endpoints = reachable_first(endpoints)
            conf.insert_json5("connect/endpoints", json.dumps(endpoints))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if mode == "client":
            # Keep trying the router at start-up instead of failing: services
            # and the router start in any order (compose, systemd).
            conf.insert_json5("connect/timeout_ms", json.dumps({"client": -1}))
            conf.insert_json5("connect/exit_on_failure", json.dumps({"client": False}))
    except zenoh.ZError as exc:
        raise ConfigError(f"bad Zenoh configuration: {_zenoh_reason(exc)}") from None
    return conf


def reachable_first(endpoints: list[str], timeout_s: float = 0.5) -> list[str]:
    """``endpoints`` with those whose host answers on its TCP port first, in their given order.

    A Zenoh 1.10 client retries its first endpoint for ever and never tries the next (eclipse-zenoh
    issue 1602's family): given a backup router after an unreachable primary it would never
    connect. So the service starts on the first endpoint that answers now (TCP or TLS: a plain
    TCP connect, closed at once); after that Zenoh reconnects to that one. Endpoints of other
    protocols, and a list where none answers, keep their order."""
    import socket

    def answers(endpoint: str) -> bool:
        proto, _, rest = endpoint.partition("/")
        if proto not in ("tcp", "tls"):
            return False
        host, _, port = rest.split("#")[0].split("?")[0].rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
                return True
        except (OSError, ValueError):
            return False

    up = [e for e in endpoints if answers(e)]
    return up + [e for e in endpoints if e not in up]


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open a client session to the local router."""
    return zenoh.open(zenoh_config(bus))


def open_session_within(bus: BusConfig, timeout_s: float, stop: threading.Event | None = None) -> zenoh.Session | None:
    """:func:`open_session`, given up after ``timeout_s`` or once ``stop`` is set: None then.

    ``zenoh.open`` retries an unreachable router for ever inside native code, where Python
    signal handlers cannot run, so it runs in a helper thread and this one waits. An error
    opening (a bad configuration) is raised here.
    """
    box: dict = {}

    def target():
        try:
            box["session"] = open_session(bus)
        except BaseException as exc:  # handed to the caller below
            box["error"] = exc

    thread = threading.Thread(target=target, name="zenoh-open", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while thread.is_alive() and time.monotonic() < deadline:
        if stop is None:
            thread.join(0.1)
        elif stop.wait(0.1):
            break
    if thread.is_alive():
        return None
    if "error" in box:
        raise box["error"]
    return box["session"]
