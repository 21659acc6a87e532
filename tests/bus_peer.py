"""A small bus peer for multi-process tests, built only from services.common.

    python tests/bus_peer.py pub  --count N [--key-kind nav] ...   publish N NavState in a burst
    python tests/bus_peer.py sub  --count N --out FILE ...          collect N messages, write JSON summary
    python tests/bus_peer.py idle ...                               a service that only lives (liveliness, health)
    python tests/bus_peer.py garbage --count N ...                  publish undecodable bytes, then N good ones
    python tests/bus_peer.py stall --count N ...                    subscribe with a queue of N, never read it
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus_schema import NavState, keys  # noqa: E402
from services.common import Service, add_bus_arguments, bus_config_from_args, cli  # noqa: E402


def nav_fields(i: int) -> dict:
    return dict(t_ns=1_700_000_000_000_000_000 + i * 10_000_000, source="fused", mode="gps", aiding=["gps_pos"],
                lat_deg=52.0 + i * 1e-7, lon_deg=4.0, h_m=10.0, vel_ned_mps=[1.0, 0.0, 0.0], roll_deg=0.0,
                pitch_deg=0.0, yaw_deg=90.0, pos_std_ned_m=[1.0, 1.0, 2.0], vel_std_ned_mps=[0.1, 0.1, 0.1],
                att_std_deg=[1.0, 1.0, 3.0], gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=float(i))


@cli
def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=["pub", "sub", "idle", "garbage", "stall"])
    parser.add_argument("--count", type=int, default=0)
    parser.add_argument("--out")
    parser.add_argument("--name", default="bus-peer")
    parser.add_argument("--wait-subscriber", type=float, default=0.0,
                        help="seconds to wait for a matching subscriber before publishing")
    parser.add_argument("--linger", type=float, default=1.0,
                        help="pub/garbage: seconds to stay on the bus after sending (SIGTERM ends it sooner)")
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    bus = bus_config_from_args(args)
    key = keys.nav(bus.prefix, bus.unit, "fused")
    with Service(args.name, bus) as svc:
        if args.mode == "stall":        # a consumer that stops reading: the queue fills and stays full
            stalled = svc.subscriber(key, maxsize=args.count)
        if args.mode != "sub":
            print("ready", flush=True)
        if args.mode in ("pub", "garbage"):
            pub = svc.publisher(key, NavState)
            deadline = time.monotonic() + args.wait_subscriber
            while args.wait_subscriber and time.monotonic() < deadline and not pub._pub.matching_status.matching:
                time.sleep(0.05)
            if args.mode == "garbage":
                for junk in (b"\xc1\xc1", b"not msgpack", b"\x81\xa1v\x07", b"\x80"):
                    pub.put_bytes(junk)
            t0 = time.perf_counter()
            for i in range(args.count):
                pub.put(**nav_fields(i))
            elapsed = time.perf_counter() - t0
            print(json.dumps({"sent": args.count, "seconds": elapsed}), flush=True)
            svc.sleep(args.linger)
        elif args.mode == "sub":
            sub = svc.subscriber(key)
            print("ready", flush=True)
            seqs, srcs, got = [], set(), 0
            t_first = None
            while got < args.count and not svc.stopping:
                item = sub.get(timeout=0.2)
                if item is None:
                    continue
                t_first = t_first or time.perf_counter()
                seqs.append(item.msg.seq)
                srcs.add(item.msg.src.rsplit("-", 1)[0])
                got += 1
            elapsed = time.perf_counter() - (t_first or time.perf_counter())
            Path(args.out).write_text(json.dumps({"seqs": seqs, "srcs": sorted(srcs), "seconds": elapsed,
                                                  "counters": svc.counters.snapshot()}))
            print("done", flush=True)
        else:
            while not svc.sleep(0.2):
                if args.mode == "stall" and stalled.queue.full():
                    print("full", flush=True)
                    args.mode = "stalled"
    return 0


if __name__ == "__main__":
    main()
