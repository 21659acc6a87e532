"""Recorder benchmark: zero-loss throughput through a real router, MB per hour, recovery.

1. throughput: a real ``d2s2-router``, the ``recorder`` as a real process, and
   a publisher process (``simulator.loadgen``, reliable + blocking
   Publishers) sending ImuSample messages (~230 B) at stepped rates for a few
   seconds each, then as fast as it can. A step counts as sustained when every
   message is in the file, the recorder's summary reports no seq gap and its
   queue (from its Health ``queue_depth``) stayed under a quarter of a
   second's worth of input. ``max_write_msg_s`` is the recorder's own write
   rate from its Health ``rates_hz``: under saturation, its capacity.
2. size: MB per hour for a nominal CIM, from the simulator's sensor and raw
   streams (IMU 100 Hz + compass 10 Hz + GPS 1 Hz + raw chunks as the readers
   publish them: one per read), with and without the nav outputs (fused and
   ins at 10 Hz) and Health of 6 services, written through the recorder's own
   sink with its default flush period (0.5 s) and zstd, and without
   compression for comparison.
3. recovery: the recorder SIGKILLed while recording 2000 msg/s; messages
   published before the kill, salvaged, the newest salvaged message's age at
   the kill; and ``recover`` speed on a one-hour nominal file.

``python -m bench.recorder [--quick]``; prints tables, writes bench/out/recorder.json.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out"


def _procs():
    from tools.procs import Procs  # own process groups, deadlines (the tests use the same)

    return Procs()


def _health_watch(endpoint: str):
    """Subscribe to the recorder's Health; returns (session, samples list)."""
    from bus_schema import keys
    from services.common import BusConfig, open_session
    from services.common.service import Counters, Subscriber

    session = open_session(BusConfig(connect=(endpoint,)))
    samples: list[dict] = []
    Subscriber(session, keys.health("d2s2", "unit1", "recorder"), Counters(),
               callback=lambda item: samples.append(dict(item.msg.counters, **{
                   f"rate.{k}": v for k, v in item.msg.rates_hz.items()})))
    return session, samples


def throughput(rates: list[float], seconds: float, work: Path) -> list[dict]:
    from bus_schema import keys
    from bus_schema.mcap import iter_records, read_metadata

    procs = _procs()
    rows = []
    try:
        _, endpoint = procs.router()
        session, samples = _health_watch(endpoint)
        for rate in rates:
            path = work / f"tp-{int(rate)}.mcap"
            rec = procs.module("services.recorder", "-o", str(path), "--connect", endpoint)
            rec.wait_line("recorder: recording", timeout=20)
            samples.clear()
            count = int(rate * seconds) if rate else 200_000
            gen = procs.module("simulator.loadgen", "--connect", endpoint, "--wait-for", "recorder",
                               "--mode", "burst", "--count", str(count), "--rate", str(rate))
            line = gen.wait_line('"published"', timeout=seconds * 10 + 120)
            report = json.loads(line)
            gen.wait(timeout=30)
            time.sleep(1.5)  # one more Health period, the tail drained
            rec.stop(timeout=60)
            key = keys.sensor("d2s2", "unit1", "imu")
            recorded = sum(1 for r in iter_records(path, topics=[key]))
            summary = read_metadata(path)["summary"][0]
            achieved = report["published"][key] / report["elapsed_s"]
            max_queue = max((s.get("queue_depth", 0) for s in samples), default=0)
            write_rate = max((s.get("rate.recorded", 0.0) for s in samples), default=0.0)
            rows.append({
                "target_msg_s": rate or "max", "published": report["published"][key],
                "achieved_msg_s": round(achieved), "recorded": recorded, "lost": int(summary["lost_total"]),
                "max_queue": max_queue, "max_write_msg_s": round(write_rate),
                "file_mb": round(path.stat().st_size / 1e6, 2),
                "zero_loss": recorded == report["published"][key] and summary["lost_total"] == "0",
                # kept up: the backlog never exceeded a quarter of a second of input
                "sustained": recorded == report["published"][key] and max_queue < 0.25 * max(achieved, 1.0),
            })
            path.unlink()
        session.close()
    finally:
        procs.close()
    return rows


