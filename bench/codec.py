"""Codec benchmark: msgspec typed Structs vs msgpack + hand-written validation.

The question (docs/bus.md, "Why msgspec"): is one declaration with msgspec
at least as fast as the usual msgpack.unpackb plus a hand-written validator
that gives errors as good? Both produce and check the same bytes.

    python -m bench.codec [--quick]
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import msgpack

import bus_schema as bs

OUT = Path(__file__).resolve().parent / "out"


def _sample() -> bs.ImuSample:
    return bs.ImuSample(v=1, unit="unit1", src="imu-reader-a1b2c3", seq=12345, t_ns=1_700_000_000_123_456_789,
                        t_rx_ns=1_700_000_000_125_000_000, count=4321, accel_mps2=[0.12, -0.05, -9.79],
                        gyro_radps=[0.001, -0.002, 0.0005], mag_ut=[21.0, -3.0, 44.0],
                        raw=[500, 480, 700, 496, 480, 756, 540, 460, 527], temp_c=None)


def hand_validate_imu(m: dict) -> dict:
    """What a careful hand-written validator for ImuSample looks like."""
    if not isinstance(m, dict):
        raise ValueError("not a map")
    if m.get("v") != 1:
        raise ValueError("field `v`: unknown schema version")
    for name in ("unit", "src"):
        if not isinstance(m.get(name), str):
            raise ValueError(f"field `{name}`: expected str")
    for name in ("seq", "t_ns", "t_rx_ns", "count"):
        if not isinstance(m.get(name), int) or isinstance(m.get(name), bool):
            raise ValueError(f"field `{name}`: expected int")
    if not 0 <= m["count"] <= 65535:
        raise ValueError("field `count`: out of range")
    for name, optional in (("accel_mps2", False), ("gyro_radps", False), ("mag_ut", True)):
        if name not in m:
            raise ValueError(f"field `{name}`: missing")
        vec = m[name]
        if vec is None and optional:
            continue
        if not isinstance(vec, list) or len(vec) != 3:
            raise ValueError(f"field `{name}`: expected 3 numbers")
        for x in vec:
            if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x):
                raise ValueError(f"field `{name}`: expected finite numbers")
    raw = m.get("raw", ...)
    if raw is ...:
        raise ValueError("field `raw`: missing")
    if raw is not None and (not isinstance(raw, list) or not all(isinstance(x, int) for x in raw)):
        raise ValueError("field `raw`: expected ints")
    temp = m.get("temp_c", ...)
    if temp is ...:
        raise ValueError("field `temp_c`: missing")
    if temp is not None and (not isinstance(temp, (int, float)) or not math.isfinite(temp)):
        raise ValueError("field `temp_c`: expected a finite number")
    return m


def _rate(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


def main(argv=None) -> int:
    msg = _sample()
    wire = bs.encode(msg)
    plain = bs.to_dict(msg)
    n = 20_000 if "--quick" in (argv or []) else 100_000
    results = {
        "msgspec_encode": _rate(lambda: bs.encode(msg), n),
        "msgpack_encode_dict": _rate(lambda: msgpack.packb(plain), n),
        "msgspec_decode_validate": _rate(lambda: bs.decode(bs.ImuSample, wire), n),
        "msgpack_decode_hand_validate": _rate(lambda: hand_validate_imu(msgpack.unpackb(wire)), n),
        "msgpack_decode_no_validation": _rate(lambda: msgpack.unpackb(wire), n),
    }
    print(f"ImuSample, {len(wire)} bytes on the wire, {n} iterations each")
    print(f"{'operation':34s} {'msgs/s':>12s} {'us/msg':>8s}")
    for name, rate in results.items():
        print(f"{name:34s} {rate:12,.0f} {1e6 / rate:8.2f}")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "codec.json").write_text(json.dumps({"wire_bytes": len(wire), "msgs_per_s": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
