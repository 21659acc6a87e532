"""Aiding measurements: each returns ``(z, H, R)`` or ``None``.

``z = h(x_hat) - observation`` (prediction minus observation, PX4's sign),
``H`` relates ``z`` to the error state (layout :data:`.state.S`), ``R`` is the
observation noise covariance. Gating, fusion and the AidReport are done once,
generically, by the engine (:meth:`.engine.FusionEngine.apply`).

Each class holds its tuning (noise, gate probability) and nothing about the
bus; the observation context comes in as plain numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .state import DOWN, EAST, NORTH, S


def wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def yaw_row(C: np.ndarray) -> np.ndarray:
    """d(yaw_hat)/d(att) for ``C_nb_hat = (I - [phi x]) C_nb``, shape (3,)."""
    c11, c21, c31 = C[0, 0], C[1, 0], C[2, 0]
    h2 = c11 * c11 + c21 * c21
    return np.array([c11 * c31, c21 * c31, -h2]) / max(h2, 1e-9)


class AdaptiveNoise:
    """The observation noise the data supports: ``R`` is raised to what the innovations show.

    Per component, an exponentially weighted mean of ``z^2 - (H P H')`` (the part of the
    innovation's spread the filter's own uncertainty does not explain) estimates the real
    observation variance (Mehra's innovation-based estimate). The pedestrian aids' errors
    are not white: a unit held off the walking direction, a gait that changes in a turn,
    stay for several steps. So the variance is further scaled by ``(1 + rho) / (1 - rho)``,
    ``rho`` the lag-one correlation of successive innovations: fusing n correlated samples
    as if independent would claim n times the information they hold.

    It is learnt only while an independent reference holds the state (GPS fused moments
    ago), so in dead reckoning the aid keeps the accuracy it showed against GPS and the
    covariance stays honest: a walker or a device whose steps say less than the nominal
    model gets a looser aid, one that fits it keeps the nominal one.
    """

    def __init__(self, size: int, memory: int = 60, max_scale: float = 100.0, max_rho: float = 0.9):
        self.alpha = 1.0 / memory
        self.var = np.zeros(size)      # observation variance beyond the filter's own
        self.zz = np.zeros(size)       # mean z^2
        self.lag = np.zeros(size)      # mean z_k z_(k-1)
        self._last: np.ndarray | None = None
        self.n = 0
        self.max_scale = max_scale
        self.max_rho = max_rho

    @property
    def rho(self) -> np.ndarray:
        return np.clip(self.lag / np.maximum(self.zz, 1e-12), 0.0, self.max_rho)

    def inflate(self, R: np.ndarray) -> np.ndarray:
        if self.n < 10:
            return R
        d = np.diag(R)
        k = len(d)
        rho = self.rho[:k]
        out = R.copy()
        out[np.diag_indices_from(out)] = np.clip(np.maximum(self.var[:k], d) * (1.0 + rho) / (1.0 - rho),
                                                 d, d * self.max_scale)
        return out

    def learn(self, z: np.ndarray, innovation_var: np.ndarray, R_used: np.ndarray) -> None:
        k = len(z)
        z = np.clip(z, -5.0 * np.sqrt(innovation_var), 5.0 * np.sqrt(innovation_var))  # a blunder must not blow it up
        hph = np.maximum(innovation_var - np.diag(R_used), 0.0)
        a = self.alpha if self.n else 1.0
        self.var[:k] += a * (np.maximum(z * z - hph, 0.0) - self.var[:k])
        self.zz[:k] += a * (z * z - self.zz[:k])
        if self._last is not None and len(self._last) == k:
            self.lag[:k] += a * (z * self._last - self.lag[:k])
        self._last = z.copy()
        self.n += 1

    def forget_sequence(self) -> None:
        """A gap in the sequence (no GPS reference for a while): the next sample has no predecessor."""
        self._last = None


@dataclass
class Aid:
    """Common tuning of an aid. ``gate_prob`` None means ungated."""

    name: str
    gate_prob: float | None = 0.999
    gate_floor: float = 0.0       # innovations within this (per component, 1 sigma) are never refused


@dataclass
class GpsPosition(Aid):
    """GPS position in local NED: ``z = r_hat(t_fix) + b_hat - r_gps``.

    ``b_hat`` is the estimated time-correlated GPS error (state block ``gps``).
    The receiver's one-sigma (``sigma_ned_m``, from GST when given, else from
    HDOP times the user-equivalent range error and the fix quality) is split
    into that correlated part (``correlated_fraction`` of the variance) and
    white noise (the rest, ``R``).

    Both depend on the fix quality: a stand-alone or DGPS fix's error is
    mostly slow (multipath, atmosphere), an RTK fixed solution's is
    centimetres and close to white, so RTK is used at the accuracy the
    receiver states, with a floor of ``MIN_SIGMA_M`` for its quality.
    """

    uere_m: float = 3.0
    vertical_factor: float = 1.8
    correlated_fraction: float = 0.85

    QUALITY = {1: 1.0, 2: 0.6, 3: 1.0, 4: 0.05, 5: 0.3, 6: 6.0}
    #: smallest one-sigma believed per GGA quality (1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 estimated)
    MIN_SIGMA_M = {1: 0.5, 2: 0.3, 3: 0.5, 4: 0.02, 5: 0.05, 6: 3.0}
    #: share of the variance that is a slow bias, per quality (the rest is white)
    CORRELATED = {4: 0.3, 5: 0.6}

    def sigma(self, fix: int, hdop: float | None, pos_std_m) -> np.ndarray | None:
        floor = self.MIN_SIGMA_M.get(fix, 0.5)
        if pos_std_m is not None:
            sig = np.maximum(np.asarray(pos_std_m, float), floor)
            return sig * max(self.QUALITY.get(fix, 1.0), 1.0) if fix == 6 else sig
        if hdop is None:
            hdop = 2.0
        s_h = max(floor, hdop * self.uere_m * self.QUALITY.get(fix, 1.0))
        return np.array([s_h, s_h, s_h * self.vertical_factor])

    def correlated(self, fix: int) -> float:
        """Share of the fix's variance carried by the GPS bias state."""
        return self.CORRELATED.get(fix, self.correlated_fraction)

    @staticmethod
    def innovation(ins, lat_rad: float, lon_rad: float, h_m: float | None, ahead_s: float,
                   gps_bias_n_m) -> np.ndarray:
        """Predicted (with the bias) minus GPS position, NED, m (3,), from the nav state ``ins``
        (a :class:`~.strapdown.Strapdown`) ``ahead_s`` after the fix: the state is moved back to
        the fix time by its velocity. Without a height the down component is the bias's alone."""
        rn_h, re_h = ins.r_n + ins.h, ins.r_e + ins.h
        b = gps_bias_n_m
        return np.array([(ins.lat - lat_rad) * rn_h - ins.vn * ahead_s + b[0],
                         (ins.lon - lon_rad) * re_h * ins.cos_lat - ins.ve * ahead_s + b[1],
                         -(ins.h - (h_m if h_m is not None else ins.h)) - ins.vd * ahead_s + b[2]])

    def matrices(self, dpos_ned_m: np.ndarray, sigma_ned_m: np.ndarray, fix: int = 1):
        """``dpos_ned_m``: predicted (with the bias) minus GPS position, NED, m (3,)."""
        H = np.zeros((3, S.N))
        H[:, S.pos] = np.eye(3)
        H[:, S.gps] = np.eye(3)
        white = (1.0 - self.correlated(fix)) * sigma_ned_m ** 2
        return np.asarray(dpos_ned_m, float), H, np.diag(white)


