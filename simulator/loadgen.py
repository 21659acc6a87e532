"""Synthetic bus traffic for exercising the recorder, replay and the GPX exporter.

Not a simulator (that is ``device-sim``): the values are plausible and valid
against bus_schema, the rates are the nominal CIM's, and the walk is simple
enough to check by eye. Used by the recorder's tests and ``bench.recorder``.

``python -m simulator.loadgen`` publishes through the bus with the
real :class:`services.common.Publisher` (reliable, blocking) and prints one
JSON line with what it published::

    {"published": {"d2s2/unit1/sensor/imu": 20000}, "src": "loadgen-1a2b3c", ...}
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Iterator

from bus_schema import keys
from bus_schema.messages import (CompassSample, GpsFix, ImuSample, Message, NavState, RawChunk, Truth)
from devices import sentences, sparkfun_6dof
from geodesy import radii_m

ORIGIN = (52.2167, 4.9333, 2.0)  # lat_deg, lon_deg, h_m: a field near Huizen
M_PER_DEG_LAT = math.radians(radii_m(math.radians(ORIGIN[0]))[0])  # WGS-84 meridian arc of one degree there


@dataclass(frozen=True)
class WalkConfig:
    """A walk around a 60 m x 40 m rectangle at 1.4 m/s; GPS absent from ``outage`` (s, s)."""

    duration_s: float = 60.0
    imu_hz: float = 100.0
    compass_hz: float = 10.0
    gps_hz: float = 1.0
    nav_hz: float = 10.0
    truth_hz: float = 10.0
    raw: bool = True
    nav: bool = True
    truth: bool = True
    outage: tuple[float, float] | None = (20.0, 35.0)
    speed_mps: float = 1.4


def _walk_position(t_s: float, speed_mps: float) -> tuple[float, float, float]:
    """North, east offsets (m) and course (deg) on the rectangle at time ``t_s``."""
    sides = ((60.0, 0.0), (40.0, 90.0), (60.0, 180.0), (40.0, 270.0))
    perimeter = sum(length for length, _ in sides)
    s = (t_s * speed_mps) % perimeter
    north = east = 0.0
    for length, course in sides:
        step = min(s, length)
        north += step * math.cos(math.radians(course))
        east += step * math.sin(math.radians(course))
        if s <= length:
            return north, east, course
        s -= length
    return north, east, 0.0


def _lla(north: float, east: float) -> tuple[float, float]:
    lat = ORIGIN[0] + north / M_PER_DEG_LAT
    lon = ORIGIN[1] + east / (M_PER_DEG_LAT * math.cos(math.radians(ORIGIN[0])))
    return lat, lon


def _nmea(body: str) -> bytes:
    return sentences.frame(body)


IMU_COUNTS = [512, 500, 530, 512, 512, 310, 465, 460, 470]    # a level, still 6DOF v4, nine channels


def walk(unit: str, t0_ns: int, config: WalkConfig = WalkConfig(), prefix: str = "d2s2"
         ) -> Iterator[tuple[str, type[Message], dict]]:
    """The walk's messages as (key, type, fields without v/unit/src/seq), in ``t_ns`` order."""
    events: list[tuple[int, int, str]] = []
    streams = [("imu", config.imu_hz), ("compass", config.compass_hz), ("gps", config.gps_hz)]
    if config.nav:
        streams.append(("nav", config.nav_hz))
    if config.truth:
        streams.append(("truth", config.truth_hz))
    order = {name: i for i, (name, _) in enumerate(streams)}
    for name, hz in streams:
        n = int(config.duration_s * hz)
        for i in range(n):
            events.append((t0_ns + int(round(i * 1e9 / hz)), order[name], name))
    events.sort()
    imu_raw = bytearray()
    count = 0
    ins_drift = 0.0
    for t_ns, _, name in events:
        t_s = (t_ns - t0_ns) / 1e9
        north, east, course = _walk_position(t_s, config.speed_mps)
        lat, lon = _lla(north, east)
        absent = config.outage is not None and config.outage[0] <= t_s < config.outage[1]
        if name == "imu":
            frame = sparkfun_6dof.encode_binary(count, IMU_COUNTS)
            yield keys.sensor(prefix, unit, "imu"), ImuSample, dict(
                t_ns=t_ns, t_rx_ns=t_ns + 300_000, count=count & 0xFFFF,
                accel_mps2=[0.1 * math.sin(t_s * 12.0), 0.0, -9.81], gyro_radps=[0.0, 0.0, 0.001],
                mag_ut=None, raw=list(IMU_COUNTS), temp_c=None)
            count += 1
            imu_raw += frame
            if config.raw and count % 10 == 0:
                yield keys.raw(prefix, unit, "imu"), RawChunk, dict(
                    t_ns=t_ns, t_rx_ns=t_ns + 300_000, device="imu", data=bytes(imu_raw))
                imu_raw.clear()
        elif name == "compass":
            heading = course
            sentence = _nmea(f"C{heading:.1f}P0.5R-1.0T25.0")
            yield keys.sensor(prefix, unit, "compass"), CompassSample, dict(
                t_ns=t_ns, t_rx_ns=t_ns + 1_000_000, heading_deg=heading, true_north=False, pitch_deg=0.5,
                roll_deg=-1.0, temp_c=25.0, mag_ut=None, accel_mps2=None)
            if config.raw:
                yield keys.raw(prefix, unit, "compass"), RawChunk, dict(
                    t_ns=t_ns, t_rx_ns=t_ns + 1_000_000, device="compass", data=sentence)
        elif name == "gps":
            fix = 0 if absent else 1
            noise_n = 1.5 * math.sin(t_s * 0.7)
            noise_e = 1.5 * math.cos(t_s * 0.9)
            glat, glon = _lla(north + noise_n, east + noise_e)
            fields = dict(t_ns=t_ns, t_rx_ns=t_ns + 50_000_000, t_utc_ns=t_ns, fix=fix,
                          lat_deg=None if absent else glat, lon_deg=None if absent else glon,
                          alt_msl_m=None if absent else 0.0, geoid_sep_m=None if absent else 44.0,
                          num_sats=0 if absent else 8, hdop=None if absent else 1.1,
                          speed_mps=None if absent else config.speed_mps, course_deg=None if absent else course,
                          pos_std_m=None, sentences=["GGA", "RMC"])
            yield keys.sensor(prefix, unit, "gps"), GpsFix, fields
            if config.raw:
                hhmmss = time.strftime("%H%M%S", time.gmtime(t_ns / 1e9))
                data = (_nmea(f"GPGGA,{hhmmss}.00,5213.0000,N,00456.0000,E,{fix},08,1.1,0.0,M,44.0,M,,")
                        + _nmea(f"GPRMC,{hhmmss}.00,{'V' if absent else 'A'},5213.0000,N,00456.0000,E,2.7,"
                                f"{course:.1f},131226,,,A"))
                yield keys.raw(prefix, unit, "gps"), RawChunk, dict(
                    t_ns=t_ns, t_rx_ns=t_ns + 50_000_000, device="gps", data=data)
        elif name == "nav":
            vn = config.speed_mps * math.cos(math.radians(course))
            ve = config.speed_mps * math.sin(math.radians(course))
            mode = "initializing" if t_s < 2.0 else ("dead_reckoning" if absent else "gps")
            ins_drift += 0.002 * (1.0 + t_s / 30.0)
            for source, dn, de in (("fused", 0.3, -0.2), ("ins", ins_drift * 3.0, ins_drift)):
                plat, plon = _lla(north + dn, east + de)
                yield keys.nav(prefix, unit, source), NavState, dict(
                    t_ns=t_ns, source=source, mode=mode if source == "fused" else
                    ("initializing" if t_s < 2.0 else "dead_reckoning"), aiding=["gps"] if not absent else [],
                    lat_deg=None if mode == "initializing" else plat,
                    lon_deg=None if mode == "initializing" else plon, h_m=46.0,
                    vel_ned_mps=[vn, ve, 0.0], roll_deg=-1.0, pitch_deg=0.5, yaw_deg=course,
                    pos_std_ned_m=[1.0, 1.0, 2.0], vel_std_ned_mps=[0.1, 0.1, 0.1], att_std_deg=[0.5, 0.5, 2.0],
                    gyro_bias_radps=[0.0, 0.0, 0.0], accel_bias_mps2=[0.0, 0.0, 0.0],
                    dist_m=t_s * config.speed_mps)
        elif name == "truth":
            vn = config.speed_mps * math.cos(math.radians(course))
            ve = config.speed_mps * math.sin(math.radians(course))
            yield keys.truth(prefix, unit), Truth, dict(
                t_ns=t_ns, lat_deg=lat, lon_deg=lon, h_m=46.0, vel_ned_mps=[vn, ve, 0.0], roll_deg=-1.0,
                pitch_deg=0.5, yaw_deg=course, dist_m=t_s * config.speed_mps,
                gps="absent" if absent else "good", blunder=False, mag_disturbed=absent)


