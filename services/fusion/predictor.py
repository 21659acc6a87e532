"""Output predictor: the navigation state at the newest IMU sample, pulled toward the delayed filter.

The filter fuses on a horizon delayed by the largest expected measurement
delay (GPS fixes arrive up to 0.7 s after their fix time), so its state is
that much in the past. The predictor integrates every IMU sample as it
arrives, with the filter's bias estimates, and keeps a short history of its
own states. Whenever the filter has advanced to an IMU sample time ``t_h``,
the predictor's state recorded at ``t_h`` is compared with the filter's and
the difference (position, velocity, attitude) is fed into the current state
with time constants ``tau_pos_s``, ``tau_vel_s``, ``tau_att_s`` (PX4 EKF2's
``EKF2_TAU_POS``/``EKF2_TAU_VEL`` complementary filter, ``output_predictor.cpp``).

The history is not rewritten on every correction: each entry remembers the
total correction applied up to its recording, and the comparison adds what
was applied since (``cum_now - cum_then``), which is what correcting every
entry would give, at O(1) per sample.

The attitude error is taken in the navigation frame, ``q_f = q(r) * q_p``
(``r`` a rotation vector in NED), and applied to the current attitude as a
navigation-frame rotation. A navigation-frame error carries over from the
delayed time to now whatever the body did in between, so a walker turning
at rate ``w`` with a horizon ``T`` gets the right correction; an error taken
in the body frame at ``t_h`` and applied to the body now would be off by the
rotation ``w T`` (PX4 PR 28751: 0.8 rad for a brisk turn and a 0.8 s horizon).

Large filter jumps (alignment, a heading taken anew, a restart) are not
smoothed: the engine calls :meth:`reset`, which starts again from the filter
state and integrates the buffered samples up to now. While the filter does
not know the heading (no compass, not walking with GNSS yet) the predictor
only coasts (:meth:`coast`): the filter's position moved on by its velocity.

No Earth-rate, Coriolis or transport-rate terms: over a one-second horizon at
walking speed they move the state by well under a millimetre (Earth rate
turns it by 0.004 deg), and the corrections pull it onto the filter (which
has them) anyway.
"""

from __future__ import annotations

import math
from collections import deque

from .strapdown import Strapdown, gap_travel_s, rotate_nav


