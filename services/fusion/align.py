"""Alignment: level, first gyro bias and heading, only when that is safe.

The aligner sums the IMU samples in blocks over a sliding window of
``window_s`` (the window's length is read from the sample times, so any IMU
rate works) and decides, when the engine has a position:

- **at rest** (the specific force's magnitude and the rates are quiet): roll
  and pitch from the mean specific force, the gyro bias from the mean rate
  (Earth rate is below one count of these gyros);
- **on the move with GNSS** (a fix with speed above ``min_speed_mps`` in the
  last 1.5 s): roll and pitch from the walking mean, heading from the GNSS
  course, velocity from the fix, and no gyro bias (a moving window's mean
  rate is the motion, not the bias);
- otherwise it waits (``refused_moving``): a moving window's mean rate taken
  as the gyro bias sends a unit kilometres off.

Yaw comes from a compass heading when there is one (waiting ``yaw_wait_s``
for it); without, at rest, it is unknown (the engine says so and finds it
from the GNSS course later).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class Alignment:
    """The initial attitude and what is known about it."""

    t_ns: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    yaw_known: bool
    yaw_sigma_rad: float          # pi when unknown
    at_rest: bool
    v_n_mps: tuple[float, float, float]
    gyro_bias_radps: tuple[float, float, float]


class Aligner:
    """Sliding-window IMU statistics and the alignment decision (see the module docstring)."""

    def __init__(self, window_s: float, yaw_wait_s: float, rest_accel_std_mps2: float, rest_gyro_std_radps: float,
                 rest_gyro_mean_radps: float, min_speed_mps: float, course_sigma_rad: float,
                 yaw_sigma_rad: float, block_n: int = 10):
        self.window_s, self.yaw_wait_s = window_s, yaw_wait_s
        self.rest_accel_std, self.rest_gyro_std, self.rest_gyro_mean = (
            rest_accel_std_mps2, rest_gyro_std_radps, rest_gyro_mean_radps)
        self.min_speed, self.course_sigma, self.yaw_sigma = min_speed_mps, course_sigma_rad, yaw_sigma_rad
        self.block_n = block_n
        self._acc = [0.0] * 12        # sums: f (3), w (3), n, |f|, |f|^2, w^2 (3)
        self._block_t0: int | None = None
        self._blocks: deque = deque()  # (t_first_ns, t_last_ns, sums)
        self.first_t: int | None = None
        self.refused_moving = False

    def add(self, t: int, fx: float, fy: float, fz: float, wx: float, wy: float, wz: float) -> bool:
        """One sample; True when a block closed (time to :meth:`try_align`)."""
        acc = self._acc
        acc[0] += fx; acc[1] += fy; acc[2] += fz
        acc[3] += wx; acc[4] += wy; acc[5] += wz; acc[6] += 1
        ff = fx * fx + fy * fy + fz * fz
        acc[7] += math.sqrt(ff); acc[8] += ff
        acc[9] += wx * wx; acc[10] += wy * wy; acc[11] += wz * wz
        if self.first_t is None:
            self.first_t = t
        if self._block_t0 is None:
            self._block_t0 = t
        if acc[6] < self.block_n:
            return False
        blocks = self._blocks
        blocks.append((self._block_t0, t, tuple(acc)))
        self._block_t0 = None
        for i in range(len(acc)):
            acc[i] = 0.0
        # keep the newest blocks that still cover the window
        while len(blocks) > 1 and self._span(1) >= self.window_s * 0.999:
            blocks.popleft()
        return True

    def _span(self, skip: int = 0) -> float:
        """Seconds covered by the blocks after the first ``skip`` (one sample interval included)."""
        blocks = self._blocks
        first, last = blocks[skip][0], blocks[-1][1]
        n = sum(b[2][6] for i, b in enumerate(blocks) if i >= skip)
        if n < 2:
            return 0.0
        return (last - first) * 1e-9 * n / (n - 1)

    def try_align(self, t: int, have_position: bool, yaw_candidate: float | None,
                  vel_candidate: tuple[int, float, float] | None) -> Alignment | None:
        """The alignment, or None (not enough data, no position, waiting for a compass, or moving without GNSS).

        ``vel_candidate``: (t_ns, speed m/s, course rad) of the newest fix with a velocity.
        """
        self.refused_moving = False
        if not self._blocks or self._span() < self.window_s * 0.999 or not have_position:
            return None
        if yaw_candidate is None and (t - self.first_t) * 1e-9 < self.window_s + self.yaw_wait_s:
            return None
        tot = [sum(b[2][i] for b in self._blocks) for i in range(12)]
        n = tot[6]
        fx, fy, fz = tot[0] / n, tot[1] / n, tot[2] / n
        w_mean = (tot[3] / n, tot[4] / n, tot[5] / n)
        f_norm = tot[7] / n
        f_std = math.sqrt(max(tot[8] / n - f_norm * f_norm, 0.0))
        w_std = max(math.sqrt(max(tot[9 + i] / n - w_mean[i] ** 2, 0.0)) for i in range(3))
        at_rest = (f_std < self.rest_accel_std and w_std < self.rest_gyro_std
                   and math.sqrt(sum(w * w for w in w_mean)) < self.rest_gyro_mean)
        vel = vel_candidate
        moving_with_gnss = vel is not None and vel[1] >= self.min_speed and 0 <= t - vel[0] <= 1_500_000_000
        if not at_rest and not moving_with_gnss:
            self.refused_moving = True
            return None
        roll = math.atan2(-fy, -fz)
        pitch = math.atan2(fx, math.hypot(fy, fz))
        if yaw_candidate is not None:
            yaw, known, sigma = yaw_candidate, True, self.yaw_sigma
        elif not at_rest:
            yaw, known, sigma = vel[2], True, self.course_sigma    # walking: the chest faces the course
        else:
            yaw, known, sigma = 0.0, False, math.pi                 # at rest without a compass: unknown yet
        v0 = (0.0, 0.0, 0.0) if at_rest else (vel[1] * math.cos(vel[2]), vel[1] * math.sin(vel[2]), 0.0)
        return Alignment(t, roll, pitch, yaw, known, sigma, at_rest, v0, w_mean if at_rest else (0.0, 0.0, 0.0))
