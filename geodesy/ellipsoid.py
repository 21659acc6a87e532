"""WGS-84 ellipsoid: defining constants, radii of curvature, normal gravity, Earth and transport rates.

Every function takes Python floats (and returns floats or shape (3,) arrays)
or numpy arrays of any broadcastable shape ``S`` (and returns arrays of shape
``S`` or ``S + (3,)``); see :mod:`geodesy.ops`.

References
----------
NIMA TR8350.2, "Department of Defense World Geodetic System 1984", 3rd ed., 2000
(table 3.1 defining parameters, table 3.4 normal gravity, eq. 4-1 Somigliana, eq. 4-3 height term).
P. D. Groves, "Principles of GNSS, Inertial, and Multisensor Integrated
Navigation Systems", 2nd ed., Artech House, 2013 (eqs. 2.105-2.106 radii, 2.123 Earth rate
in NED, 2.133-2.134 normal gravity, 5.44 transport rate).
"""

from __future__ import annotations

import numpy as np

from .ops import ops_for

A_M = 6378137.0                   # semi-major axis
F = 1.0 / 298.257223563           # flattening
B_M = A_M * (1.0 - F)             # semi-minor axis
E2 = F * (2.0 - F)                # first eccentricity squared
OMEGA_IE_RADPS = 7.292115e-5      # Earth rotation rate
GM_M3PS2 = 3.986004418e14         # gravitational constant (with the atmosphere)
GAMMA_E_MPS2 = 9.7803253359       # normal gravity at the equator
GAMMA_P_MPS2 = 9.8321849378       # normal gravity at the poles
K_SOMIGLIANA = (B_M * GAMMA_P_MPS2) / (A_M * GAMMA_E_MPS2) - 1.0
M_RATIO = OMEGA_IE_RADPS ** 2 * A_M ** 2 * B_M / GM_M3PS2


def radii_m(lat_rad):
    """Meridian (north-south) and transverse (east-west, prime vertical) radii of curvature.

    Returns
    -------
    r_n_m, r_e_m : float or ndarray, shape of ``lat_rad``
    """
    ops = ops_for(lat_rad)
    s2 = ops.sin(lat_rad) ** 2
    d = 1.0 - E2 * s2
    return A_M * (1.0 - E2) / d ** 1.5, A_M / ops.sqrt(d)


def gravity_mps2(lat_rad, h_m):
    """Magnitude of normal gravity at geodetic latitude and ellipsoidal height (Somigliana, free-air term).

    Points down in NED: ``g_n = [0, 0, gravity_mps2(lat, h)]``.
    """
    ops = ops_for(lat_rad, h_m)
    s2 = ops.sin(lat_rad) ** 2
    g0 = GAMMA_E_MPS2 * (1.0 + K_SOMIGLIANA * s2) / ops.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A_M * (1.0 + F + M_RATIO - 2.0 * F * s2) * h_m + 3.0 * h_m ** 2 / A_M ** 2)


def gravity_n_mps2(lat_rad, h_m):
    """Normal gravity vector in NED, shape ``S + (3,)``."""
    ops = ops_for(lat_rad, h_m)
    return ops.vec(0.0, 0.0, gravity_mps2(lat_rad, h_m))


def omega_ie_n_radps(lat_rad):
    """Earth rotation rate resolved in NED, shape ``S + (3,)``."""
    ops = ops_for(lat_rad)
    lat_rad = ops.asarray(lat_rad)
    return ops.vec(OMEGA_IE_RADPS * ops.cos(lat_rad), 0.0, OMEGA_IE_RADPS * -ops.sin(lat_rad))


def omega_en_n_radps(lat_rad, h_m, v_n_mps):
    """Transport rate (rotation of NED over the ellipsoid for velocity ``v_n_mps``, shape ``S + (3,)``) in NED."""
    ops = ops_for(lat_rad, h_m)
    v_n_mps = np.asarray(v_n_mps, dtype=float)
    r_n, r_e = radii_m(lat_rad)
    v_north, v_east = v_n_mps[..., 0], v_n_mps[..., 1]
    return ops.vec(v_east / (r_e + h_m), -v_north / (r_n + h_m), -v_east * ops.tan(lat_rad) / (r_e + h_m))
