"""Positions between frames: geodetic (lat, lon, h) <-> ECEF <-> a reference point's local NED.

Shapes: scalars give shape (3,) vectors and (3, 3) matrices; arrays of shape
``S`` give ``S + (3,)`` and ``S + (3, 3)``; ECEF and NED inputs have a last
axis of 3. Radians inside; :func:`local_ne_m` takes degrees, because its
callers (plots, reports, benchmark errors) hold positions as they are on the
bus.

References
----------
P. D. Groves, "Principles of GNSS, Inertial, and Multisensor Integrated
Navigation Systems", 2nd ed., 2013, eqs. 2.112 (geodetic to ECEF), 2.113-2.117
(ECEF to geodetic, iterated), 2.150 (``C_en``).
"""

from __future__ import annotations

import numpy as np

from .ellipsoid import A_M, E2, radii_m
from .ops import ops_for

_ECEF_TO_LLA_ITERATIONS = 6   # from the spherical start: 1e-15 rad after 4 at walking heights, 6 leaves margin


def lla_to_ecef_m(lat_rad, lon_rad, h_m):
    """Geodetic latitude, longitude (rad) and ellipsoidal height (m) -> ECEF position, m."""
    ops = ops_for(lat_rad, lon_rad, h_m)
    _, r_e = radii_m(lat_rad)
    cos_lat = ops.cos(lat_rad)
    return ops.vec((r_e + h_m) * cos_lat * ops.cos(lon_rad),
                   (r_e + h_m) * cos_lat * ops.sin(lon_rad),
                   (r_e * (1.0 - E2) + h_m) * ops.sin(lat_rad))


def ecef_to_lla(r_e_m):
    """ECEF position (m, last axis 3) -> geodetic ``(lat_rad, lon_rad, h_m)``.

    Fixed-point iteration on latitude from a spherical start, with the height
    ``h = p cos(lat) + z sin(lat) - a sqrt(1 - e^2 sin^2(lat))`` that holds at
    every latitude, the poles included. Undefined at the centre of the Earth.
    """
    r_e_m = np.asarray(r_e_m, dtype=float)
    if r_e_m.ndim == 1:
        x, y, z = (float(c) for c in r_e_m)
    else:
        x, y, z = r_e_m[..., 0], r_e_m[..., 1], r_e_m[..., 2]
    ops = ops_for(x, y, z)
    lon = ops.atan2(y, x)
    p = ops.hypot(x, y)
    lat = ops.atan2(z, p * (1.0 - E2))
    for _ in range(_ECEF_TO_LLA_ITERATIONS):
        _, r_e = radii_m(lat)
        h = _height_m(ops, p, z, lat)
        lat = ops.atan2(z, p * (1.0 - E2 * r_e / (r_e + h)))
    return lat, lon, _height_m(ops, p, z, lat)


def _height_m(ops, p_m, z_m, lat_rad):
    s = ops.sin(lat_rad)
    return p_m * ops.cos(lat_rad) + z_m * s - A_M * ops.sqrt(1.0 - E2 * s * s)


def C_en(lat_rad, lon_rad):
    """Rotation from the NED frame at (lat, lon) to ECEF: ``r_e = C_en @ r_n``."""
    ops = ops_for(lat_rad, lon_rad)
    sl, cl = ops.sin(lat_rad), ops.cos(lat_rad)
    so, co = ops.sin(lon_rad), ops.cos(lon_rad)
    return ops.mat((-sl * co, -so, -cl * co),
                   (-sl * so, co, -cl * so),
                   (cl, 0.0, -sl))


def _rotate(C, v, transpose: bool = False) -> np.ndarray:
    """``C @ v`` (or ``C.T @ v``) over the leading axes, broadcast."""
    if transpose:
        C = np.swapaxes(C, -1, -2)
    return (C @ np.asarray(v, dtype=float)[..., None])[..., 0]


def ecef_to_ned_m(r_e_m, lat0_rad, lon0_rad, h0_m):
    """ECEF position -> position relative to the reference point, in the reference's NED, m."""
    d_e = np.asarray(r_e_m, dtype=float) - lla_to_ecef_m(lat0_rad, lon0_rad, h0_m)
    return _rotate(C_en(lat0_rad, lon0_rad), d_e, transpose=True)


def ned_to_ecef_m(ned_m, lat0_rad, lon0_rad, h0_m):
    """Inverse of :func:`ecef_to_ned_m`."""
    return lla_to_ecef_m(lat0_rad, lon0_rad, h0_m) + _rotate(C_en(lat0_rad, lon0_rad), ned_m)


def lla_to_ned_m(lat_rad, lon_rad, h_m, lat0_rad, lon0_rad, h0_m):
    """Geodetic position -> position relative to a reference point, resolved in the reference's NED, m."""
    return ecef_to_ned_m(lla_to_ecef_m(lat_rad, lon_rad, h_m), lat0_rad, lon0_rad, h0_m)


def ned_to_lla(ned_m, lat0_rad, lon0_rad, h0_m):
    """Inverse of :func:`lla_to_ned_m`: ``(lat_rad, lon_rad, h_m)``."""
    return ecef_to_lla(ned_to_ecef_m(ned_m, lat0_rad, lon0_rad, h0_m))


def local_ne_m(lat_deg, lon_deg, lat0_deg, lon0_deg):
    """North and east offsets (m) of points from a reference point, both on the ellipsoid (h = 0).

    The north and east components, in the reference's NED, of the straight
    line from the reference to each point: exact (what ``pymap3d.geodetic2ned``
    gives, to a few nanometres); the down component, dropped, is the Earth's
    curvature (0.7 m at 3 km). Heights are ignored: a height difference ``dh``
    moves the offsets by ``dh * distance / R`` (1.6 mm for 10 m at 1 km).

    Returns
    -------
    north_m, east_m : ndarray, shape of the broadcast inputs
    """
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    ned = lla_to_ned_m(lat, lon, np.zeros_like(lat), np.radians(float(lat0_deg)), np.radians(float(lon0_deg)), 0.0)
    return ned[..., 0], ned[..., 1]
