"""``bft``: blue-force tracking at the station — every unit's fused position, how sure, GPS or dead reckoning.

Subscribes ``{prefix}/*/nav/fused``, ``{prefix}/*/alert`` and the team's liveliness
tokens, and asks ``{prefix}/*/nav/last`` at start (every unit's last position at once); prints a
table, optionally serves an offline web map (``--web``), sends Cursor-on-Target
events to TAK clients and servers (``--cot udp://…``, ``tcp://…``, ``tls://…``), and keeps a JSON snapshot
(``--snapshot``).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec
import zenoh

from bus_schema import Alert, MessageError, NavState, codec, keys
from services.common import (ArgumentParser, BusConfig, ConfigError, Service, add_bus_arguments,
                             bus_config_from_args, cli)

from .cot import CotConfig, CotOptions, CotOut, PositionFeed, alert_event, parse_target
from .team import TeamPicture
from .web import serve

LAST_QUERY_TIMEOUT_S = 2.0   # how long the start-up nav/last query waits for the team's replies


@dataclass(frozen=True)
class BftConfig:
    bus: BusConfig
    web: tuple[str, int] | None
    cot: CotConfig | None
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
    parser.add_argument("--cot", metavar="URL", action="append", default=[],
                        help="send Cursor-on-Target events: udp://HOST:PORT (mesh SA), tcp://HOST:PORT or "
                             "tls://HOST:PORT (TAK server); repeat for several")
    parser.add_argument("--cot-cert", metavar="PEM", help="tls: this client certificate (PEM)")
    parser.add_argument("--cot-key", metavar="PEM", help="tls: its private key, unless in --cot-cert")
    parser.add_argument("--cot-ca", metavar="PEM", help="tls: the CA that signed the server (default: the system's)")
    parser.add_argument("--cot-stale", type=float, default=CotOptions.stale_s, metavar="S",
                        help="a position stays valid on TAK this long after its fix (default %(default)s)")
    parser.add_argument("--callsign-prefix", default="", metavar="TEXT", help="TAK callsign = TEXT + unit id")
    parser.add_argument("--cot-group", default=CotOptions.group, metavar="COLOUR",
                        help="ATAK team colour (default %(default)s)")
    parser.add_argument("--cot-role", default=CotOptions.role, metavar="ROLE", help="ATAK role (default %(default)s)")
    parser.add_argument("--table-period", type=float, default=2.0, metavar="S",
                        help="print the team table every S seconds (0: never)")
    parser.add_argument("--snapshot", metavar="FILE.json", help="keep the team table in this JSON file")
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    cot = None
    if args.cot:
        try:
            cot = CotConfig(targets=tuple(parse_target(url, cert=args.cot_cert, key=args.cot_key, ca=args.cot_ca)
                                          for url in args.cot),
                            options=CotOptions(callsign_prefix=args.callsign_prefix, group=args.cot_group,
                                               role=args.cot_role, stale_s=args.cot_stale))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    if not (math.isfinite(args.table_period) and args.table_period >= 0):
        raise ConfigError(f"--table-period must be a finite number of seconds >= 0, got {args.table_period}")
    if args.snapshot and not Path(args.snapshot).resolve().parent.is_dir():
        raise ConfigError(f"--snapshot {args.snapshot}: its folder does not exist")
    return BftConfig(bus=bus_config_from_args(args), web=_host_port(args.web, "--web") if args.web else None,
                     cot=cot, table_period_s=args.table_period,
                     snapshot=Path(args.snapshot) if args.snapshot else None)


def _write_snapshot(path: Path | None, team: TeamPicture, svc: Service) -> None:
    if path is None:
        return
    try:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(team.rows(time.time_ns()), indent=1))
        os.replace(tmp, path)
    except OSError:
        svc.counters.inc("snapshot_errors")  # a full disk must not take the team picture down


class Emergencies:
    """Which man-down alerts TAK has been told of: a 911 (``b-a-o-tbl``) when a unit's alarm or
    manual alarm starts and every CoT period while it lasts, its cancel (``b-a-o-can``) once when
    it ends; a pre-alarm only goes into the unit's position remarks."""

    def __init__(self, options: CotOptions):
        self.options = options
        self._raised: dict[str, str] = {}        # unit -> kind of the emergency TAK shows

    def changed(self, alerts, navs) -> list[bytes]:
        """Events for the alerts whose state TAK does not know yet."""
        return [event for _, event in self._changed(alerts, {nav.unit: nav for nav in navs})]

    def repeat(self, alerts, navs) -> list[bytes]:
        """What changed, and the 911 of every alarm still on (ATAK repeats its own while it lasts)."""
        by_unit = {nav.unit: nav for nav in navs}
        fresh = self._changed(alerts, by_unit)
        done = {unit for unit, _ in fresh}
        again = [alert_event(alerts[unit], by_unit.get(unit), options=self.options)
                 for unit in self._raised if unit not in done]
        return [event for _, event in fresh] + [event for event in again if event is not None]

    def _changed(self, alerts, by_unit) -> list[tuple[str, bytes]]:
        out = []
        for unit, alert in alerts.items():
            active = alert.kind in ("alarm", "manual")
            if active and self._raised.get(unit) != alert.kind:
                self._raised[unit] = alert.kind
            elif not active and unit in self._raised:
                del self._raised[unit]          # cleared (or only a pre-alarm again): cancel the 911
                if alert.kind != "cleared":
                    alert = msgspec.structs.replace(alert, kind="cleared")
            else:
                continue
            event = alert_event(alert, by_unit.get(unit), options=self.options)
            if event is not None:
                out.append((unit, event))
        return out

    @staticmethod
    def notes(alerts) -> dict[str, str]:
        """A pre-alarm in words, for the unit's position remarks."""
        return {unit: f"PASS pre-alarm: {a.reason}" for unit, a in alerts.items() if a.kind == "pre_alarm"}


