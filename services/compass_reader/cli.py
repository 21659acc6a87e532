"""``compass-reader``: OceanServer OS5000 on a serial port -> ``sensor/compass`` (CompassSample) and ``raw/compass``.

Inputs: ``$C...*cc`` sentences. Outputs: ``{prefix}/{unit}/sensor/compass``
(CompassSample; ``t_ns`` is ``t_rx_ns`` minus the sentence's transmission
time at ``--baud``, 10 bits per byte), ``{prefix}/{unit}/raw/compass``
(RawChunk), ``health/compass-reader`` (frames_ok, frames_bad and
frames_bad_<reason>, ``invalid`` for a sentence that could not be
published, bytes, reconnects, open_failures, port_errors, parser_errors,
every one from the first report; rates_hz: frames_ok), ``{prefix}/{unit}/device/compass``
(DeviceInfo: model, port, baud, mag units, true north) and the liveliness
token ``alive/compass-reader``. Units and axes: see
devices/os5000.py and docs/devices.md.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from bus_schema import keys
from bus_schema.messages import CompassSample
from devices.os5000 import BAD_REASONS, CompassParser, to_fields
from services.common import ArgumentParser, add_bus_arguments, bus_config_from_args, cli
from services.common.bus import BusConfig
from services.common.reader import (FrameBook, PortConfig, ReaderService, add_port_arguments,
                                    byte_time_ns, device_facts, port_config_from_args, read_loop)

NAME = "compass-reader"


@dataclass(frozen=True)
class CompassConfig:
    bus: BusConfig
    port: PortConfig
    mag_units: str
    true_north: bool


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    add_port_arguments(parser, "compass", 19200)
    parser.add_argument("--mag-units", choices=("mG", "none"), default="mG",
                        help="what the compass's Mx/My/Mz are: milligauss after the user's field calibration "
                             "(default), or unknown (publish mag_ut nil)")
    parser.add_argument("--true-north", action="store_true",
                        help="the compass has the local declination entered: its heading is true")
    add_bus_arguments(parser)
    return parser.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> CompassConfig:
    bus = bus_config_from_args(args)
    return CompassConfig(bus, port_config_from_args(args, "compass"), args.mag_units, args.true_north)


def run(config: CompassConfig) -> int:
    byte_ns = byte_time_ns(config.port.baud)
    parser = CompassParser(byte_ns)
    device = device_facts("compass", "oceanserver-os5000", port=config.port, mag_units=config.mag_units,
                          true_north=config.true_north)
    with ReaderService(NAME, config.bus, rates=("frames_ok",), device=device, bad_reasons=BAD_REASONS) as svc:
        pub = svc.publisher(keys.sensor(svc.prefix, svc.unit, "compass"), CompassSample)
        book = FrameBook(svc)

        def publish(sentence) -> None:
            pub.put(t_ns=sentence.t_rx_ns - sentence.size * byte_ns, t_rx_ns=sentence.t_rx_ns,
                    **to_fields(sentence.values, mag_units=config.mag_units, true_north=config.true_north))
            svc.counters.inc("frames_ok")

        def on_data(data: bytes, t_rx_ns: int) -> None:
            book.each(parser.feed(data, t_rx_ns), publish)
            book.count_bad(parser.bad)

        def on_open(port) -> None:
            parser.reset()  # an unfinished sentence of the old connection must not join the new one's bytes
            book.count_bad(parser.bad)

        read_loop(svc, config.port, on_data, on_open=on_open)
    return 0


@cli
def main(argv: list[str] | None = None) -> int:
    return run(config_from_args(parse_args(argv)))