def build_messages(stream, unit: str, src: str) -> Iterator[tuple[str, Message]]:
    """Turn (key, type, fields) into messages with per-key ``seq`` from 0, as a Publisher would."""
    seqs: dict[str, int] = {}
    for key, cls, fields in stream:
        seq = seqs.get(key, 0)
        seqs[key] = seq + 1
        yield key, cls(v=1, unit=unit, src=src, seq=seq, **fields)


def write_walk(path, unit: str = "unit1", config: WalkConfig = WalkConfig(), t0_ns: int | None = None,
               src: str = "loadgen-000000") -> dict[str, int]:
    """Write the walk to an MCAP file as ``device-sim --batch`` would; returns messages per key."""
    from bus_schema.mcap import BusMcapWriter

    counts: dict[str, int] = {}
    t0 = t0_ns if t0_ns is not None else 1_797_000_000_000_000_000
    with BusMcapWriter(path) as writer:
        for key, msg in build_messages(walk(unit, t0, config), unit, src):
            writer.write(key, msg)
            counts[key] = counts.get(key, 0) + 1
    return counts


def _imu_burst(unit: str, prefix: str, n: int) -> Iterator[tuple[str, type[Message], dict]]:
    key = keys.sensor(prefix, unit, "imu")
    for i in range(n):
        t_ns = time.time_ns()
        yield key, ImuSample, dict(t_ns=t_ns, t_rx_ns=t_ns, count=i & 0xFFFF, accel_mps2=[0.0, 0.0, -9.81],
                                   gyro_radps=[0.0, 0.0, 0.0], mag_ut=None, raw=[512] * 9, temp_c=None)


