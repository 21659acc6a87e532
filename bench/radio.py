"""Radio budget: bytes per second crossing the CIM <-> station link for one unit, steady state.

Two hosts (Linux network namespaces joined by a veth pair, the "radio"), each
with its own ``d2s2-router`` from ``config/``: on the CIM the simulator on
pseudo-terminals, the three readers, fusion (fused and ins) and a recorder; on
the station bft and a recorder of the whole team. After a warm-up, the veth's
byte counters (``/sys/class/net/*/statistics``) are read over a measuring
window, both ways, and the station's recording says what crossed, per key.

    python -m bench.radio [--seconds 60] [--warmup 25]   (root: it makes network namespaces)
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path

from tools import netns
from tools.stack import ROOT, Stack

OUT = Path(__file__).resolve().parent / "out"
GOAL_BPS = 1000.0


def per_key(mcap: Path, t0_ns: int, t1_ns: int) -> dict[str, dict[str, float]]:
    from bus_schema.mcap import iter_records

    counts: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0])
    for rec in iter_records(mcap, log_time_order=False):
        if t0_ns <= rec.publish_time_ns <= t1_ns:
            counts[rec.topic][0] += 1
            counts[rec.topic][1] += len(rec.data)
    span = (t1_ns - t0_ns) * 1e-9
    return {k: {"hz": n / span, "payload_bps": b / span} for k, (n, b) in sorted(counts.items())}


def measure(seconds: float, warmup: float, scenario: str = "test2") -> dict:
    hosts = netns.Hosts()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        try:
            cim, station = hosts.host("cim"), hosts.host("station")
            cim_if, _, station_if, station_addr = hosts.link(cim, station)
            st = Stack(tmp / "station", prefix=hosts.run_in(station, []), endpoint="tcp/127.0.0.1:7447")
            cm = Stack(tmp / "cim", prefix=hosts.run_in(cim, []), endpoint="tcp/127.0.0.1:7447")
            st.wait_log(st.start("router", "services.router", "--config",
                                 str(ROOT / "config" / "router-station.json5"), bus=False), "listening", 20)
            # station services live under their own id, not a unit's
            st.start("recorder", "services.recorder", "-o", str(tmp / "station.mcap"), "--unit", "station")
            st.start("bft", "services.bft", "--table-period", "30", "--unit", "station")
            cm.wait_log(cm.start("router", "services.router", "--config", str(ROOT / "config" / "router-cim.json5"),
                                 "--connect", f"tcp/{station_addr}:7447", bus=False), "listening", 20)
            cm.start("recorder", "services.recorder", "-o", str(tmp / "cim.mcap"))
            cm.start("fusion", "services.fusion")
            cm.start("fusion-ins", "services.fusion", "--aiding", "ins")
            time.sleep(1.0)
            ports_file = tmp / "ports.json"
            sim = cm.start("device-sim", "simulator", "--scenario", scenario, "--ports-file", str(ports_file),
                           bus=False)
            ports = cm.wait_file(ports_file, 30, sim)
            cm.start("imu-reader", "services.imu_reader", "--port", ports["imu"])
            cm.start("compass-reader", "services.compass_reader", "--port", ports["compass"])
            cm.start("gps-reader", "services.gps_reader", "--port", ports["gps"])
            time.sleep(warmup)
            up0, down0, t0 = hosts.tx_bytes(cim, cim_if), hosts.tx_bytes(station, station_if), time.time_ns()
            time.sleep(seconds)
            up1, down1, t1 = hosts.tx_bytes(cim, cim_if), hosts.tx_bytes(station, station_if), time.time_ns()
            alive = {c.name: c.alive() for c in cm.children + st.children}
        finally:
            for stack in ("st", "cm"):
                if stack in locals():
                    locals()[stack].close()
            hosts.close()
        span = (t1 - t0) * 1e-9
        return {"seconds": span, "cim_to_station_bps": (up1 - up0) / span,
                "station_to_cim_bps": (down1 - down0) / span, "alive": alive,
                "crossed": per_key(tmp / "station.mcap", t0, t1) if (tmp / "station.mcap").exists() else {}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.radio", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--warmup", type=float, default=25.0)
    args = parser.parse_args(argv)
    reason = netns.unavailable_reason()
    if reason:
        print(f"radio: skipped: {reason}")
        return 0
    res = measure(args.seconds, args.warmup)
    print(f"radio link, one unit, {res['seconds']:.0f} s steady state: CIM -> station "
          f"{res['cim_to_station_bps']:.0f} B/s, station -> CIM {res['station_to_cim_bps']:.0f} B/s "
          f"(goal <= {GOAL_BPS:.0f} B/s per unit, both ways)")
    print("| key crossing to the station | Hz | payload B/s |")
    print("|---|---|---|")
    for key, row in res["crossed"].items():
        print(f"| {key} | {row['hz']:.2f} | {row['payload_bps']:.0f} |")
    dead = [k for k, v in res["alive"].items() if not v and k != "device-sim"]
    if dead:
        print(f"radio: processes died: {', '.join(dead)}")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "radio.json").write_text(json.dumps(res, indent=1))
    return 1 if dead else 0


if __name__ == "__main__":
    sys.exit(main())
