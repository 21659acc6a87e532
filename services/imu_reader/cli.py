"""``imu-reader``: SparkFun IMU 6DOF v4 on a serial port -> ``sensor/imu`` (ImuSample) and ``raw/imu``.

Inputs: the device's byte stream (binary or ASCII frames). Outputs:
``{prefix}/{unit}/sensor/imu`` (ImuSample, SI, body frame x forward, y right,
z down, ``t_ns`` from the counter clock model), ``{prefix}/{unit}/raw/imu``
(RawChunk, the bytes as read), ``health/imu-reader`` (frames_ok, frames_bad
and frames_bad_<reason>: the parser's reasons, and ``invalid`` for a frame
that could not be published, bytes, reconnects, open_failures, port_errors,
parser_errors, dropped, duplicates, clock_resets, clock_outliers, every one
from the first report; rates_hz: frames_ok and sample_rate_hz, the device's measured
rate), ``{prefix}/{unit}/device/imu`` (DeviceInfo: model, port, baud,
format, calibration, channels) and the liveliness token ``alive/imu-reader``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, replace

from bus_schema import keys
from bus_schema.messages import ImuSample
from devices.sparkfun_6dof import BAD_REASONS, CHANNELS, Calibration, CalibrationError, ImuFrame, make_parser
from services.common import ArgumentParser, ConfigError, add_bus_arguments, bus_config_from_args, cli
from services.common.bus import BusConfig
from services.common.reader import (FrameBook, PortConfig, ReaderService, add_port_arguments,
                                    byte_time_ns, device_facts, port_config_from_args, read_loop)

from .clock import HostStamps

NAME = "imu-reader"
GROUPS = ("mag", "accel", "gyro")


@dataclass(frozen=True)
class ImuConfig:
    bus: BusConfig
    port: PortConfig
    fmt: str
    calibration: Calibration
    calibration_file: str | None = None


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    add_port_arguments(parser, "imu", 115200)
    parser.add_argument("--format", choices=("binary", "ascii"), default="binary", help="frame format (default binary)")
    parser.add_argument("--calibration", metavar="FILE.json",
                        help="calibration file (zero levels, accel range, axis mapping, active channels); "
                             "default: the thesis's values")
    parser.add_argument("--channels", metavar="GROUPS",
                        help="active channel groups, comma-separated from mag,accel,gyro "
                             "(overrides the calibration's 'active'; accel and gyro are required)")
    add_bus_arguments(parser)
    return parser.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> ImuConfig:
    bus = bus_config_from_args(args)
    port = port_config_from_args(args, "imu")
    try:
        cal = Calibration.load(args.calibration) if args.calibration else Calibration()
        if args.channels:
            groups = [g.strip() for g in args.channels.split(",") if g.strip()]
            unknown = [g for g in groups if g not in GROUPS]
            if unknown:
                raise ConfigError(f"--channels: unknown group(s) {unknown} (known: {list(GROUPS)})")
            cal = replace(cal, active=tuple(c for c in CHANNELS if c.split("_")[0] in groups))
    except CalibrationError as exc:
        raise ConfigError(str(exc)) from None
    if not (cal.has("accel") and cal.has("gyro")):
        raise ConfigError("accel and gyro channels must be active (ImuSample carries both)")
    return ImuConfig(bus, port, args.format, cal, args.calibration)


class ImuConverter:
    """Frame counts (active channels, frame order) -> ImuSample fields."""

    def __init__(self, cal: Calibration):
        self.cal = cal
        self.index = {name: i for i, name in enumerate(cal.active)}

    def _group(self, values, group: str):
        return [values[self.index[f"{group}_{a}"]] for a in "xyz"]

    def fields(self, frame: ImuFrame) -> dict:
        v = frame.values
        mag = self.cal.mag_ut(self._group(v, "mag")).tolist() if self.cal.has("mag") else None
        return dict(count=frame.count, accel_mps2=self.cal.accel_mps2(self._group(v, "accel")).tolist(),
                    gyro_radps=self.cal.gyro_radps(self._group(v, "gyro")).tolist(), mag_ut=mag,
                    raw=list(v), temp_c=None)


def host_and_monotonic_ns() -> tuple[int, int]:
    """The host clock and the monotonic clock read together: the closest of three tries (a few
    microseconds apart unless the scheduler came between them)."""
    best = None
    for _ in range(3):
        before = time.time_ns()
        mono = time.monotonic_ns()
        after = time.time_ns()
        spread = after - before           # negative: the host clock stepped back between the two
        if spread >= 0 and (best is None or spread < best[0]):
            best = (spread, (before + after) // 2, mono)
        if best is not None and best[0] < 100_000:
            break
    if best is None:
        return time.time_ns(), time.monotonic_ns()
    return best[1], best[2]


def run(config: ImuConfig) -> int:
    stamps = HostStamps()
    clock = stamps.clock
    parser = make_parser(config.fmt, len(config.calibration.active), byte_time_ns(config.port.baud))
    convert = ImuConverter(config.calibration)
    byte_ns = byte_time_ns(config.port.baud)
    cal = config.calibration
    device = device_facts("imu", "sparkfun-imu-6dof-v4", port=config.port, format=config.fmt,
                          calibration=config.calibration_file or "default",
                          channels=[g for g in GROUPS if cal.has(g)], accel_range_g=cal.accel_range_g)
    with ReaderService(NAME, config.bus, rates=("frames_ok",), device=device, bad_reasons=BAD_REASONS,
                       counters=("dropped", "duplicates", "clock_resets", "clock_outliers"),
                       extra_rates=lambda: {"sample_rate_hz": clock.rate_hz}) as svc:
        pub = svc.publisher(keys.sensor(svc.prefix, svc.unit, "imu"), ImuSample)
        book = FrameBook(svc)

        def publish(frame: ImuFrame) -> None:
            stamp = stamps.update(frame.count, frame.t_rx_ns, frame.size * byte_ns)
            if stamp is None:
                return
            pub.put(t_ns=stamp.t_ns, t_rx_ns=frame.t_rx_ns, **convert.fields(frame))
            svc.counters.inc("frames_ok")

        def on_data(data: bytes, t_rx_ns: int) -> None:
            stamps.observe(*host_and_monotonic_ns(), t_rx_ns)
            book.each(parser.feed(data, t_rx_ns), publish)
            book.count_bad(parser.bad)
            svc.counters.set("dropped", clock.dropped)
            svc.counters.set("duplicates", clock.duplicates)
            svc.counters.set("clock_resets", clock.resets)
            svc.counters.set("clock_outliers", clock.outliers)

        def on_open(port) -> None:
            # Bytes of the old connection must not be spliced with the new one's into a frame. The
            # clock model stays: a device that was away kept counting, and its counter says how much
            # was lost (dropped); one that restarted resets the model by its counter.
            parser.reset()
            book.count_bad(parser.bad)

        read_loop(svc, config.port, on_data, on_open=on_open)
    return 0


@cli
def main(argv: list[str] | None = None) -> int:
    return run(config_from_args(parse_args(argv)))
