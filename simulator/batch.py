"""Batch mode: an MCAP of the sensor messages the readers would publish, plus the truth.

The messages are what imu_reader, compass_reader and gps_reader publish from
the simulated bytes: IMU values are the ADC counts converted back with the
same :class:`Calibration` (bit-identical to the reader's conversion), the
compass values are the numbers in the ``$C`` sentence, the GPS fix is decoded
from the NMEA sentences by gps_reader's own decoder (:class:`devices.nmea.NmeaDecoder`:
the same parser and epoch assembler, so the same rules). ``t_ns`` is the sampling instant
on the CIM clock (for GPS the receiver's fix time), ``t_rx_ns`` when the
frame's last byte reached the host.

Channels (``prefix``/``unit`` configurable)::

    d2s2/unit1/sensor/imu       ImuSample
    d2s2/unit1/sensor/compass   CompassSample
    d2s2/unit1/sensor/gps       GpsFix (also fix = 0 epochs, with nil position)
    d2s2/unit1/truth            Truth, 10 Hz and at every GPS epoch
    d2s2/unit1/raw/{device}     RawChunk, one per frame / sentence (with raw=True)

Metadata records: "session", "device" (one per device), "scenario"; layout in
docs/simulator.md.
"""

from __future__ import annotations

import json
import math
from importlib import metadata as _metadata
from pathlib import Path

import numpy as np

from bus_schema import keys
from bus_schema.mcap import BusMcapWriter
from bus_schema.messages import CompassSample, GpsFix, ImuSample, RawChunk, Truth
from devices.constants import STANDARD_GRAVITY_MPS2
from devices import os5000
from devices.nmea import NmeaDecoder

from . import scenario as scenario_mod
from .devices import Simulation, SiTables, disturbance_n, simulate

TRUTH_HZ = 10.0
SRC = {"imu": "imu-reader-sim", "compass": "compass-reader-sim", "gps": "gps-reader-sim", "truth": "device-sim"}


def software_version() -> str:
    try:
        return _metadata.version("d2s2-nav")
    except _metadata.PackageNotFoundError:
        return "unknown"


def _ns(sc, t_s) -> np.ndarray:
    return sc.start_ns + np.rint(np.asarray(t_s, float) * 1e9).astype(np.int64)


def gps_fixes(epochs) -> list[dict]:
    """GpsFix fields (with ``t_utc_ns``) of each epoch's NMEA sentences, decoded as gps_reader decodes them.

    One decoder runs over the whole stream (the date carries over between
    epochs as in the reader); the simulator knows where each epoch ends, so
    each is flushed at its end instead of waiting for the next one.
    """
    decoder = NmeaDecoder()
    out = []
    for ep in epochs:
        fixes = decoder.feed(b"".join(ep.sentences)) + decoder.flush()
        if len(fixes) != 1:
            raise RuntimeError(f"simulated GPS epoch at {ep.t_utc_ns} ns decoded into {len(fixes)} fixes")
        out.append(dict(fixes[0].fields, t_utc_ns=fixes[0].t_utc_ns))
    return out


def _windows_ns(sim: Simulation) -> list[dict]:
    """GPS condition intervals over the whole run, gaps filled with "absent"."""
    sc = sim.scenario
    edges = sorted({0.0, sim.duration_s, *[min(max(x, 0.0), sim.duration_s) for w in sc.gps.windows
                                            for x in (w.start_s, w.end_s)]})
    out = []
    for a, b in zip(edges, edges[1:]):
        if b <= a:
            continue
        kind = sc.gps_condition(0.5 * (a + b))
        if out and out[-1]["condition"] == kind:
            out[-1]["end_ns"] = int(_ns(sc, b))
        else:
            out.append({"condition": kind, "start_ns": int(_ns(sc, a)), "end_ns": int(_ns(sc, b))})
    return out