def run(args: argparse.Namespace) -> int:
    from services.common import Service, bus_config_from_args

    bus = bus_config_from_args(args)
    with Service("loadgen", bus) as svc:
        if args.wait_for:
            _wait_alive(svc, args.wait_for, args.wait_timeout_s)
        if args.mode == "burst":
            stream = _imu_burst(svc.unit, svc.prefix, args.count)
            pace_hz = args.rate
        else:
            config = WalkConfig(duration_s=args.duration_s, raw=not args.no_raw)
            stream = walk(svc.unit, time.time_ns(), config, prefix=svc.prefix)
            pace_hz = None
        pubs: dict[str, object] = {}
        counts: dict[str, int] = {}
        first = last = None
        start = time.monotonic()
        t0 = None
        for i, (key, cls, fields) in enumerate(stream):
            if svc.stopping:
                break
            if pace_hz:
                delay = start + i / pace_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            elif args.mode == "walk" and args.speedup > 0:
                t0 = fields["t_ns"] if t0 is None else t0
                delay = start + (fields["t_ns"] - t0) / 1e9 / args.speedup - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = svc.publisher(key, cls)
            msg = pub.put(**fields)
            counts[key] = counts.get(key, 0) + 1
            first = msg.t_ns if first is None else first
            last = msg.t_ns
            if args.progress and counts[key] % args.progress == 0:
                print(json.dumps({"progress": key, "n": counts[key], "t_ns": msg.t_ns}), flush=True)
        elapsed = time.monotonic() - start
        time.sleep(args.linger_s)  # let the router deliver the tail before the session closes
        print(json.dumps({"published": counts, "src": svc.src, "first_t_ns": first, "last_t_ns": last,
                          "elapsed_s": elapsed}), flush=True)
    return 0


def _wait_alive(svc, service: str, timeout_s: float) -> None:
    key = keys.team(svc.prefix, f"alive/{service}")     # the service may live under another unit id (a station)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not svc.stopping:
        replies = list(svc.session.liveliness().get(key, timeout=1.0))
        if any(r.ok is not None for r in replies):
            time.sleep(0.3)  # the subscriber is declared right after the token
            return
        time.sleep(0.1)
    print(f"loadgen: warning: {service} not alive after {timeout_s} s", file=sys.stderr)


def main(argv: list[str] | None = None) -> None:
    from services.common import add_bus_arguments, cli

    def inner(argv):
        parser = argparse.ArgumentParser(prog="loadgen", description=__doc__.splitlines()[0])
        parser.add_argument("--mode", choices=("walk", "burst"), default="walk")
        parser.add_argument("--count", type=int, default=20000, help="burst: messages to publish")
        parser.add_argument("--rate", type=float, default=0.0, help="burst: messages/s (0 = as fast as possible)")
        parser.add_argument("--duration-s", type=float, default=60.0, help="walk: length of the walk")
        parser.add_argument("--speedup", type=float, default=0.0, help="walk: x real time (0 = as fast as possible)")
        parser.add_argument("--no-raw", action="store_true", help="walk: no raw chunks")
        parser.add_argument("--wait-for", metavar="SERVICE", help="wait until this service is alive first")
        parser.add_argument("--wait-timeout-s", type=float, default=15.0)
        parser.add_argument("--progress", type=int, default=0, help="print a line every N messages of a key")
        parser.add_argument("--linger-s", type=float, default=0.5)
        add_bus_arguments(parser)
        return run(parser.parse_args(argv))

    cli(inner)(argv)


if __name__ == "__main__":
    main()
