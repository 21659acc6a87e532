"""Three simulated units for the station's tests: fused positions on the bus, one goes quiet, one goes down.

    python tests/team_peer.py --connect EP [--rate-hz 4] [--stop unit3@5] [--alarm unit2@8] [--duration 60]

unit1 walks a circle on GPS, unit2 walks east in dead reckoning (its error
growing), unit3 walks north-west on GPS. ``--stop U@S``: unit U publishes no
more after S seconds (its nav/last still answers, as a fusion does whose puts
are lost). ``--alarm U@S``: unit U stops moving at S - 2, raises a pre-alarm
at S - 1 and the alarm at S, each with its position. Prints one line per
event ("ready", "stopped unit3", "pre_alarm unit2", "alarm unit2").
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus_schema import Alert, NavState, codec, keys  # noqa: E402
from services.common import Publisher, Service, add_bus_arguments, bus_config_from_args, cli  # noqa: E402

LAT0_DEG, LON0_DEG = 52.0, 4.0
M_PER_DEG_LAT = 111_320.0          # close enough for a test's walk of a few tens of metres
UNITS = ("unit1", "unit2", "unit3")


def walk(unit: str, t_s: float) -> tuple[float, float, str, float]:
    """Where ``unit`` is after ``t_s`` of walking: (north_m, east_m, mode, horizontal sigma per axis in m)."""
    if unit == "unit1":
        angle = t_s * 1.5 / 25.0                   # 1.5 m/s on a circle of 25 m
        return 25.0 * math.sin(angle), 25.0 * (1 - math.cos(angle)), "gps", 2.0
    if unit == "unit2":
        return -20.0, 10.0 + 1.2 * t_s, "dead_reckoning", 1.5 + 0.3 * t_s
    return 15.0 + 1.0 * t_s, -10.0 - 0.8 * t_s, "gps", 3.0


def nav_fields(unit: str, t_s: float, still_after_s: float | None) -> dict:
    moving = still_after_s is None or t_s < still_after_s
    at_s = t_s if moving else still_after_s
    north_m, east_m, mode, sigma_m = walk(unit, at_s)
    ahead_n, ahead_e, _, _ = walk(unit, at_s + 0.1)
    v_n, v_e = ((ahead_n - north_m) / 0.1, (ahead_e - east_m) / 0.1) if moving else (0.0, 0.0)
    return dict(t_ns=time.time_ns(), source="fused", mode=mode if moving else "stationary",
                aiding=["gps_pos"] if mode == "gps" else [],
                lat_deg=LAT0_DEG + north_m / M_PER_DEG_LAT,
                lon_deg=LON0_DEG + east_m / (M_PER_DEG_LAT * math.cos(math.radians(LAT0_DEG))),
                h_m=40.0, vel_ned_mps=[v_n, v_e, 0.0], roll_deg=0.0, pitch_deg=0.0,
                yaw_deg=math.degrees(math.atan2(v_e, v_n)), pos_std_ned_m=[sigma_m, sigma_m, 2 * sigma_m],
                vel_std_ned_mps=[0.1] * 3, att_std_deg=[1.0, 1.0, 3.0], gyro_bias_radps=[0.0] * 3,
                accel_bias_mps2=[0.0] * 3, dist_m=1.4 * at_s)


def _at(text: str) -> tuple[str, float]:
    unit, sep, seconds = text.partition("@")
    if unit not in UNITS or not sep:
        raise argparse.ArgumentTypeError(f"expected UNIT@SECONDS with UNIT one of {UNITS}, got {text!r}")
    return unit, float(seconds)


@cli
def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--rate-hz", type=float, default=4.0)
    parser.add_argument("--stop", type=_at, help="UNIT@S: this unit publishes nothing after S seconds")
    parser.add_argument("--alarm", type=_at, help="UNIT@S: this unit lies still and raises the alarm at S")
    parser.add_argument("--duration", type=float, default=60.0)
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    stop_unit, stop_s = args.stop or (None, math.inf)
    alarm_unit, alarm_s = args.alarm or (None, math.inf)
    with Service("team-peer", bus_config_from_args(args)) as svc:
        pubs = {u: Publisher(svc.session, keys.nav(svc.prefix, u, "fused"), NavState, unit=u, src=svc.src)
                for u in UNITS}
        last: dict[str, bytes] = {}
        lock = threading.Lock()

        def answer(unit):
            def on_query(query):
                with lock:
                    data = last.get(unit)
                if data is not None:
                    query.reply(keys.nav_last(svc.prefix, unit), data)
            return on_query

        queryables = [svc.session.declare_queryable(keys.nav_last(svc.prefix, u), answer(u)) for u in UNITS]
        alert_pub = (Publisher(svc.session, keys.alert(svc.prefix, alarm_unit), Alert, unit=alarm_unit, src=svc.src)
                     if alarm_unit else None)
        alerts = [(alarm_s - 1.0, "pre_alarm", "no motion for 20 s"), (alarm_s, "alarm", "no motion for 30 s")]
        print("ready", flush=True)
        t0 = time.monotonic()
        stopped = False
        while not svc.sleep(1.0 / args.rate_hz):
            t_s = time.monotonic() - t0
            if t_s > args.duration:
                break
            for unit, pub in pubs.items():
                if unit == stop_unit and t_s >= stop_s:
                    if not stopped:
                        print(f"stopped {unit}", flush=True)
                        stopped = True
                    continue
                msg = pub.build(**nav_fields(unit, t_s, alarm_s - 2.0 if unit == alarm_unit else None))
                data = codec.encode(msg)
                pub.put_bytes(data)
                with lock:
                    last[unit] = data
            while alerts and t_s >= alerts[0][0]:
                _, kind, reason = alerts.pop(0)
                with lock:
                    where = codec.decode(NavState, last[alarm_unit])
                alert_pub.put(t_ns=time.time_ns(), kind=kind, reason=reason, lat_deg=where.lat_deg,
                              lon_deg=where.lon_deg, h_m=where.h_m)
                print(f"{kind} {alarm_unit}", flush=True)
        for queryable in queryables:
            queryable.undeclare()
        for pub in [*pubs.values(), *([alert_pub] if alert_pub else [])]:
            pub.close()
    return 0


if __name__ == "__main__":
    main()
