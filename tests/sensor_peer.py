"""Sensor-stream peer for router tests, built only from services.common.

    python tests/sensor_peer.py pub --seconds S [--bulk] ...   ImuSample at 100 Hz, GpsFix at 4 Hz, NavState at 10 Hz
                                                               for S seconds or until SIGTERM
    python tests/sensor_peer.py sub --seconds S --out FILE ... count what arrives per key (after the unit)
                                                               for S seconds from the first message
                                                               (--until-end: until the publisher's end, S at most;
                                                               --until KEY=N,...: until that many of each key)

The publisher prints what it sent per key, then the ``t_ns`` of every nav/fused it sent, and ends with
an end marker on nav/smoothed (no router rule limits that key, and it travels behind nav/fused in the
same queues): a subscriber that has the marker has everything of nav/fused that was ever to reach it.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus_peer import nav_fields  # noqa: E402
from bus_schema import GpsFix, ImuSample, NavState, keys  # noqa: E402
from services.common import Service, add_bus_arguments, bus_config_from_args, cli  # noqa: E402

IMU_HZ = 100
GPS_EVERY = 25  # one fix per 25 IMU samples: 4 Hz


BULK_KEY = "nav/smoothed"   # no CIM router rule limits it (it is made after the fact): 100 Hz of it crosses
                            # the link unthrottled
END_T_NS = 0                # the end marker: a NavState on BULK_KEY with this t_ns


def publish(svc: Service, prefix: str, unit: str, seconds: float, bulk: bool = False) -> dict:
    imu = svc.publisher(keys.sensor(prefix, unit, "imu"), ImuSample)
    gps = svc.publisher(keys.sensor(prefix, unit, "gps"), GpsFix)
    nav = svc.publisher(keys.nav(prefix, unit, "fused"), NavState)
    bulk_pub = svc.publisher(keys.nav(prefix, unit, "smoothed"), NavState) if bulk else None
    deadline = time.monotonic() + 20
    while not all(p._pub.matching_status.matching for p in (imu, gps, nav)):
        if time.monotonic() > deadline or svc.sleep(0.05):
            raise SystemExit("no subscriber matched within 20 s")
    svc.sleep(1.0)  # let subscriptions of other hosts reach this router too
    start = time.monotonic()
    sent = collections.Counter()
    nav_t_ns = []
    i = 0
    while time.monotonic() - start < seconds and not svc.stopping:
        t_ns = time.time_ns()
        imu.put(t_ns=t_ns, t_rx_ns=t_ns, count=i % 65536, accel_mps2=[0.0, 0.0, -9.8], gyro_radps=[0.0] * 3,
                mag_ut=None, raw=None, temp_c=None)
        sent["sensor/imu"] += 1
        if bulk_pub is not None:
            bulk_pub.put(**dict(nav_fields(i), t_ns=t_ns, source="smoothed"))
            sent[BULK_KEY] += 1
        if i % 10 == 0:
            nav.put(**dict(nav_fields(i), t_ns=t_ns))
            sent["nav/fused"] += 1
            nav_t_ns.append(t_ns)
        if i % GPS_EVERY == 0:
            gps.put(t_ns=t_ns, t_rx_ns=t_ns, t_utc_ns=t_ns, fix=1, lat_deg=52.0, lon_deg=4.0, alt_msl_m=0.0,
                    geoid_sep_m=47.0, num_sats=9, hdop=0.9, speed_mps=None, course_deg=None, pos_std_m=None,
                    sentences=["GGA"])
            sent["sensor/gps"] += 1
        i += 1
        time.sleep(max(0.0, start + i / IMU_HZ - time.monotonic()))
    end = bulk_pub or svc.publisher(keys.nav(prefix, unit, "smoothed"), NavState)
    end.put(**dict(nav_fields(i), t_ns=END_T_NS, source="smoothed"))
    return dict(sent), nav_t_ns


@cli
def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=["pub", "sub"])
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--out")
    parser.add_argument("--bulk", action="store_true", help=f"pub: also NavState at 100 Hz on {BULK_KEY}")
    parser.add_argument("--until-end", action="store_true", help="sub: end at the publisher's end marker")
    parser.add_argument("--until", default="", metavar="KEY=N,...",
                        help="sub: end once at least N of each KEY (after the unit, e.g. sensor/imu) came")
    parser.add_argument("--progress", type=int, default=0, metavar="N",
                        help='sub: print {"progress": count} after every N messages')
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    bus = bus_config_from_args(args)
    with Service(f"sensor-peer-{args.mode}", bus) as svc:
        if args.mode == "pub":
            print("ready", flush=True)
            sent, nav_t_ns = publish(svc, bus.prefix, bus.unit, args.seconds, args.bulk)
            print(json.dumps(sent), flush=True)
            print(json.dumps({"nav_t_ns": nav_t_ns}), flush=True)
            time.sleep(1.0)   # also when stopped (SIGTERM ends the stream early): the end marker leaves
            return 0
        subs = [svc.subscriber(f"{bus.prefix}/{bus.unit}/{kind}/**") for kind in ("sensor", "nav")]
        subs.append(svc.subscriber(keys.truth(bus.prefix, bus.unit)))
        print("ready", flush=True)
        got = collections.Counter()
        first = collections.defaultdict(lambda: None)
        last = {}
        gap = collections.defaultdict(float)
        fused = []          # (t_ns, t_recv_ns) of every nav/fused
        ended = False
        until = {k: int(n) for k, n in (item.split("=") for item in args.until.split(",") if item)}
        # the window opens at the first message, not at "ready": a publisher that is slow to start
        # (a loaded machine) must not eat into it; nothing at all for a minute ends it too
        deadline = time.monotonic() + args.seconds + 60.0
        opened = False
        while time.monotonic() < deadline and not svc.stopping and not ended:
            items = [i for sub in subs for i in sub.drain()]
            if not items:
                time.sleep(0.02)
                continue
            if not opened:
                opened, deadline = True, time.monotonic() + args.seconds
            for item in items:
                name = item.key.split("/", 2)[2]
                if name == BULK_KEY and item.msg.t_ns == END_T_NS:
                    ended = ended or args.until_end
                    continue
                if name == "nav/fused":
                    fused.append((item.msg.t_ns, item.t_recv_ns))
                got[name] += 1
                total = sum(got.values())
                if args.progress and total % args.progress == 0:
                    print(json.dumps({"progress": total}), flush=True)
                now = time.monotonic()
                if name in last:
                    gap[name] = max(gap[name], now - last[name])
                first[name] = first[name] or now
                last[name] = now
            if until and all(got[k] >= n for k, n in until.items()):
                ended = True
        Path(args.out).write_text(json.dumps({"got": dict(got), "max_gap_s": dict(gap),
                                              "span_s": {k: last[k] - first[k] for k in last},
                                              "nav_fused": fused, "ended": ended}))
        print("done", flush=True)
    return 0


if __name__ == "__main__":
    main()
