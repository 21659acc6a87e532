"""``d2s2-router``: a real Zenoh router, in-process (eclipse-zenoh, mode "router").

Takes zenohd's JSON5 config format (``--config``); ``--listen`` and
``--connect`` endpoints, when given, replace the config's. Multicast scouting is
always off: routers are linked by explicit endpoints.

Downsampling and QoS overrides are for the radio, never for the services of
this host: a ``downsampling`` or ``qos/network`` item of the config that names
no ``interfaces`` is applied to every network interface of the host except
loopback (the interfaces present when the router starts). Services of the host reach their router on loopback
and get every message; the link toward the other host is throttled, whatever
the radio's interface is called in this deployment. An item that names its
``interfaces`` is taken as written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import threading
from pathlib import Path

import zenoh

from services.common import ArgumentParser, BusConfig, ConfigError, check_endpoint, cli, stop_on_signals, zenoh_config

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(prog="d2s2-router", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help=f"endpoint to listen on, repeatable; replaces the config's (default: the config's, "
                             f"else {DEFAULT_LISTEN})")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="another router to link to (e.g. the station across the radio), repeatable; replaces "
                             "the config's (default: the config's)")
    parser.add_argument("--config", metavar="FILE.json5", help="router config in zenohd's JSON5 format")
    args = parser.parse_args(argv)
    for endpoint in args.listen:
        check_endpoint(endpoint, "--listen")
    for endpoint in args.connect:
        check_endpoint(endpoint, "--connect")
    return args


def _endpoints(conf: zenoh.Config, path: str) -> list[str]:
    value = json.loads(conf.get_json(path) or "null") or []
    if isinstance(value, dict):  # per-mode form: {router: [...], peer: [...]}
        value = value.get("router", [])
    return list(value)


def build_config(args: argparse.Namespace) -> zenoh.Config:
    """The config file (if any), ``--listen`` and ``--connect`` in place of its endpoints when given
    (the file holds a deployment's defaults, the command line says where this router runs)."""
    if args.config and not os.path.isfile(args.config):
        raise ConfigError(f"--config {args.config}: no such file")
    base = zenoh_config(BusConfig(connect=(), zenoh_config=args.config), mode="router")
    # Without a file, zenoh's built-in router default (tcp/[::]:7447) is not "the config's":
    # taking it would make every router also bind 7447 on all interfaces.
    listen = list(args.listen) or (_endpoints(base, "listen/endpoints") if args.config else [])
    connect = list(args.connect) or _endpoints(base, "connect/endpoints")
    conf = zenoh_config(BusConfig(connect=tuple(dict.fromkeys(connect)), zenoh_config=args.config), mode="router",
                        listen=tuple(dict.fromkeys(listen or [DEFAULT_LISTEN])))
    check_downsampling(conf, args.config)
    return conf


def check_downsampling(conf: zenoh.Config, source: str | None) -> None:
    """Every downsampling rule's ``freq`` is a finite rate >= 0 (0: nothing crosses); Zenoh takes a
    negative one without a word, and the radio budget would then be whatever it makes of it."""
    for item in json.loads(conf.get_json("downsampling") or "null") or []:
        for rule in item.get("rules") or []:
            freq = rule.get("freq")
            if not isinstance(freq, (int, float)) or isinstance(freq, bool) or not math.isfinite(freq) or freq < 0:
                raise ConfigError(f"{source or 'config'}: downsampling rule for {rule.get('key_expr')!r}: "
                                  f"freq must be a rate >= 0 (Hz), not {freq!r}")


_IFF_LOOPBACK = 0x8


def _is_loopback(name: str) -> bool:
    try:
        return bool(int(Path(f"/sys/class/net/{name}/flags").read_text(), 16) & _IFF_LOOPBACK)
    except (OSError, ValueError):
        return name == "lo" or name.startswith("lo")


def link_interfaces() -> list[str]:
    """The host's network interfaces that can carry a link to another host (all but loopback)."""
    return sorted(name for _, name in socket.if_nameindex() if not _is_loopback(name))


LINK_LISTS = ("downsampling", "qos/network")   # config lists whose items may be limited to the links


def limit_to_links(conf: zenoh.Config, interfaces: list[str]) -> int:
    """Give every ``downsampling`` and ``qos/network`` item that names neither ``interfaces`` nor
    ``link_protocols`` the list ``interfaces``; returns how many changed."""
    changed = 0
    for path in LINK_LISTS:
        items = json.loads(conf.get_json(path) or "null") or []
        n = 0
        for item in items:
            if item.get("interfaces") is None and item.get("link_protocols") is None:
                item["interfaces"] = list(interfaces)
                n += 1
        if n:
            for item in items:  # zenoh's own nulls are "absent", and not every field accepts null on insert
                for name in [k for k, v in item.items() if v is None]:
                    del item[name]
            conf.insert_json5(path, json.dumps(items))
        changed += n
    return changed


@cli
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    conf = build_config(args)
    interfaces = link_interfaces()
    if limit_to_links(conf, interfaces):
        print(f"d2s2-router downsampling and QoS rules apply to the links on {', '.join(interfaces) or 'no interface'}"
              " (not loopback)", flush=True)
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot start router: {str(exc).split(' at /')[0]}") from None
    endpoints = _endpoints(conf, "listen/endpoints")
    print(f"d2s2-router {session.zid()} listening on {', '.join(endpoints)}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0
