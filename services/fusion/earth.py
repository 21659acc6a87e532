"""WGS-84 earth model: radii of curvature, normal gravity, Earth and transport rates, frames.

Notation for the whole fusion package (pyins style):

- ``vec_a`` is a vector resolved in frame ``a``; frames are ``i`` (inertial),
  ``e`` (ECEF), ``n`` (local NED), ``b`` (body: x forward, y right, z down).
- ``C_ab`` rotates frame ``b`` into ``a``: ``f_n = C_nb @ f_b`` (inner letters cancel).
- ``omega_ab_c`` is the angular rate of frame ``b`` relative to ``a`` resolved in ``c``.
- SI units and radians inside; degrees only at the edges, with ``_deg`` names.

References
----------
NIMA TR8350.2, "Department of Defense World Geodetic System 1984", 3rd ed., 2000.
P. D. Groves, "Principles of GNSS, Inertial, and Multisensor Integrated
Navigation Systems", 2nd ed., Artech House, 2013 (eqs. 2.105-2.106, 2.132-2.141, 5.44).
"""

from __future__ import annotations

import math

import numpy as np

A_M = 6378137.0                   # semi-major axis
F = 1.0 / 298.257223563           # flattening
B_M = A_M * (1.0 - F)             # semi-minor axis
E2 = F * (2.0 - F)                # first eccentricity squared
OMEGA_IE_RADPS = 7.292115e-5      # Earth rotation rate
GM_M3PS2 = 3.986004418e14         # gravitational constant
GAMMA_E_MPS2 = 9.7803253359       # normal gravity at the equator
GAMMA_P_MPS2 = 9.8321849378       # normal gravity at the poles
K_SOMIGLIANA = (B_M * GAMMA_P_MPS2) / (A_M * GAMMA_E_MPS2) - 1.0
M_RATIO = OMEGA_IE_RADPS ** 2 * A_M ** 2 * B_M / GM_M3PS2


def radii(lat_rad: float) -> tuple[float, float]:
    """Meridian (north-south) and transverse (east-west) radii of curvature, m."""
    s2 = math.sin(lat_rad) ** 2
    d = 1.0 - E2 * s2
    r_n = A_M * (1.0 - E2) / d ** 1.5
    r_e = A_M / math.sqrt(d)
    return r_n, r_e


def gravity(lat_rad: float, h_m: float) -> float:
    """Magnitude of normal gravity (Somigliana with the free-air height term), m/s^2.

    Points down in NED: ``g_n = [0, 0, gravity(lat, h)]``.
    """
    s2 = math.sin(lat_rad) ** 2
    g0 = GAMMA_E_MPS2 * (1.0 + K_SOMIGLIANA * s2) / math.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A_M * (1.0 + F + M_RATIO - 2.0 * F * s2) * h_m + 3.0 * h_m ** 2 / A_M ** 2)


def gravity_n(lat_rad: float, h_m: float) -> np.ndarray:
    """Normal gravity vector in NED, shape (3,)."""
    return np.array([0.0, 0.0, gravity(lat_rad, h_m)])


def omega_ie_n(lat_rad: float) -> np.ndarray:
    """Earth rotation rate resolved in NED, rad/s, shape (3,)."""
    return OMEGA_IE_RADPS * np.array([math.cos(lat_rad), 0.0, -math.sin(lat_rad)])


def omega_en_n(lat_rad: float, h_m: float, v_n: np.ndarray) -> np.ndarray:
    """Transport rate (rotation of NED over the ellipsoid) resolved in NED, rad/s, shape (3,)."""
    r_n, r_e = radii(lat_rad)
    return np.array([
        v_n[1] / (r_e + h_m),
        -v_n[0] / (r_n + h_m),
        -v_n[1] * math.tan(lat_rad) / (r_e + h_m),
    ])


def lla_to_ecef(lat_rad: float, lon_rad: float, h_m: float) -> np.ndarray:
    """Geodetic latitude, longitude, ellipsoidal height -> ECEF position, m."""
    _, r_e = radii(lat_rad)
    cl, sl = math.cos(lat_rad), math.sin(lat_rad)
    return np.array([(r_e + h_m) * cl * math.cos(lon_rad),
                     (r_e + h_m) * cl * math.sin(lon_rad),
                     (r_e * (1.0 - E2) + h_m) * sl])


def ecef_to_lla(r_e_m: np.ndarray) -> tuple[float, float, float]:
    """ECEF position -> geodetic (lat_rad, lon_rad, h_m), by Bowring's method with iteration."""
    x, y, z = (float(c) for c in r_e_m)
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - E2))
    for _ in range(6):
        _, r_e = radii(lat)
        h = p / math.cos(lat) - r_e if abs(lat) < math.radians(89.0) else z / math.sin(lat) - r_e * (1.0 - E2)
        lat = math.atan2(z, p * (1.0 - E2 * r_e / (r_e + h)))
    _, r_e = radii(lat)
    h = p / math.cos(lat) - r_e if abs(lat) < math.radians(89.0) else z / math.sin(lat) - r_e * (1.0 - E2)
    return lat, lon, h


def C_en(lat_rad: float, lon_rad: float) -> np.ndarray:
    """Rotation from NED to ECEF at (lat, lon), shape (3, 3)."""
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    so, co = math.sin(lon_rad), math.cos(lon_rad)
    return np.array([[-sl * co, -so, -cl * co],
                     [-sl * so, co, -cl * so],
                     [cl, 0.0, -sl]])


def lla_to_ned(lat_rad, lon_rad, h_m, lat0_rad, lon0_rad, h0_m) -> np.ndarray:
    """Position relative to a reference point, resolved in the reference's NED, m."""
    d_e = lla_to_ecef(lat_rad, lon_rad, h_m) - lla_to_ecef(lat0_rad, lon0_rad, h0_m)
    return C_en(lat0_rad, lon0_rad).T @ d_e


def ned_to_lla(ned_m, lat0_rad, lon0_rad, h0_m) -> tuple[float, float, float]:
    """Inverse of :func:`lla_to_ned`."""
    r_e = lla_to_ecef(lat0_rad, lon0_rad, h0_m) + C_en(lat0_rad, lon0_rad) @ np.asarray(ned_m, float)
    return ecef_to_lla(r_e)


def local_ne_m(lat_deg, lon_deg, lat0_deg: float, lon0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised small-area north/east offsets (m) of lat/lon arrays from a reference.

    Uses the radii at the reference; error below 1 mm over a few km, which is
    what error statistics and plots need.
    """
    r_n, r_e = radii(math.radians(lat0_deg))
    north = np.radians(np.asarray(lat_deg, float) - lat0_deg) * r_n
    east = np.radians(np.asarray(lon_deg, float) - lon0_deg) * r_e * math.cos(math.radians(lat0_deg))
    return north, east
