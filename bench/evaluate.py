"""Compare tracks with the simulator's truth: loading from MCAP, interpolation, horizontal errors.

Shared by the demo summary and the benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus_schema import codec, keys
from bus_schema.mcap import iter_records
from bus_schema.messages import GpsFix, NavState, Truth
from services.fusion.earth import local_ne_m


@dataclass
class Tracks:
    """Arrays loaded from one or more MCAP files; times in ns, angles in degrees."""

    truth: np.ndarray   # (n, 6): t_ns, lat, lon, h, dist_m, gps_good
    gps: np.ndarray     # (n, 3): t_ns, lat, lon   (fixes with fix > 0)
    nav: dict[str, np.ndarray]  # source -> (n, 6): t_ns, lat, lon, h, sigma_n, sigma_e
    modes: dict[str, list[str]]


def load(*paths: Path) -> Tracks:
    truth, gps = [], []
    nav: dict[str, list] = {"fused": [], "ins": []}
    modes: dict[str, list[str]] = {"fused": [], "ins": []}
    for path in paths:
        for rec in iter_records(path):
            try:
                key = keys.parse(rec.topic)
            except ValueError:
                continue
            if key.kind == "truth":
                m = codec.decode(Truth, rec.data)
                truth.append((m.t_ns, m.lat_deg, m.lon_deg, m.h_m, m.dist_m, m.gps == "good"))
            elif key.kind == "sensor" and key.name == "gps":
                m = codec.decode(GpsFix, rec.data)
                if m.fix and m.lat_deg is not None and m.lon_deg is not None:
                    gps.append((m.t_ns, m.lat_deg, m.lon_deg))
            elif key.kind == "nav" and key.name in nav:
                m = codec.decode(NavState, rec.data)
                if m.mode != "initializing" and m.lat_deg is not None:
                    nav[key.name].append((m.t_ns, m.lat_deg, m.lon_deg, m.h_m or 0.0, *m.pos_std_ned_m[:2]))
                    modes[key.name].append(m.mode)
    as_array = lambda rows, width: np.array(sorted(rows), dtype=float).reshape(-1, width)  # noqa: E731
    return Tracks(as_array(truth, 6), as_array(gps, 3), {k: as_array(v, 6) for k, v in nav.items()}, modes)


def horizontal_error_m(track: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) of each track point (t_ns, lat, lon, ...) from the interpolated truth."""
    if len(track) == 0 or len(truth) < 2:
        return np.zeros(0)
    inside = (track[:, 0] >= truth[0, 0]) & (track[:, 0] <= truth[-1, 0])
    track = track[inside]
    lat = np.interp(track[:, 0], truth[:, 0], truth[:, 1])
    lon = np.interp(track[:, 0], truth[:, 0], truth[:, 2])
    lat0, lon0 = float(truth[0, 1]), float(truth[0, 2])
    n_t, e_t = local_ne_m(lat, lon, lat0, lon0)
    n, e = local_ne_m(track[:, 1], track[:, 2], lat0, lon0)
    return np.hypot(n - n_t, e - e_t)


def error_stats(track: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    err = horizontal_error_m(track, truth)
    if len(err) == 0:
        return {"n": 0, "rms_m": None, "max_m": None, "end_m": None}
    return {"n": int(len(err)), "rms_m": float(np.sqrt(np.mean(err ** 2))), "max_m": float(err.max()),
            "end_m": float(err[-1])}
