"""Test support: free loopback ports, processes in their own groups with deadlines, a real router."""

from __future__ import annotations

from pathlib import Path

from tools.procs import PYTHON, Proc, Procs, wait_for  # noqa: F401  (shared with bench)
from tools.stack import free_port  # noqa: F401  (one free-port helper for tests and tools)

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"


def team_recording(path: Path, units, *, first_seed: int, duration_s: float, scenario: str = "demo") -> Path:
    """One recording of several simulated units (each its own seed), as a station would hold."""
    from bus_schema.mcap import BusMcapWriter, iter_records
    from simulator.batch import write_batch

    parts = [write_batch(scenario, first_seed + i, path.parent / f"{path.stem}-{unit}", duration_s=duration_s,
                         unit=unit) for i, unit in enumerate(units)]
    with BusMcapWriter(path) as writer:
        for part in parts:
            for rec in iter_records(part):
                writer.write_bytes(rec.topic, rec.data, log_time_ns=rec.log_time_ns,
                                   publish_time_ns=rec.publish_time_ns, sequence=rec.sequence,
                                   type_name=rec.type_name)
    return path