class OutputPredictor:
    """Navigation state at the current time (plain floats, see the module docstring).

    Attributes
    ----------
    lat, lon, h, vn, ve, vd, qa, qb, qc, qd : float
        The predicted state (rad, m, m/s, quaternion ``q_nb``).
    t_ns : int or None
        Time of the predicted state (the newest IMU sample integrated).
    diff_sq_h_m2, diff_n, diff_max_h_m : float, int, float
        Horizontal distance predictor-minus-filter at the delayed time, before
        each correction: what the prediction costs (RMS = sqrt(sq / n)).
    """

    def __init__(self, tau_pos_s: float = 0.25, tau_vel_s: float = 0.25, tau_att_s: float = 0.5,
                 correct_every: int = 5, max_gap_s: float = 0.5, gap_velocity_tau_s: float = 0.0):
        self.tau_pos_s, self.tau_vel_s, self.tau_att_s = tau_pos_s, tau_vel_s, tau_att_s
        self.max_gap_s, self.gap_velocity_tau_s = max_gap_s, gap_velocity_tau_s
        self.correct_every = correct_every
        self.active = False
        self.t_ns: int | None = None
        self._hist: deque = deque()
        self.diff_sq_h_m2 = 0.0
        self.diff_n = 0
        self.diff_max_h_m = 0.0

    # ------------------------------------------------------------------ state
    def reset(self, ins: Strapdown, t_ns: int, samples) -> None:
        """Start from the filter state ``ins`` at ``t_ns`` and integrate ``samples``
        (``(t_ns, fx, fy, fz, wx, wy, wz)``, newer than ``t_ns``) up to now."""
        self.lat, self.lon, self.h = ins.lat, ins.lon, ins.h
        self.vn, self.ve, self.vd = ins.vn, ins.ve, ins.vd
        self.qa, self.qb, self.qc, self.qd = ins.qa, ins.qb, ins.qc, ins.qd
        self._take_filter_terms(ins)
        self.t_ns = t_ns
        self._cum = (0.0,) * 9          # pos NED m, vel NED m/s, att NED rad applied so far (immutable:
                                        # each history entry keeps the one of its time)
        self._hist.clear()
        self._last_corr_t = t_ns
        self._n = 0
        self.active = True
        self._record()
        for t, fx, fy, fz, wx, wy, wz, dt in samples:
            self.step(t, dt, fx, fy, fz, wx, wy, wz)

    def _take_filter_terms(self, ins: Strapdown) -> None:
        self.bg, self.ba = list(ins.bg), list(ins.ba)
        self.g = ins.g
        self.rn_h, self.re_h, self.cos_lat = ins.r_n + ins.h, ins.r_e + ins.h, ins.cos_lat

    def _record(self) -> None:
        self._hist.append((self.t_ns, self.lat, self.lon, self.h, self.vn, self.ve, self.vd,
                           self.qa, self.qb, self.qc, self.qd, self._cum))

    def step(self, t_ns: int, dt: float, fx: float, fy: float, fz: float, wx: float, wy: float, wz: float) -> None:
        """Integrate one IMU sample. After a gap (``dt`` over ``max_gap_s``) it is not integrated, as
        in the filter: the position moves on as the filter's does (:func:`~.strapdown.gap_travel_s`)."""
        if dt > self.max_gap_s:
            travel = gap_travel_s(dt, self.gap_velocity_tau_s)
            if travel > 0.0:
                self.lat += self.vn * travel / self.rn_h
                self.lon += self.ve * travel / (self.re_h * self.cos_lat)
                self.h -= self.vd * travel
        elif dt > 0.0:
            bg, ba = self.bg, self.ba
            wx -= bg[0]; wy -= bg[1]; wz -= bg[2]
            fx -= ba[0]; fy -= ba[1]; fz -= ba[2]
            a, b, c, d = self.qa, self.qb, self.qc, self.qd
            # body rotation q <- q * q(omega dt), second order in the angle
            hx, hy, hz = 0.5 * wx * dt, 0.5 * wy * dt, 0.5 * wz * dt
            r0 = 1.0 - 0.5 * (hx * hx + hy * hy + hz * hz)
            a, b, c, d = (a * r0 - b * hx - c * hy - d * hz,
                          a * hx + b * r0 + c * hz - d * hy,
                          a * hy - b * hz + c * r0 + d * hx,
                          a * hz + b * hy - c * hx + d * r0)
            # (the second-order update keeps |q| to 1e-8 per sample: normalised at each correction)
            self.qa, self.qb, self.qc, self.qd = a, b, c, d
            aa, bb, cc, dd = a * a, b * b, c * c, d * d
            an = (aa + bb - cc - dd) * fx + 2 * (b * c - a * d) * fy + 2 * (b * d + a * c) * fz
            ae = 2 * (b * c + a * d) * fx + (aa - bb + cc - dd) * fy + 2 * (c * d - a * b) * fz
            ad = 2 * (b * d - a * c) * fx + 2 * (c * d + a * b) * fy + (aa - bb - cc + dd) * fz + self.g
            vn, ve, vd = self.vn, self.ve, self.vd
            vn2, ve2, vd2 = vn + an * dt, ve + ae * dt, vd + ad * dt
            self.vn, self.ve, self.vd = vn2, ve2, vd2
            self.lat += 0.5 * (vn + vn2) * dt / self.rn_h
            self.lon += 0.5 * (ve + ve2) * dt / (self.re_h * self.cos_lat)
            self.h -= 0.5 * (vd + vd2) * dt
        self.t_ns = t_ns
        self._record()

    def coast(self, ins: Strapdown, t_h: int) -> None:
        """While the filter does not know the heading, the IMU's horizontal accelerations cannot be
        resolved: the filter's position moved on by its velocity (which GNSS gives), its velocity and
        attitude. A heading found later resets the predictor."""
        dt = (self.t_ns - t_h) * 1e-9
        rn_h, re_h = ins.r_n + ins.h, ins.r_e + ins.h
        self.lat = ins.lat + ins.vn * dt / rn_h
        self.lon = ins.lon + ins.ve * dt / (re_h * ins.cos_lat)
        self.h = ins.h - ins.vd * dt
        self.vn, self.ve, self.vd = ins.vn, ins.ve, ins.vd
        self.qa, self.qb, self.qc, self.qd = ins.qa, ins.qb, ins.qc, ins.qd
        self._take_filter_terms(ins)

    # ------------------------------------------------------------------ correction
    def correct(self, ins: Strapdown, t_h: int) -> None:
        """Pull toward the filter state ``ins`` valid at ``t_h`` (every ``correct_every`` calls)."""
        self._n += 1
        if self._n < self.correct_every:
            return
        hist = self._hist
        while hist and hist[0][0] < t_h:
            hist.popleft()
        if not hist or hist[0][0] != t_h:
            return                      # not a sample the predictor integrated (cannot happen in order)
        self._n = 0
        _, lat, lon, h, vn, ve, vd, qa, qb, qc, qd, cum_then = hist[0]
        cum = self._cum
        rn_h, re_h = ins.r_n + ins.h, ins.r_e + ins.h
        # filter minus predictor at t_h, with the corrections applied since that entry
        e = [(ins.lat - lat) * rn_h, (ins.lon - lon) * re_h * ins.cos_lat, h - ins.h,
             ins.vn - vn, ins.ve - ve, ins.vd - vd]
        for i in range(6):
            e[i] -= cum[i] - cum_then[i]
        self.diff_sq_h_m2 += e[0] * e[0] + e[1] * e[1]
        self.diff_n += 1
        dh = math.hypot(e[0], e[1])
        if dh > self.diff_max_h_m:
            self.diff_max_h_m = dh
        # q_f * conj(q_p): the navigation-frame rotation from the predictor's attitude to the filter's
        fa, fb, fc, fd = ins.qa, ins.qb, ins.qc, ins.qd
        w = fa * qa + fb * qb + fc * qc + fd * qd
        sgn = 2.0 if w >= 0.0 else -2.0
        rx = sgn * (-fa * qb + qa * fb - (fc * qd - fd * qc))
        ry = sgn * (-fa * qc + qa * fc - (fd * qb - fb * qd))
        rz = sgn * (-fa * qd + qa * fd - (fb * qc - fc * qb))
        ex, ey, ez = rx - (cum[6] - cum_then[6]), ry - (cum[7] - cum_then[7]), rz - (cum[8] - cum_then[8])
        dt = max((t_h - self._last_corr_t) * 1e-9, 1e-3)
        self._last_corr_t = t_h
        kp = dt / max(self.tau_pos_s, dt)
        kv = dt / max(self.tau_vel_s, dt)
        ka = dt / max(self.tau_att_s, dt)
        cn, ce, cd = kp * e[0], kp * e[1], kp * e[2]
        self.lat += cn / self.rn_h
        self.lon += ce / (self.re_h * self.cos_lat)
        self.h -= cd
        self.vn += kv * e[3]; self.ve += kv * e[4]; self.vd += kv * e[5]
        ra, rb, rc = ka * ex, ka * ey, ka * ez
        self.qa, self.qb, self.qc, self.qd = rotate_nav(self.qa, self.qb, self.qc, self.qd, ra, rb, rc)
        self._cum = tuple(c + v for c, v in zip(cum, (cn, ce, cd, kv * e[3], kv * e[4], kv * e[5], ra, rb, rc)))
        self._take_filter_terms(ins)
