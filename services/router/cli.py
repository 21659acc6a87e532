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
import sys
import threading

import zenoh

from services.common import BusConfig, ConfigError, cli, zenoh_config

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="d2s2-router", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN} unless the config has one)")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="another router to link to (e.g. the station across the radio), repeatable")
    parser.add_argument("--config", metavar="FILE.json5", help="router config in zenohd's JSON5 format")
    return parser.parse_args(argv)


def build_config(args: argparse.Namespace) -> zenoh.Config:
    if args.config and not os.path.isfile(args.config):
        raise ConfigError(f"--config {args.config}: no such file")
    bus = BusConfig(connect=tuple(args.connect), zenoh_config=args.config)
    listen = tuple(args.listen)
    if not listen:
        has_listen = False
        if args.config:
            conf = zenoh_config(bus, mode="router")
            has_listen = bool(json.loads(conf.get_json("listen/endpoints") or "null"))
        listen = () if has_listen else (DEFAULT_LISTEN,)
    return zenoh_config(bus, mode="router", listen=listen)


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
        raise ConfigError(f"cannot start router: {exc}") from None
    endpoints = json.loads(conf.get_json("listen/endpoints") or "[]")
    if isinstance(endpoints, dict):
        endpoints = endpoints.get("router", [])
    print(f"d2s2-router {session.zid()} listening on {', '.join(endpoints)}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0