def _nominal_stream(duration_s: float, with_nav: bool):
    """(key, bytes, t_ns) of a nominal CIM in t_ns order: simulator sensors + raw, optional nav and health."""
    import heapq

    from bus_schema import codec, keys
    from bus_schema.mcap import iter_records
    from bus_schema.messages import Health
    from simulator import loadgen
    from simulator.batch import write_batch

    tmp = Path(tempfile.mkdtemp(prefix="bench-rec-"))
    sim = write_batch("demo", 1, tmp, duration_s=duration_s, raw=True)
    sensors = ((r.topic, r.data, r.log_time_ns) for r in iter_records(sim)
               if keys.parse(r.topic).kind in ("sensor", "raw"))
    if not with_nav:
        yield from sensors
        return
    first = next(iter_records(sim)).log_time_ns
    nav_cfg = loadgen.WalkConfig(duration_s=duration_s, imu_hz=0, compass_hz=0, gps_hz=0, truth=False, raw=False)
    nav = ((k, codec.encode(m), m.t_ns) for k, m in loadgen.build_messages(
        loadgen.walk("unit1", first, nav_cfg), "unit1", "fusion-000000"))

    def health():
        services = ("imu-reader", "compass-reader", "gps-reader", "fusion", "fusion-ins", "recorder")
        for i in range(int(duration_s)):
            for name in services:
                msg = Health(v=1, unit="unit1", src=f"{name}-000000", seq=i, t_ns=first + i * 1_000_000_000,
                             service=name, status="ok", detail="reading /dev/ttyUSB0",
                             counters={"frames_ok": i * 100, "frames_bad": 0, "bytes": i * 2200, "reconnects": 0},
                             rates_hz={"frames_ok": 100.0})
                yield keys.health("d2s2", "unit1", name), codec.encode(msg), msg.t_ns

    yield from heapq.merge(sensors, nav, health(), key=lambda item: item[2])


def size_per_hour(duration_s: float, work: Path) -> list[dict]:
    from services.recorder.sink import RecordingSink, SinkConfig

    rows = []
    for with_nav in (False, True):
        items = list(_nominal_stream(duration_s, with_nav))
        span_s = (items[-1][2] - items[0][2]) / 1e9
        for compression in ("zstd", "none"):
            clock = [0.0]
            path = work / f"size-{int(with_nav)}-{compression}.mcap"
            sink = RecordingSink(SinkConfig(path=path, fsync=False, compression=compression),
                                 clock=lambda: clock[0])
            t0 = items[0][2]
            started = time.perf_counter()
            for key, data, t_ns in items:
                clock[0] = (t_ns - t0) / 1e9  # flush on the stream's own time: a chunk per 0.5 s, as live
                sink.add(key, data, t_ns)
                sink.tick()
            sink.close()
            cpu_s = time.perf_counter() - started
            size = path.stat().st_size
            rows.append({"stream": "sensors+raw+nav+health" if with_nav else "sensors+raw",
                         "compression": compression, "msg_s": round(len(items) / span_s, 1),
                         "payload_mb_h": round(sum(len(d) for _, d, _ in items) / span_s * 3600 / 1e6, 1),
                         "file_mb_h": round(size / span_s * 3600 / 1e6, 1),
                         "write_cpu_pct": round(100 * cpu_s / span_s, 2)})
            path.unlink()
    return rows


