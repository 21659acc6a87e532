"""What stands between arrival and the filter: the future guard and the delayed-horizon buffer.

The filter fuses on a horizon ``horizon_ns`` behind the newest IMU sample.
:class:`DelayBuffer` holds the IMU samples and the measurements (GPS,
compass) newer than that horizon and gives them back in ``(t_ns, kind,
arrival)`` order as the horizon moves; a measurement that arrives older than
the horizon is refused (the filter has passed it), so a given input in
sample-time order gives one output however it arrived, as long as nothing
arrives later than the horizon.
"""

from __future__ import annotations

import heapq
from collections import deque

RANK = {"imu": 0, "gps": 1, "compass": 2}


class FutureGuard:
    """Refuse a ``t_ns`` far ahead of every stream's newest accepted sample.

    One sample with a clock an hour ahead would otherwise lift the release
    bound and turn every real sample after it into "late". A sample more than
    ``ahead_ns`` ahead of the newest accepted sample of all streams (its own
    included) is refused and kept as a candidate; the next sample of that
    stream confirms a real jump (every stream stopped together and came back)
    when it follows the candidate within ``ahead_ns``.

    The reference is all streams, not the sample's own: one stream's gap is
    normal (GPS indoors, a compass unplugged) and its first sample after the
    gap is in line with the IMU that kept going; it must be fused, not held
    as suspect. Live arrival order differs from sample-time order by less
    than a second, far below ``ahead_ns``, so live and offline decide alike.
    Not caught: a future sample that is the very first message of all.
    """

    def __init__(self, ahead_ns: int):
        self.ahead_ns = ahead_ns
        self._newest_all: int | None = None
        self._candidate: dict[str, int] = {}

    def admit(self, kind: str, t_ns: int) -> bool:
        ref = self._newest_all
        if ref is not None and t_ns - ref > self.ahead_ns:
            cand = self._candidate.get(kind)
            if cand is None or not 0 < t_ns - cand <= self.ahead_ns:
                self._candidate[kind] = t_ns
                return False
        self._candidate.pop(kind, None)
        if ref is None or t_ns > ref:
            self._newest_all = t_ns
        return True

    def rebase(self, newest_t: int) -> None:
        """The filter's time was re-based (:class:`ClockSteps`): ``newest_t`` is every stream's newest
        now, and a candidate held on the old time is forgotten."""
        self._newest_all = newest_t
        self._candidate.clear()


class DelayBuffer:
    """IMU samples and measurements between the filter's horizon and now, merged in time order."""

    def __init__(self):
        self.imu: deque = deque()      # (t_ns, fx, fy, fz, wx, wy, wz, dt_s), in order
        self._heap: list = []
        self._arrival = 0
        self.horizon_t = -(1 << 62)    # everything at or before this has gone to the filter

    def add_imu(self, sample: tuple) -> None:
        self.imu.append(sample)

    def add(self, kind: str, msg) -> bool:
        """Queue a measurement; False when it is older than the horizon (refused as late)."""
        t = msg.t_ns
        if t <= self.horizon_t:
            return False
        self._arrival += 1
        heapq.heappush(self._heap, (t, RANK[kind], self._arrival, kind, msg))
        return True

    def next_measurement_t(self) -> int:
        """Time of the oldest measurement waiting (a far-future sentinel when there is none)."""
        return self._heap[0][0] if self._heap else 1 << 62

    def advance_horizon(self, upto_t: int) -> None:
        if upto_t > self.horizon_t:
            self.horizon_t = upto_t

    def rebase(self, newest_t: int, delta_ns: int) -> tuple[int, int]:
        """The filter's time moved by ``delta_ns`` for the streams that have followed the CIM's clock
        (:class:`ClockSteps`, a step ahead): a waiting measurement that ``delta_ns`` brings nearer
        ``newest_t`` (the newest IMU sample) was stamped on the new clock and is moved with it. Returns
        how many moved, and the kinds of those the move put behind the horizon (refused as late)."""
        moved, late = 0, []
        kept = []
        for t, rank, arrival, kind, msg in self._heap:
            if abs(t + delta_ns - newest_t) < abs(t - newest_t):
                moved += 1
                t += delta_ns
                if t <= self.horizon_t:
                    late.append(kind)
                    continue
                msg.t_ns = t
            kept.append((t, rank, arrival, kind, msg))
        heapq.heapify(kept)
        self._heap = kept
        return moved, late

    def newest_t(self) -> int:
        t = self.imu[-1][0] if self.imu else self.horizon_t
        return max([t] + [item[0] for item in self._heap])

    def pop_until(self, upto_t: int):
        """Yield ``("imu", sample)`` and ``(kind, msg)`` with ``t_ns <= upto_t``, oldest first
        (an IMU sample before a measurement of the same time)."""
        imu, heap = self.imu, self._heap
        while True:
            ti = imu[0][0] if imu else None
            tm = heap[0][0] if heap else None
            if ti is not None and (tm is None or ti <= tm):
                if ti > upto_t:
                    break
                yield "imu", imu.popleft()
            elif tm is not None and tm <= upto_t:
                item = heapq.heappop(heap)
                yield item[3], item[4]
            else:
                break
        if upto_t > self.horizon_t:
            self.horizon_t = upto_t


