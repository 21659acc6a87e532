"""``d2s2-router``: a real Zenoh router, in-process (eclipse-zenoh, mode "router").

Takes zenohd's JSON5 config format (``--config``), plus ``--listen`` and
``--connect`` endpoints that are applied on top of it. Multicast scouting is
always off: routers are linked by explicit endpoints.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading

import zenoh

from services.common import ArgumentParser, BusConfig, ConfigError, check_endpoint, cli, zenoh_config

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(prog="d2s2-router", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help=f"endpoint to listen on, added to the config's, repeatable (default {DEFAULT_LISTEN} if none)")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="another router to link to (e.g. the station across the radio), added to the config's, repeatable")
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
    """The config file (if any), with ``--listen`` and ``--connect`` added to its endpoints."""
    if args.config and not os.path.isfile(args.config):
        raise ConfigError(f"--config {args.config}: no such file")
    base = zenoh_config(BusConfig(connect=(), zenoh_config=args.config), mode="router")
    # Without a file, zenoh's built-in router default (tcp/[::]:7447) is not "the config's":
    # taking it would make every router also bind 7447 on all interfaces.
    listen = (_endpoints(base, "listen/endpoints") if args.config else []) + list(args.listen)
    connect = _endpoints(base, "connect/endpoints") + list(args.connect)
    return zenoh_config(BusConfig(connect=tuple(dict.fromkeys(connect)), zenoh_config=args.config), mode="router",
                        listen=tuple(dict.fromkeys(listen or [DEFAULT_LISTEN])))


@cli
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    conf = build_config(args)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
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
