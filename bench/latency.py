"""Latency benchmark: from a sample's ``t_rx_ns`` to the nav/fused built from it at a subscriber.

Starts a real ``d2s2-router`` and a real ``fusion`` process on loopback, then
publishes a simulator recording in real time from this process, as the
readers would (each message re-timed to now, so ``t_rx_ns`` is the moment it
is published). A subscriber through the router receives nav/fused; for each
NavState the latency is its arrival time minus the ``t_rx_ns`` of the IMU
sample whose ``t_ns`` it carries. Reports median, p90, p99, max.

Messages are published in their real arrival order (``t_rx_ns``): the GPS fix
of second k arrives 0.4-0.7 s after its fix time at 4800 baud, while the IMU
keeps flowing. The filter fuses it on its delayed horizon and the output
predictor publishes nav/fused right after the IMU sample that crosses each
output instant, so the latency is the cost of one IMU sample through the
service and the router, not the GPS delay.

Run ``python -m bench.latency`` (60 s) or ``--quick`` (20 s).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "out"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args, needle, timeout=30.0):
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    deadline = time.monotonic() + timeout
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline().decode(errors="replace")
        if not line and proc.poll() is not None:
            break
        lines.append(line)
        if needle in line:
            threading.Thread(target=lambda: [None for _ in iter(proc.stdout.readline, b"")], daemon=True).start()
            return proc
    _stop(proc)
    raise RuntimeError(f"{args[:4]} did not print {needle!r}: {''.join(lines[-10:])}")


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.latency", description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of real-time input (default 60)")
    parser.add_argument("--quick", action="store_true", help="20 s")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    if args.quick:
        args.duration = 20.0
    from bus_schema import codec, keys
    from bus_schema.mcap import iter_records
    from bus_schema.messages import NavState
    from services.common.bus import BusConfig, open_session
    from services.common.service import Publisher
    from simulator.batch import write_batch

    work = args.out / "latency"
    work.mkdir(parents=True, exist_ok=True)
    rec = write_batch("demo", 1, work, duration_s=args.duration + 2.0)
    msgs = []
    for r in iter_records(rec):
        k = keys.parse(r.topic)
        if k.kind == "sensor":
            msgs.append((r.topic, k.name, codec.decode(keys.SENSOR_TYPES[k.name], r.data)))
    # in their real arrival order: a GPS fix reaches the host 0.4-0.7 s after its fix time,
    # while the IMU samples of that time are already flowing
    msgs.sort(key=lambda item: item[2].t_rx_ns)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    py = sys.executable
    router = _start([py, "-m", "services.router", "--listen", endpoint], "listening on")
    fusion = None
    try:
        fusion = _start([py, "-m", "services.fusion", "--connect", endpoint], "running on")
        published: dict[int, int] = {}
        arrivals: list[tuple[int, int]] = []
        lock = threading.Lock()
        with open_session(BusConfig(connect=(endpoint,))) as session:
            def on_nav(sample):
                now = time.time_ns()
                m = codec.decode(NavState, sample.payload.to_bytes())
                with lock:
                    arrivals.append((m.t_ns, now))

            sub = session.declare_subscriber(keys.nav("d2s2", "unit1", "fused"), on_nav)
            health = []
            hsub = session.declare_subscriber(keys.health("d2s2", "unit1", "fusion"),
                                              lambda s: health.append(s.payload.to_bytes()))
            pubs = {}
            time.sleep(1.0)
            t_first = msgs[0][2].t_rx_ns
            wall0 = time.time_ns() + 200_000_000
            for topic, kind, m in msgs:
                # the message as a reader would publish it now: same offsets, today's clock
                due = wall0 + (m.t_rx_ns - t_first)
                delay = (due - time.time_ns()) / 1e9
                if delay > 0:
                    time.sleep(delay)
                shift = wall0 - t_first
                fields = {f: getattr(m, f) for f in m.__struct_fields__}
                fields["t_ns"] = m.t_ns + shift
                fields["t_rx_ns"] = time.time_ns()
                if kind == "gps" and fields.get("t_utc_ns") is not None:
                    fields["t_utc_ns"] += shift
                msg = type(m)(**fields)
                pub = pubs.get(topic)
                if pub is None:
                    pub = pubs[topic] = Publisher(session, topic, type(m), unit=m.unit, src=m.src)
                pub.put_message(msg)
                if kind == "imu":
                    published[msg.t_ns] = fields["t_rx_ns"]
            time.sleep(1.5)
            sub.undeclare()
            hsub.undeclare()
    finally:
        if fusion is not None:
            _stop(fusion)
        _stop(router)
    lat = np.array([(arr - published[t]) / 1e6 for t, arr in arrivals if t in published])
    lat = lat[len(lat) // 10:]           # after the start-up hold and alignment
    res = {"nav_messages": int(len(lat)), "median_ms": float(np.median(lat)), "p90_ms": float(np.percentile(lat, 90)),
           "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()), "duration_s": args.duration}
    # spacing of the arrivals: evenly at the configured rate (10 Hz), not in bursts
    arr_ms = np.diff(np.array(sorted(a for _, a in arrivals))[len(arrivals) // 10:]) / 1e6
    res.update(interval_median_ms=float(np.median(arr_ms)), interval_p1_ms=float(np.percentile(arr_ms, 1)),
               interval_p99_ms=float(np.percentile(arr_ms, 99)))
    if health:
        from bus_schema.messages import Health
        counters = codec.decode(Health, health[-1]).counters
        res["late_or_dropped"] = {k: v for k, v in counters.items() if k.endswith("_late") or "bad" in k}
    print(f"nav/fused latency over {len(lat)} messages ({args.duration:.0f} s real time, loopback router): "
          f"median {res['median_ms']:.1f} ms, p90 {res['p90_ms']:.1f} ms, p99 {res['p99_ms']:.1f} ms, "
          f"max {res['max_ms']:.1f} ms; interval between messages median {res['interval_median_ms']:.1f} ms "
          f"(p1 {res['interval_p1_ms']:.1f}, p99 {res['interval_p99_ms']:.1f}); "
          f"late/bad messages: {res.get('late_or_dropped', {}) or 'none'}")
    out = args.out / ("latency-quick.json" if args.quick else "latency.json")
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