@dataclass
class GpsVelocity(Aid):
    """Horizontal velocity from RMC speed over ground and course (true).

    A receiver's velocity is its Doppler solution: per axis about HDOP times the range-rate
    error (``uere_mps``, the GNSS profile's ``gps_speed_uere_mps``), with a floor of
    ``MIN_SIGMA_MPS``; HDOP 2 when the receiver gives none. It is the antenna's velocity: an
    antenna ``lever_m`` from the IMU (``gps_lever_m``, not modelled) moves at the body's rate
    times that lever besides, so the sigma grows with the rate the gyros measure (a turn in the
    hand, the trunk's swing). The course adds ``course_sigma_rad`` of the speed across the
    track (receivers hold or smooth the course at walking speed).

    A receiver's navigation filter smooths its velocity: the error of one fix is much the
    error of the next when the fixes come faster than it forgets (``tau_s``, the GNSS
    profile's ``gps_speed_tau_s``). Fused as independent, ten fixes a second would claim ten
    times the information they carry and the track would follow the receiver's velocity
    error; each fix's ``R`` is raised by ``(1 + phi) / (1 - phi)``, ``phi = exp(-interval /
    tau_s)``, which gives a sequence of such fixes the information of its independent part."""

    uere_mps: float = 0.1
    lever_m: float = 0.0
    tau_s: float = 0.0
    course_sigma_rad: float = math.radians(8.0)

    MIN_SIGMA_MPS = 0.05

    def sigma(self, hdop: float | None, rate_radps: float = 0.0) -> float:
        doppler = max(self.MIN_SIGMA_MPS, (2.0 if hdop is None else hdop) * self.uere_mps)
        return math.hypot(doppler, rate_radps * self.lever_m)

    def correlation_factor(self, interval_s: float) -> float:
        """What one fix's variance is raised by at this fix interval (1: white)."""
        if self.tau_s <= 0.0:
            return 1.0
        phi = math.exp(-max(interval_s, 1e-3) / self.tau_s)
        return (1.0 + phi) / (1.0 - phi)

    def matrices(self, v_ne_hat: np.ndarray, speed_mps: float, course_rad: float, hdop: float | None = None,
                 rate_radps: float = 0.0, interval_s: float = 1.0):
        v_obs = np.array([speed_mps * math.cos(course_rad), speed_mps * math.sin(course_rad)])
        H = np.zeros((2, S.N))
        H[:, [S.index("vel", NORTH), S.index("vel", EAST)]] = np.eye(2)
        # along-track from the speed, cross-track from the course
        c, s = math.cos(course_rad), math.sin(course_rad)
        sigma = self.sigma(hdop, rate_radps)
        along = sigma ** 2
        cross = sigma ** 2 + (speed_mps * self.course_sigma_rad) ** 2
        Rot = np.array([[c, -s], [s, c]])
        R = Rot @ np.diag([along, cross]) @ Rot.T * self.correlation_factor(interval_s)
        return np.asarray(v_ne_hat[:2], float) - v_obs, H, R