def metadata_records(sim: Simulation) -> dict[str, list[dict[str, str]]]:
    """The metadata records of a batch file (name -> records of string -> string)."""
    sc = sim.scenario
    sess = {"software": f"d2s2-nav {software_version()}", "producer": "device-sim batch", "scenario": sc.name,
            "seed": str(sim.seed), "start_time_ns": str(sc.start_ns), "start_utc": sc.utc,
            "duration_s": repr(sim.duration_s), "units": "unit1", "config": json.dumps(sc.raw, sort_keys=True)}
    imu = sim.imu
    devices = [
        {"device": "imu", "port": "sim", "baud": str(sc.imu.baud), "format": sc.imu.format,
         "rate_hz": repr(sc.imu.rate_hz), "clock_ppm": repr(sc.imu.clock_ppm),
         "calibration": json.dumps(imu.calibration.to_dict()), "errors": json.dumps(imu.errors)},
        {"device": "compass", "port": "sim", "baud": str(sc.compass.baud), "format": "os5000-$C",
         "rate_hz": repr(sc.compass.rate_hz), "axes": "forward-left-up", "mag_unit": "mG"},
        {"device": "gps", "port": "sim", "baud": str(sc.gps.baud), "format": "nmea",
         "rate_hz": repr(sc.gps.rate_hz), "talker": sc.gps.talker, "gst": str(sc.gps.gst).lower()},
    ]
    end = sim.duration_s
    dist = [{"start_ns": int(_ns(sc, w.start_s)), "end_ns": int(_ns(sc, min(w.end_s, end))),
             "strength_ut": w.strength_ut} for w in sc.magnetic.disturbances if w.start_s < end]
    blunders = [{"start_ns": int(_ns(sc, b.start_s)), "end_ns": int(_ns(sc, b.end_s)),
                 "offset_n_m": b.offset_ne_m[0], "offset_e_m": b.offset_ne_m[1],
                 "magnitude_m": math.hypot(*b.offset_ne_m)} for b in sim.blunders]
    scen = {"name": sc.name, "seed": str(sim.seed), "start_ns": str(sc.start_ns),
            "end_ns": str(int(_ns(sc, end))), "duration_s": repr(end),
            "start": json.dumps({"lat_deg": sc.lat_deg, "lon_deg": sc.lon_deg, "h_m": sc.h_m,
                                 "heading_deg": sc.heading_deg}),
            "declination_deg": repr(sc.magnetic.declination_deg),
            "gps_windows": json.dumps(_windows_ns(sim)), "blunders": json.dumps(blunders),
            "mag_disturbances": json.dumps(dist)}
    return {"session": [sess], "device": devices, "scenario": [scen]}


