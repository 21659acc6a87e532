"""Truth trajectory of a walk and the ideal IMU output it implies (pure numpy).

The walk is built from smooth analytic profiles, so velocity, acceleration,
attitude and attitude rate are known in closed form at any time:

- base motion: forward speed ``u(t)``, path heading ``psi(t)`` and vertical
  speed ``w(t)`` (stairs), each a sum of quintic smooth steps (continuous
  acceleration), one per segment boundary;
- gait of a chest-worn unit, scaled by ``u / reference_speed``: vertical bob at
  the step frequency, lateral sway at the stride frequency (half the step
  frequency), forward surge, and small torso pitch / roll / yaw oscillations;
  the cadence rises linearly with speed (``step_hz`` at the reference speed),
  so the gait phase is a function of time and distance walked;
- position: ``lat, lon, h`` integrate ``v_n`` on WGS-84
  (``dlat/dt = v_N / (R_N + h)``, ``dlon/dt = v_E / ((R_E + h) cos lat)``,
  ``dh/dt = -v_D``) on a 200 Hz grid (trapezoid, whose error telescopes to
  ``dt^2/12 * (a(T) - a(0))``, below 1e-5 m) and are read at any time by cubic
  Hermite interpolation with the exact derivatives.

The ideal IMU samples are the *instantaneous* specific force and angular rate
at the sampling instant (the 6DOF v4 samples its analog sensors with an ADC;
the sensors' bandwidth is far above gait content, so there is no averaging
over the sample interval)::

    f_b        = C_bn (dv_n/dt + (2 omega_ie_n + omega_en_n) x v_n - g_n)
    omega_ib_b = omega_nb_b + C_bn (omega_ie_n + omega_en_n)

with normal gravity and rates from :mod:`geodesy` (the model fusion uses).
Integrating them with a WGS-84 strapdown
mechanization reproduces the truth to millimetres over 60 s
(:mod:`simulator.reference_ins`, tests/test_simulator_truth.py).

Notation (as in the fusion package): ``vec_a`` is resolved in frame ``a``;
``C_ab`` rotates ``b`` into ``a``; frames ``n`` (local NED) and ``b`` (body:
x forward, y right, z down); SI units and radians inside, ``_deg`` at edges.
Euler angles are ZYX: ``C_nb = Rz(yaw) Ry(pitch) Rx(roll)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import geodesy

from .scenario import Scenario

GRID_HZ = 200.0
_RAMP_S = 1.5  # speed changes take 1.5 s (or the whole segment when shorter)


# --------------------------------------------------------------------------- attitude
def euler_to_C_nb(roll_rad, pitch_rad, yaw_rad) -> np.ndarray:
    """ZYX Euler angles -> ``C_nb``, shape (M, 3, 3)."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack([
        np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], axis=-1),
        np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], axis=-1),
        np.stack([-sp, sr * cp, cr * cp], axis=-1),
    ], axis=-2)


