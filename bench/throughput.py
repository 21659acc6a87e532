"""Throughput benchmark: IMU samples per second through ``fusion offline``, one core.

Builds a 10-minute, 100 Hz recording with the simulator (the test2 loop walked
three times, GPS good for the first half and absent for the second, so every
aid runs), then times :func:`services.fusion.offline.run_offline` on it,
end to end: MCAP read and decode, engine, NavState/AidReport encode and MCAP
write. Reports the best of ``--repeat`` runs and the multiple of real time.

Run ``python -m bench.throughput`` (``--quick``: a 2-minute recording).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from importlib import resources
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out"


def make_scenario(path: Path, duration_s: float) -> Path:
    base = json.loads(resources.files("simulator").joinpath("scenarios/test2.json").read_text())
    loop = base["walk"]
    loop_s = sum(seg["duration_s"] for seg in loop)
    reps = int(duration_s // loop_s) + 1
    base["name"] = f"throughput{int(duration_s)}"
    base["description"] = f"test2 loop x{reps}: GPS good for the first half, absent after (throughput benchmark)"
    base["walk"] = loop * reps
    base["duration_s"] = duration_s
    base["gps"]["windows"] = [{"start_s": 0, "end_s": duration_s / 2, "condition": "good"}]
    path.write_text(json.dumps(base, indent=1))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.throughput", description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="recording length, s (default 600)")
    parser.add_argument("--quick", action="store_true", help="a 120 s recording, one run")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    if args.quick:
        args.duration, args.repeat = 120.0, 1
    try:   # one core, as on the CIM
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    from services.fusion.engine import FusionConfig
    from services.fusion.offline import run_offline
    from simulator.batch import write_batch

    work = args.out / "throughput"
    work.mkdir(parents=True, exist_ok=True)
    scen = make_scenario(work / f"throughput{int(args.duration)}.json", args.duration)
    t0 = time.perf_counter()
    rec = write_batch(str(scen), 1, work)
    print(f"recording {rec.name}: {rec.stat().st_size / 1e6:.1f} MB, simulated in {time.perf_counter() - t0:.1f} s")
    rows = []
    for aiding in ("full", "ins"):
        best = None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            cpu0 = time.process_time()
            res = run_offline(rec, work / f"out-{aiding}.mcap", FusionConfig(aiding=aiding))
            wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
            if best is None or wall < best[0]:
                best = (wall, cpu, res)
        wall, cpu, res = best
        imu_hz = res.imu_samples / args.duration
        row = {"aiding": aiding, "imu_samples": res.imu_samples, "wall_s": wall, "cpu_s": cpu,
               "samples_per_s": res.imu_samples / wall, "x_real_time": args.duration / wall,
               "imu_rate_hz": imu_hz, "nav_messages": res.nav_messages, "aid_reports": res.aid_reports}
        rows.append(row)
        print(f"{aiding:4s}: {res.imu_samples} IMU samples in {wall:.2f} s wall ({cpu:.2f} s CPU): "
              f"{row['samples_per_s']:.0f} samples/s = {row['x_real_time']:.0f}x real time "
              f"({res.nav_messages} nav, {res.aid_reports} aid reports written)")
    out = args.out / ("throughput-quick.json" if args.quick else "throughput.json")
    out.write_text(json.dumps({"recording": rec.name, "duration_s": args.duration, "runs": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
