"""GPS time model: the receiver's UTC fix time mapped to the host clock (pure, no I/O).

A receiver computes a fix for an instant ``t_utc`` and then spends some time
(processing, then the serial line) before the first byte of that epoch's
first sentence arrives. The host sees that sentence complete at
``t_rx_first``; ``t_rx_first - tx_first - t_utc`` is then the host-minus-GPS
clock offset plus the receiver's processing latency, a delay that is never
negative and varies from epoch to epoch. Its minimum over a window of recent
epochs is the tightest estimate of the offset (the latency's fixed part
cannot be told apart from the offset and stays in it), and
``t_ns = t_utc + offset`` has neither the serial jitter nor the
processing jitter. Until an epoch with a full UTC time has been seen, and
for epochs without a date, ``t_ns`` is the first sentence's ``t_rx`` minus
its transmission time.

A host clock step, a receiver that jumps its time, or one epoch with a
wrong UTC time (a bad date, a wrong day-rollover guess) gives an offset
more than ``step_ns`` away from the current one, above or below. Such an
epoch is stamped with its arrival time (``t_rx`` minus transmission time,
as before the offset was known), never with an offset it contradicts, and
its offset is only a candidate: it enters the window when ``stale_after``
epochs in a row agree on the new offset, and the window then restarts
from them (``resets``). An epoch that disagrees alone changes nothing.
"""

from __future__ import annotations

from collections import deque


class GpsClock:
    def __init__(self, window: int = 30, step_ns: int = 2_000_000_000, stale_after: int = 5):
        self.window = window
        self.step_ns = step_ns
        self.stale_after = stale_after
        self._offsets: deque[int] = deque(maxlen=window)
        self._candidates: list[int] = []  # offsets that contradict the window, not yet confirmed
        self.resets = 0

    @property
    def offset_ns(self) -> int | None:
        """Current host-minus-UTC offset estimate (includes the minimum receiver latency), ns."""
        return min(self._offsets) if self._offsets else None

    def update(self, t_utc_ns: int | None, t_rx_first_ns: int, tx_first_ns: int = 0) -> int:
        """One epoch; returns its ``t_ns`` on the host clock."""
        arrival = t_rx_first_ns - tx_first_ns
        if t_utc_ns is None:
            return arrival
        sample = arrival - t_utc_ns
        current = self.offset_ns
        if current is None or abs(sample - current) <= self.step_ns:
            self._candidates.clear()
            self._offsets.append(sample)
            return t_utc_ns + self.offset_ns
        if self._candidates and abs(sample - min(self._candidates)) > self.step_ns:
            self._candidates.clear()  # the candidates do not agree with one another: start again
        self._candidates.append(sample)
        if len(self._candidates) < self.stale_after:
            return arrival
        self._offsets.clear()
        self._offsets.extend(self._candidates)
        self._candidates.clear()
        self.resets += 1
        return t_utc_ns + self.offset_ns
