"""Stationary and step detectors on the chest-worn IMU, per sample, plain floats; the step accumulator."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


def _axis_std(sums: list, n: float) -> tuple:
    """Per-axis standard deviations from sums ``(x, y, z, x^2, y^2, z^2)`` of ``n`` samples."""
    return tuple(math.sqrt(max(sums[3 + i] / n - (sums[i] / n) ** 2, 0.0)) for i in range(3))


class StationaryDetector:
    """Fires when the specific-force magnitude and the rate are quiet over a window.

    Statistics are kept per block of samples (sum and sum of squares) so the
    per-sample cost is a few additions; the decision uses the last
    ``blocks`` blocks.

    A walker setting off accelerates forward before the gait's bounce is any
    size, and ``|f_b| = sqrt(g^2 + a^2)`` hardly moves then: judged by the
    magnitude alone, a rest lasted until the walker was at 0.1-0.4 m/s, and
    the zero-velocity updates held that motion at zero. So a rest that has
    filled the window also ends when any axis of ``f_b`` spreads
    (``axis_exit``); until the magnitude shows the walk, it comes back only
    when the axes are quiet too. A rest begins on the magnitude and the rate
    alone (a stop's deceleration is still in the window then).

    Parameters
    ----------
    accel_std_mps2 : float
        Maximum standard deviation of |f_b| over the window, and of each axis of f_b to stay at rest.
    gyro_rms_radps : float
        Maximum RMS of the bias-corrected rate over the window.
    axis_exit : bool
        End a rest on the spread of an axis as well as on the magnitude's.
    """

    def __init__(self, accel_std_mps2: float = 0.35, gyro_rms_radps: float = 0.08, blocks: int = 5,
                 axis_exit: bool = True):
        self.accel_std = accel_std_mps2
        self.gyro_rms = gyro_rms_radps
        self.axis_exit = axis_exit
        self.blocks: deque = deque(maxlen=blocks)
        self._n = 0
        self._sa = self._saa = self._sw = 0.0
        self._sg = [0.0] * 6
        self._sf = [0.0] * 6
        self._rest_blocks = 0          # blocks since the rest began
        self._leaving = False          # a rest ended on the axes while the magnitude was quiet
        self.std_accel_axes = (0.0, 0.0, 0.0)
        self.stationary = False
        self.mean_gyro = (0.0, 0.0, 0.0)
        self.std_gyro = (0.0, 0.0, 0.0)
        self.mean_accel_norm = 0.0
        self.rate2 = 0.0

    def add(self, fx, fy, fz, wx, wy, wz, bgx, bgy, bgz) -> None:
        a = math.sqrt(fx * fx + fy * fy + fz * fz)
        sf = self._sf
        sf[0] += fx; sf[1] += fy; sf[2] += fz
        sf[3] += fx * fx; sf[4] += fy * fy; sf[5] += fz * fz
        self._sa += a
        self._saa += a * a
        ux, uy, uz = wx - bgx, wy - bgy, wz - bgz
        self.rate2 = ux * ux + uy * uy + uz * uz       # the latest sample's, (rad/s)^2
        self._sw += self.rate2
        sg = self._sg
        sg[0] += wx; sg[1] += wy; sg[2] += wz
        sg[3] += wx * wx; sg[4] += wy * wy; sg[5] += wz * wz
        self._n += 1

    def end_block(self) -> bool:
        """Close the current block and re-evaluate; returns ``stationary``."""
        if self._n:
            self.blocks.append((self._n, self._sa, self._saa, self._sw, tuple(self._sg), tuple(self._sf)))
        self._n = 0
        self._sa = self._saa = self._sw = 0.0
        self._sg = [0.0] * 6
        self._sf = [0.0] * 6
        if len(self.blocks) < self.blocks.maxlen:
            self.stationary = False
            return False
        n = sa = saa = sw = 0.0
        g = [0.0] * 6
        f = [0.0] * 6
        for bn, bsa, bsaa, bsw, bsg, bsf in self.blocks:
            n += bn; sa += bsa; saa += bsaa; sw += bsw
            for i in range(6):
                g[i] += bsg[i]
                f[i] += bsf[i]
        gx, gy, gz = g[0], g[1], g[2]
        self.std_gyro = _axis_std(g, n)
        self.std_accel_axes = _axis_std(f, n)
        mean = sa / n
        var = max(saa / n - mean * mean, 0.0)
        self.mean_accel_norm = mean
        self.mean_gyro = (gx / n, gy / n, gz / n)
        quiet = math.sqrt(var) < self.accel_std and math.sqrt(sw / n) < self.gyro_rms
        axes = not self.axis_exit or max(self.std_accel_axes) < self.accel_std
        if not quiet:
            self._leaving = False
            stationary = False
        elif self.stationary:
            # a stop's deceleration is in the window until the rest has lasted as long as it
            stationary = axes or (not self._leaving and self._rest_blocks < self.blocks.maxlen)
            self._leaving = self._leaving or not stationary
        else:
            stationary = axes or not self._leaving
        self._rest_blocks = self._rest_blocks + 1 if stationary else 0
        self.stationary = stationary
        return stationary


class StepDetector:
    """Steps from peaks of the low-passed specific-force magnitude (chest bounce).

    A step is a maximum of the filtered |f_b| above ``g + threshold``, at
    least ``min_interval_s`` after the previous one. The low-pass follows the
    sample interval of the data (``rate_hz`` only until the second sample). ``frequency_hz`` is the
    inverse of the mean of the last intervals (bounded to a walking range).
    """

    def __init__(self, g_mps2: float = 9.81, threshold_mps2: float = 1.0, cutoff_hz: float = 3.0,
                 min_interval_s: float = 0.3, max_interval_s: float = 1.2, rate_hz: float = 100.0):
        self.g = g_mps2
        self.threshold = threshold_mps2
        self.min_interval_ns = int(min_interval_s * 1e9)
        self.max_interval_ns = int(max_interval_s * 1e9)
        self.cutoff_hz = cutoff_hz
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / rate_hz)   # until the data gives the rate
        self._last_t: int | None = None
        self._dt_ns = 0
        self._lp = g_mps2
        self._above = False
        self._peak = 0.0
        self._peak_t = 0
        self.last_step_ns: int | None = None
        self._idle_from: int | None = None
        self.intervals: deque = deque(maxlen=4)
        self.steps = 0
        self.new_step = False
        self._lo = self._hi = g_mps2
        self.last_app = 0.0      # peak-to-peak of the filtered |f_b| over the last step, m/s^2

    def add(self, t_ns: int, fx: float, fy: float, fz: float) -> bool:
        """Feed one sample; True when a step has just been completed."""
        last = self._last_t
        self._last_t = t_ns
        if last is not None and t_ns - last != self._dt_ns:
            # the low-pass's gain from the sample interval the data has (any IMU rate)
            self._dt_ns = t_ns - last
            self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * self._dt_ns * 1e-9)
        a = math.sqrt(fx * fx + fy * fy + fz * fz)
        lp = self._lp + self._alpha * (a - self._lp)
        self._lp = lp
        if lp > self._hi:
            self._hi = lp
        elif lp < self._lo:
            self._lo = lp
        if lp > self.g + self.threshold:
            if not self._above or lp > self._peak:
                self._peak, self._peak_t = lp, t_ns
            self._above = True
            return False
        if self._above and lp < self.g:
            self._above = False
            t = self._peak_t
            last = self.last_step_ns
            if last is None or t - last >= self.min_interval_ns:
                if last is not None and t - last <= self.max_interval_ns:
                    self.intervals.append(t - last)
                elif last is not None:
                    self.intervals.clear()
                self.last_step_ns = t
                self.steps += 1
                self.last_app = self._hi - self._lo
                self._hi = self._lo = lp
                return True
        return False

    def gap(self, t_ns: int) -> None:
        """The samples before ``t_ns`` were lost: the step under way and the intervals are forgotten,
        and the time without a step counts from ``t_ns`` (the walker's steps went on unseen)."""
        self.last_step_ns = None
        self.intervals.clear()
        self._above = False
        self._last_t = None
        self._idle_from = t_ns

    def walking(self, t_ns: int) -> bool:
        """A step in the last ``1.5 * max_interval_s``."""
        return self.last_step_ns is not None and t_ns - self.last_step_ns < self.max_interval_ns * 1.5

    def idle_s(self, t_ns: int) -> float:
        """Seconds since the last step, or since a gap in the samples (infinite before either)."""
        last = self.last_step_ns if self.last_step_ns is not None else self._idle_from
        return math.inf if last is None else (t_ns - last) * 1e-9

    def excursion_m(self) -> float:
        """Vertical excursion of the chest over the last step, m (sinusoidal bounce at the step rate)."""
        f = self.frequency_hz
        if f <= 0.0:
            return 0.0
        w = 2.0 * math.pi * f
        # the low-pass attenuates the bounce: undo its gain at the step rate
        gain = 1.0 / math.sqrt(1.0 + (f / self.cutoff_hz) ** 2)
        return self.last_app / gain / (w * w)

    @property
    def frequency_hz(self) -> float:
        if not self.intervals:
            return 0.0
        return 1e9 * len(self.intervals) / sum(self.intervals)


@dataclass(frozen=True, slots=True)
class StepSummary:
    """The unit's velocity over one step, resolved along the walking direction (means over the step).

    ``fwd_mps``, ``lat_mps``: along and across the walking direction; ``vd_mps``: down;
    ``cos_mean``, ``sin_mean``: the walking direction's mean (a unit vector, NED north/east);
    ``turn_rad``: how much it turned during the step.
    """

    fwd_mps: float
    lat_mps: float
    vd_mps: float
    cos_mean: float
    sin_mean: float
    turn_rad: float


class StepAccumulator:
    """Sums, per IMU sample, the INS velocity in the walking direction until the step detector fires."""

    __slots__ = ("_fwd", "_lat", "_vd", "_c", "_s", "_n", "_start")

    def __init__(self):
        self.clear()

    def clear(self) -> None:
        """Forget the step being summed (its heading was wrong, or it is over)."""
        self._fwd = self._lat = self._vd = self._c = self._s = 0.0
        self._n = 0
        self._start: tuple[float, float] | None = None

    def add(self, c: float, s: float, vn: float, ve: float, vd: float) -> None:
        """One sample: walking direction (``c``, ``s`` = cos, sin) and NED velocity."""
        self._fwd += c * vn + s * ve
        self._lat += c * ve - s * vn
        self._vd += vd
        self._c += c
        self._s += s
        self._n += 1
        if self._start is None:
            self._start = (c, s)

    def close(self, c: float, s: float) -> StepSummary | None:
        """The step just detected (None when nothing was summed); the next starts at (``c``, ``s``)."""
        n = self._n
        if not n:
            return None
        c0, s0 = self._start
        turn = abs(math.atan2(c0 * s - s0 * c, c0 * c + s0 * s))
        mc, ms = self._c / n, self._s / n
        nm = math.hypot(mc, ms) or 1.0
        step = StepSummary(self._fwd / n, self._lat / n, self._vd / n, mc / nm, ms / nm, turn)
        self.clear()
        self._start = (c, s)
        return step


class GaitDirection:
    """The walking direction in the unit's levelled frame, from the trunk's fore-aft surge.

    Walking, the trunk surges forward and back once per step and sways left and right once per
    stride (two steps); its vertical bounce is at the step rate too, but vertical. So at the step
    frequency the horizontal acceleration of a chest-worn unit is a line along the walking
    direction, and that line's angle from the unit's x axis (levelled, so that the heading cancels)
    is the mounting offset, with or without GNSS.

    Samples (``ax``, ``ay``: the specific force along the levelled x and y axes of the unit) are
    kept over ``window_s`` of walking; :meth:`direction` takes their Fourier component at the step
    frequency (searched within 15 % of the step detector's) and the principal axis of that complex
    2-vector. The power across that axis (none for a line) gives the angle's own sigma, and with
    the amplitude says how much of a surge there was: a unit held in the hand, or shuffling, gives
    no line.
    """

    def __init__(self, window_s: float = 8.0):
        self.window_s = window_s
        self.t: list[float] = []
        self.x: list[float] = []
        self.y: list[float] = []
        self.start_ns: int | None = None
        self.steps_at_start = 0

    def add(self, t_ns: int, ax: float, ay: float, steps: int) -> bool:
        """One sample while walking; True when the window is full (call :meth:`direction`, then :meth:`reset`)."""
        if self.start_ns is None:
            self.start_ns, self.steps_at_start = t_ns, steps
        self.t.append((t_ns - self.start_ns) * 1e-9)
        self.x.append(ax)
        self.y.append(ay)
        return self.t[-1] >= self.window_s

    def reset(self) -> None:
        self.t.clear(); self.x.clear(); self.y.clear()
        self.start_ns = None

    def direction(self, step_hz: float):
        """``(angle_rad, sigma_rad, amplitude_mps2)`` of the surge at about ``step_hz``, or None.

        The angle is of the walking direction from the unit's x axis, in (-pi/2, pi/2]: a line has
        no sign, and a strapped unit faces forward."""
        if step_hz <= 0.0 or len(self.t) < 16:
            return None
        t = np.asarray(self.t)
        x = np.asarray(self.x); y = np.asarray(self.y)
        x = x - x.mean(); y = y - y.mean()
        # a Hann window: the sway, at half the step rate and often the larger, would otherwise
        # leak into the step rate's component by a few per cent of itself (degrees of angle)
        span = max(t[-1] - t[0], 1e-6)
        win = 0.5 - 0.5 * np.cos(2.0 * np.pi * (t - t[0]) / span)
        x = x * win; y = y * win
        freqs = step_hz * np.linspace(0.85, 1.15, 31)
        E = np.exp(-2j * np.pi * np.outer(freqs, t))
        X, Y = E @ x, E @ y
        power = np.abs(X) ** 2 + np.abs(Y) ** 2
        k = int(np.argmax(power))
        X, Y = X[k], Y[k]
        xy = float((X * np.conj(Y)).real)
        M = np.array([[abs(X) ** 2, xy], [xy, abs(Y) ** 2]])
        w, V = np.linalg.eigh(M)
        if w.sum() <= 0.0:
            return None
        angle = math.atan2(V[1, 1], V[0, 1])
        if angle > math.pi / 2:
            angle -= math.pi
        elif angle <= -math.pi / 2:
            angle += math.pi
        amplitude = 2.0 * math.sqrt(float(power[k])) / float(win.sum())
        # what lies across the line is noise; it tilts the line by about its ratio to the line
        return angle, math.sqrt(max(float(w[0]), 0.0) / float(w[1])), amplitude