@dataclass
class GaitMount(Aid):
    """The mounting offset measured from the gait (``detectors.GaitDirection``): ``z = mount_hat - angle``.

    ``sigma_rad`` is one window's; ``floor_rad`` how well a gait can tell the walking direction
    at all (a real trunk's surge is not exactly along its path: an uneven gait, a box that rolls
    on the chest): the engine fuses it only while the offset is less certain than that."""

    sigma_rad: float = math.radians(2.0)
    floor_rad: float = math.radians(2.0)

    def matrices(self, mount_hat_rad: float, angle_rad: float):
        H = np.zeros((1, S.N))
        H[0, S.index("mount")] = 1.0
        return np.array([wrap_pi(mount_hat_rad - angle_rad)]), H, np.array([[self.sigma_rad ** 2]])


@dataclass
class CompassHeading(Aid):
    """Heading (true) of the body x axis: ``z = wrap(yaw_hat - yaw_obs)``."""

    sigma_rad: float = math.radians(3.0)

    def matrices(self, C_nb: np.ndarray, yaw_obs_rad: float):
        yaw_hat = math.atan2(C_nb[1, 0], C_nb[0, 0])
        H = np.zeros((1, S.N))
        H[0, S.att] = yaw_row(C_nb)
        return np.array([wrap_pi(yaw_hat - yaw_obs_rad)]), H, np.array([[self.sigma_rad ** 2]])


@dataclass
class ZeroVelocity(Aid):
    """ZUPT: the velocity is zero while the stationary detector fires."""

    sigma_mps: float = 0.02

    def matrices(self, v_n_hat: np.ndarray):
        H = np.zeros((3, S.N))
        H[:, S.vel] = np.eye(3)
        return np.asarray(v_n_hat, float), H, np.eye(3) * self.sigma_mps ** 2


