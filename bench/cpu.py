"""CPU benchmark: CPU seconds per hour of operation of the whole CIM stack at nominal rates.

Runs the CIM processes (router, device simulator on ptys at IMU 100 Hz,
compass 10 Hz, GPS 1 Hz, the three readers, fusion fused + ins, pass-monitor, recorder) for
a fixed span of real time and reads each process's user + system CPU time
from /proc. The simulator's own CPU is reported but not counted: on a real
CIM the devices are hardware. The CIM runs on a battery, so this is the number
that matters for endurance.

    python -m bench.cpu [--quick] [--seconds S]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from tools.stack import Stack, start_system

OUT = Path(__file__).resolve().parent / "out"
CIM = ("router", "imu-reader", "compass-reader", "gps-reader", "fusion", "fusion-ins", "pass-monitor", "recorder")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="bench.cpu", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=None, help="measured span (default 60, quick 30)")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    span = args.seconds or (30.0 if args.quick else 60.0)
    warmup = 15.0  # alignment and start-up are not steady state
    with tempfile.TemporaryDirectory(prefix="d2s2-cpu-") as tmp:
        stack = Stack(Path(tmp))
        try:
            start_system(stack, scenario="test2", seed=1, mcap=Path(tmp) / "cpu.mcap",
                         duration_s=warmup + span + 5, publish_truth=False)
            time.sleep(warmup)
            before, t0 = stack.cpu_seconds(), time.monotonic()
            time.sleep(span)
            after, t1 = stack.cpu_seconds(), time.monotonic()
        finally:
            stack.close()
    wall = t1 - t0
    rows = {name: (after.get(name, 0.0) - before.get(name, 0.0)) / wall * 3600.0
            for name in after if name in before}
    cim_total = sum(v for k, v in rows.items() if k in CIM)
    print(f"CPU seconds per hour of operation, measured over {wall:.0f} s of steady state")
    print(f"{'process':16s} {'cpu s/h':>9s} {'% of a core':>12s}")
    for name, value in sorted(rows.items(), key=lambda kv: -kv[1]):
        tag = "" if name in CIM else "   (not on a real CIM)"
        print(f"{name:16s} {value:9.0f} {value / 36.0:11.1f}%{tag}")
    print(f"{'CIM total':16s} {cim_total:9.0f} {cim_total / 36.0:11.1f}%")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "cpu.json").write_text(json.dumps({"span_s": wall, "cpu_s_per_h": rows, "cim_total_cpu_s_per_h": cim_total},
                                             indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
