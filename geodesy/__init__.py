"""WGS-84 geodesy shared by fusion, the simulator, the exporters and the benchmarks.

One copy of the Earth model: :mod:`geodesy.ellipsoid` (defining constants,
radii of curvature, normal gravity, Earth and transport rates) and
:mod:`geodesy.frames` (geodetic <-> ECEF <-> local NED, north/east offsets).
Every function works on Python floats and on numpy arrays (:mod:`geodesy.ops`).

Notation, for this package and the code that uses it (fusion, simulator; pyins style):

- ``vec_a`` is a vector resolved in frame ``a``; frames are ``i`` (inertial),
  ``e`` (ECEF), ``n`` (local NED: north, east, down), ``b`` (body: x forward,
  y right, z down).
- ``C_ab`` rotates frame ``b`` into ``a``: ``f_n = C_nb @ f_b`` (inner letters cancel).
- ``omega_ab_c`` is the angular rate of frame ``b`` relative to ``a`` resolved in ``c``.
- Latitude is geodetic, height is above the ellipsoid. SI units and radians
  inside; degrees only at the edges. Units are in the names (``_m``, ``_rad``,
  ``_deg``, ``_mps``, ``_mps2``, ``_radps``).
"""

from .ellipsoid import (A_M, B_M, E2, F, GAMMA_E_MPS2, GAMMA_P_MPS2, GM_M3PS2, K_SOMIGLIANA, M_RATIO,
                        OMEGA_IE_RADPS, gravity_mps2, gravity_n_mps2, omega_en_n_radps, omega_ie_n_radps, radii_m)
from .frames import (C_en, ecef_to_lla, ecef_to_ned_m, lla_to_ecef_m, lla_to_ned_m, local_ne_m, ned_to_ecef_m,
                     ned_to_lla)

__all__ = ["A_M", "B_M", "E2", "F", "GAMMA_E_MPS2", "GAMMA_P_MPS2", "GM_M3PS2", "K_SOMIGLIANA", "M_RATIO",
           "OMEGA_IE_RADPS", "gravity_mps2", "gravity_n_mps2", "omega_en_n_radps", "omega_ie_n_radps", "radii_m",
           "C_en", "ecef_to_lla", "ecef_to_ned_m", "lla_to_ecef_m", "lla_to_ned_m", "local_ne_m", "ned_to_ecef_m",
           "ned_to_lla"]
