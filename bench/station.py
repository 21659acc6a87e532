"""Station benchmark: the man-down timeline across the radio, and 50 units into one station.

    python -m bench.station [--quick] [--units 50] [--browsers 5] [--seconds S]

1. **Man-down.** A CIM (its router with the radio rules, ``pass-monitor`` at
   its defaults, 20 s pre-alarm and 30 s alarm, and a wearer who walks 5 s
   and then lies still, ``simulator.wearer``) linked by the radio relay of
   ``make demo`` to a station (its router, ``bft --web`` with CoT to a local
   TAK server, taky, and a TAK client reading what the server relays).
   Reported, in seconds from the wearer's last motion: the pre-alarm and the
   alarm at the station (the Alert on the station's router), the alarm on
   bft's page (its server-sent events) and the 911 (``b-a-o-tbl``) at the TAK
   client.
2. **Scale.** ``--units`` units publishing nav/fused at 1 Hz into one station
   router; ``bft`` with its table, its page with ``--browsers`` clients
   reading the event stream as browsers do, and CoT out over UDP. Reported:
   bft's CPU (its process time over the span, % of one core) and the page
   update latency (a fix's arrival on the event stream minus its ``t_ns``,
   which the publisher sets to the wall clock when it publishes).

Needs taky (the test extra) for part 1; without it the TAK column is left out.
"""

from __future__ import annotations

import argparse
import http.client
import json
import math
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from tools.procs import wait_for

OUT = Path(__file__).resolve().parent / "out"


# ------------------------------------------------------------------ helpers
class EventStream:
    """One "browser": reads bft's ``/events`` and records every fix's latency (arrival - t_ns)."""

    def __init__(self, port: int):
        self.latencies_s: list[float] = []
        self.alerts: dict[str, list[tuple[str, int]]] = {}    # unit -> [(kind, arrival ns)]
        self.events = 0
        self._stop = threading.Event()
        self._conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        self._conn.request("GET", "/events")
        self._resp = self._conn.getresponse()
        self._seen: dict[str, int] = {}
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        kind = None
        try:
            while not self._stop.is_set():
                line = self._resp.fp.readline()
                if not line:
                    return
                line = line.decode().rstrip("\n")
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: ") and kind in ("snapshot", "update"):
                    self._take(json.loads(line[6:]), time.time_ns(), kind == "update")
        except (OSError, ValueError):
            return

    def _take(self, data: dict, now_ns: int, update: bool) -> None:
        self.events += 1
        for unit in data.get("units", []):
            name, t = unit["unit"], unit.get("t_ns")
            if update and t is not None and t != self._seen.get(name):
                self.latencies_s.append((now_ns - t) / 1e9)
            if t is not None:
                self._seen[name] = t
            if unit.get("alert"):
                self.alerts.setdefault(name, []).append((unit["alert"]["kind"], now_ns))

    def close(self) -> None:
        self._stop.set()
        sock = self._conn.sock or getattr(self._resp.fp, "raw", None) and getattr(self._resp.fp.raw, "_sock", None)
        try:
            if sock is not None:
                sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._resp.close()
        self._conn.close()
        self._thread.join(2)


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    s = sorted(values)
    return {"n": len(s), "median": statistics.median(s), "p99": s[min(len(s) - 1, int(math.ceil(0.99 * len(s))) - 1)],
            "max": s[-1]}


