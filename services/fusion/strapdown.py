"""Strapdown mechanization in NED on the WGS-84 ellipsoid, with plain floats.

The per-sample update runs 100+ times a second and must leave room for the
filter, so it works on Python floats (no numpy temporaries). Attitude is the
quaternion ``q_nb`` (Hamilton, scalar first; ``C_nb`` from it), updated by
the body rotation vector ``alpha = omega_ib_b * dt`` (exact for a constant
rate, thesis eq. 4.35-4.36) and by the navigation-frame rotation
``zeta = (omega_ie_n + omega_en_n) * dt``. Velocity includes normal gravity
with height, Coriolis and transport-rate terms; position integrates
latitude, longitude and ellipsoidal height with the meridian and transverse
radii (trapezoidal in velocity).

The earth terms that depend on latitude and height only (radii, gravity,
Earth rate in NED) are refreshed every ``earth_every`` samples: they change
by parts in 1e9 per second at walking speed.

References
----------
P. D. Groves, "Principles of GNSS, Inertial, and Multisensor Integrated
Navigation Systems", 2nd ed., 2013, sec. 5.4 (local-navigation-frame mechanization).

Notation (frames, ``C_nb``, ``f_b``, ``v_n``, units): :mod:`geodesy`.
"""

from __future__ import annotations

import math

import numpy as np

import geodesy


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """Quaternion ``q_nb`` of the body with the given roll, pitch, yaw (ZYX)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def quat_to_dcm(a: float, b: float, c: float, d: float) -> np.ndarray:
    """``C_nb`` (3, 3) of the unit quaternion ``q_nb = (a, b, c, d)``."""
    return np.array([
        [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
        [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
        [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
    ])


def rotate_nav(a: float, b: float, c: float, d: float, phi_n, phi_e, phi_d) -> tuple[float, float, float, float]:
    """``q(phi) * q`` for a small navigation-frame rotation vector ``phi`` (rad), normalised."""
    px, py, pz = 0.5 * phi_n, 0.5 * phi_e, 0.5 * phi_d
    a, b, c, d = (a - px * b - py * c - pz * d,
                  b + px * a + py * d - pz * c,
                  c - px * d + py * a + pz * b,
                  d + px * c - py * b + pz * a)
    inv = 1.0 / math.sqrt(a * a + b * b + c * c + d * d)
    return a * inv, b * inv, c * inv, d * inv


def dcm_to_euler(C_nb: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of ``C_nb``; yaw in (-pi, pi]."""
    roll = math.atan2(C_nb[2, 1], C_nb[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, C_nb[2, 0])))
    yaw = math.atan2(C_nb[1, 0], C_nb[0, 0])
    return roll, pitch, yaw


def gap_travel_s(dt_s: float, tau_s: float) -> float:
    """How many seconds of the velocity before a gap of ``dt_s`` in the IMU's samples the walker is
    taken to have covered: the expected displacement of a velocity that decorrelates over ``tau_s``
    (first-order Gauss-Markov), ``tau (1 - exp(-dt / tau))``. About ``dt`` for a short gap, at most
    ``tau`` for a long one (0: stood still). Nothing measured the motion in the gap; a walker keeps
    going for a second, but over several turns and stops (a backyard of tight turns, real walk:
    2-3 s; the simulator's corridors: over 10 s)."""
    if tau_s <= 0.0:
        return 0.0
    return tau_s * -math.expm1(-dt_s / tau_s)