# --------------------------------------------------------------------------- smooth profiles
def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic smooth step 0 -> 1 on [0, 1] and its first two derivatives (per unit x)."""
    x = np.clip(x, 0.0, 1.0)
    s = x ** 3 * (10.0 - 15.0 * x + 6.0 * x ** 2)
    ds = 30.0 * x ** 2 * (1.0 - x) ** 2
    dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
    return s, ds, dds


class _Steps:
    """``y(t) = y0 + sum_i dy_i S((t - t_i) / T_i)`` with exact first and second derivatives."""

    def __init__(self, y0: float, starts, lengths, deltas):
        self.y0 = float(y0)
        self.t0 = np.asarray(starts, float)
        self.T = np.asarray(lengths, float)
        self.dy = np.asarray(deltas, float)

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, float)
        if self.dy.size == 0:
            z = np.zeros_like(t)
            return z + self.y0, z, z
        x = (t[:, None] - self.t0[None, :]) / self.T[None, :]
        s, ds, dds = _smoothstep(x)
        inside = (x > 0.0) & (x < 1.0)
        ds = np.where(inside, ds, 0.0)
        dds = np.where(inside, dds, 0.0)
        y = self.y0 + s @ self.dy
        dy = ds @ (self.dy / self.T)
        ddy = dds @ (self.dy / self.T ** 2)
        return y, dy, ddy


def _osc(a, da, dda, amp: float, k: float, th, dth, ddth, phase: float):
    """``g = a(t) * amp * sin(k * th(t) + phase)`` and its two derivatives."""
    arg = k * th + phase
    sin, cos = np.sin(arg), np.cos(arg)
    s = amp * sin
    ds = amp * k * dth * cos
    dds = amp * (k * ddth * cos - (k * dth) ** 2 * sin)
    return a * s, da * s + a * ds, dda * s + 2.0 * da * ds + a * dds


# cadence rises about linearly with walking speed (1.66 Hz at 1.0 m/s, 1.9 Hz at 1.4 m/s, 1.96 Hz at 1.5 m/s
# for step_hz 1.9): f = step_hz * (CADENCE_BASE + CADENCE_SLOPE * u / reference_speed)
CADENCE_BASE = 0.55
CADENCE_SLOPE = 0.45


@dataclass(frozen=True)
class TruthState:
    """Truth at M instants. Angles in radians, ``yaw_rad`` unwrapped."""

    t_s: np.ndarray            # (M,)
    lat_rad: np.ndarray        # (M,)
    lon_rad: np.ndarray        # (M,)
    h_m: np.ndarray            # (M,)
    v_n: np.ndarray            # (M, 3) NED, m/s
    a_n: np.ndarray            # (M, 3) dv_n/dt in the n frame, m/s^2
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    omega_nb_b: np.ndarray     # (M, 3) rad/s
    C_nb: np.ndarray           # (M, 3, 3)
    dist_m: np.ndarray         # (M,) distance walked along the path

    @property
    def lat_deg(self) -> np.ndarray:
        return np.degrees(self.lat_rad)

    @property
    def lon_deg(self) -> np.ndarray:
        return np.degrees(self.lon_rad)

    @property
    def yaw_deg(self) -> np.ndarray:
        """True heading of the body x axis, degrees in [0, 360)."""
        return np.mod(np.degrees(self.yaw_rad), 360.0)


class Trajectory:
    """The truth of one scenario, evaluable at any time in ``[0, duration_s]``.

    Parameters
    ----------
    scenario : Scenario
        The walk, gait and start.
    duration_s : float, optional
        Only the first ``duration_s`` seconds (default: the whole scenario).
    """

    def __init__(self, scenario: Scenario, duration_s: float | None = None):
        self.scenario = scenario
        self.duration_s = scenario.duration_s if duration_s is None else min(float(duration_s), scenario.duration_s)
        gait = scenario.gait
        starts, lengths, speeds, turns, climbs = [], [], [], [], []
        t = 0.0
        for seg in scenario.segments:
            starts.append(t)
            lengths.append(seg.duration_s)
            speeds.append(seg.speed_mps)
            turns.append(math.radians(seg.turn_deg))
            climbs.append(-seg.rise_m / seg.duration_s if seg.kind == "stairs" else 0.0)  # down positive
            t += seg.duration_s
        ramps = [min(_RAMP_S, d) for d in lengths]
        self._u = _Steps(0.0, starts, ramps, np.diff(speeds, prepend=0.0))
        self._psi = _Steps(math.radians(scenario.heading_deg), starts, lengths, turns)
        self._w = _Steps(0.0, starts, ramps, np.diff(climbs, prepend=0.0))
        self._gait = gait
        self._build_grid()

    # ------------------------------------------------------------------ kinematics (closed form)
    def _kinematics(self, t: np.ndarray, dist: np.ndarray | None = None):
        g = self._gait
        t = np.asarray(t, float)
        u, du, ddu = self._u(t)
        if dist is None:
            dist = self._hermite("dist", t)
        # stride phase (the step phase is twice it): cadence follows speed, so its integral is
        # pi * step_hz * (base * t + slope * distance / reference_speed)
        c = math.pi * g.step_hz
        th = c * (CADENCE_BASE * t + CADENCE_SLOPE * dist / g.reference_speed_mps)
        dth = c * (CADENCE_BASE + CADENCE_SLOPE * u / g.reference_speed_mps)
        ddth = c * CADENCE_SLOPE * du / g.reference_speed_mps
        ph = (th, dth, ddth)
        psi, dpsi, ddpsi = self._psi(t)
        w, dw, _ = self._w(t)
        a, da, dda = u / g.reference_speed_mps, du / g.reference_speed_mps, ddu / g.reference_speed_mps
        ox, dox, ddox = _osc(a, da, dda, g.surge_m, 2.0, *ph, 0.7)
        oy, doy, ddoy = _osc(a, da, dda, g.sway_m, 1.0, *ph, 0.0)
        oz, doz, ddoz = _osc(a, da, dda, g.bob_m, 2.0, *ph, -math.pi / 2)
        c, s = np.cos(psi), np.sin(psi)

        def rot(x, y):  # R(psi) [x, y]
            return c * x - s * y, s * x + c * y

        # v = psi' R J o + R o' ; a = psi'' R J o - psi'^2 R o + 2 psi' R J o' + R o''   (J o = [-y, x])
        pn, pe = rot(ox, oy)
        jn, je = rot(-oy, ox)
        vn_o, ve_o = rot(dox, doy)
        jvn, jve = rot(-doy, dox)
        an_o, ae_o = rot(ddox, ddoy)
        v_n = np.stack([u * c + dpsi * jn + vn_o, u * s + dpsi * je + ve_o, w + doz], axis=-1)
        a_n = np.stack([
            du * c - u * dpsi * s + ddpsi * jn - dpsi ** 2 * pn + 2.0 * dpsi * jvn + an_o,
            du * s + u * dpsi * c + ddpsi * je - dpsi ** 2 * pe + 2.0 * dpsi * jve + ae_o,
            dw + ddoz,
        ], axis=-1)
        roll, droll, _ = _osc(a, da, dda, math.radians(g.roll_deg), 1.0, *ph, 0.4)
        pitch, dpitch, _ = _osc(a, da, dda, math.radians(g.pitch_deg), 2.0, *ph, 1.1)
        pitch = pitch + math.radians(g.mount_pitch_deg)
        yaw_o, dyaw_o, _ = _osc(a, da, dda, math.radians(g.yaw_deg), 1.0, *ph, 0.2)
        yaw, dyaw = psi + yaw_o + math.radians(g.mount_yaw_deg), dpsi + dyaw_o
        sr, cr = np.sin(roll), np.cos(roll)
        sp, cp = np.sin(pitch), np.cos(pitch)
        omega_nb_b = np.stack([droll - dyaw * sp,
                               dpitch * cr + dyaw * sr * cp,
                               -dpitch * sr + dyaw * cr * cp], axis=-1)
        return dict(u=u, v_n=v_n, a_n=a_n, roll=roll, pitch=pitch, yaw=yaw, omega_nb_b=omega_nb_b)

    # ------------------------------------------------------------------ position on a grid
    def _build_grid(self) -> None:
        sc = self.scenario
        n = int(math.ceil(self.duration_s * GRID_HZ)) + 2
        tg = np.arange(n) / GRID_HZ
        dt = 1.0 / GRID_HZ

        def cumtrapz(y):
            out = np.empty_like(y)
            out[0] = 0.0
            np.cumsum(0.5 * dt * (y[1:] + y[:-1]), out=out[1:])
            return out

        u = self._u(tg)[0]
        self._grid_t = tg
        self._grid = {"dist": (cumtrapz(u), u)}
        k = self._kinematics(tg, self._grid["dist"][0])
        v = k["v_n"]

        h = sc.h_m - cumtrapz(v[:, 2])
        lat = np.full(n, math.radians(sc.lat_deg))
        for _ in range(3):  # fixed point: radii depend (very weakly) on latitude
            r_n, r_e = geodesy.radii_m(lat)
            dlat = v[:, 0] / (r_n + h)
            lat = math.radians(sc.lat_deg) + cumtrapz(dlat)
        r_n, r_e = geodesy.radii_m(lat)
        dlat = v[:, 0] / (r_n + h)
        dlon = v[:, 1] / ((r_e + h) * np.cos(lat))
        lon = math.radians(sc.lon_deg) + cumtrapz(dlon)
        self._grid.update({"lat": (lat, dlat), "lon": (lon, dlon), "h": (h, -v[:, 2])})

    def _hermite(self, name: str, t: np.ndarray) -> np.ndarray:
        y, dy = self._grid[name]
        dt = 1.0 / GRID_HZ
        i = np.clip(np.floor(t * GRID_HZ).astype(int), 0, len(y) - 2)
        x = (t - self._grid_t[i]) / dt
        x2, x3 = x * x, x * x * x
        return ((2 * x3 - 3 * x2 + 1) * y[i] + (x3 - 2 * x2 + x) * dt * dy[i]
                + (-2 * x3 + 3 * x2) * y[i + 1] + (x3 - x2) * dt * dy[i + 1])

    # ------------------------------------------------------------------ public
    def state(self, t_s) -> TruthState:
        """Truth at scenario times ``t_s`` (s, shape (M,))."""
        t = np.atleast_1d(np.asarray(t_s, float))
        if t.size and (t.min() < -1e-9 or t.max() > self.duration_s + 1.0 / GRID_HZ):
            raise ValueError(f"times outside the scenario [0, {self.duration_s}] s")
        k = self._kinematics(t)
        return TruthState(t_s=t, lat_rad=self._hermite("lat", t), lon_rad=self._hermite("lon", t),
                          h_m=self._hermite("h", t), v_n=k["v_n"], a_n=k["a_n"], roll_rad=k["roll"],
                          pitch_rad=k["pitch"], yaw_rad=k["yaw"], omega_nb_b=k["omega_nb_b"],
                          C_nb=euler_to_C_nb(k["roll"], k["pitch"], k["yaw"]), dist_m=self._hermite("dist", t))

    def ideal_imu(self, t_s, state: TruthState | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Instantaneous ideal specific force ``f_b`` (m/s^2) and rate ``omega_ib_b`` (rad/s), (M, 3) each."""
        st = state if state is not None else self.state(t_s)
        w_ie = geodesy.omega_ie_n_radps(st.lat_rad)
        w_en = geodesy.omega_en_n_radps(st.lat_rad, st.h_m, st.v_n)
        g_n = geodesy.gravity_n_mps2(st.lat_rad, st.h_m)
        f_n = st.a_n + np.cross(2.0 * w_ie + w_en, st.v_n) - g_n
        C_bn = np.transpose(st.C_nb, (0, 2, 1))
        f_b = np.einsum("mij,mj->mi", C_bn, f_n)
        omega_ib_b = st.omega_nb_b + np.einsum("mij,mj->mi", C_bn, w_ie + w_en)
        return f_b, omega_ib_b

    def speed(self, t_s) -> np.ndarray:
        """Base walking speed along the path, m/s (0 when stopped)."""
        return self._u(np.atleast_1d(np.asarray(t_s, float)))[0]


