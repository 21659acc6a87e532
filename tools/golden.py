"""A golden summary of what the product computes, to show that a refactor changes no output.

    python -m tools.golden > before.json     (then change the code)
    python -m tools.golden | diff before.json -

For fixed inputs (simulator recordings of test2 and test4, seed 1, 240 s;
the real walk with three 15 s outages), it runs ``fusion offline`` and
``fusion smooth`` and prints, per input, the number and a hash of every
output message (NavState fused/ins/smoothed, AidReport), the simulator
recording's own hash (the simulator and the device models), the GPX exporter's
output hash, and the accuracy benchmark's numbers for those runs. Equal
hashes: the same bytes on the bus; the numbers say how far a change moved
something when a hash differs.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path


def _hash_records(path: Path) -> dict:
    from bus_schema.mcap import iter_records

    by_kind: dict[str, hashlib._Hash] = {}
    counts: dict[str, int] = {}
    for rec in iter_records(path):
        h = by_kind.setdefault(rec.topic, hashlib.sha256())
        h.update(rec.data)
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
    return {topic: f"{counts[topic]} {h.hexdigest()[:16]}" for topic, h in sorted(by_kind.items())}


def main() -> int:
    from bench.accuracy import evaluate
    from services.fusion.engine import FusionConfig
    from services.fusion.offline import run_offline, run_smooth
    from simulator.batch import write_batch

    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="d2s2-golden-") as tmp:
        work = Path(tmp)
        for scenario in ("test2", "test4"):
            batch = write_batch(scenario, 1, work / "in", duration_s=240.0)
            entry = out[batch.name] = {"input": _hash_records(batch)}
            fused = work / f"{batch.stem}-offline.mcap"
            run_offline(batch, fused, FusionConfig())
            entry["fusion offline"] = _hash_records(fused)
            smoothed = work / f"{batch.stem}-smooth.mcap"
            run_smooth(batch, smoothed, FusionConfig())
            entry["fusion smooth"] = _hash_records(smoothed)
            gpx = work / f"{batch.stem}.gpx"
            import subprocess
            subprocess.run([sys.executable, "-m", "services.gpx_exporter", str(batch), str(fused), "-o", str(gpx)],
                           check=True, capture_output=True, timeout=120)
            entry["gpx"] = hashlib.sha256(gpx.read_bytes()).hexdigest()[:16]
            acc = evaluate(batch, work)
            entry["accuracy"] = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in acc.items()
                                 if k not in ("smooth_s", "samples_per_s", "file")}
        try:
            import bench.realwalk as rw
            walk = rw.load_walk()
        except (OSError, FileNotFoundError):
            walk = None
        if walk is not None:
            res = rw.run_case(walk, "outages3x15", 0, work)
            out["realwalk outages3x15"] = {k: v for k, v in res.items() if k not in ("counters",)}
    json.dump(out, sys.stdout, indent=1, sort_keys=True, default=lambda v: round(v, 6) if isinstance(v, float) else str(v))
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