class Strapdown:
    """Navigation state (nominal) and its per-sample mechanization.

    Attributes
    ----------
    lat, lon : float
        Geodetic latitude and longitude, rad.
    h : float
        Ellipsoidal height, m.
    vn, ve, vd : float
        Velocity, NED, m/s.
    qa, qb, qc, qd : float
        Attitude quaternion ``q_nb``.
    ba : list of 3 float
        Accelerometer bias estimate, body, m/s^2 (subtracted from the samples).
    bg : list of 3 float
        Gyro bias estimate, body, rad/s.
    bg_hold : list of 3 (float or None), or None
        At rest, per axis, what the gyro reads there (Earth rate removed), used instead of ``bg``
        on the axes where it is not None: an undithered gyro at rest reads one count, whose
        difference from the bias is the same every sample, so the attitude integrates it as a
        rotation that is not there (``FusionEngine._zero_rate``). None: ``bg`` on every axis.
    """

    def __init__(self, lat_rad: float, lon_rad: float, h_m: float, v_n=(0.0, 0.0, 0.0),
                 rpy_rad=(0.0, 0.0, 0.0), earth_every: int = 10):
        self.lat, self.lon, self.h = float(lat_rad), float(lon_rad), float(h_m)
        self.vn, self.ve, self.vd = (float(v) for v in v_n)
        self.qa, self.qb, self.qc, self.qd = quat_from_euler(*rpy_rad)
        self.ba = [0.0, 0.0, 0.0]
        self.bg = [0.0, 0.0, 0.0]
        self.bg_hold: list[float | None] | None = None
        self.earth_every = int(earth_every)
        self._count = 0
        # The last bias-corrected specific force and rate in NED / body, for the filter.
        self.f_n = [0.0, 0.0, 0.0]
        self.dv_acc = [0.0, 0.0, 0.0]   # sum of f_n * dt since the filter last took it
        self.t_acc = 0.0
        self.refresh_earth()

    def refresh_earth(self) -> None:
        """Recompute radii, gravity and Earth rate at the current position."""
        lat, h = self.lat, self.h
        self.r_n, self.r_e = geodesy.radii_m(lat)
        self.g = geodesy.gravity_mps2(lat, h)
        self.sin_lat, self.cos_lat = math.sin(lat), math.cos(lat)
        self.tan_lat = self.sin_lat / self.cos_lat
        self.wie_n = geodesy.OMEGA_IE_RADPS * self.cos_lat
        self.wie_d = -geodesy.OMEGA_IE_RADPS * self.sin_lat

    def step(self, dt: float, wx: float, wy: float, wz: float, fx: float, fy: float, fz: float) -> None:
        """Advance by one IMU sample of rates ``omega_ib_b`` (rad/s) and specific force ``f_b`` (m/s^2)."""
        self._count += 1
        if self._count >= self.earth_every:
            self._count = 0
            self.refresh_earth()
        bg, ba = self.bg, self.ba
        hold = self.bg_hold
        if hold is not None:
            bg = [b if h is None else h for b, h in zip(bg, hold)]
        wx -= bg[0]; wy -= bg[1]; wz -= bg[2]
        fx -= ba[0]; fy -= ba[1]; fz -= ba[2]
        vn, ve, vd = self.vn, self.ve, self.vd
        h = self.h
        rn_h = self.r_n + h
        re_h = self.r_e + h
        # omega_en_n (transport rate) and omega_in_n = omega_ie_n + omega_en_n
        wen_n = ve / re_h
        wen_e = -vn / rn_h
        wen_d = -ve * self.tan_lat / re_h
        win_n = self.wie_n + wen_n
        win_e = wen_e
        win_d = self.wie_d + wen_d

        a, b, c, d = self.qa, self.qb, self.qc, self.qd
        # Body rotation: q <- q * q(alpha), alpha = omega_ib_b dt (rotation vector)
        ax, ay, az = wx * dt, wy * dt, wz * dt
        n2 = ax * ax + ay * ay + az * az
        if n2 > 1e-12:
            n = math.sqrt(n2)
            s = math.sin(0.5 * n) / n
            ra, rb, rc, rd = math.cos(0.5 * n), ax * s, ay * s, az * s
        else:
            ra, rb, rc, rd = 1.0 - n2 / 8.0, 0.5 * ax, 0.5 * ay, 0.5 * az
        a, b, c, d = (a * ra - b * rb - c * rc - d * rd,
                      a * rb + b * ra + c * rd - d * rc,
                      a * rc - b * rd + c * ra + d * rb,
                      a * rd + b * rc - c * rb + d * ra)
        # Navigation-frame rotation: q <- q(-zeta) * q, zeta = omega_in_n dt (tiny: first order)
        za, zb, zc = -0.5 * win_n * dt, -0.5 * win_e * dt, -0.5 * win_d * dt
        a, b, c, d = (a - za * b - zb * c - zc * d,
                      b + za * a + zb * d - zc * c,
                      c - za * d + zb * a + zc * b,
                      d + za * c - zb * b + zc * a)
        inv = 1.0 / math.sqrt(a * a + b * b + c * c + d * d)
        a *= inv; b *= inv; c *= inv; d *= inv
        self.qa, self.qb, self.qc, self.qd = a, b, c, d

        # Specific force to NED with the updated attitude
        aa, bb, cc, dd = a * a, b * b, c * c, d * d
        f_n = (aa + bb - cc - dd) * fx + 2 * (b * c - a * d) * fy + 2 * (b * d + a * c) * fz
        f_e = 2 * (b * c + a * d) * fx + (aa - bb + cc - dd) * fy + 2 * (c * d - a * b) * fz
        f_d = 2 * (b * d - a * c) * fx + 2 * (c * d + a * b) * fy + (aa - bb - cc + dd) * fz
        fn = self.f_n
        fn[0] = f_n; fn[1] = f_e; fn[2] = f_d
        acc = self.dv_acc
        acc[0] += f_n * dt; acc[1] += f_e * dt; acc[2] += f_d * dt
        self.t_acc += dt
        # Coriolis + transport: (2 omega_ie + omega_en) x v
        cx = 2 * self.wie_n + wen_n
        cy = wen_e
        cz = 2 * self.wie_d + wen_d
        an = f_n - (cy * vd - cz * ve)
        ae = f_e - (cz * vn - cx * vd)
        ad = f_d + self.g - (cx * ve - cy * vn)
        vn2 = vn + an * dt
        ve2 = ve + ae * dt
        vd2 = vd + ad * dt
        self.vn, self.ve, self.vd = vn2, ve2, vd2
        # Position, trapezoidal in velocity
        self.lat += 0.5 * (vn + vn2) * dt / rn_h
        self.lon += 0.5 * (ve + ve2) * dt / (re_h * self.cos_lat)
        self.h -= 0.5 * (vd + vd2) * dt

    def coast(self, travel_s: float) -> None:
        """Move on by ``travel_s`` seconds of the current velocity, the velocity and attitude held:
        what a gap in the IMU's samples leaves to go on."""
        if travel_s <= 0.0:
            return
        self.lat += self.vn * travel_s / (self.r_n + self.h)
        self.lon += self.ve * travel_s / ((self.r_e + self.h) * self.cos_lat)
        self.h -= self.vd * travel_s
        self.refresh_earth()

    # ------------------------------------------------------------------ helpers
    def C_nb(self) -> np.ndarray:
        return quat_to_dcm(self.qa, self.qb, self.qc, self.qd)

    def euler(self) -> tuple[float, float, float]:
        return dcm_to_euler(self.C_nb())

    def v_n(self) -> np.ndarray:
        return np.array([self.vn, self.ve, self.vd])

    def omega_in_n(self) -> np.ndarray:
        rn_h, re_h = self.r_n + self.h, self.r_e + self.h
        return np.array([self.wie_n + self.ve / re_h, -self.vn / rn_h,
                         self.wie_d - self.ve * self.tan_lat / re_h])

    def set_attitude(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> None:
        self.qa, self.qb, self.qc, self.qd = quat_from_euler(roll_rad, pitch_rad, yaw_rad)

    def take_accumulated(self) -> tuple[np.ndarray, float]:
        """Sum of ``f_n dt`` and of ``dt`` since the last call (for the covariance step)."""
        dv = np.array(self.dv_acc)
        t = self.t_acc
        self.dv_acc[0] = self.dv_acc[1] = self.dv_acc[2] = 0.0
        self.t_acc = 0.0
        return dv, t

    def correct(self, dpos_n, dvel_n, phi_n, dba_b, dbg_b) -> None:
        """Feed an error estimate (estimate minus truth) back into the nominal state."""
        dpos_n, dvel_n, phi_n = dpos_n.tolist(), dvel_n.tolist(), phi_n.tolist()
        dba_b, dbg_b = dba_b.tolist(), dbg_b.tolist()
        self.lat -= dpos_n[0] / (self.r_n + self.h)
        self.lon -= dpos_n[1] / ((self.r_e + self.h) * self.cos_lat)
        self.h += dpos_n[2]
        self.vn -= dvel_n[0]; self.ve -= dvel_n[1]; self.vd -= dvel_n[2]
        # C_nb = (I + [phi x]) C_nb_hat  ->  q <- q(phi) * q
        self.qa, self.qb, self.qc, self.qd = rotate_nav(self.qa, self.qb, self.qc, self.qd, *phi_n)
        for i in range(3):
            self.ba[i] -= dba_b[i]
            self.bg[i] -= dbg_b[i]
