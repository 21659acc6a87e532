"""The IMU clock model: the device's sample counter mapped to the host clock (pure, no I/O).

The IMU samples on its own crystal and numbers each frame with a 16-bit
counter. The host sees each frame at ``t_rx_ns``: the sampling instant plus
the frame's transmission time plus a delay that is never negative (UART
FIFOs, USB latency timers, Bluetooth, the scheduler). Serial jitter only
ever *delays*, so the best straight line ``t = b + T * n`` under the points
(unwrapped count ``n``, ``t_rx_ns``) is the one that touches them from below
and stays as close to them as possible: the linear program

    minimise  sum_i (t_i - b - T n_i)   subject to  t_i >= b + T n_i,

whose solution is the edge of the lower convex hull of the window's points
that spans the mean of ``n`` (the convex-hull skew estimator of clock
synchronisation; Moon, Skelly and Towsley, INFOCOM 1999). It ignores how
late the late frames were, which least squares cannot. ``T`` is the real
sample period (the measured rate is ``1e9 / T``), and ``t_ns`` for a frame
is the line at its count minus the frame's transmission time: no serial
jitter left.

Counter handling: a step of the counter by more than one counts the missing
samples as ``dropped``; the counter wraps at 65536 and is unwrapped, and
when the model knows the period, the host time since the last frame decides
how many wraps a long silence hid. A counter that goes back, or a frame far
off the line (the device restarted, the host clock was stepped), resets the
model (``resets``); so does a run of frames far above it that lasts longer
than a stall followed by a catch-up burst can.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

COUNT_MOD = 65536


@dataclass(frozen=True)
class Stamp:
    """What the clock model says about one frame."""

    t_ns: int
    n: int  # unwrapped count since the last reset
    dropped: int  # samples missing right before this one
    fitted: bool  # False while the model has too few points: t_ns is t_rx minus transmission time


class CounterClock:
    """Online lower-envelope fit of (unwrapped count, t_rx_ns).

    Parameters
    ----------
    window : int
        Points kept for the fit (2000 = 20 s at 100 Hz: long enough to
        average the jitter, short enough to follow crystal drift with temperature).
    refit_every : int
        Refit after this many new points (and at once when a point falls below the line).
    min_points : int
        Points needed before the fit is used.
    reset_ns : int
        A frame this far below the line resets the model; this far above it,
        for ``stale_ns`` of host time in a row, too.
    """

    def __init__(self, window: int = 2000, refit_every: int = 20, min_points: int = 8,
                 reset_ns: int = 500_000_000, stale_ns: int = 2_000_000_000):
        self.window = window
        self.refit_every = refit_every
        self.min_points = min_points
        self.reset_ns = reset_ns
        self.stale_ns = stale_ns
        self.dropped = 0
        self.duplicates = 0
        self.resets = 0
        self._reset()

    def _reset(self) -> None:
        self._pts: deque[tuple[int, int]] = deque(maxlen=self.window)
        self._late_since: int | None = None
        self._last_count: int | None = None
        self._last_n = 0
        self._last_t = 0
        self._n0 = 0
        self._t0 = 0
        self._b = None  # line: t - t0 = b + T * (n - n0), float ns
        self._T = None
        self._since_fit = 0

    @property
    def period_ns(self) -> float | None:
        return self._T

    @property
    def rate_hz(self) -> float | None:
        """Measured sampling rate of the device, Hz (None until fitted)."""
        return 1e9 / self._T if self._T else None

    def _predict(self, n: int) -> float:
        return self._t0 + self._b + self._T * (n - self._n0)

    def update(self, count: int, t_rx_ns: int, tx_ns: int = 0) -> Stamp | None:
        """Add one frame: counter ``count`` (0..65535) read at ``t_rx_ns``, ``tx_ns`` on the wire.

        Returns None for a repeated counter (the same sample twice), which is counted in ``duplicates``.
        """
        dropped = 0
        if self._last_count is None:
            n = count
            self._n0, self._t0 = n, t_rx_ns
        else:
            delta = (count - self._last_count) % COUNT_MOD
            if delta == 0:
                self.duplicates += 1
                return None
            if self._T:
                expected = (t_rx_ns - self._last_t) / self._T
                delta += COUNT_MOD * round((expected - delta) / COUNT_MOD)
            n = self._last_n + delta
            if delta <= 0 or self._off_line(n, t_rx_ns):
                self.resets += 1
                self._reset()
                return self.update(count, t_rx_ns, tx_ns)
            dropped = delta - 1
            self.dropped += dropped
        self._last_count, self._last_n, self._last_t = count, n, t_rx_ns
        self._pts.append((n, t_rx_ns))
        self._since_fit += 1
        below = self._T is not None and t_rx_ns < self._predict(n)
        if len(self._pts) >= self.min_points and (self._T is None or below or self._since_fit >= self.refit_every):
            self._fit()
        if self._T is None:
            return Stamp(t_rx_ns - tx_ns, n, dropped, False)
        return Stamp(round(self._predict(n)) - tx_ns, n, dropped, True)

    def _off_line(self, n: int, t_rx_ns: int) -> bool:
        """Does this frame say the model no longer holds?

        Far below the line is impossible under the delay model (the host clock
        stepped back or the device restarted): reset at once. Far above can be
        a stall followed by a burst (Bluetooth): reset only when it lasts
        ``stale_ns`` of host time.
        """
        if not self._T:
            return False
        residual = t_rx_ns - self._predict(n)
        if residual < -self.reset_ns:
            return True
        if residual > self.reset_ns:
            if self._late_since is None:
                self._late_since = t_rx_ns
            return t_rx_ns - self._late_since > self.stale_ns
        self._late_since = None
        return False

    def _fit(self) -> None:
        self._since_fit = 0
        n0, t0 = self._pts[0]
        xs = [n - n0 for n, _ in self._pts]
        ys = [float(t - t0) for _, t in self._pts]
        hull: list[int] = []  # lower convex hull (indices), monotone chain; xs are increasing
        for i in range(len(xs)):
            while len(hull) >= 2:
                j, k = hull[-2], hull[-1]
                # keep k only if it lies strictly below the segment j -> i
                if (ys[k] - ys[j]) * (xs[i] - xs[j]) >= (ys[i] - ys[j]) * (xs[k] - xs[j]):
                    hull.pop()
                else:
                    break
            hull.append(i)
        if len(hull) < 2:
            return
        mean_x = sum(xs) / len(xs)
        for j, k in zip(hull, hull[1:]):
            if xs[k] >= mean_x:
                break
        slope = (ys[k] - ys[j]) / (xs[k] - xs[j])
        if slope <= 0:
            return
        self._n0, self._t0 = n0, t0
        self._T = slope
        self._b = ys[j] - slope * xs[j]