def recovery(work: Path) -> dict:
    from bus_schema import keys
    from bus_schema.mcap import iter_records
    from services.recorder.recover import recover

    procs = _procs()
    try:
        _, endpoint = procs.router()
        broken = work / "killed.mcap"
        rec = procs.module("services.recorder", "-o", str(broken), "--connect", endpoint)
        rec.wait_line("recorder: recording", timeout=20)
        gen = procs.module("simulator.loadgen", "--connect", endpoint, "--wait-for", "recorder",
                           "--mode", "burst", "--count", "1000000", "--rate", "2000", "--progress", "100")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and sum('"progress"' in ln for ln in gen.stdout_lines) < 100:
            time.sleep(0.05)
        t_kill = time.time_ns()
        os.killpg(rec.pid, signal.SIGKILL)
        rec.wait(timeout=10)
        progress = [json.loads(ln) for ln in gen.stdout_lines if '"progress"' in ln]
        published_before = max(p["n"] for p in progress if p["t_ns"] <= t_kill)
        gen.stop()
    finally:
        procs.close()
    fixed = work / "fixed.mcap"
    report = recover(broken, fixed)
    key = keys.sensor("d2s2", "unit1", "imu")
    kept = [r.log_time_ns for r in iter_records(fixed, topics=[key])]
    out = {"published_before_kill_at_least": published_before, "salvaged": len(kept),
           "newest_salvaged_age_at_kill_s": round((t_kill - max(kept)) / 1e9, 3),
           "bytes_dropped_at_tail": report.bytes_dropped, "input_bytes": report.input_bytes}
    # recover speed on a one-hour nominal file (40 x the 90 s demo stream)
    from services.recorder.sink import RecordingSink, SinkConfig

    items = list(_nominal_stream(90.0, True))
    clock = [0.0]
    big = work / "hour.mcap"
    sink = RecordingSink(SinkConfig(path=big, fsync=False), clock=lambda: clock[0])
    span = items[-1][2] - items[0][2] + 10_000_000
    for rep in range(40):
        for key_, data, t_ns in items:
            clock[0] = (t_ns - items[0][2] + rep * span) / 1e9
            sink.add(key_, data, t_ns + rep * span)
            sink.tick()
    sink.flush()
    data = big.read_bytes()
    cut = work / "hour-cut.mcap"
    cut.write_bytes(data[: len(data) - 1234])  # as left by a power cut: no summary, a torn last chunk
    sink.close()
    t0 = time.perf_counter()
    rep_big = recover(cut, work / "hour-fixed.mcap")
    seconds = time.perf_counter() - t0
    out.update({"hour_file_mb": round(len(data) / 1e6, 1), "hour_messages_salvaged": rep_big.messages,
                "hour_recover_s": round(seconds, 2), "recover_mb_s": round(len(data) / 1e6 / seconds, 1),
                "recover_msg_s": round(rep_big.messages / seconds)})
    for p in (broken, fixed, big, cut, work / "hour-fixed.mcap"):
        p.unlink(missing_ok=True)
    return out


def _table(rows: list[dict]) -> str:
    cols = list(rows[0])
    widths = [max(len(c), *(len(str(r[c])) for r in rows)) for c in cols]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths))]
    lines += ["  ".join(str(r[c]).rjust(w) for c, w in zip(cols, widths)) for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.recorder", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer rate steps, shorter runs")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="bench-recorder-"))
    rates = [2000, 10000, 0] if args.quick else [1000, 5000, 10000, 20000, 40000, 0]
    seconds = 3.0 if args.quick else 5.0

    tp = throughput(rates, seconds, work)
    print("recorder throughput (ImuSample ~230 B, real router, recorder and publisher as processes)")
    print(_table(tp))
    best = max((r["achieved_msg_s"] for r in tp if r["sustained"]), default=0)
    capacity = max((r["max_write_msg_s"] for r in tp), default=0)
    print(f"sustained with zero loss: {best} msg/s; recorder write rate under saturation up to {capacity} msg/s; "
          f"zero loss at every step: {all(r['zero_loss'] for r in tp)}")

    sizes = size_per_hour(60.0 if args.quick else 90.0, work)
    print("\nfile size per hour, nominal CIM (IMU 100 Hz + compass 10 Hz + GPS 1 Hz + raw chunks)")
    print(_table(sizes))

    rec = recovery(work)
    print("\nrecovery (SIGKILL at 2000 msg/s; recover of a one-hour file cut mid-chunk)")
    for name, value in rec.items():
        print(f"  {name}: {value}")

    result = {"throughput": tp, "sustained_zero_loss_msg_s": best, "max_write_msg_s": capacity, "size_per_hour": sizes, "recovery": rec}
    (args.out / "recorder.json").write_text(json.dumps(result, indent=1))
    print(f"\nwrote {args.out / 'recorder.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