def _web_up(port: int, owner, timeout: float = 20.0) -> None:
    def up():
        if not owner.alive():
            raise RuntimeError(f"{owner.name} exited: {owner.tail()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return True
        except OSError:
            return False
    wait_for(up, timeout, what="bft's web page")


# ------------------------------------------------------------------ 1. man-down
def man_down(workdir: Path) -> dict:
    from bus_schema import Alert, codec, keys
    from services.common.bus import BusConfig, open_session
    from tools.radio import Relay, radio_config, socket_endpoint, station_config
    from tools.stack import Stack, free_port
    from tools.tak import TakClient, write_taky_config

    sockets = Path(tempfile.mkdtemp(prefix="d2s2-st-"))
    cim, station = Stack(workdir / "cim"), Stack(workdir / "station")
    relay = viewer = stream = None
    at_station: list[tuple[str, int]] = []
    try:
        station.router("--config", str(station_config(workdir / "router-station.json5")),
                       "--listen", socket_endpoint(sockets / "station.sock"), name="station-router")
        relay = Relay(sockets / "radio.sock", sockets / "station.sock")
        cim.router("--config", str(radio_config(workdir / "router-cim.json5")), "--connect", relay.endpoint)
        tak_port, web_port = free_port(), free_port()
        try:
            import taky  # noqa: F401
            conf = write_taky_config(workdir / "taky", tak_port)
            taky_proc = station.start("taky", "taky.cot", "-c", str(conf), "-l", "info", bus=False)
            station.wait_log(taky_proc, "Listening for", 20)
            cot = ["--cot", f"tcp://127.0.0.1:{tak_port}"]
        except ImportError:
            cot = []
        bft = station.start("bft", "services.bft", "--unit", "station", "--web", f"127.0.0.1:{web_port}",
                            "--table-period", "0", *cot)
        _web_up(web_port, bft)
        viewer = TakClient(tak_port) if cot else None
        stream = EventStream(web_port)
        with open_session(BusConfig(connect=(station.endpoint,))) as session:
            sub = session.declare_subscriber(
                keys.team("d2s2", "alert"),
                lambda s: at_station.append((codec.decode(Alert, s.payload.to_bytes()).kind, time.time_ns())))
            cim.start("pass-monitor", "services.pass_monitor")
            time.sleep(2.0)                  # its subscriptions reach the router before the first sample
            wearer = cim.start("wearer", "simulator.wearer", "--nav", "--script", "walk:5,lie:40")
            line = wait_for(lambda: next((x for x in wearer.log.read_text().splitlines()
                                          if x.startswith("phase lie")), None), 30, what="the wearer lying down")
            still_ns = int(line.split()[-1])
            wait_for(lambda: any(k == "alarm" for k, _ in at_station) and
                  (viewer is None or viewer.first(lambda e: e.get("type") == "b-a-o-tbl")) and
                  any(k == "alarm" for k, _ in stream.alerts.get("unit1", [])), 60, what="the alarm everywhere")
            sub.undeclare()

        def since(kind, items):
            t = next((t for k, t in items if k == kind), None)
            return None if t is None else (t - still_ns) / 1e9

        tak = viewer.first(lambda e: e.get("type") == "b-a-o-tbl") if viewer else None
        return {"pre_alarm_at_station_s": since("pre_alarm", at_station),
                "alarm_at_station_s": since("alarm", at_station),
                "pre_alarm_on_page_s": since("pre_alarm", stream.alerts.get("unit1", [])),
                "alarm_on_page_s": since("alarm", stream.alerts.get("unit1", [])),
                "alarm_at_tak_client_s": None if tak is None else (tak[1] - still_ns) / 1e9}
    finally:
        try:
            for item in (stream, viewer):
                if item is not None:
                    item.close()
        finally:
            cim.close()
            station.close()
            if relay is not None:
                relay.close()


# ------------------------------------------------------------------ 2. scale
def publish(connect: str, units: int, rate_hz: float, seconds: float) -> int:
    """The team: ``units`` units' nav/fused at ``rate_hz``, spread over the period, t_ns = now."""
    from bus_schema import NavState, keys
    from services.common import BusConfig, Service
    from services.common.service import Publisher

    with Service("team-sim", BusConfig(connect=(connect,), unit="teamsim")) as svc:
        names = [f"u{k:02d}" for k in range(units)]
        pubs = [Publisher(svc.session, keys.nav(svc.prefix, u, "fused"), NavState, unit=u, src=f"fusion-{u}")
                for u in names]
        print("ready", flush=True)
        t0 = time.monotonic()
        k = 0
        while not svc.stopping and time.monotonic() - t0 < seconds:
            for i, pub in enumerate(pubs):
                due = t0 + (k + i / units) / rate_hz
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                a = 2 * math.pi * (k / 120.0 + i / units)
                pub.put(t_ns=time.time_ns(), source="fused", mode="gps" if i % 3 else "dead_reckoning",
                        aiding=["gps_pos"], lat_deg=52.3 + 3e-4 * math.sin(a) + i * 1e-4,
                        lon_deg=5.24 + 5e-4 * math.cos(a), h_m=48.0, vel_ned_mps=[1.2 * math.cos(a), -1.2 * math.sin(a), 0.0],
                        roll_deg=0.0, pitch_deg=0.0, yaw_deg=(90 - math.degrees(a)) % 360,
                        pos_std_ned_m=[2.0, 2.0, 4.0], vel_std_ned_mps=[0.1] * 3, att_std_deg=[1.0, 1.0, 3.0],
                        gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=1.2 * k / rate_hz)
            k += 1
    return 0


def scale(workdir: Path, units: int, browsers: int, seconds: float) -> dict:
    from tools.stack import Stack, free_port

    stack = Stack(workdir / "scale")
    streams: list[EventStream] = []
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(0.2)
    datagrams = [0]
    stop = threading.Event()

    def drain():
        while not stop.is_set():
            try:
                udp.recvfrom(65536)
                datagrams[0] += 1
            except socket.timeout:
                pass
            except OSError:
                return

    threading.Thread(target=drain, daemon=True).start()
    try:
        stack.router()
        web_port = free_port()
        bft = stack.start("bft", "services.bft", "--unit", "station", "--web", f"127.0.0.1:{web_port}",
                          "--cot", f"udp://127.0.0.1:{udp.getsockname()[1]}", "--table-period", "2")
        _web_up(web_port, bft)
        streams = [EventStream(web_port) for _ in range(browsers)]
        warmup = 8.0
        stack.start("team-sim", "bench.station", "--publish", str(units), "--publish-seconds",
                    str(warmup + seconds + 5))
        time.sleep(warmup)
        before, t0 = stack.cpu_seconds(), time.monotonic()
        for s in streams:
            s.latencies_s.clear()
        d0 = datagrams[0]
        time.sleep(seconds)
        after, t1 = stack.cpu_seconds(), time.monotonic()
        lat = [x for s in streams for x in s.latencies_s]
        seen = {len(s._seen) for s in streams}
        return {"units": units, "browsers": browsers, "span_s": t1 - t0,
                "bft_cpu_pct_of_core": 100.0 * (after["bft"] - before["bft"]) / (t1 - t0),
                "router_cpu_pct_of_core": 100.0 * (after["router"] - before["router"]) / (t1 - t0),
                "units_on_page": sorted(seen), "page_latency_s": _percentiles(lat),
                "cot_datagrams_per_s": (datagrams[0] - d0) / (t1 - t0)}
    finally:
        stop.set()
        try:
            for s in streams:
                s.close()
        finally:
            stack.close()
            udp.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="bench.station", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 20 s scale span")
    parser.add_argument("--units", type=int, default=50)
    parser.add_argument("--browsers", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=None, help="scale: measured span (default 60, quick 20)")
    parser.add_argument("--skip-man-down", action="store_true")
    parser.add_argument("--publish", type=int, metavar="N", help=argparse.SUPPRESS)    # the team publisher
    parser.add_argument("--publish-seconds", type=float, default=60.0, help=argparse.SUPPRESS)
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.publish:
        return publish(args.connect, args.publish, 1.0, args.publish_seconds)
    span = args.seconds or (20.0 if args.quick else 60.0)
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="d2s2-station-") as tmp:
        if not args.skip_man_down:
            md = results["man_down"] = man_down(Path(tmp))
            fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
            print("man-down, seconds after the wearer's last motion (pass-monitor defaults: 20 s / 30 s):")
            print("| pre-alarm at the station | alarm at the station | alarm on bft's page | 911 at the TAK client |")
            print("|---|---|---|---|")
            print(f"| {fmt(md['pre_alarm_at_station_s'])} | {fmt(md['alarm_at_station_s'])} | "
                  f"{fmt(md['alarm_on_page_s'])} | {fmt(md['alarm_at_tak_client_s'])} |")
        sc = results["scale"] = scale(Path(tmp), args.units, args.browsers, span)
        lat = sc["page_latency_s"]
        print(f"\n{sc['units']} units at 1 Hz into one station, {sc['browsers']} pages open, CoT over UDP, "
              f"{sc['span_s']:.0f} s:")
        print("| bft CPU, % of one core | station router CPU | units on the page | page update latency median / p99 / max, s | CoT datagrams/s |")
        print("|---|---|---|---|---|")
        print(f"| {sc['bft_cpu_pct_of_core']:.1f} | {sc['router_cpu_pct_of_core']:.1f} | {sc['units_on_page']} | "
              f"{lat.get('median', float('nan')):.2f} / {lat.get('p99', float('nan')):.2f} / "
              f"{lat.get('max', float('nan')):.2f} | {sc['cot_datagrams_per_s']:.0f} |")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / ("station-quick.json" if args.quick else "station.json")).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