def trajectory(scenario: Scenario) -> Trajectory:
    """The truth trajectory of ``scenario``."""
    return Trajectory(scenario)


def truth_arrays(scenario: Scenario, rate_hz: float = 10.0) -> dict[str, np.ndarray]:
    """Truth sampled at ``rate_hz`` from t = 0: named columns for benchmarks and plots.

    Returns
    -------
    dict
        ``t_s``, ``t_ns`` (absolute, CIM clock), ``lat_deg``, ``lon_deg``, ``h_m``,
        ``vel_ned_mps`` (M, 3), ``roll_deg``, ``pitch_deg``, ``yaw_deg``, ``dist_m``.
    """
    traj = Trajectory(scenario)
    t = np.arange(0.0, scenario.duration_s + 1e-9, 1.0 / rate_hz)
    st = traj.state(t)
    return {"t_s": t, "t_ns": scenario.start_ns + np.rint(t * 1e9).astype(np.int64),
            "lat_deg": st.lat_deg, "lon_deg": st.lon_deg, "h_m": st.h_m, "vel_ned_mps": st.v_n,
            "roll_deg": np.degrees(st.roll_rad), "pitch_deg": np.degrees(st.pitch_rad), "yaw_deg": st.yaw_deg,
            "dist_m": st.dist_m}
