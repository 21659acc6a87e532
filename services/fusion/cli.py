"""Command line of ``fusion`` (live), ``fusion offline IN.mcap -o OUT.mcap`` and ``fusion smooth IN.mcap -o OUT.mcap``."""

from __future__ import annotations

import argparse
import math
import os
import time

from services.common.bus import ArgumentParser, ConfigError, add_bus_arguments, bus_config_from_args
from services.common.service import cli

from . import profiles
from .engine import FusionConfig


def _position(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        raise ConfigError(f"--initial-position {text!r}: expected LAT,LON,H in degrees, degrees, metres") from None
    if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
        raise ConfigError(f"--initial-position {text!r}: expected LAT,LON,H in degrees, degrees, metres")
    lat, lon, h = parts
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1000 <= h <= 10000):
        raise ConfigError(f"--initial-position {text!r}: out of range")
    return lat, lon, h


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--aiding", choices=("full", "ins"), default="full",
                        help="full: GPS, compass, pedestrian aids; ins: zero-velocity updates only (thesis INS track)")
    parser.add_argument("--initial-position", metavar="LAT,LON,H",
                        help="start position (deg, deg, m ellipsoidal) instead of the first good GPS fix")
    parser.add_argument("--declination-deg", type=float, default=None,
                        help="magnetic declination, true = magnetic + declination (default 0; offline: "
                             "the recording's scenario metadata when present)")
    parser.add_argument("--rate", type=float, default=10.0, help="NavState rate, Hz (default 10)")
    parser.add_argument("--horizon", type=float, default=None, metavar="S",
                        help="the filter fuses this far behind the newest IMU sample: the largest delay of a "
                             "measurement (default: the GNSS profile's gps_max_delay_s); live and offline must "
                             "use the same value to give the same output")
    for kind in ("imu", "gnss", "compass"):
        parser.add_argument(f"--{kind}-profile", metavar="NAME|FILE.json", default=profiles.DEFAULTS[kind],
                            help=f"{kind} device profile: a shipped name or a JSON file (default {profiles.DEFAULTS[kind]})")


_INPUT_HELP = ("the recording: one file, or several read as one in t_ns order (its rotated segments, "
               "the recordings of the team's CIMs); a message in more than one file is read once")


def _fusion_config(args) -> FusionConfig:
    if not 0.1 <= args.rate <= 100.0:
        raise ConfigError(f"--rate {args.rate}: must be within 0.1..100 Hz")
    if args.horizon is not None and not 0.0 <= args.horizon <= 10.0:
        raise ConfigError(f"--horizon {args.horizon}: must be within 0..10 s")
    if args.declination_deg is not None and not -90 <= args.declination_deg <= 90:
        raise ConfigError(f"--declination-deg {args.declination_deg}: must be within -90..90")
    try:
        return FusionConfig(aiding=args.aiding, rate_hz=args.rate,
                            initial_position=_position(args.initial_position) if args.initial_position else None,
                            declination_deg=args.declination_deg or 0.0, imu_profile=args.imu_profile,
                            gnss_profile=args.gnss_profile, compass_profile=args.compass_profile,
                            horizon_s=args.horizon)
    except profiles.ProfileError as exc:
        raise ConfigError(str(exc)) from None


def _file_config(args) -> FusionConfig:
    """The checks of a file run (input readable, output not the input and in a folder that exists)
    and its configuration, the declination from the recording's scenario when not given."""
    from pathlib import Path

    from bus_schema.mcap import open_recording

    from .offline import scenario_declination_deg

    out = Path(args.output)
    for src in map(Path, args.input):
        open_recording(src)       # missing, empty, not MCAP, truncated: one line, before any work
        if out.resolve() == src.resolve() or (out.exists() and os.path.samefile(out, src)):
            raise ConfigError(f"-o {args.output}: is the input file {src}; it would be overwritten before it is read")
    if not out.resolve().parent.is_dir():
        raise ConfigError(f"-o {args.output}: no such folder {out.resolve().parent}")
    config = _fusion_config(args)
    if args.declination_deg is None:
        dec = scenario_declination_deg(args.input)
        if dec is not None:
            config.declination_deg = dec
    return config


def _say_stepped(prog: str, res) -> None:
    if res.stepped:
        print(f"{prog}: {res.prefix}/{res.unit}: the CIM's clock stepped back in {', '.join(res.stepped)}: "
              f"read in the order recorded (the recorder's files by their numbers), the filter's time running "
              f"on across the step")


def offline_main(argv: list[str]) -> int:
    from .offline import NoImuError, OutputError, run_offline

    parser = ArgumentParser(prog="fusion offline",
                            description="Run the fusion engine on a recording as fast as possible.")
    parser.add_argument("input", metavar="IN.mcap", nargs="+", help=_INPUT_HELP)
    parser.add_argument("-o", "--output", metavar="OUT.mcap", required=True)
    parser.add_argument("--unit", help="unit to navigate when the recording holds several (default: the first)")
    _common(parser)
    args = parser.parse_args(argv)
    config = _file_config(args)
    t0 = time.perf_counter()
    try:
        res = run_offline(args.input, args.output, config, unit=args.unit)
    except (NoImuError, OutputError) as exc:
        raise ConfigError(str(exc)) from None
    dt = time.perf_counter() - t0
    _say_stepped("fusion offline", res)
    print(f"fusion offline: {res.prefix}/{res.unit}: {res.imu_samples} IMU samples in {dt:.2f} s "
          f"({res.imu_samples / max(dt, 1e-9):.0f}/s), {res.nav_messages} nav, {res.aid_reports} aid reports, "
          f"{res.bad_messages} bad messages -> {args.output}")
    return 0


def smooth_main(argv: list[str]) -> int:
    from .offline import NoImuError, OutputError, run_smooth

    parser = ArgumentParser(prog="fusion smooth",
                            description="After the mission: the forward filter and a fixed-interval (RTS) smoother "
                                        "over a recording, for every unit in it; writes nav/fused and nav/smoothed.")
    parser.add_argument("input", metavar="IN.mcap", nargs="+", help=_INPUT_HELP)
    parser.add_argument("-o", "--output", metavar="OUT.mcap", required=True)
    _common(parser)
    args = parser.parse_args(argv)
    if args.aiding != "full":
        raise ConfigError("--aiding ins: the smoother runs over the full filter only")
    config = _file_config(args)
    try:
        results = run_smooth(args.input, args.output, config)
    except (NoImuError, OutputError) as exc:
        raise ConfigError(str(exc)) from None
    for r in results:
        _say_stepped("fusion smooth", r)
        print(f"fusion smooth: {r.prefix}/{r.unit}: {r.imu_samples} IMU samples, forward {r.forward_s:.1f} s, "
              f"backward {r.backward_s:.1f} s over {r.steps} steps ({r.log_bytes / 1e6:.0f} MB), "
              f"{r.nav_messages} nav/fused, {r.smoothed_messages} nav/smoothed -> {args.output}")
    return 0


def live_main(argv: list[str]) -> int:
    from .service import LiveConfig, run

    parser = ArgumentParser(
        prog="fusion", description="Strapdown INS + error-state EKF: subscribes the unit's sensors, "
                                   "publishes nav/fused (or nav/ins), AidReports and nav/last. "
                                   "Use 'fusion offline IN.mcap -o OUT.mcap' for recordings, "
                                   "'fusion smooth IN.mcap -o OUT.mcap' for the smoothed tracks after a mission.")
    _common(parser)
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    return run(LiveConfig(bus=bus_config_from_args(args), fusion=_fusion_config(args)))


main = cli(live_main, subcommands={"offline": offline_main, "smooth": smooth_main})
