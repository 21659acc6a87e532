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
from geodesy import local_ne_m


@dataclass
class Tracks:
    """Arrays loaded from one or more MCAP files; times in ns, angles in degrees."""

    truth: np.ndarray   # (n, 7): t_ns, lat, lon, h, dist_m, gps_good, blunder
    gps: np.ndarray     # (n, 3): t_ns, lat, lon   (fixes with fix > 0)
    nav: dict[str, np.ndarray]  # source -> (n, 7): t_ns, lat, lon, h, sigma_n, sigma_e, sigma_d
    modes: dict[str, list[str]]


def load(*paths: Path) -> Tracks:
    truth, gps = [], []
    nav: dict[str, list] = {"fused": [], "ins": [], "smoothed": []}
    modes: dict[str, list[str]] = {"fused": [], "ins": [], "smoothed": []}
    for path in paths:
        for rec in iter_records(path):
            try:
                key = keys.parse(rec.topic)
            except ValueError:
                continue
            if key.kind == "truth":
                m = codec.decode(Truth, rec.data)
                truth.append((m.t_ns, m.lat_deg, m.lon_deg, m.h_m, m.dist_m, m.gps == "good", m.blunder))
            elif key.kind == "sensor" and key.name == "gps":
                m = codec.decode(GpsFix, rec.data)
                if m.fix and m.lat_deg is not None and m.lon_deg is not None:
                    gps.append((m.t_ns, m.lat_deg, m.lon_deg))
            elif key.kind == "nav" and key.name in nav:
                m = codec.decode(NavState, rec.data)
                if m.mode != "initializing" and m.lat_deg is not None:
                    nav[key.name].append((m.t_ns, m.lat_deg, m.lon_deg, m.h_m or 0.0, *m.pos_std_ned_m))
                    modes[key.name].append(m.mode)
    as_array = lambda rows, width: np.array(sorted(rows), dtype=float).reshape(-1, width)  # noqa: E731
    return Tracks(as_array(truth, 7), as_array(gps, 3), {k: as_array(v, 7) for k, v in nav.items()}, modes)


def yaw_error_rms_deg(recording: Path, output: Path, name: str) -> float | None:
    """RMS of ``nav/{name}``'s yaw in ``output`` against the truth's yaw in ``recording``, degrees
    (wrapped; states before alignment left out)."""
    truth, track = [], []
    for path, want in ((recording, "truth"), (output, "nav")):
        for rec in iter_records(path):
            try:
                key = keys.parse(rec.topic)
            except ValueError:
                continue
            if key.kind == "truth" and want == "truth":
                m = codec.decode(Truth, rec.data)
                truth.append((m.t_ns, m.yaw_deg))
            elif key.kind == "nav" and want == "nav" and key.name == name:
                m = codec.decode(NavState, rec.data)
                if m.mode != "initializing" and m.yaw_deg is not None:
                    track.append((m.t_ns, m.yaw_deg))
    if len(truth) < 2 or not track:
        return None
    truth, track = np.array(sorted(truth), float), np.array(sorted(track), float)
    true_yaw = np.unwrap(np.radians(truth[:, 1]))
    err = (np.radians(track[:, 1]) - np.interp(track[:, 0], truth[:, 0], true_yaw) + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.sqrt(np.mean(err ** 2))))


def ned_errors(track: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """North, east (and down, when the track has heights) error of each track point against the truth.

    ``track`` rows are (t_ns, lat, lon[, h, ...]); the truth is interpolated
    linearly in time (held at its ends).
    """
    lat0, lon0 = float(truth[0, 1]), float(truth[0, 2])
    n_t, e_t = local_ne_m(np.interp(track[:, 0], truth[:, 0], truth[:, 1]),
                          np.interp(track[:, 0], truth[:, 0], truth[:, 2]), lat0, lon0)
    n, e = local_ne_m(track[:, 1], track[:, 2], lat0, lon0)
    down = -(track[:, 3] - np.interp(track[:, 0], truth[:, 0], truth[:, 3])) if track.shape[1] > 3 else None
    return n - n_t, e - e_t, down


def horizontal_error_m(track: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) of each track point inside the truth's time span from the truth."""
    if len(track) == 0 or len(truth) < 2:
        return np.zeros(0)
    track = track[(track[:, 0] >= truth[0, 0]) & (track[:, 0] <= truth[-1, 0])]
    north, east, _ = ned_errors(track, truth)
    return np.hypot(north, east)


def error_stats(track: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    err = horizontal_error_m(track, truth)
    if len(err) == 0:
        return {"n": 0, "rms_m": None, "max_m": None, "end_m": None}
    return {"n": int(len(err)), "rms_m": float(np.sqrt(np.mean(err ** 2))), "max_m": float(err.max()),
            "end_m": float(err[-1])}
