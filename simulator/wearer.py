"""A wearer's chest IMU for the man-down alarm: walking, standing or lying still (breathing), with the
6DOF v4's noise and 10-bit quantization; and a bus peer that publishes it at 100 Hz in real time:

    python -m simulator.wearer --script walk:2,lie:30 [--nav] [bus options]

(The scenario simulator has no lying wearer; this is the motion pass-monitor must tell apart.)
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

G = 9.80665
ACCEL_LSB = 0.0475          # m/s^2 per count (MMA7260Q at 1.5 g on a 10-bit ADC)
GYRO_LSB = 0.02815          # rad/s per count (IDG300 on a 10-bit ADC)


def phase_samples(kind: str, seconds: float, t0_ns: int, rng, rate_hz: float = 100.0):
    """``(t_ns, accel_mps2, gyro_radps)`` of one phase: ``walk``, ``stand`` (upright, still, breathing),
    ``lie`` (on the back, still, breathing)."""
    n = int(round(seconds * rate_hz))
    t = np.arange(n) / rate_hz
    breath = 0.005 * (2 * math.pi * 0.25) ** 2 * np.sin(2 * math.pi * 0.25 * t)   # 5 mm chest rise at 15/min
    f = np.zeros((n, 3))
    w = np.zeros((n, 3))
    if kind == "walk":
        f[:, 0] = 1.5 * np.sin(2 * math.pi * 1.8 * t)
        f[:, 1] = 0.8 * np.sin(2 * math.pi * 0.9 * t)
        f[:, 2] = -G - 2.5 * np.sin(2 * math.pi * 1.8 * t + 0.5)
        w[:, 0] = 0.25 * np.sin(2 * math.pi * 0.9 * t)
        w[:, 2] = 0.35 * np.sin(2 * math.pi * 0.9 * t + 1.0)
    elif kind == "stand":
        f[:, 0] = breath + 0.02 * np.sin(2 * math.pi * 0.1 * t)        # sway
        f[:, 2] = -G
    elif kind == "lie":
        f[:, 0] = -G                   # on the back: the chest's forward axis points up
        f[:, 2] = breath
    else:
        raise ValueError(f"unknown phase {kind!r}")
    f += rng.normal(0.0, 0.044, (n, 3)) + np.array([0.05, -0.03, 0.04])
    w += rng.normal(0.0, 0.003, (n, 3)) + np.array([0.004, -0.006, 0.002])
    f = np.round(f / ACCEL_LSB) * ACCEL_LSB
    w = np.round(w / GYRO_LSB) * GYRO_LSB
    for i in range(n):
        yield t0_ns + int(round(t[i] * 1e9)), f[i].tolist(), w[i].tolist()


def script_samples(script: str, t0_ns: int = 1_700_000_000_000_000_000, seed: int = 0):
    """``"walk:2,lie:30"`` -> every sample of the phases one after the other."""
    rng = np.random.default_rng(seed)
    t = t0_ns
    for part in script.split(","):
        kind, _, seconds = part.partition(":")
        samples = list(phase_samples(kind, float(seconds), t, rng))
        yield from samples
        t = samples[-1][0] + 10_000_000 if samples else t


def main(argv=None) -> int:
    from bus_schema import ImuSample, NavState, keys
    from services.common import Service, add_bus_arguments, bus_config_from_args

    parser = argparse.ArgumentParser()
    parser.add_argument("--script", required=True)
    parser.add_argument("--nav", action="store_true", help="also publish a fused position at 10 Hz (a fixed point)")
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    bus = bus_config_from_args(args)
    with Service("wearer", bus) as svc:
        imu = svc.publisher(keys.sensor(bus.prefix, bus.unit, "imu"), ImuSample)
        nav = svc.publisher(keys.nav(bus.prefix, bus.unit, "fused"), NavState)
        print(f"ready {time.time_ns()}", flush=True)
        rng = np.random.default_rng(1)
        seq = 0
        for part in args.script.split(","):
            kind, _, seconds = part.partition(":")
            print(f"phase {part} {time.time_ns()}", flush=True)      # when this phase starts (wall clock, ns)
            start = time.monotonic()
            for i, (_, f, w) in enumerate(phase_samples(kind, float(seconds), 0, rng)):
                if svc.stopping:
                    return 0
                delay = start + i / 100.0 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                t_ns = time.time_ns()
                imu.put(t_ns=t_ns, t_rx_ns=t_ns, count=seq % 65536, accel_mps2=f, gyro_radps=w,
                        mag_ut=None, raw=None, temp_c=None)
                if args.nav and i % 10 == 0:
                    nav.put(**_nav_fields(t_ns, seq))
                seq += 1
        print(f"done {time.time_ns()}", flush=True)
    return 0


def _nav_fields(t_ns: int, i: int) -> dict:
    return dict(t_ns=t_ns, source="fused", mode="dead_reckoning", aiding=["pedestrian"], lat_deg=52.2991,
                lon_deg=5.2432, h_m=48.0, vel_ned_mps=[0.0, 0.0, 0.0], roll_deg=0.0, pitch_deg=0.0, yaw_deg=45.0,
                pos_std_ned_m=[1.5, 1.5, 3.0], vel_std_ned_mps=[0.1, 0.1, 0.1], att_std_deg=[1.0, 1.0, 3.0],
                gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=float(i) * 0.013)


if __name__ == "__main__":
    sys.exit(main())
