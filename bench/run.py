"""``make bench``: run every benchmark, print its table, write JSON under bench/out/.

    python -m bench.run [--quick] [--only NAME ...]

Benchmarks measure; tests check behaviour. No benchmark number is asserted in a test.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
import traceback

BENCHMARKS = ["codec", "accuracy", "realwalk", "campaign", "gaps", "consistency", "throughput", "latency", "radio", "recorder", "cpu", "station"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer seeds and shorter runs")
    parser.add_argument("--only", nargs="+", choices=BENCHMARKS, help="run only these")
    args = parser.parse_args(argv)
    failed = []
    for name in args.only or BENCHMARKS:
        try:
            module = importlib.import_module(f"bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"bench.{name}":
                print(f"\n== {name}: not available in this build", flush=True)
                continue
            raise
        print(f"\n== {name}", flush=True)
        t0 = time.perf_counter()
        bench_argv = ["--quick"] if args.quick and _accepts_quick(module) else []
        try:
            code = module.main(bench_argv)
        except Exception:
            traceback.print_exc()
            code = 1
        print(f"== {name}: {'ok' if not code else 'FAILED'} in {time.perf_counter() - t0:.1f} s", flush=True)
        if code:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


def _accepts_quick(module) -> bool:
    return "--quick" in (module.__doc__ or "") or getattr(module, "ACCEPTS_QUICK", False)


if __name__ == "__main__":
    sys.exit(main())
