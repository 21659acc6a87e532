"""A small reference strapdown integrator that checks the simulator's ideal IMU output.

Not the product's mechanization (that is services/fusion): a deliberately
plain, high-order integrator of the WGS-84 navigation equations in NED, used
to prove that the truth and the ideal samples are physically consistent::

    dq/dt   = 1/2 q (x) [0, omega_nb_b],  omega_nb_b = omega_ib_b - C_bn (omega_ie_n + omega_en_n)
    dv_n/dt = C_nb f_b - (2 omega_ie_n + omega_en_n) x v_n + g_n
    dlat/dt = v_N / (R_N + h),  dlon/dt = v_E / ((R_E + h) cos lat),  dh/dt = -v_D

The samples are instantaneous values at equally spaced instants (see
:mod:`simulator.truth`), so classical RK4 is applied over two sample intervals
with samples k, k+1, k+2 as the start, middle and end of the step.

The switches drop one physical term at a time so a test can show that the
check fails without it.
"""

from __future__ import annotations

import math

import numpy as np

import geodesy


def _quat_mul(p, q):
    a1, b1, c1, d1 = p
    a2, b2, c2, d2 = q
    return np.array([a1 * a2 - b1 * b2 - c1 * c2 - d1 * d2,
                     a1 * b2 + b1 * a2 + c1 * d2 - d1 * c2,
                     a1 * c2 - b1 * d2 + c1 * a2 + d1 * b2,
                     a1 * d2 + b1 * c2 - c1 * b2 + d1 * a2])


def quat_to_C(q) -> np.ndarray:
    """Unit quaternion (scalar first, body -> nav) -> ``C_nb``."""
    a, b, c, d = q
    return np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                     [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                     [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])


def C_to_quat(C) -> np.ndarray:
    """``C_nb`` -> unit quaternion (scalar first)."""
    tr = np.trace(C)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (C[2, 1] - C[1, 2]) / s, (C[0, 2] - C[2, 0]) / s, (C[1, 0] - C[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(C)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + C[i, i] - C[j, j] - C[k, k])
        q = np.empty(4)
        q[0] = (C[k, j] - C[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (C[j, i] + C[i, j]) / s
        q[1 + k] = (C[k, i] + C[i, k]) / s
    return q / np.linalg.norm(q)


def integrate(lat_rad: float, lon_rad: float, h_m: float, v_n, C_nb, f_b: np.ndarray, omega_ib_b: np.ndarray,
              dt_s: float, *, earth_rate: bool = True, transport_rate: bool = True, coriolis: bool = True,
              gravity_height: bool = True) -> dict[str, np.ndarray]:
    """Integrate ideal samples from an initial state.

    Parameters
    ----------
    lat_rad, lon_rad, h_m, v_n, C_nb
        State at the instant of sample 0.
    f_b, omega_ib_b : ndarray, shape (N, 3)
        Instantaneous specific force (m/s^2) and angular rate (rad/s) at
        ``t_k = k * dt_s``; N odd so the last RK4 step ends on a sample.

    Returns
    -------
    dict
        ``lat_rad``, ``lon_rad``, ``h_m`` (shape (N//2 + 1,)), ``v_n`` and
        ``C_nb`` at samples 0, 2, 4, ...
    """
    def deriv(x, f, w):
        q, v, lat, h = x[0:4], x[4:7], x[7], x[9]
        C = quat_to_C(q)
        w_ie = geodesy.omega_ie_n_radps(lat) if earth_rate else np.zeros(3)
        w_en = geodesy.omega_en_n_radps(lat, h, v) if transport_rate else np.zeros(3)
        w_nb = w - C.T @ (w_ie + w_en)
        dq = 0.5 * _quat_mul(q, np.array([0.0, *w_nb]))
        g = geodesy.gravity_n_mps2(lat, h if gravity_height else 0.0)
        dv = C @ f + g - (np.cross(2.0 * w_ie + w_en, v) if coriolis else 0.0)
        r_n, r_e = geodesy.radii_m(lat)
        return np.concatenate([dq, dv, [v[0] / (r_n + h), v[1] / ((r_e + h) * math.cos(lat)), -v[2]]])

    x = np.concatenate([C_to_quat(np.asarray(C_nb, float)), np.asarray(v_n, float), [lat_rad, lon_rad, h_m]])
    n = len(f_b)
    steps = (n - 1) // 2
    out = np.empty((steps + 1, 10))
    out[0] = x
    h2 = 2.0 * dt_s
    for s in range(steps):
        k0 = 2 * s
        k1 = deriv(x, f_b[k0], omega_ib_b[k0])
        k2 = deriv(x + 0.5 * h2 * k1, f_b[k0 + 1], omega_ib_b[k0 + 1])
        k3 = deriv(x + 0.5 * h2 * k2, f_b[k0 + 1], omega_ib_b[k0 + 1])
        k4 = deriv(x + h2 * k3, f_b[k0 + 2], omega_ib_b[k0 + 2])
        x = x + h2 / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[0:4] /= np.linalg.norm(x[0:4])
        out[s + 1] = x
    return {"lat_rad": out[:, 7], "lon_rad": out[:, 8], "h_m": out[:, 9], "v_n": out[:, 4:7],
            "C_nb": np.array([quat_to_C(q) for q in out[:, 0:4]])}
