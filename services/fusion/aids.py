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

from .state import S


def wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def yaw_row(C: np.ndarray) -> np.ndarray:
    """d(yaw_hat)/d(att) for ``C_nb_hat = (I - [phi x]) C_nb``, shape (3,)."""
    c11, c21, c31 = C[0, 0], C[1, 0], C[2, 0]
    h2 = c11 * c11 + c21 * c21
    return np.array([c11 * c31, c21 * c31, -h2]) / max(h2, 1e-9)


@dataclass
class Aid:
    """Common tuning of an aid. ``gate_prob`` None means ungated."""

    name: str
    gate_prob: float | None = 0.999


@dataclass
class GpsPosition(Aid):
    """GPS position in local NED: ``z = r_hat(t_fix) + b_hat - r_gps``.

    ``b_hat`` is the estimated time-correlated GPS error (state block ``gps``).
    The receiver's one-sigma (``sigma_ned_m``, from GST when given, else from
    HDOP times the user-equivalent range error and the fix quality) is split
    into that correlated part (``correlated_fraction`` of the variance) and
    white noise (the rest, ``R``).
    """

    uere_m: float = 3.0
    vertical_factor: float = 1.8
    min_sigma_m: float = 0.5
    correlated_fraction: float = 0.85

    QUALITY = {1: 1.0, 2: 0.6, 3: 1.0, 4: 0.05, 5: 0.3, 6: 6.0}

    def sigma(self, fix: int, hdop: float | None, pos_std_m) -> np.ndarray | None:
        if pos_std_m is not None:
            sig = np.maximum(np.asarray(pos_std_m, float), self.min_sigma_m)
            return sig * max(self.QUALITY.get(fix, 1.0), 1.0) if fix == 6 else sig
        if hdop is None:
            hdop = 2.0
        s_h = max(self.min_sigma_m, hdop * self.uere_m * self.QUALITY.get(fix, 1.0))
        return np.array([s_h, s_h, s_h * self.vertical_factor])

    def matrices(self, dpos_ned_m: np.ndarray, sigma_ned_m: np.ndarray):
        """``dpos_ned_m``: predicted (with the bias) minus GPS position, NED, m (3,)."""
        H = np.zeros((3, S.N))
        H[:, S.pos] = np.eye(3)
        H[:, S.gps] = np.eye(3)
        white = (1.0 - self.correlated_fraction) * sigma_ned_m ** 2
        return np.asarray(dpos_ned_m, float), H, np.diag(white)


@dataclass
class GpsVelocity(Aid):
    """Horizontal velocity from RMC speed over ground and course (true)."""

    sigma_mps: float = 0.3
    course_sigma_rad: float = math.radians(8.0)

    def matrices(self, v_ne_hat: np.ndarray, speed_mps: float, course_rad: float):
        v_obs = np.array([speed_mps * math.cos(course_rad), speed_mps * math.sin(course_rad)])
        H = np.zeros((2, S.N))
        H[:, S.vel.start:S.vel.start + 2] = np.eye(2)
        # along-track from the speed, cross-track from the course
        c, s = math.cos(course_rad), math.sin(course_rad)
        along = self.sigma_mps ** 2
        cross = self.sigma_mps ** 2 + (speed_mps * self.course_sigma_rad) ** 2
        Rot = np.array([[c, -s], [s, c]])
        R = Rot @ np.diag([along, cross]) @ Rot.T
        return np.asarray(v_ne_hat[:2], float) - v_obs, H, R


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


def _horizontal_frame_rows(yaw: float, v_n: np.ndarray, C_nb: np.ndarray):
    """Forward/lateral horizontal velocity and their H rows (vel and att parts)."""
    c, s = math.cos(yaw), math.sin(yaw)
    fwd = c * v_n[0] + s * v_n[1]
    lat = -s * v_n[0] + c * v_n[1]
    yr = yaw_row(C_nb)
    h_fwd = np.zeros(S.N)
    h_fwd[S.vel.start] = c
    h_fwd[S.vel.start + 1] = s
    h_fwd[S.att] = lat * yr          # d(fwd)/d(yaw) = lat
    h_lat = np.zeros(S.N)
    h_lat[S.vel.start] = -s
    h_lat[S.vel.start + 1] = c
    h_lat[S.att] = -fwd * yr         # d(lat)/d(yaw) = -fwd
    return fwd, lat, h_fwd, h_lat


@dataclass
class PedestrianConstraint(Aid):
    """Chest-worn walker: little lateral and vertical velocity, averaged over a step.

    Velocities are the mean over the last step (the gait sway and bounce
    average out); the walking direction is taken as the chest's heading.
    """

    lateral_sigma_mps: float = 0.12
    vertical_sigma_mps: float = 0.08

    def matrices(self, yaw: float, v_mean_n: np.ndarray, C_nb: np.ndarray):
        _, lat, _, h_lat = _horizontal_frame_rows(yaw, v_mean_n, C_nb)
        # The walking direction is not the chest's heading to better than a few degrees, and a
        # lateral velocity error comes from the accelerometers at least as often as from the
        # heading: the constraint corrects velocity only, heading is left to gyro and compass.
        h_lat[S.att] = 0.0
        h_vert = np.zeros(S.N)
        h_vert[S.vel.start + 2] = 1.0
        H = np.vstack([h_lat, h_vert])
        z = np.array([lat, v_mean_n[2]])
        return z, H, np.diag([self.lateral_sigma_mps ** 2, self.vertical_sigma_mps ** 2])


@dataclass
class StepSpeed(Aid):
    """Forward speed from the step rate: ``v_fwd = L * f_step`` (L the learnt step length)."""

    sigma_mps: float = 0.1

    def matrices(self, yaw: float, v_mean_n: np.ndarray, C_nb: np.ndarray, step_len_m: float, f_step_hz: float):
        fwd, _, h_fwd, _ = _horizontal_frame_rows(yaw, v_mean_n, C_nb)
        h = h_fwd.copy()
        h[S.step] = -f_step_hz
        return np.array([fwd - step_len_m * f_step_hz]), h[None, :], np.array([[self.sigma_mps ** 2]])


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
        H[0, S.pos.start + 2] = 1.0
        # down position error: D_hat - D_ref = -(h_hat - h_ref)
        var = self.sigma0_m ** 2 + self.drift_m2ps * max(age_s, 0.0)
        return np.array([-(h_hat_m - h_ref_m)]), H, np.array([[var]])
