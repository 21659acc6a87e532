"""Closed-loop error-state Kalman filter: covariance propagation, gated correction.

The filter estimates the error of the nominal :class:`~.strapdown.Strapdown`
state (layout in :mod:`.state`); after every correction the estimate is fed
back into the nominal state and the error state is zero again, so only the
covariance ``P`` is carried.

Continuous error model (estimate minus truth, ``C = C_nb``)::

    d(pos)/dt = vel
    d(vel)/dt = [f_n x] att - C ba - (2 omega_ie_n + omega_en_n) x vel
    d(att)/dt = -omega_in_n x att + C bg
    d(ba)/dt  = -ba / tau_a + w_ba      d(bg)/dt = -bg / tau_g + w_bg
    d(step)/dt = w_step
    d(gps)/dt  = -gps / tau_gps + w_gps          (GPS bias, Gauss-Markov)
    d(mount)/dt = w_mount                        (mounting offset, a random constant)

Propagation uses ``Phi = I + F T + (F T)^2 / 2`` over an interval ``T`` of
several IMU samples, with ``f_n`` the mean specific force over the interval.

Measurements follow pyins: ``z = h(x_hat) - observation = H dx + noise``
(PX4's innovation sign: prediction minus observation).

References
----------
P. D. Groves, 2013, sec. 14.2; pyins ``kalman.correct``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .state import S

# Chi-square quantiles, chi2.ppf(p, dof) for dof 1..3 (no scipy dependency).
CHI2 = {
    0.99: (6.635, 9.210, 11.345),
    0.999: (10.828, 13.816, 16.266),
    0.9999: (15.137, 18.421, 21.108),
}


def chi2_threshold(prob: float, dof: int) -> float:
    return CHI2[prob][dof - 1]


def skew(v) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _set_skew(F: np.ndarray, row: int, col: int, v, sign: float) -> None:
    """``F[row:row+3, col:col+3] = sign * [v x]``, element by element (no temporary array)."""
    x, y, z = sign * float(v[0]), sign * float(v[1]), sign * float(v[2])
    F[row, col + 1] = -z; F[row, col + 2] = y
    F[row + 1, col] = z; F[row + 1, col + 2] = -x
    F[row + 2, col] = -y; F[row + 2, col + 1] = x


@dataclass
class Correction:
    """The outcome of one gated measurement (what the AidReport carries)."""

    innovation: np.ndarray
    innovation_var: np.ndarray
    test_ratio: float
    rejected: bool
    fused: bool
    dx: np.ndarray | None


class ErrorStateEKF:
    """Covariance ``P`` (N, N) of the error state and the generic update.

    Parameters
    ----------
    P0 : ndarray (N,)
        Initial variances.
    noise : dict
        ``accel_psd_m2ps3`` (m/s^2)^2/Hz, ``gyro_psd_rad2ps`` (rad/s)^2/Hz, ``ba_psd_m2ps5``
        (m/s^2)^2/s, ``bg_psd_rad2ps3`` (rad/s)^2/s (bias random walks), ``tau_ba_s``, ``tau_bg_s``
        (bias correlation times), ``step_psd_m2ps`` m^2/s, ``mount_psd_rad2ps`` rad^2/s,
        ``tau_gps_s`` (GPS error correlation time).
    """

    def __init__(self, P0: np.ndarray, noise: dict):
        self.N = S.N
        self.P = np.diag(np.asarray(P0, float))
        self.noise = dict(noise)
        self._I = np.eye(self.N)
        self._F = np.zeros((self.N, self.N))
        q = np.zeros(self.N)
        q[S.vel] = noise["accel_psd_m2ps3"]
        q[S.att] = noise["gyro_psd_rad2ps"]
        q[S.ba] = noise["ba_psd_m2ps5"]
        q[S.bg] = noise["bg_psd_rad2ps3"]
        q[S.step] = noise["step_psd_m2ps"]
        q[S.mount] = noise.get("mount_psd_rad2ps", 0.0)
        self._qc = q
        self._F[S.pos, S.vel] = np.eye(3)
        self._F[S.ba, S.ba] = -np.eye(3) / noise["tau_ba_s"]
        self._F[S.bg, S.bg] = -np.eye(3) / noise["tau_bg_s"]
        self._F[S.gps, S.gps] = -np.eye(3) / noise["tau_gps_s"]
        self.gps_sigma = np.array([3.0, 3.0, 5.0])   # current GPS bias sigma (from the receiver's reports)
        self._diag = np.diag_indices(self.N)
        self.log = None          # a smoother.SmootherLog records what the backward pass needs
        self._vel, self._att = S.index("vel"), S.index("att")

    @classmethod
    def aligned(cls, noise: dict, *, pos_sigma_m: float, pos_from_gps: bool, gps_bias_share: float,
                vel_sigma_mps: float, att_sigma_rad, ba_sigma_mps2: float, bg_sigma_radps: float,
                step_sigma_m: float, mount_sigma_rad: float,
                vertical_sigma_m: float | None = None) -> "ErrorStateEKF":
        """The filter right after alignment, its initial covariance built from what is known.

        ``pos_sigma_m``: one-sigma of the start position per horizontal axis
        (``vertical_sigma_m`` vertically when it is a GPS fix: the fix's own; default twice the
        horizontal). A start position from a GPS fix carries the fix's
        error, and ``gps_bias_share`` of its variance is the receiver's slow bias: the position
        error and the GPS-bias error start correlated (-1), so the first fixes do not pull the
        position toward a bias they share.
        """
        P0 = np.zeros(S.N)
        P0[S.pos] = pos_sigma_m ** 2
        sig_v = 2.0 * pos_sigma_m if vertical_sigma_m is None else vertical_sigma_m
        P0[S.index("pos", 2)] = (sig_v if pos_from_gps else pos_sigma_m) ** 2
        P0[S.vel] = vel_sigma_mps ** 2
        P0[S.att] = np.asarray(att_sigma_rad, float) ** 2
        P0[S.ba] = ba_sigma_mps2 ** 2
        P0[S.bg] = bg_sigma_radps ** 2
        P0[S.step] = step_sigma_m ** 2
        P0[S.mount] = mount_sigma_rad ** 2
        ekf = cls(P0, noise)
        sig_b = np.array([pos_sigma_m, pos_sigma_m, sig_v]) * math.sqrt(gps_bias_share)
        P = ekf.P
        for i in range(3):
            g, p = S.index("gps", i), S.index("pos", i)
            P[g, g] = sig_b[i] ** 2
            if pos_from_gps:
                P[p, g] = P[g, p] = -sig_b[i] ** 2
        ekf.gps_sigma = sig_b
        return ekf

    def propagate(self, T: float, f_n: np.ndarray, C_nb: np.ndarray, omega_in_n: np.ndarray,
                  coriolis_n: np.ndarray, extra_q: np.ndarray | None = None, t_ns: int = 0,
                  bg_held: np.ndarray | None = None) -> None:
        """Propagate ``P`` over ``T`` s with the mean specific force ``f_n`` (3,) (``t_ns``: for the log;
        ``bg_held``: (3,) bool, the gyro axes whose rate the strapdown held, ``Strapdown.bg_hold``)."""
        if T <= 0.0:
            return
        F = self._F
        _set_skew(F, self._vel, self._att, f_n, 1.0)
        F[S.vel, S.ba] = -C_nb
        _set_skew(F, self._vel, self._vel, coriolis_n, -1.0)
        _set_skew(F, self._att, self._att, omega_in_n, -1.0)
        # an axis whose rate the strapdown holds at rest does not integrate the bias error
        F[S.att, S.bg] = C_nb if bg_held is None else C_nb * ~bg_held
        FT = F * T
        Phi = self._I + FT + 0.5 * (FT @ FT)
        P = Phi @ self.P @ Phi.T
        q = self._qc * T
        q[S.gps] = 2.0 * self.gps_sigma ** 2 / self.noise["tau_gps_s"] * T
        if extra_q is not None:
            q = q + extra_q * T
        # position picks up the integrated velocity noise (T^3/3 term)
        q[S.pos] += self.noise["accel_psd_m2ps3"] * T ** 3 / 3.0
        P[self._diag] += q
        if self.log is not None:
            self.log.propagate(t_ns, self.P, Phi, q)
        self.P = 0.5 * (P + P.T)

    def propagate_gap(self, T: float, travel_s: float, t_ns: int = 0) -> None:
        """Propagate ``P`` over a gap of ``T`` s in the IMU's samples, across which nothing was
        integrated and the position moved on by ``travel_s`` seconds of the velocity
        (:func:`~.strapdown.gap_travel_s`): the position error takes that much of the velocity
        error, the slow states decay and gain their noise over ``T``, and the attitude and the
        velocity keep theirs (no force or rate was integrated to couple them)."""
        if T <= 0.0:
            return
        Phi = self._I.copy()
        Phi[S.pos, S.vel] = np.eye(3) * travel_s
        noise = self.noise
        for block, tau in ((S.ba, noise["tau_ba_s"]), (S.bg, noise["tau_bg_s"]), (S.gps, noise["tau_gps_s"])):
            Phi[block, block] = np.eye(3) * math.exp(-T / tau)
        P = Phi @ self.P @ Phi.T
        q = self._qc * T
        q[S.gps] = 2.0 * self.gps_sigma ** 2 / noise["tau_gps_s"] * T
        q[S.pos] += noise["accel_psd_m2ps3"] * T ** 3 / 3.0
        P[self._diag] += q
        if self.log is not None:
            self.log.propagate(t_ns, self.P, Phi, q)
        self.P = 0.5 * (P + P.T)

    def correct(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float | None,
                fuse: bool = True, frozen=None, gate_floor_var: float = 0.0) -> Correction:
        """Gate and fuse ``z = H dx + v``, ``v ~ N(0, R)``.

        ``gate`` is the chi-square threshold (None: no gate). The test ratio is
        ``z' S^-1 z / gate`` (reject when > 1), as PX4 EKF2 reports it; with
        ``gate_floor_var`` the test uses ``S + gate_floor_var I`` instead.
        ``frozen`` states (a slice or index list) are "considered" (Schmidt-Kalman): their uncertainty
        enters the innovation covariance but they are not corrected (zero gain
        rows; the Joseph form keeps ``P`` right for any gain).
        Returns the :class:`Correction`; its ``dx`` is the error estimate to feed back.
        """
        P = self.P
        PHt = P @ H.T
        Sm = H @ PHt + R
        try:
            Sinv = np.linalg.inv(Sm)
        except np.linalg.LinAlgError:
            return Correction(z, np.diag(Sm).copy(), math.inf, True, False, None)
        if gate_floor_var > 0.0:
            # the gate tests against S plus a floor: an innovation that small is the
            # filter's own error, never a blunder worth refusing (RTK: S is centimetres)
            d2 = float(z @ np.linalg.solve(Sm + np.eye(len(z)) * gate_floor_var, z))
        else:
            d2 = float(z @ Sinv @ z)
        ratio = d2 / gate if gate else 0.0
        rejected = bool(gate is not None and ratio > 1.0)
        if rejected or not fuse:
            return Correction(z, np.diag(Sm).copy(), ratio, rejected, False, None)
        K = PHt @ Sinv
        if frozen is not None:
            K[frozen, :] = 0.0
        dx = K @ z
        IKH = self._I - K @ H
        P = IKH @ P @ IKH.T + K @ R @ K.T   # Joseph form: stays symmetric positive
        self.P = 0.5 * (P + P.T)
        if self.log is not None:
            self.log.feedback(dx)
        return Correction(z, np.diag(Sm).copy(), ratio, False, True, dx)

    def reset_block(self, indices, variances, t_ns: int | None = None) -> None:
        """Forget what the filter knew about some states: their rows and columns of ``P``
        are cleared and their variances set to ``variances`` (a re-initialisation, e.g. a
        heading taken from the GNSS course, or a position taken from a fix after divergence).
        ``t_ns``: the state's time, for the smoother's log (None: the previous step's)."""
        idx = np.atleast_1d(np.asarray(indices, int))
        if self.log is not None:
            # for the smoother a re-initialisation is a step x+ = Phi x + w with Phi's rows of those
            # states zero and w their new variances: what was known of them does not carry across,
            # what is known of the other states does
            Phi = np.eye(self.N)
            Phi[idx, idx] = 0.0
            q = np.zeros(self.N)
            q[idx] = np.broadcast_to(np.asarray(variances, float), idx.shape)
            self.log.propagate(t_ns, self.P, Phi, q)
        P = self.P
        P[idx, :] = 0.0
        P[:, idx] = 0.0
        P[idx, idx] = np.broadcast_to(np.asarray(variances, float), idx.shape)

    def add_noise(self, indices, variances, t_ns: int | None = None) -> None:
        """Add independent noise of ``variances`` to some states at once (a step ``x+ = x + w``):
        the GNSS error when the receiver's stated sigma grows (worse conditions, a lower fix
        quality) gains a new part of its own, on top of the slow error it had.
        ``t_ns``: the state's time, for the smoother's log (None: the previous step's)."""
        idx = np.atleast_1d(np.asarray(indices, int))
        q = np.zeros(self.N)
        q[idx] = np.broadcast_to(np.asarray(variances, float), idx.shape)
        if self.log is not None:
            self.log.propagate(t_ns, self.P, np.eye(self.N), q)
        self.P[np.diag_indices(self.N)] += q

    def std(self, block: slice) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.P)[block], 0.0))
