"""A real walk through the product: ``../shared/data/realwalk/`` (consumer MEMS IMU, u-blox RTK, no compass).

The recording is converted to a bus recording (``sensor/imu`` ImuSample in the
body frame, ``sensor/gps`` GpsFix from the receiver's own 4 Hz RTK solution),
then GNSS is withheld in windows or degraded, ``fusion offline`` runs on it,
and the fused track is scored against the RTK *fixed* epochs (centimetre
level; the only truth there is), including the withheld ones.

Cases (``CASES``):

- ``outages3x15``: three 15 s outages; error at each window end, RMS outside;
- ``outage30``: one 30 s outage; error at its end;
- ``degraded``: GNSS with a 2.5 m RMS error per horizontal axis, as an ordinary receiver
  has: 2.0 m correlated over 60 s (Gauss-Markov) plus 1.5 m white, its sigma stated
  honestly (2.5 m); fused / GNSS-only RMS;
- ``degraded_outage30``: the same with a 30 s outage; error at its end;
- ``degraded_bias_only``: all 2.5 m as the 60 s bias (shown for what it is: a bias that
  outlasts the walk cannot be averaged away, fused / GNSS-only stays near 1);
- ``switch_on`` / ``switch_on_degraded``: the unit switched on 20 s into the walk, while it is
  carried at walking speed (nothing recorded before), scored from 30 s later: RTK input, and the
  degraded GNSS against GNSS alone ("better in n of 5").

The GNSS comes either from the receiver's own solution file (``.pos``: position,
velocity and their sigmas) or, with ``--via-reader``, from the receiver's raw
byte stream (``gnss_1730.ubx``: UBX binary with NMEA between) played to a
pseudo-terminal with its original timing (``.tag``, sped up) and read by the
real ``gps-reader`` through a real router: GGA quality 4/5 RTK fixes whose only
accuracy is the HDOP, as a unit in the field would get them.

Every window end is also compared with the reported horizontal sigma
(``err / sigma_h``; honest when it stays under about 2.5).

Degraded cases draw their GNSS error from seeds: ``TUNE_SEEDS`` are the ones
the filter may be tuned on, ``REPORT_SEEDS`` the ones reported (worst case).

    python -m bench.realwalk [--seeds report|tune] [--via-reader] [--set NAME=VALUE]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import struct
import sys
import tempfile
import time
import tty
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus_schema import GpsFix, ImuSample, keys
from bus_schema.mcap import BusMcapWriter
from devices.constants import STANDARD_GRAVITY_MPS2
from geodesy import local_ne_m, radii_m

from .ideal import ideal_rms

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "realwalk"
OUT = Path(__file__).resolve().parent / "out"
GPST_MINUS_UTC_S = 18
# imu_misalign = [180, 0, -90] of the author's configuration: sensor axes -> forward-right-down
C_BODY_SENSOR = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
GEOID_SEP_M = -21.387          # from the receiver's own $GNGGA in gnss_1730.ubx
FIX_OF_Q = {1: 4, 2: 5, 5: 1}  # RTKLIB Q (1 fixed, 2 float, 5 single) -> GGA quality
UNIT = "walker"
IMU_PROFILE = "imu-consumer-mems"   # the walk's IMU; the (absent) compass keeps its default
GNSS_PROFILE = "gnss-ublox-rtk"     # the walk's receiver (its fixes arrive within 0.1 s: the filter's horizon)
TUNE_SEEDS = (101, 102, 103)
REPORT_SEEDS = (1, 2, 3, 4, 5)


@dataclass
class Walk:
    imu: np.ndarray     # (n, 7): t_utc_s, f_FRD (3) m/s^2, w_FRD (3) rad/s
    gnss: np.ndarray    # (m, 11): t_utc_s, lat, lon, h_msl, Q, sdn, sde, sdu, vn, ve, vu
    t0: float           # first GNSS epoch, UTC s

    def rel(self, t_s):
        return np.asarray(t_s) - self.t0


def load_walk(data: Path = DATA) -> Walk:
    raw = np.loadtxt(data / "imu_1730_gpst_raw.csv", delimiter=",", skiprows=1)
    # a third of the rows repeat the previous sample exactly: the sensor's own rate is ~100 Hz
    keep = np.ones(len(raw), bool)
    keep[1:] = np.any(raw[1:, 1:] != raw[:-1, 1:], axis=1)
    raw = raw[keep]
    t = raw[:, 0] - GPST_MINUS_UTC_S
    order = np.argsort(t, kind="stable")
    raw, t = raw[order], t[order]
    f = raw[:, 1:4] @ C_BODY_SENSOR.T * STANDARD_GRAVITY_MPS2
    w = np.radians(raw[:, 4:7]) @ C_BODY_SENSOR.T
    rows = []
    for line in (data / "gnss_1730_sf.pos").read_text().splitlines():
        if not line.strip() or line.startswith("%"):
            continue
        p = line.split()
        hh, mm, ss = p[1].split(":")
        date = np.datetime64(p[0].replace("/", "-") + "T00:00:00", "s").astype(np.int64)
        t_gpst = date + int(hh) * 3600 + int(mm) * 60 + float(ss)
        # lat lon height Q ns sdn sde sdu sdne sdeu sdun age ratio vn ve vu
        rows.append([t_gpst - GPST_MINUS_UTC_S, *(float(p[k]) for k in (2, 3, 4, 5, 7, 8, 9, 15, 16, 17))])
    gnss = np.array(rows)
    return Walk(np.column_stack([t, f, w]), gnss, float(gnss[0, 0]))


def velocity_error_correlation(walk: Walk, lags: int = 4) -> dict:
    """The receiver's Doppler velocity against the RTK-fixed track: how far apart they are and how
    long that stays correlated (the GNSS profile's ``gps_speed_tau_s``). While walking this is the
    receiver's noise and the antenna's motion about the track (a hand's swing, what the filter's
    velocity innovation carries too); at rest the receiver's noise alone is millimetres a second.

    The reference is the central difference of the fixed positions either side of an epoch (their
    centimetre noise shares no sample between neighbours). ``tau_equiv_s`` is the Gauss-Markov
    correlation time with the same information per fix as the measured autocorrelations:
    ``(1 + phi) / (1 - phi) = 1 + 2 sum(rho_k)``, ``phi = exp(-dt / tau)``.
    """
    g = walk.gnss
    t, fixed = g[:, 0], g[:, 4] == 1
    n, e = local_ne_m(g[:, 1], g[:, 2], g[0, 1], g[0, 2])
    span = t[2:] - t[:-2]
    ok = fixed[2:] & fixed[:-2] & fixed[1:-1]
    err = np.column_stack([g[1:-1, 8] - (n[2:] - n[:-2]) / span, g[1:-1, 9] - (e[2:] - e[:-2]) / span])[ok]
    rho = [float(np.mean([np.corrcoef(err[:-k, i], err[k:, i])[0, 1] for i in (0, 1)])) for k in range(1, lags + 1)]
    dt = float(np.median(np.diff(t)))
    factor = 1.0 + 2.0 * sum(r for r in rho if r > 0.0)
    phi = (factor - 1.0) / (factor + 1.0)
    return {"epochs": int(ok.sum()), "dt_s": dt, "std_mps": float(err.std(axis=0).mean()), "rho": rho,
            "tau_equiv_s": float(-dt / math.log(phi)) if phi > 0.0 else 0.0}


def gauss_markov(n: int, dt: float, tau: float, sigma: float, rng) -> np.ndarray:
    a = math.exp(-dt / tau)
    x = np.empty(n)
    x[0] = rng.normal(0.0, sigma)
    q = sigma * math.sqrt(1.0 - a * a)
    for i in range(1, n):
        x[i] = a * x[i - 1] + rng.normal(0.0, q)
    return x


def _tag_schedule(tag: Path) -> list[tuple[float, int]]:
    """RTKLIB time tags: (seconds after the start, file position) of each block of the log."""
    data = tag.read_bytes()[76:]      # 60-byte header, then tick_f, time, sec
    return [(ms / 1000.0, pos) for ms, pos in struct.iter_unpack("<II", data[: len(data) // 8 * 8])]


def fixes_through_reader(data: Path = DATA, speed: float = 8.0) -> list[GpsFix]:
    """The receiver's byte stream through a pseudo-terminal, a real router and a real ``gps-reader``.

    Returns the GpsFix messages the reader published, with ``t_ns`` set to their
    receiver UTC (``t_utc_ns``): the walk's clock is the receiver's, and the IMU is
    stamped in it; the reader's own host-clock mapping is for live units.
    """
    from services.common import Service
    from services.common.bus import BusConfig
    from tools.stack import Stack

    stream = (data / "gnss_1730.ubx").read_bytes()
    schedule = _tag_schedule(data / "gnss_1730.ubx.tag")
    master, slave = os.openpty()
    tty.setraw(slave)
    with tempfile.TemporaryDirectory() as tmp:
        stack = Stack(Path(tmp))
        try:
            stack.router()
            reader = stack.start("gps-reader", "services.gps_reader", "--port", os.ttyname(slave),
                                 "--baud", "115200", "--unit", UNIT)
            bus = BusConfig(connect=(stack.endpoint,), unit=UNIT)
            with Service("realwalk-bench", bus) as svc:
                sub = svc.subscriber(keys.sensor(bus.prefix, UNIT, "gps"))
                health = svc.subscriber(keys.health(bus.prefix, UNIT, "gps-reader"))
                deadline = time.monotonic() + 30
                while health.get(timeout=0.2) is None:   # its first Health: the port is open
                    if time.monotonic() > deadline or not reader.alive():
                        raise RuntimeError(f"gps-reader did not come up: {reader.tail()}")
                start, sent = time.monotonic(), 0
                for t_s, pos in schedule + [(schedule[-1][0] + 0.25, len(stream))]:
                    time.sleep(max(0.0, start + t_s / speed - time.monotonic()))
                    if pos > sent:
                        os.write(master, stream[sent:pos])
                        sent = pos
                fixes, quiet_since = [], time.monotonic()
                while time.monotonic() - quiet_since < 3.0:   # the reader closes its last epoch when quiet
                    item = sub.get(timeout=0.2)
                    if item is not None and item.msg is not None:
                        fixes.append(item.msg)
                        quiet_since = time.monotonic()
        finally:
            stack.close()
            os.close(master)
            os.close(slave)
    out = []
    for i, m in enumerate(sorted(fixes, key=lambda m: m.t_utc_ns or 0)):
        if m.t_utc_ns is None:
            continue
        fields = {f: getattr(m, f) for f in m.__struct_fields__}
        fields.update(t_ns=m.t_utc_ns, t_rx_ns=m.t_utc_ns, seq=i, unit=UNIT)
        out.append(GpsFix(**fields))
    return out


def write_recording(path: Path, walk: Walk, *, outages=(), degrade_sigma_m: float = 0.0, seed: int = 0,
                    degrade_tau_s: float = 60.0, white_share: float = 0.36, on_s: float = 0.0,
                    reader_fixes: list[GpsFix] | None = None, imu_lost=()) -> np.ndarray:
    """The walk as a bus recording; returns the GNSS fixes given to fusion (t, lat, lon) for scoring.

    With ``reader_fixes`` (from :func:`fixes_through_reader`) those are the GNSS input,
    withheld in the same windows, instead of the receiver's solution file. ``on_s``: the unit is
    switched on this long after the first fix (nothing before it is recorded). ``imu_lost``:
    windows ``(a, b]`` (s from the first fix) whose IMU samples are not recorded, the frame
    counter moving on past them as a device's does (:mod:`bench.gaps`).
    """
    outages = tuple(outages) + (((-1e9, on_s),) if on_s > 0.0 else ())
    imu_topic, gps_topic = keys.sensor("d2s2", UNIT, "imu"), keys.sensor("d2s2", UNIT, "gps")
    g = walk.gnss
    lat, lon = g[:, 1].copy(), g[:, 2].copy()
    fix = np.array([FIX_OF_Q.get(int(q), 1) for q in g[:, 4]])
    sd = g[:, 5:8].copy()
    if degrade_sigma_m > 0.0:
        rng = np.random.default_rng(seed)
        dt = float(np.median(np.diff(g[:, 0])))
        # per horizontal axis: a slow part (multipath, atmosphere; Gauss-Markov) and white noise,
        # together degrade_sigma_m RMS; white_share is the white part's share of the variance
        sig_c = degrade_sigma_m * math.sqrt(1.0 - white_share)
        sig_w = degrade_sigma_m * math.sqrt(white_share)
        en = gauss_markov(len(g), dt, degrade_tau_s, sig_c, rng) + rng.normal(0.0, sig_w, len(g))
        ee = gauss_markov(len(g), dt, degrade_tau_s, sig_c, rng) + rng.normal(0.0, sig_w, len(g))
        r_n, r_e = radii_m(np.radians(lat))
        lat = lat + np.degrees(en / r_n)
        lon = lon + np.degrees(ee / (r_e * np.cos(np.radians(lat))))
        sd = np.column_stack([np.full(len(g), degrade_sigma_m)] * 2 + [np.full(len(g), 1.8 * degrade_sigma_m)])
        fix = np.ones(len(g), int)
    t_rel = walk.rel(g[:, 0])
    given = np.ones(len(g), bool)
    for a, b in outages:
        given &= ~((t_rel > a) & (t_rel <= b))
    msgs = []
    for i, row in enumerate(walk.imu):
        rel = walk.rel(row[0])
        if rel < on_s or any(a < rel <= b for a, b in imu_lost):
            continue
        t_ns = int(round(row[0] * 1e9))
        msgs.append((t_ns, 0, imu_topic, ImuSample(
            v=1, unit=UNIT, src="realwalk-imu", seq=i, t_ns=t_ns, t_rx_ns=t_ns, count=i % 65536,
            accel_mps2=row[1:4].tolist(), gyro_radps=row[4:7].tolist(), mag_ut=None, raw=None, temp_c=None)))
    seq = 0
    for i in np.flatnonzero(given):
        row = g[i]
        t_ns = int(round(row[0] * 1e9))
        vn, ve = float(row[8]), float(row[9])
        speed = math.hypot(vn, ve)
        msgs.append((t_ns, 1, gps_topic, GpsFix(
            v=1, unit=UNIT, src="realwalk-gnss", seq=seq, t_ns=t_ns, t_rx_ns=t_ns, t_utc_ns=t_ns, fix=int(fix[i]),
            lat_deg=float(lat[i]), lon_deg=float(lon[i]), alt_msl_m=float(row[3]), geoid_sep_m=GEOID_SEP_M,
            num_sats=None, hdop=None, speed_mps=speed, course_deg=math.degrees(math.atan2(ve, vn)) % 360.0,
            pos_std_m=sd[i].tolist(), sentences=["NAV-PVT"])))
        seq += 1
    if reader_fixes is not None:
        msgs = [m for m in msgs if m[2] != gps_topic]
        kept = [f for f in reader_fixes
                if not any(a < walk.rel(f.t_ns * 1e-9) <= b for a, b in outages)]
        msgs += [(f.t_ns, 1, gps_topic, f) for f in kept]
        given = np.array([(f.t_ns * 1e-9, f.lat_deg, f.lon_deg) for f in kept if f.lat_deg is not None])
        msgs.sort(key=lambda m: (m[0], m[1]))
        with BusMcapWriter(path) as writer:
            writer.add_metadata("session", {"units": UNIT, "source": "shared/data/realwalk via gps-reader"})
            for _, _, topic, msg in msgs:
                writer.write(topic, msg)
        return given
    msgs.sort(key=lambda m: (m[0], m[1]))
    with BusMcapWriter(path) as writer:
        writer.add_metadata("session", {"units": UNIT, "source": "shared/data/realwalk (BSD-3-Clause, T. Everett)"})
        for _, _, topic, msg in msgs:
            writer.write(topic, msg)
    return np.column_stack([g[given, 0], lat[given], lon[given]])


CASES = {
    "outages3x15": dict(outages=((20.0, 35.0), (45.0, 60.0), (70.0, 85.0))),
    "outage30": dict(outages=((45.0, 75.0),)),
    "degraded": dict(degrade_sigma_m=2.5),
    "degraded_outage30": dict(degrade_sigma_m=2.5, outages=((45.0, 75.0),)),
    # the same 2.5 m as a slow bias only: no filter can average it out without another reference
    "degraded_bias_only": dict(degrade_sigma_m=2.5, white_share=0.0),
    # switched on while walking (20 s after the first fix, the walker under way at 1.2 m/s),
    # scored from 30 s later: RTK input, and the degraded GNSS against GNSS alone
    "switch_on": dict(on_s=20.0),
    "switch_on_degraded": dict(on_s=20.0, degrade_sigma_m=2.5),
}
SETTLE_S = 30.0     # a unit switched on is scored from this long after


def run_case(walk: Walk, name: str, seed: int, workdir: Path, overrides: dict | None = None,
             reader_fixes: list[GpsFix] | None = None, imu_lost=()) -> dict:
    from bench.evaluate import load
    from services.fusion.engine import FusionConfig, FusionEngine
    from services.fusion.offline import run_smooth
    from services.fusion.smoother import SmootherLog

    spec = CASES[name]
    rec = workdir / f"realwalk-{name}-s{seed}.mcap"
    out = workdir / f"realwalk-{name}-s{seed}-fused.mcap"
    given = write_recording(rec, walk, seed=seed, reader_fixes=reader_fixes, imu_lost=imu_lost, **spec)
    engine = FusionEngine(FusionConfig(**{"imu_profile": IMU_PROFILE, "gnss_profile": GNSS_PROFILE,
                                          **(overrides or {})}), smoother_log=SmootherLog())
    result = run_smooth(rec, out, engine.cfg, engines=[engine])[0]     # forward (nav/fused) and smoothed
    tracks = load(out)
    nav, smoothed = tracks.nav["fused"], tracks.nav["smoothed"]
    g = walk.gnss
    fixed = g[g[:, 4] == 1]
    lat0, lon0 = float(fixed[0, 1]), float(fixed[0, 2])
    # fused position at every fixed epoch (nav at 10 Hz, linear interpolation; the walker is slow)
    inside = (fixed[:, 0] * 1e9 >= nav[0, 0]) & (fixed[:, 0] * 1e9 <= nav[-1, 0])
    fixed = fixed[inside]
    tf = fixed[:, 0] * 1e9
    n_f, e_f = local_ne_m(np.interp(tf, nav[:, 0], nav[:, 1]), np.interp(tf, nav[:, 0], nav[:, 2]), lat0, lon0)
    n_t, e_t = local_ne_m(fixed[:, 1], fixed[:, 2], lat0, lon0)
    err = np.hypot(n_f - n_t, e_f - e_t)
    sig_h = np.hypot(np.interp(tf, nav[:, 0], nav[:, 4]), np.interp(tf, nav[:, 0], nav[:, 5]))
    n_s, e_s = local_ne_m(np.interp(tf, smoothed[:, 0], smoothed[:, 1]), np.interp(tf, smoothed[:, 0], smoothed[:, 2]),
                          lat0, lon0)
    err_s = np.hypot(n_s - n_t, e_s - e_t)
    sig_s = np.hypot(np.interp(tf, smoothed[:, 0], smoothed[:, 4]), np.interp(tf, smoothed[:, 0], smoothed[:, 5]))
    t_rel = walk.rel(fixed[:, 0])
    res: dict = {"case": name, "seed": seed, "counters": {k: v for k, v in result.counters.items()
                                                           if "rejected" in k or "reacq" in k or "restart" in k
                                                           or k.startswith(("aligned", "heading_"))}}
    # a unit switched on is scored once it has had SETTLE_S to converge
    scored_from_s = spec["on_s"] + SETTLE_S if spec.get("on_s") else -math.inf
    outside = t_rel >= scored_from_s
    ends = []
    for a, b in spec.get("outages", ()):
        win = (t_rel > a) & (t_rel <= b)
        outside &= ~win
        j = int(np.flatnonzero(win)[-1])
        ends.append({"window_s": [a, b], "end_error_m": float(err[j]), "sigma_h_m": float(sig_h[j]),
                     "ratio": float(err[j] / max(sig_h[j], 1e-9)),
                     # after the fact: the smoothed track's worst inside the window, and its honesty there
                     "smoothed_max_m": float(err_s[win].max()),
                     "smoothed_in_2sigma": float(np.mean(err_s[win] <= 2.0 * sig_s[win]))})
    res["window_ends"] = ends
    res["prediction_rms_m"] = engine.prediction_error.rms_m      # output predictor - delayed filter
    res["rms_outside_m"] = float(np.sqrt(np.mean(err[outside] ** 2)))
    res["max_outside_m"] = float(err[outside].max())
    if spec.get("degrade_sigma_m"):
        gi = ((given[:, 0] >= fixed[0, 0]) & (given[:, 0] <= fixed[-1, 0])
              & (walk.rel(given[:, 0]) >= scored_from_s))
        n_g, e_g = local_ne_m(given[gi, 1], given[gi, 2], lat0, lon0)
        n_gt = np.interp(given[gi, 0], fixed[:, 0], n_t)
        e_gt = np.interp(given[gi, 0], fixed[:, 0], e_t)
        gnss_rms = float(np.sqrt(np.mean((n_g - n_gt) ** 2 + (e_g - e_gt) ** 2)))
        res["gnss_only_rms_m"] = gnss_rms
        res["fused_over_gnss"] = res["rms_outside_m"] / gnss_rms
        res["better_than_gnss"] = bool(res["fused_over_gnss"] < 1.0)
        if not spec.get("outages"):
            # the ideal filter (perfect dead reckoning, the exact error model this seed's GNSS was drawn
            # with) gets every fix the product got from the first one, scored on the same epochs
            all_fixed = g[g[:, 4] == 1]
            ga = (given[:, 0] >= all_fixed[0, 0]) & (given[:, 0] <= all_fixed[-1, 0])
            n_a, e_a = local_ne_m(given[ga, 1], given[ga, 2], lat0, lon0)
            n_at, e_at = local_ne_m(all_fixed[:, 1], all_fixed[:, 2], lat0, lon0)
            err_a = np.column_stack([n_a - np.interp(given[ga, 0], all_fixed[:, 0], n_at),
                                     e_a - np.interp(given[ga, 0], all_fixed[:, 0], e_at)])
            sig, ws = spec["degrade_sigma_m"], spec.get("white_share", 0.36)
            ideal = ideal_rms(err_a, given[ga, 0], spec.get("degrade_tau_s", 60.0), sig * math.sqrt(1.0 - ws),
                              sig * math.sqrt(ws), score=gi[ga])
            res["ideal_over_gnss"] = ideal / gnss_rms
    rec.unlink(missing_ok=True)
    out.unlink(missing_ok=True)
    return res


def summarise(results: list[dict]) -> dict[str, dict]:
    """Worst case over seeds, per case."""
    table: dict[str, dict] = {}
    for name in CASES:
        rows = [r for r in results if r["case"] == name]
        if not rows:
            continue
        n_ends = len(rows[0]["window_ends"])
        table[name] = {
            "seeds": [r["seed"] for r in rows],
            "window_end_max_m": [max(r["window_ends"][k]["end_error_m"] for r in rows) for k in range(n_ends)],
            "window_end_ratio_max": max((e["ratio"] for r in rows for e in r["window_ends"]), default=None),
            "rms_outside_max_m": max(r["rms_outside_m"] for r in rows),
            "fused_over_gnss_max": max((r["fused_over_gnss"] for r in rows if "fused_over_gnss" in r), default=None),
            "better_than_gnss": [sum(r.get("better_than_gnss", False) for r in rows), len(rows)],
            # the ideal filter on the seed that gave the worst fused / GNSS-only (bench.ideal)
            "ideal_at_worst": max(((r["fused_over_gnss"], r.get("ideal_over_gnss")) for r in rows
                                   if "fused_over_gnss" in r), default=(None, None))[1],
            "rejected_max": max(sum(v for k, v in r["counters"].items() if "gps_pos_rejected" in k) for r in rows),
            "prediction_rms_max_m": max(r["prediction_rms_m"] for r in rows),
            "smoothed_max_m": [max(r["window_ends"][k]["smoothed_max_m"] for r in rows) for k in range(n_ends)],
            "smoothed_in_2sigma_min": min((e["smoothed_in_2sigma"] for r in rows for e in r["window_ends"]),
                                          default=None),
        }
    return table


def print_table(table: dict[str, dict]) -> None:
    print("| case | seeds | error at window ends, m (worst seed) | err / sigma_h at ends (worst) "
          "| RMS outside outages, m (worst) | fused / GNSS-only RMS (worst) | GNSS fixes rejected (worst) "
          "| ideal filter on that seed | predictor - filter RMS, m (worst) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, row in table.items():
        fmt = lambda v, f="{:.2f}": "-" if v is None else f.format(v)  # noqa: E731
        ends = " / ".join(f"{v:.1f}" for v in row["window_end_max_m"]) or "-"
        print(f"| {name} | {len(row['seeds'])} | {ends} | {fmt(row['window_end_ratio_max'])} "
              f"| {fmt(row['rms_outside_max_m'])} | {fmt(row['fused_over_gnss_max'])}"
              + (" (better in {} of {})".format(*row["better_than_gnss"]) if row["fused_over_gnss_max"] else "")
              + f" | {row['rejected_max']} "
              f"| {fmt(row['ideal_at_worst'])} | {fmt(row['prediction_rms_max_m'])} |")
    print("(ideal filter: fused / GNSS-only of a causal filter with perfect dead reckoning and the exact error "
          "model on that seed's GNSS error, bench/ideal.py; a goal below it asks to beat the ideal filter)")
    print("\nsmoothed after the fact (fusion smooth), worst seed: | case | forward error at window end, m | "
          "smoothed max inside the window, m | smoothed true error within 2 sigma_h inside (min) |")
    for name, row in table.items():
        if row["window_end_max_m"]:
            print(f"| {name} | " + " / ".join(f"{v:.1f}" for v in row["window_end_max_m"]) + " | "
                  + " / ".join(f"{v:.1f}" for v in row["smoothed_max_m"])
                  + f" | {row['smoothed_in_2sigma_min']:.2f} |")


def run_source(walk: Walk, source: str, cases: list[str], seeds, overrides: dict, speed: float) -> dict:
    """Every case on one GNSS source (``pos``: the receiver's solution file; ``reader``: its byte stream
    through gps-reader); prints a line per run and the table, returns the summary."""
    reader_fixes = None
    if source == "reader":
        reader_fixes = fixes_through_reader(speed=speed)
        qual = collections.Counter(f.fix for f in reader_fixes)
        print(f"gps-reader published {len(reader_fixes)} fixes from the .ubx stream (GGA quality: {dict(qual)})")
        cases = [c for c in cases if not CASES[c].get("degrade_sigma_m")]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in cases:
            for seed in (seeds if CASES[name].get("degrade_sigma_m") else (0,)):
                r = run_case(walk, name, seed, Path(tmp), overrides, reader_fixes)
                results.append(r)
                ends = ", ".join(f"{e['end_error_m']:.1f} m ({e['ratio']:.1f} sigma)" for e in r["window_ends"])
                print(f"{name} s{seed}: ends [{ends}] rms outside {r['rms_outside_m']:.2f} m"
                      + (f" fused/GNSS {r['fused_over_gnss']:.2f}" if "fused_over_gnss" in r else "")
                      + (f" (ideal {r['ideal_over_gnss']:.2f})" if "ideal_over_gnss" in r else "")
                      + f" {r['counters']}", flush=True)
    table = summarise(results)
    print(f"\nreal walk, GNSS from {'the .pos solution' if source == 'pos' else 'the .ubx stream via gps-reader'}:")
    print_table(table)
    return {"results": results, "summary": table}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.realwalk", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", choices=["report", "tune"], default="report")
    parser.add_argument("--cases", nargs="*", default=list(CASES))
    parser.add_argument("--source", choices=["pos", "reader", "both"], default="both",
                        help="GNSS from the receiver's .pos solution, from the raw .ubx stream through a "
                             "pseudo-terminal and the real gps-reader (RTK cases only), or both (default)")
    parser.add_argument("--via-reader", action="store_true", help="the same as --source reader")
    parser.add_argument("--speed", type=float, default=8.0, help="reader: play the stream this much faster")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a FusionConfig field (tuning)")
    args = parser.parse_args(argv)
    if not DATA.is_dir():
        print(f"realwalk: {DATA} not found (it comes with ../shared)", file=sys.stderr)
        return 2
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    seeds = REPORT_SEEDS if args.seeds == "report" else TUNE_SEEDS
    sources = ["reader"] if args.via_reader else (["pos", "reader"] if args.source == "both" else [args.source])
    walk = load_walk()
    vel = velocity_error_correlation(walk)
    print(f"receiver velocity against the RTK-fixed track ({vel['epochs']} epochs, {vel['dt_s']:.2f} s apart): "
          f"error {vel['std_mps']:.3f} m/s per axis, autocorrelation "
          f"{' / '.join(f'{r:.2f}' for r in vel['rho'])} at lags 1-{len(vel['rho'])}: correlated over about "
          f"{vel['tau_equiv_s']:.2f} s (the u-blox profile's gps_speed_tau_s)")
    out = {src: run_source(walk, src, list(args.cases), seeds, overrides, args.speed) for src in sources}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"realwalk-{args.seeds}.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