def messages(sim: Simulation, *, raw: bool = False, prefix: str = "d2s2", unit: str = "unit1"):
    """Every (topic, message) of the batch file, in ``t_ns`` order."""
    sc = sim.scenario
    out: list[tuple[int, int, str, object]] = []
    seq = {k: 0 for k in ("imu", "compass", "gps", "truth", "raw_imu", "raw_compass", "raw_gps")}
    topic = {d: keys.sensor(prefix, unit, d) for d in ("imu", "compass", "gps")}
    raw_topic = {d: keys.raw(prefix, unit, d) for d in ("imu", "compass", "gps")}
    truth_topic = keys.truth(prefix, unit)

    def add(kind, t, tp, msg):
        out.append((int(t), len(out), tp, msg))

    # IMU
    imu = sim.imu
    idx = np.flatnonzero(imu.sent)
    acc, gyr, mag = SiTables(imu.calibration).convert(imu.counts[idx])
    has_mag = imu.calibration.has("mag")
    t_ns, t_rx = _ns(sc, imu.t_s[idx]), _ns(sc, imu.t_rx_s[idx])
    counts = imu.counts[idx][:, imu.active_idx].tolist()
    acc_l, gyr_l, mag_l = acc.tolist(), gyr.tolist(), mag.tolist()
    frames = imu.frames() if raw else None
    for j, i in enumerate(idx.tolist()):
        add("imu", t_ns[j], topic["imu"], ImuSample(
            v=1, unit=unit, src=SRC["imu"], seq=seq["imu"], t_ns=int(t_ns[j]), t_rx_ns=int(t_rx[j]),
            count=int(imu.count[i]), accel_mps2=acc_l[j], gyro_radps=gyr_l[j],
            mag_ut=mag_l[j] if has_mag else None, raw=counts[j], temp_c=None))
        seq["imu"] += 1
        if raw:
            add("raw", t_rx[j], raw_topic["imu"], RawChunk(v=1, unit=unit, src=SRC["imu"], seq=seq["raw_imu"],
                                                           t_ns=int(t_rx[j]), t_rx_ns=int(t_rx[j]), device="imu",
                                                           data=frames[j]))
            seq["raw_imu"] += 1
    # compass
    cp = sim.compass
    ct, crx = _ns(sc, cp.t_s), _ns(sc, cp.t_rx_s)
    b = np.array(os5000.TO_BODY)
    for i in range(cp.t_s.size):
        add("compass", ct[i], topic["compass"], CompassSample(
            v=1, unit=unit, src=SRC["compass"], seq=seq["compass"], t_ns=int(ct[i]), t_rx_ns=int(crx[i]),
            heading_deg=float(cp.heading_deg[i]), true_north=False, pitch_deg=float(cp.pitch_deg[i]),
            roll_deg=float(cp.roll_deg[i]), temp_c=float(cp.temp_c[i]),
            mag_ut=(cp.mag_mg[i] * b * os5000.UT_PER_MILLIGAUSS).tolist(),
            accel_mps2=(cp.accel_g[i] * b * STANDARD_GRAVITY_MPS2).tolist()))
        seq["compass"] += 1
        if raw:
            add("raw", crx[i], raw_topic["compass"], RawChunk(
                v=1, unit=unit, src=SRC["compass"], seq=seq["raw_compass"], t_ns=int(crx[i]), t_rx_ns=int(crx[i]),
                device="compass", data=cp.sentences[i]))
            seq["raw_compass"] += 1
    # GPS
    for ep, fields in zip(sim.gps, gps_fixes(sim.gps)):
        rx = _ns(sc, ep.t_rx_s)
        add("gps", ep.t_utc_ns, topic["gps"], GpsFix(v=1, unit=unit, src=SRC["gps"], seq=seq["gps"],
                                                     t_ns=int(ep.t_utc_ns), t_rx_ns=int(rx[-1]), **fields))
        seq["gps"] += 1
        if raw:
            for s, r in zip(ep.sentences, rx.tolist()):
                add("raw", r, raw_topic["gps"], RawChunk(v=1, unit=unit, src=SRC["gps"], seq=seq["raw_gps"],
                                                         t_ns=int(r), t_rx_ns=int(r), device="gps", data=s))
                seq["raw_gps"] += 1
    # truth: 10 Hz and every GPS epoch
    t_truth = np.unique(np.round(np.concatenate([np.arange(0.0, sim.duration_s + 1e-9, 1.0 / TRUTH_HZ),
                                                 [ep.t_s for ep in sim.gps]]), 9))
    st = sim.trajectory.state(t_truth)
    blunder_at = np.zeros(t_truth.size, bool)
    for bl in sim.blunders:
        blunder_at |= (t_truth >= bl.start_s) & (t_truth < bl.end_s)
    _, disturbed = disturbance_n(sc, t_truth, st.dist_m, sim.seed)
    tt = _ns(sc, t_truth)
    roll, pitch, yaw = np.degrees(st.roll_rad), np.degrees(st.pitch_rad), st.yaw_deg
    lat, lon, v = st.lat_deg.tolist(), st.lon_deg.tolist(), st.v_n.tolist()
    for i in range(t_truth.size):
        add("truth", tt[i], truth_topic, Truth(
            v=1, unit=unit, src=SRC["truth"], seq=seq["truth"], t_ns=int(tt[i]), lat_deg=lat[i], lon_deg=lon[i],
            h_m=float(st.h_m[i]), vel_ned_mps=v[i], roll_deg=float(roll[i]), pitch_deg=float(pitch[i]),
            yaw_deg=float(yaw[i]), dist_m=float(st.dist_m[i]), gps=sc.gps_condition(float(t_truth[i])),
            blunder=bool(blunder_at[i]), mag_disturbed=bool(disturbed[i])))
        seq["truth"] += 1
    out.sort(key=lambda item: (item[0], item[1]))
    return [(tp, msg) for _, _, tp, msg in out]


def write_batch(scenario: str, seed: int, outdir, *, duration_s: float | None = None, raw: bool = False,
                prefix: str = "d2s2", unit: str = "unit1") -> Path:
    """Simulate ``scenario`` (name or path) with ``seed`` and write ``OUTDIR/<name>-s<seed>.mcap``.

    Returns the path of the file. Deterministic for a given scenario, seed and duration.
    """
    sc = scenario_mod.load(scenario)
    sim = simulate(sc, seed, duration_s)
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / f"{sc.name}-s{seed}.mcap"
    tmp = path.with_name(path.name + ".part")
    with BusMcapWriter(tmp) as writer:
        for name, records in metadata_records(sim).items():
            for rec in records:
                if name == "session":
                    rec = dict(rec, units=unit)
                writer.add_metadata(name, rec)
        for tp, msg in messages(sim, raw=raw, prefix=prefix, unit=unit):
            writer.write(tp, msg, publish_time_ns=getattr(msg, "t_rx_ns", msg.t_ns))
    tmp.replace(path)
    return path
