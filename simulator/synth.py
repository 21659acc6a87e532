"""Synthetic sensor streams for tests and quick benchmarks (no scenario, no device models).

A level body moving at a constant NED velocity on WGS-84, with the exact
specific force and rate that motion implies (so a perfect INS stays on the
analytic truth), plus optional seeded white noise, biases, GPS and compass.
Messages are the bus types, so they can go through the engine, MCAP files
and the bus unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import geodesy
from bus_schema.messages import CompassSample, GpsFix, ImuSample, Truth

from .truth import euler_to_C_nb

T0_NS = 1_767_268_800_000_000_000   # 2026-01-01T12:00:00Z


@dataclass
class SynthSpec:
    lat_deg: float = 52.0
    lon_deg: float = 5.0
    h_m: float = 10.0
    v_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    duration_s: float = 60.0
    imu_hz: float = 100.0
    accel_sigma: float = 0.0
    gyro_sigma: float = 0.0
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gps_sigma_m: float | None = None        # None: no GPS
    gps_tau_s: float = 60.0                 # GPS error: first-order Gauss-Markov, like a real receiver
    compass_sigma_deg: float | None = None  # None: no compass
    compass_hz: float = 10.0
    seed: int = 0


def truth_at(spec: SynthSpec, t_s: float) -> tuple[float, float, float]:
    """(lat_rad, lon_rad, h_m) of the constant-velocity truth (latitude-rate integrated exactly)."""
    lat0, lon0 = math.radians(spec.lat_deg), math.radians(spec.lon_deg)
    vn, ve, vd = spec.v_ned_mps
    h = spec.h_m - vd * t_s
    # fine numerical quadrature of dlat, dlon (latitude changes slowly)
    n = max(1, int(t_s * 10))
    lat, lon, hh = lat0, lon0, spec.h_m
    dt = t_s / n
    for _ in range(n):
        for _k in range(1):
            r_n, r_e = geodesy.radii_m(lat)
            lat_mid = lat + 0.5 * vn * dt / (r_n + hh)
            r_n, r_e = geodesy.radii_m(lat_mid)
            h_mid = hh - 0.5 * vd * dt
            lat += vn * dt / (r_n + h_mid)
            lon += ve * dt / ((r_e + h_mid) * math.cos(lat_mid))
            hh -= vd * dt
    return lat, lon, h


def generate(spec: SynthSpec):
    """Yield ``(kind, message)`` in time order; kind is imu|gps|compass|truth."""
    rng = np.random.default_rng(spec.seed)
    v_n = np.array(spec.v_ned_mps, float)
    C_nb = euler_to_C_nb(0.0, 0.0, math.radians(spec.yaw_deg))
    C_bn = C_nb.T
    n_imu = int(round(spec.duration_s * spec.imu_hz))
    step_ns = int(round(1e9 / spec.imu_hz))
    comp_every = max(1, int(round(spec.imu_hz / spec.compass_hz)))
    gps_every = int(round(spec.imu_hz))
    lat, lon, h = math.radians(spec.lat_deg), math.radians(spec.lon_deg), spec.h_m
    seq = 0
    gps_err = rng.normal(0, 1.0, 3) * (spec.gps_sigma_m or 0.0)
    phi = math.exp(-1.0 / spec.gps_tau_s)
    for k in range(n_imu):
        t_s = k / spec.imu_hz
        t_ns = T0_NS + k * step_ns
        if k % 10 == 0:
            lat, lon, h = truth_at(spec, t_s)
        w_ie = geodesy.omega_ie_n_radps(lat)
        w_en = geodesy.omega_en_n_radps(lat, h, v_n)
        f_n = np.cross(2 * w_ie + w_en, v_n) - geodesy.gravity_n_mps2(lat, h)
        f_b = C_bn @ f_n + np.array(spec.accel_bias) + rng.normal(0, spec.accel_sigma, 3) * (spec.accel_sigma > 0)
        w_b = C_bn @ (w_ie + w_en) + np.array(spec.gyro_bias) + rng.normal(0, spec.gyro_sigma, 3) * (spec.gyro_sigma > 0)
        yield "imu", ImuSample(v=1, unit="unit1", src="synth", seq=k, t_ns=t_ns, t_rx_ns=t_ns, count=k % 65536,
                               accel_mps2=[float(x) for x in f_b], gyro_radps=[float(x) for x in w_b],
                               mag_ut=None, raw=None, temp_c=None)
        if spec.compass_sigma_deg is not None and k % comp_every == 5:
            hdg = (spec.yaw_deg + rng.normal(0, spec.compass_sigma_deg)) % 360.0
            yield "compass", CompassSample(v=1, unit="unit1", src="synth", seq=k // comp_every, t_ns=t_ns + 1,
                                           t_rx_ns=t_ns, heading_deg=float(hdg), true_north=True, pitch_deg=0.0,
                                           roll_deg=0.0, temp_c=None, mag_ut=None, accel_mps2=None)
        if spec.gps_sigma_m is not None and k % gps_every == 50:
            tl, tn, th = truth_at(spec, t_s + 1e-9)
            r_n, r_e = geodesy.radii_m(tl)
            gps_err = phi * gps_err + math.sqrt(1 - phi * phi) * rng.normal(0, spec.gps_sigma_m, 3)
            e = gps_err
            speed = float(math.hypot(v_n[0], v_n[1]))
            course = float(math.degrees(math.atan2(v_n[1], v_n[0])) % 360.0)
            yield "gps", GpsFix(v=1, unit="unit1", src="synth", seq=k // gps_every, t_ns=t_ns + 2, t_rx_ns=t_ns,
                                t_utc_ns=t_ns, fix=1, lat_deg=math.degrees(tl + e[0] / (r_n + th)),
                                lon_deg=math.degrees(tn + e[1] / ((r_e + th) * math.cos(tl))),
                                alt_msl_m=float(th - e[2]), geoid_sep_m=0.0, num_sats=9, hdop=1.0,
                                speed_mps=speed, course_deg=course,
                                pos_std_m=[spec.gps_sigma_m] * 3, sentences=["GGA", "RMC", "GST"])
        if k % 10 == 0:
            yield "truth", Truth(v=1, unit="unit1", src="synth", seq=seq, t_ns=t_ns, lat_deg=math.degrees(lat),
                                 lon_deg=math.degrees(lon), h_m=h, vel_ned_mps=[float(x) for x in v_n],
                                 roll_deg=0.0, pitch_deg=0.0, yaw_deg=spec.yaw_deg,
                                 dist_m=float(math.hypot(v_n[0], v_n[1]) * t_s),
                                 gps="good" if spec.gps_sigma_m is not None else "absent",
                                 blunder=False, mag_disturbed=False)
            seq += 1
