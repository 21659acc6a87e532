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
how many wraps a long silence hid. The fitted period is bounded by what the
device can do (DESIGN 7: 1-300 Hz, with a margin): a fit outside that is
refused and the previous model kept.

The model is fitted on the host's monotonic clock and its stamps are given on
the host clock (:class:`HostStamps`): the two move together except when the
host clock is stepped (set from GPS, corrected by a time service), and a step
must not look like a long silence (a step ahead of an hour read as five
wraps of the counter, 327680 samples dropped) or restart the model. Across
a step the stamps follow the host clock from the next frame on.

A frame that does not fit the model -- its counter goes back, it lies far
below the line, or its counter moved further than the device could have
counted in the host time since the last frame -- is held back (not stamped,
``update`` returns None): one corrupted counter (an ASCII digit, a flipped
bit) must not throw the model away, and must not become the first point of
a new one. If the next frame continues the old model, the held frame was an
``outliers``; if ``confirm`` frames in a row continue one another instead
(the device restarted; on the host clock alone, a step of it), the model
restarts from them (``resets``). A run of frames far above the line that lasts longer than
a stall followed by a catch-up burst can also resets it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from devices.sparkfun_6dof import RATE_HZ_MAX, RATE_HZ_MIN

COUNT_MOD = 65536
RATE_MARGIN = 0.1  # beyond the device's nominal rate range: crystal tolerance and then some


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
        A frame this far below the line does not fit the model (held back, see
        the module docstring); this far above it, for ``stale_ns`` of host time
        in a row, the model resets.
    min_rate_hz, max_rate_hz : float
        The device's possible sampling rates: a fitted period outside
        ``1e9 / max_rate_hz .. 1e9 / min_rate_hz`` ns is refused, and a counter
        step larger than ``max_rate_hz`` allows in the elapsed host time (plus
        ``stale_ns`` of bunching) does not fit.
    confirm : int
        Frames in a row, continuing one another but not the model, that restart it.
    """

    def __init__(self, window: int = 2000, refit_every: int = 20, min_points: int = 8,
                 reset_ns: int = 500_000_000, stale_ns: int = 2_000_000_000,
                 min_rate_hz: float = RATE_HZ_MIN * (1 - RATE_MARGIN),
                 max_rate_hz: float = RATE_HZ_MAX * (1 + RATE_MARGIN), confirm: int = 3):
        self.window = window
        self.refit_every = refit_every
        self.min_points = min_points
        self.reset_ns = reset_ns
        self.stale_ns = stale_ns
        self.min_period_ns = 1e9 / max_rate_hz
        self.max_period_ns = 1e9 / min_rate_hz
        self.max_rate_hz = max_rate_hz
        self.confirm = confirm
        self.dropped = 0
        self.duplicates = 0
        self.outliers = 0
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
        self._held: list[tuple[int, int]] = []  # (count, t_rx_ns) of frames that do not fit the model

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

        Returns None for a repeated counter (the same sample twice, counted in
        ``duplicates``) and for a frame that does not fit the model (held back:
        an ``outliers``, or one of the first frames of a restart).
        """
        if self._last_count is None:
            n = count
            self._n0, self._t0 = n, t_rx_ns
            return self._accept(count, n, t_rx_ns, tx_ns, 0)
        delta = (count - self._last_count) % COUNT_MOD
        if delta == 0:
            self.duplicates += 1
            return None
        if self._T:
            expected = (t_rx_ns - self._last_t) / self._T
            delta += COUNT_MOD * round((expected - delta) / COUNT_MOD)
        n = self._last_n + delta
        if delta <= 0 or not self._possible(delta, t_rx_ns) or self._below(n, t_rx_ns):
            return self._hold(count, t_rx_ns, tx_ns)
        if self._stale(n, t_rx_ns):
            self.outliers += len(self._held)
            self._restart([])
            return self.update(count, t_rx_ns, tx_ns)
        self.outliers += len(self._held)
        self._held.clear()
        self.dropped += delta - 1
        return self._accept(count, n, t_rx_ns, tx_ns, delta - 1)

    def _accept(self, count: int, n: int, t_rx_ns: int, tx_ns: int, dropped: int) -> Stamp:
        self._last_count, self._last_n, self._last_t = count, n, t_rx_ns
        self._pts.append((n, t_rx_ns))
        self._since_fit += 1
        below = self._T is not None and t_rx_ns < self._predict(n)
        if len(self._pts) >= self.min_points and (self._T is None or below or self._since_fit >= self.refit_every):
            self._fit()
        if self._T is None:
            return Stamp(t_rx_ns - tx_ns, n, dropped, False)
        return Stamp(round(self._predict(n)) - tx_ns, n, dropped, True)

    def _hold(self, count: int, t_rx_ns: int, tx_ns: int) -> Stamp | None:
        """A frame that does not fit the model: an outlier, unless ``confirm`` such frames continue one another."""
        held = self._held
        if held and count == (held[-1][0] + 1) % COUNT_MOD and t_rx_ns >= held[-1][1]:
            held.append((count, t_rx_ns))
        else:
            self.outliers += len(held)
            held[:] = [(count, t_rx_ns)]
        if len(held) < self.confirm:
            return None
        run = list(held)
        self._restart(run[:-1])
        return self.update(count, t_rx_ns, tx_ns)

    def _restart(self, run: list[tuple[int, int]]) -> None:
        """A new model, its first points ``run`` (held frames, already known to continue one another)."""
        self.resets += 1
        self._reset()
        for c, t in run:
            self.update(c, t)

    def _possible(self, delta: int, t_rx_ns: int) -> bool:
        """Could the device have counted ``delta`` samples since the last frame? Frames can
        bunch up after a stall, so ``stale_ns`` of host time is allowed on top."""
        elapsed_ns = max(t_rx_ns - self._last_t, 0) + self.stale_ns
        return delta <= 1 + self.max_rate_hz * elapsed_ns / 1e9

    def _below(self, n: int, t_rx_ns: int) -> bool:
        """Far below the line: impossible under the delay model (a corrupted counter, the
        host clock stepped back, the device restarted)."""
        return bool(self._T) and t_rx_ns - self._predict(n) < -self.reset_ns

    def _stale(self, n: int, t_rx_ns: int) -> bool:
        """Far above the line for ``stale_ns`` of host time in a row. Far above can be a stall
        followed by a burst (Bluetooth), so a shorter run does not count."""
        if not self._T:
            return False
        if t_rx_ns - self._predict(n) > self.reset_ns:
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
        if not self.min_period_ns <= slope <= self.max_period_ns:
            return  # not a rate the device can have: keep the model as it was
        self._n0, self._t0 = n0, t0
        self._T = slope
        self._b = ys[j] - slope * xs[j]