@dataclass
class ZeroRate(Aid):
    """Zero angular rate at rest: the mean gyro output is the bias plus Earth rate."""

    sigma_radps: float = 0.003

    def matrices(self, mean_gyro_b: np.ndarray, bg_hat_b: np.ndarray, omega_ie_b: np.ndarray):
        H = np.zeros((3, S.N))
        H[:, S.bg] = np.eye(3)
        z = (np.asarray(bg_hat_b) + omega_ie_b) - np.asarray(mean_gyro_b)
        return z, H, np.eye(3) * self.sigma_radps ** 2


def heading_frame(C_nb: np.ndarray, v_n) -> tuple[float, float, float, float]:
    """(cos, sin) of the chest heading and the forward / lateral horizontal velocity."""
    c, s = float(C_nb[0, 0]), float(C_nb[1, 0])
    n = math.hypot(c, s) or 1.0
    c, s = c / n, s / n
    return c, s, c * v_n[0] + s * v_n[1], -s * v_n[0] + c * v_n[1]


@dataclass
class PedestrianConstraint(Aid):
    """Chest-worn walker: little lateral and vertical velocity, averaged over a step.

    The velocities are means over the last step, each sample resolved in the
    chest's heading at that sample (the gait sway and bounce average out, and
    a turn does not leak the forward speed into "lateral"). The walking
    direction lags the chest in a turn, so the lateral variance grows with the
    heading change over the step. Corrects velocity only: a lateral velocity
    error comes from the accelerometers at least as often as from the heading,
    which is left to the gyros and the compass.
    """

    lateral_sigma_mps: float = 0.12
    vertical_sigma_mps: float = 0.08

    def matrices(self, lat_mean: float, vd_mean: float, cos_mean: float, sin_mean: float, turn_rad: float,
                 speed_mps: float, forward_mps: float = 0.0):
        H = np.zeros((2, S.N))
        H[0, S.index("vel", NORTH)] = -sin_mean
        H[0, S.index("vel", EAST)] = cos_mean
        # the direction is the heading turned by the mounting offset: an offset error turns
        # the forward speed into apparent lateral velocity
        H[0, S.mount] = -forward_mps
        H[1, S.index("vel", DOWN)] = 1.0
        lat_var = self.lateral_sigma_mps ** 2 + (0.5 * turn_rad * speed_mps) ** 2
        return np.array([lat_mean, vd_mean]), H, np.diag([lat_var, self.vertical_sigma_mps ** 2])


@dataclass
class StepSpeed(Aid):
    """Forward speed from the steps: ``v_fwd = L * f_step`` with ``L = K sqrt(h)``.

    ``h`` is the chest's vertical excursion over the step (from the bounce of
    the specific force), ``K`` the walker's step-length coefficient (state
    block ``step``; inverted-pendulum model of the body's centre of mass,
    Zijlstra & Hof 2003: ``L = 2 sqrt(2 l h)`` times an empirical 1.25).
    ``K`` is learnt while GPS is good and frozen otherwise. ``fwd_mean`` is
    the forward velocity averaged over the step like the constraint's.
    """

    sigma_mps: float = 0.1

    def matrices(self, fwd_mean: float, cos_mean: float, sin_mean: float, speed_mps: float, dspeed_dk: float):
        H = np.zeros((1, S.N))
        H[0, S.index("vel", NORTH)] = cos_mean
        H[0, S.index("vel", EAST)] = sin_mean
        H[0, S.step] = -dspeed_dk
        return np.array([fwd_mean - speed_mps]), H, np.array([[self.sigma_mps ** 2]])


@dataclass
class HeightHold(Aid):
    """Without GPS height: the walker stays near the last known height.

    ``R`` grows with the time since that height was known (a random walk of
    ``drift_m2ps`` m^2/s), so the covariance stays honest about stairs or ramps.
    """

    sigma0_m: float = 1.0
    drift_m2ps: float = 0.02

    def matrices(self, h_hat_m: float, h_ref_m: float, age_s: float):
        H = np.zeros((1, S.N))
        H[0, S.index("pos", DOWN)] = 1.0
        # down position error: D_hat - D_ref = -(h_hat - h_ref)
        var = self.sigma0_m ** 2 + self.drift_m2ps * max(age_s, 0.0)
        return np.array([-(h_hat_m - h_ref_m)]), H, np.array([[var]])
