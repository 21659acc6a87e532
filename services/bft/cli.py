"""``bft``: blue-force tracking at the station — every unit's fused position, how sure, GPS or dead reckoning.

Subscribes ``{prefix}/*/nav/fused`` and the team's liveliness tokens; prints a
table, optionally serves an offline web map (``--web``), sends Cursor-on-Target
events to a TAK client (``--cot udp://host:port``), and keeps a JSON snapshot
(``--snapshot``).
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import zenoh

from bus_schema import keys
from services.common import (ArgumentParser, BusConfig, ConfigError, Service, add_bus_arguments,
                             bus_config_from_args, cli)

from .team import TeamPicture, cot_event
from .web import serve


@dataclass(frozen=True)
class BftConfig:
    bus: BusConfig
    web: tuple[str, int] | None
    cot: tuple[str, str, int] | None
    table_period_s: float
    snapshot: Path | None


def _host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"{what} must be HOST:PORT, got {text!r}")
    return host, int(port)


def parse_args(argv) -> BftConfig:
    parser = ArgumentParser(prog="bft", description=__doc__.splitlines()[0])
    parser.add_argument("--web", metavar="HOST:PORT", help="serve the offline web map here")
    parser.add_argument("--cot", metavar="URL", help="send Cursor-on-Target events: udp://HOST:PORT or tcp://HOST:PORT")
    parser.add_argument("--table-period", type=float, default=2.0, metavar="S",
                        help="print the team table every S seconds (0: never)")
    parser.add_argument("--snapshot", metavar="FILE.json", help="keep the team table in this JSON file")
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    cot = None
    if args.cot:
        url = urlparse(args.cot)
        if url.scheme not in ("udp", "tcp") or not url.hostname or not url.port:
            raise ConfigError(f"--cot must be udp://HOST:PORT or tcp://HOST:PORT, got {args.cot!r}")
        cot = (url.scheme, url.hostname, url.port)
    if args.table_period < 0:
        raise ConfigError("--table-period must be >= 0")
    if args.snapshot and not Path(args.snapshot).resolve().parent.is_dir():
        raise ConfigError(f"--snapshot {args.snapshot}: its folder does not exist")
    return BftConfig(bus=bus_config_from_args(args), web=_host_port(args.web, "--web") if args.web else None,
                     cot=cot, table_period_s=args.table_period,
                     snapshot=Path(args.snapshot) if args.snapshot else None)


class CotSender:
    def __init__(self, scheme: str, host: str, port: int):
        self.scheme, self.addr = scheme, (host, port)
        self.sock: socket.socket | None = None

    def send(self, payload: bytes) -> bool:
        try:
            if self.sock is None:
                if self.scheme == "udp":
                    self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                else:
                    self.sock = socket.create_connection(self.addr, timeout=2.0)
            if self.scheme == "udp":
                self.sock.sendto(payload, self.addr)
            else:
                self.sock.sendall(payload)
            return True
        except OSError:
            if self.sock is not None:
                self.sock.close()
            self.sock = None
            return False


def _write_snapshot(path: Path | None, team: TeamPicture, svc: Service) -> None:
    if path is None:
        return
    try:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(team.rows(time.time_ns()), indent=1))
        os.replace(tmp, path)
    except OSError:
        svc.counters.inc("snapshot_errors")  # a full disk must not take the team picture down


def run(config: BftConfig) -> int:
    team = TeamPicture(own_unit=config.bus.unit)   # the station's own services are not a wearer
    web = None
    if config.web:
        # Bind before joining the bus, so a taken or unknown address is a one-line start-up error.
        try:
            web = serve(*config.web, lambda: team.rows(time.time_ns()))
        except OSError as exc:
            raise ConfigError(f"--web {config.web[0]}:{config.web[1]}: {exc.strerror or exc}") from None
    with Service("bft", config.bus) as svc:
        sub = svc.subscriber(keys.team(svc.prefix, "nav/fused"))

        def on_token(sample):
            try:
                key = keys.parse(str(sample.key_expr))
            except ValueError:
                return
            if (key.unit, key.name) == (svc.unit, svc.name):
                return  # the station's own token is not a team member
            team.on_alive(key.unit, key.name, sample.kind == zenoh.SampleKind.PUT)

        tokens = svc.session.liveliness().declare_subscriber(keys.team(svc.prefix, "alive/*"), on_token, history=True)
        cot = CotSender(*config.cot) if config.cot else None
        last_table = last_cot = time.monotonic()
        while not svc.stopping:
            item = sub.get(timeout=0.2)
            if item is not None:
                team.on_nav(item.msg, item.t_recv_ns)
                svc.counters.inc("nav_in")
            now = time.monotonic()
            if cot and now - last_cot >= 1.0:
                last_cot = now
                for nav in team.latest():
                    svc.counters.inc("cot_sent" if cot.send(cot_event(nav)) else "cot_errors")
            if config.table_period_s and now - last_table >= config.table_period_s:
                last_table = now
                print(team.table(time.time_ns()), flush=True)
                _write_snapshot(config.snapshot, team, svc)
        _write_snapshot(config.snapshot, team, svc)
        tokens.undeclare()
        if web:
            web.shutdown()
    return 0


@cli
def main(argv=None) -> int:
    return run(parse_args(argv))