class HostStamps:
    """A :class:`CounterClock` fitted on the monotonic clock, its stamps on the host clock.

    ``offset`` is the host clock less the monotonic one, from a pair of
    readings made together (``time.time_ns()``, ``time.monotonic_ns()``) at
    each chunk; it moves only when the host clock is stepped by more than
    ``step_ns``, so the microseconds between the two readings put no jitter on
    the stamps. A chunk's receive time was read before its pair: if the host
    clock stepped between the two, the chunk is on the old offset (the one
    that puts its receive time just before the pair's monotonic reading).
    """

    def __init__(self, clock: CounterClock | None = None, step_ns: int = 5_000_000):
        self.clock = clock or CounterClock()
        self.step_ns = step_ns
        self.offset: int | None = None
        self._chunk_offset = 0
        self.steps = 0          # host clock steps seen

    def observe(self, host_ns: int, monotonic_ns: int, t_rx_ns: int | None = None) -> None:
        """The pair read for a chunk received at ``t_rx_ns`` (host clock, read before the pair)."""
        offset = host_ns - monotonic_ns
        if self.offset is None:
            self.offset = offset
        elif abs(offset - self.offset) > self.step_ns:
            old, self.offset = self.offset, offset
            self.steps += 1
            if t_rx_ns is not None:
                # the chunk was read on whichever clock puts its receipt just before the pair
                lag_old, lag_new = monotonic_ns - (t_rx_ns - old), monotonic_ns - (t_rx_ns - offset)
                if 0 <= lag_old and (lag_new < 0 or lag_old < lag_new):
                    self._chunk_offset = old
                    return
        self._chunk_offset = self.offset

    def update(self, count: int, t_rx_ns: int, tx_ns: int = 0) -> Stamp | None:
        """:meth:`CounterClock.update` for a frame of the chunk last observed, received at
        ``t_rx_ns`` on the host clock; the stamp is on the host clock."""
        offset = self._chunk_offset
        stamp = self.clock.update(count, t_rx_ns - offset, tx_ns)
        if stamp is None:
            return None
        return Stamp(stamp.t_ns + offset, stamp.n, stamp.dropped, stamp.fitted)