def _counts_between(earlier: int, later: int) -> int:
    """Frames from counter ``earlier`` to ``later`` (16 bits, wrapping)."""
    return (later - earlier) % 65536


class ClockSteps:
    """The filter's own time, continuous across a step of the CIM's clock, back or ahead.

    The readers stamp samples on the host clock; when it steps back (set from
    GPS, corrected by a time service) every stream's ``t_ns`` does, at moments
    of its own (the IMU reader when its clock model has re-fitted, the
    compass at once, the GPS when its offset has re-tracked). Time that goes
    back is never real, so the filter runs on ``t_ns + offset``: when
    ``confirm`` IMU samples in a row come at least ``min_step_ns`` behind the
    newest one, in order among themselves, the offset grows so that the first
    of them follows the newest by one sample interval. A measurement is then
    put on whichever of the last offsets brings it nearest the newest IMU
    sample (a stream that has not stepped yet keeps the old one). An output's
    time is given back on the clock its moment had (:meth:`host_time`).

    Fewer behind in a row is a sample out of order, refused as before; a step
    back shorter than ``min_step_ns`` loses at most that much IMU.

    A step ahead is told from a gap by the IMU's frame counter
    (:meth:`ahead`): a sample at least ``min_step_ns`` further ahead than its
    counter says samples were lost is a clock that jumped. When the next
    sample follows it too (one sample stamped ahead is refused alone), the
    offset shrinks so that it follows the newest by as many sample intervals
    as the counter moved. Taken as a gap it would stop dead reckoning for the
    step's length and widen the covariance by it: an hour for a clock set an
    hour ahead. A shorter step ahead is left a gap.
    With no step the offset is 0 and nothing changes.
    """

    KEEP = 3          # offsets a late measurement may still be on

    def __init__(self, min_step_ns: int, confirm: int = 5):
        self.min_step_ns = min_step_ns
        self.confirm = confirm
        self.offset = 0
        self.steps: list[tuple[int, int]] = []     # (filter time from which, offset)
        self.held: list = []                       # IMU messages behind, in order among themselves
        self.dropped = 0                           # held messages given up as out of order
        self.ahead_waiting = None                  # an IMU message ahead, waiting for the next to follow it
        self.ahead_refused = 0                     # such messages no other followed

    def measurement_t(self, t_ns: int, newest_t: int | None) -> int:
        """``t_ns`` on the filter's time: the offset that puts it nearest the newest IMU sample."""
        if not self.steps:
            return t_ns
        if newest_t is None:
            return t_ns + self.offset
        offsets = [0] + [off for _, off in self.steps[-self.KEEP:]]
        return min((t_ns + off for off in offsets), key=lambda t: abs(t - newest_t))

    def hold(self, msg, newest_t: int, interval_ns: int) -> list | None:
        """An IMU message at or behind the newest (``newest_t``, filter time): None when it is
        refused as out of order; [] while held; the held messages, now on the new offset, once
        ``confirm`` of them make a step."""
        t = msg.t_ns + self.offset
        if newest_t - t < self.min_step_ns:
            return None
        held = self.held
        if held and not 0 < msg.t_ns - held[-1].t_ns <= self.min_step_ns:
            # not in line with the run held (a gap in it, or the clock stepped again): the run
            # was out of order, and a new one starts from this sample
            self.dropped += len(held)
            held.clear()
        held.append(msg)
        if len(held) < self.confirm:
            return []
        self.offset = newest_t + interval_ns - held[0].t_ns      # the first held follows the newest
        self.steps.append((newest_t + interval_ns, self.offset))
        self.held = []
        return held

    def ahead(self, msg, newest_t: int, newest_count: int, interval_ns: int, gap_ns: int,
              measured=()) -> tuple | None:
        """An IMU message ahead of the newest (``newest_t``, filter time; ``newest_count`` its frame
        counter; ``interval_ns`` the mean sample interval; ``measured``: the GPS and compass times
        taken since the newest). None unless the lead is ``min_step_ns`` more than its counter
        explains (and a tenth of that, for the interval's own error) and no measurement was stamped
        inside the jump (time that passed: the IMU was silent while the others went on, a gap the
        counter cannot tell when it wrapped or the device restarted): a gap, for the guards to
        judge; ``()`` while it waits for the next sample to follow it (within ``gap_ns``); the two
        messages, to be taken at ``t_ns + offset`` on the new offset, once it does. Steps ahead
        shorter than ``min_step_ns`` are gaps, for the reason steps back are: a fix up to 0.7 s
        late could be put on the wrong clock."""
        count = _counts_between(newest_count, msg.count)
        explained = count * interval_ns
        t = msg.t_ns + self.offset
        if count == 0 or t - newest_t - explained < max(self.min_step_ns, explained // 10):
            return None
        if any(newest_t + self.min_step_ns < m < t - self.min_step_ns for m in measured):
            return None
        first = self.ahead_waiting
        if first is None or not (0 < msg.t_ns - first.t_ns <= gap_ns
                                 and 0 < _counts_between(first.count, msg.count) * interval_ns <= gap_ns):
            self.ahead_refused += first is not None      # the one before was ahead alone
            self.ahead_waiting = msg
            return ()
        self.ahead_waiting = None
        count = _counts_between(newest_count, first.count)
        start = newest_t + count * interval_ns          # where the counter puts the first of them
        self.offset = start - first.t_ns
        self.steps.append((start, self.offset))
        return first, msg

    def forget_ahead(self) -> int:
        """A sample in line came: the one waiting ahead (if any) was stamped ahead alone. How many
        were, since the last call."""
        n = self.ahead_refused + (self.ahead_waiting is not None)
        self.ahead_waiting, self.ahead_refused = None, 0
        return n

    def take_ahead_refused(self) -> int:
        """How many messages waiting ahead no other followed, since the last call."""
        n, self.ahead_refused = self.ahead_refused, 0
        return n

    def drop_held(self) -> int:
        """Forget the held messages (a sample in order came: they were out of order), and return how
        many were given up since the last call."""
        n = len(self.held) + self.dropped
        self.held, self.dropped = [], 0
        return n

    def take_dropped(self) -> int:
        """How many held messages were given up (a run broken) since the last call."""
        n, self.dropped = self.dropped, 0
        return n

    def host_time(self, t_ns: int) -> int:
        """A filter time back on the host clock of its moment."""
        off = 0
        for start, value in self.steps:
            if t_ns < start:
                break
            off = value
        return t_ns - off