def run(config: BftConfig) -> int:
    team = TeamPicture(own_unit=config.bus.unit)   # the station's own services are not a wearer
    web = None
    if config.web:
        # Bind before joining the bus, so a taken or unknown address is a one-line start-up error.
        try:
            web = serve(*config.web, team)
        except OSError as exc:
            raise ConfigError(f"--web {config.web[0]}:{config.web[1]}: {exc.strerror or exc}") from None
    with Service("bft", config.bus) as svc:
        # a unit is who its key says (access control checks keys, not bodies): check_unit drops the rest
        sub = svc.subscriber(keys.team(svc.prefix, "nav/fused"), check_unit=True)

        alert_news = threading.Event()

        def on_alert(item):
            team.on_alert(item.msg, item.t_recv_ns)  # straight from the delivery thread: never queued behind nav
            svc.counters.inc("alerts_in")
            alert_news.set()

        svc.subscriber(keys.team(svc.prefix, "alert"), callback=on_alert, check_unit=True)

        def ask(what: str, cls, take) -> None:
            """Query the team's ``what`` and hand every decodable reply to ``take``."""
            for reply in svc.session.get(keys.team(svc.prefix, what), timeout=LAST_QUERY_TIMEOUT_S):
                if reply.ok is None:
                    continue
                try:
                    msg = codec.decode(cls, reply.ok.payload.to_bytes())
                except MessageError:
                    svc.counters.inc("bad_messages")
                    continue
                if not keys.same_unit(str(reply.ok.key_expr), msg):
                    svc.counters.inc("bad_messages")
                    svc.counters.inc("bad_unit")
                    continue
                take(msg)

        def on_last_nav(nav) -> None:
            # A reply is not news: it is as old as its sample (capped at now for a CIM clock ahead of ours).
            team.on_nav(nav, min(time.time_ns(), nav.t_ns))
            svc.counters.inc("nav_last_in")

        def on_asked_alert(alert) -> None:
            team.on_alert(alert, time.time_ns())
            svc.counters.inc("alerts_asked")
            alert_news.set()

        def ask_last_positions():
            try:
                ask("nav/last", NavState, on_last_nav)
                ask("alert", Alert, on_asked_alert)      # pass-monitor answers with its newest alert
            except zenoh.ZError:
                svc.counters.inc("nav_last_errors")

        # A late-joining station shows every unit's last position and alert at once, not at its next message.
        threading.Thread(target=ask_last_positions, name="nav-last", daemon=True).start()

        def on_token(sample):
            try:
                key = keys.parse(str(sample.key_expr))
            except ValueError:
                return
            if (key.unit, key.name) == (svc.unit, svc.name):
                return  # the station's own token is not a team member
            team.on_alive(key.unit, key.name, sample.kind == zenoh.SampleKind.PUT)

        tokens = svc.session.liveliness().declare_subscriber(keys.team(svc.prefix, "alive/*"), on_token, history=True)
        cot = CotOut(config.cot.targets) if config.cot else None   # its own thread: never blocks this loop
        positions = PositionFeed(config.cot.options) if config.cot else None
        emergencies = Emergencies(config.cot.options) if config.cot else None
        last_table = last_cot = time.monotonic()
        while not svc.stopping:
            item = sub.get(timeout=0.1 if cot else 0.2)
            if item is not None:
                team.on_nav(item.msg, item.t_recv_ns)
                svc.counters.inc("nav_in")
            now = time.monotonic()
            if cot and alert_news.is_set():
                alert_news.clear()          # a new alarm or its clear goes out now, not at the next period
                for event in emergencies.changed(team.alerts(), team.latest()):
                    cot.send(event, urgent=True)
            if cot and now - last_cot >= config.cot.period_s:
                last_cot = now
                now_ns = time.time_ns()
                # the team picture knows when each fix arrived (a nav/last reply is as old as its sample)
                ages_s = {row["unit"]: row["age_s"] for row in team.rows(now_ns)}
                alerts, navs = team.alerts(), team.latest()
                for event in emergencies.repeat(alerts, navs):      # ATAK repeats its own 911 while it lasts
                    cot.send(event, urgent=True)
                for event in positions.events(navs, now_ns, ages_s=ages_s, notes=emergencies.notes(alerts)):
                    cot.send(event)
                for name, value in cot.counters().items():
                    svc.counters.set(f"cot_{name}", value)
            if config.table_period_s and now - last_table >= config.table_period_s:
                last_table = now
                print(team.table(time.time_ns()), flush=True)
                _write_snapshot(config.snapshot, team, svc)
        _write_snapshot(config.snapshot, team, svc)
        if cot:
            cot.close()
        tokens.undeclare()
        if web:
            web.shutdown()
    return 0


@cli
def main(argv=None) -> int:
    return run(parse_args(argv))
