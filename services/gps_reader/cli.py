"""``gps-reader``: an NMEA-0183 receiver on a serial port, or a gpsd -> ``sensor/gps`` (GpsFix) and ``raw/gps``.

Inputs: NMEA sentences (``--port``), or gpsd's JSON TPV/SKY/GST reports
(``--gpsd HOST:PORT``). Outputs: ``{prefix}/{unit}/sensor/gps`` (GpsFix,
one per receiver epoch; ``t_ns`` is the receiver's UTC fix time mapped to
the host clock), ``{prefix}/{unit}/raw/gps`` (RawChunk, serial mode only:
gpsd's JSON is not the device's byte stream), ``health/gps-reader``
(frames_ok, frames_bad and frames_bad_<reason>, ``invalid`` for a fix that
could not be published, sentences_ignored, fixes,
bytes, reconnects, open_failures, port_errors, parser_errors, every one from
the first report; rates_hz: frames_ok, fixes), ``{prefix}/{unit}/device/gps``
(DeviceInfo: model, port and baud or gpsd) and the liveliness token
``alive/gps-reader``.
"""

from __future__ import annotations

import argparse
import urllib.parse
from dataclasses import dataclass

from bus_schema import keys
from bus_schema.messages import GpsFix
from devices.nmea import BAD_REASONS, NmeaDecoder
from services.common import ArgumentParser, ConfigError, add_bus_arguments, bus_config_from_args, cli
from services.common.bus import BusConfig
from services.common.reader import (FrameBook, PortConfig, ReaderService, add_port_arguments,
                                    byte_time_ns, check_port, device_facts, port_config_from_args, read_loop)

from .gpsd import WATCH, GpsdDecoder
from .timing import GpsClock

NAME = "gps-reader"
QUIET_FLUSH_NS = 1_500_000_000  # an epoch with no new sentence for this long is complete


@dataclass(frozen=True)
class GpsConfig:
    bus: BusConfig
    port: PortConfig
    gpsd: bool


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    add_port_arguments(parser, "gps", 4800, port_group=source)
    source.add_argument("--gpsd", metavar="HOST:PORT",
                        help="take fixes from a running gpsd (JSON TPV); an IPv6 host in brackets: [::1]:2947")
    add_bus_arguments(parser)
    return parser.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> GpsConfig:
    bus = bus_config_from_args(args)
    if args.gpsd is not None:
        return GpsConfig(bus, PortConfig(gpsd_url(args.gpsd), 115200, "gps", raw=False), gpsd=True)
    return GpsConfig(bus, port_config_from_args(args, "gps"), gpsd=False)


def gpsd_url(text: str) -> str:
    """``HOST:PORT`` or ``[IPV6]:PORT`` -> the ``socket://`` URL of gpsd (ConfigError if it cannot be one)."""
    bad = f"--gpsd {text!r}: expected HOST:PORT, e.g. localhost:2947 or [::1]:2947"
    bracketed = text.startswith("[")
    if bracketed:
        host, sep, port = text[1:].partition("]:")
    else:
        host, sep, port = text.rpartition(":")
        if ":" in host:
            raise ConfigError(f"--gpsd {text!r}: an IPv6 address goes in brackets, e.g. [::1]:2947")
    if not sep or not host or not (port.isascii() and port.isdigit()) or not 0 < int(port) < 65536:
        raise ConfigError(bad)
    url = f"socket://[{host}]:{int(port)}" if bracketed else f"socket://{host}:{int(port)}"
    try:  # a host with a '/', '?', '#', '@' or a blank would be read as another URL
        parts = urllib.parse.urlsplit(url)
        same = (parts.hostname == host.lower() and parts.port == int(port)
                and not (parts.path or parts.query or parts.fragment or parts.username))
    except ValueError:
        same = False
    if not same or any(c.isspace() for c in host):
        raise ConfigError(bad)
    try:
        check_port(url, 115200)
    except ConfigError as exc:
        raise ConfigError(f"--gpsd {text!r}: {exc}") from None
    return url


def run(config: GpsConfig) -> int:
    byte_ns = 0 if config.gpsd else byte_time_ns(config.port.baud)
    clock = GpsClock()
    nmea = NmeaDecoder(byte_ns)
    gpsd = GpsdDecoder()
    if config.gpsd:
        device = device_facts("gps", "gpsd", gpsd=config.port.url.removeprefix("socket://"))
    else:
        device = device_facts("gps", "nmea-0183", port=config.port)
    # "range": a value no receiver can mean, from the epoch assembler or gpsd's decoder
    with ReaderService(NAME, config.bus, rates=("frames_ok", "fixes"), device=device,
                       bad_reasons=(*BAD_REASONS, "range"), counters=("sentences_ignored", "fixes")) as svc:
        pub = svc.publisher(keys.sensor(svc.prefix, svc.unit, "gps"), GpsFix)
        book = FrameBook(svc)

        def publish_nmea_fix(fix) -> None:
            t_ns = clock.update(fix.t_utc_ns, fix.t_rx_first_ns, fix.tx_first_ns)
            pub.put(t_ns=t_ns, t_rx_ns=fix.t_rx_last_ns, t_utc_ns=fix.t_utc_ns, **fix.fields)
            svc.counters.inc("fixes")

        def publish_nmea(fixes) -> None:
            book.each(fixes, publish_nmea_fix)

        def count(decoder, extra: dict[str, int] | None = None) -> None:
            svc.counters.set("frames_ok", decoder.ok)
            svc.counters.set("sentences_ignored", sum(decoder.ignored.values()))
            book.count_bad({**decoder.bad, **(extra or {})})

        def on_nmea(data: bytes, t_rx_ns: int) -> None:
            publish_nmea(nmea.feed(data, t_rx_ns))
            # an impossible value (a position beyond +-90 / +-180 deg, a negative HDOP, ...) is
            # dropped from its fix and counted
            count(nmea.parser, {"range": nmea.assembler.range_errors} if nmea.assembler.range_errors else None)

        def on_idle(now_ns: int) -> None:
            open_epoch = nmea.assembler.epoch.sentences
            if open_epoch and now_ns - open_epoch[-1].t_rx_ns > QUIET_FLUSH_NS:
                publish_nmea(nmea.flush())

        def publish_gpsd_fix(fix) -> None:
            t_ns = clock.update(fix.t_utc_ns, fix.t_rx_ns)
            pub.put(t_ns=t_ns, t_rx_ns=fix.t_rx_ns, t_utc_ns=fix.t_utc_ns, **fix.fields)
            svc.counters.inc("fixes")

        def on_gpsd(data: bytes, t_rx_ns: int) -> None:
            book.each(gpsd.feed(data, t_rx_ns), publish_gpsd_fix)
            count(gpsd)

        def on_open_gpsd(port) -> None:
            gpsd.buf.clear()
            port.write(WATCH)

        def on_open_nmea(port) -> None:
            # the epoch open when the port was lost is complete as far as it goes: publish it now,
            # before the new connection's sentences could join it
            publish_nmea(nmea.reset())
            count(nmea.parser)

        if config.gpsd:
            read_loop(svc, config.port, on_gpsd, on_open=on_open_gpsd)
        else:
            read_loop(svc, config.port, on_nmea, on_open=on_open_nmea, on_idle=on_idle)
    return 0


@cli
def main(argv: list[str] | None = None) -> int:
    return run(config_from_args(parse_args(argv)))
