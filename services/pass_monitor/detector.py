"""Man-down (PASS) logic: motion from the IMU, the pre-alarm and alarm timers, clears. Pure, no I/O.

A firefighter's PASS device (Personal Alert Safety System, NFPA 1982; MSA's
G1 SCBA for example) sounds a pre-alarm after 20 s without motion and the
full alarm after 30 s. Here the motion sensor is the chest IMU the unit
already carries: every second of samples (by sample time) is one block, and
a block is *motion* when any of these holds:

- the specific force's magnitude varies (standard deviation above
  ``accel_std_mps2``): steps, crawling, a hand pushing the body;
- the body turns (angular rate about its own block mean above
  ``gyro_std_radps``, or the mean rate itself above ``gyro_mean_radps`` for a
  slow steady roll that a gyro bias cannot explain);
- gravity has turned in the body by more than ``tilt_deg`` since the
  wearer last stopped (rolled over, sat up).

Breathing moves a still chest by millimetres (far below 0.01 m/s^2 and a
degree), the IMU's own noise is about 0.05 m/s^2 and 0.03 rad/s after
10-bit quantization: both stay below the defaults, so a wearer standing or
lying still is still, and one who moves at all is moving.

States: ``ok`` -> ``pre_alarm`` (still for ``pre_alarm_s``) -> ``alarm``
(still for ``alarm_s``). Motion ends a pre-alarm by itself. An alarm stays
until the wearer has moved *and* someone cleared it (the wearer's own
``pass-monitor --clear``, or the station on ``alert/cmd``), in either order:
a clear while the wearer is still motionless is held until motion. A manual
alarm (a panic button) stays until it is cleared; a manual alarm whose
wearer then stops moving becomes the alarm. While an alert is active it is
repeated every ``repeat_s`` (:meth:`PassMonitor.tick`, from the service's
loop, so that it goes on when the IMU falls silent), so a station that joins
late or lost a message over the radio learns it.

The timers run on sample time, but survive a step of the CIM's clock (set
from GPS at boot, or corrected): a sample more than ``STEP_S`` before or
after the one before is a discontinuity, and the timers move with it, by the
jump less the time that really passed (the caller's monotonic clock, when it
gives one). A clock stepped back must not silence the alarm for the size of
the step, one stepped ahead must not raise it at once.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

NS = 1_000_000_000
ACTIVE = ("pre_alarm", "alarm", "manual")
STEP_S = 2.0        # samples further apart than this (or going back) in t_ns: the clock stepped, or the IMU paused


@dataclass(frozen=True)
class PassConfig:
    pre_alarm_s: float = 20.0
    alarm_s: float = 30.0
    accel_std_mps2: float = 0.3
    gyro_std_radps: float = 0.3
    gyro_mean_radps: float = 0.5
    tilt_deg: float = 15.0
    block_s: float = 1.0
    repeat_s: float = 5.0

    def __post_init__(self):
        for name in ("pre_alarm_s", "alarm_s", "accel_std_mps2", "gyro_std_radps", "gyro_mean_radps", "tilt_deg",
                     "block_s", "repeat_s"):
            if not math.isfinite(getattr(self, name)):      # an infinite alarm time is no alarm at all
                raise ValueError(f"{name} must be a finite number, not {getattr(self, name)}")
        if not 0.0 < self.pre_alarm_s < self.alarm_s:
            raise ValueError(f"the pre-alarm ({self.pre_alarm_s} s) must come before the alarm ({self.alarm_s} s)")
        for name in ("accel_std_mps2", "gyro_std_radps", "gyro_mean_radps", "tilt_deg", "block_s", "repeat_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, not {getattr(self, name)}")


@dataclass(frozen=True)
class Event:
    """An alert to publish: ``kind`` as in :class:`bus_schema.Alert`, at sample time ``t_ns``."""

    t_ns: int
    kind: str
    reason: str


@dataclass
class _Block:
    t0: int
    n: int = 0
    s_a: float = 0.0
    s_aa: float = 0.0
    s_w: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    s_ww: float = 0.0
    s_f: list = field(default_factory=lambda: [0.0, 0.0, 0.0])


class PassMonitor:
    """Feed IMU samples (:meth:`on_imu`) and commands (:meth:`clear`, :meth:`manual`); collect events."""

    def __init__(self, config: PassConfig | None = None):
        self.cfg = config or PassConfig()
        self.state = "ok"
        self.reason = ""
        self.t_ns: int | None = None            # newest sample time
        self.last_motion_ns: int | None = None  # on the sample clock (moved with its steps)
        self._mono_ns: int | None = None        # the caller's monotonic clock at the newest sample
        self._block: _Block | None = None
        self._rest_gravity: tuple[float, float, float] | None = None   # gravity direction since the last stop
        self._moved_since_alarm = False
        self._clear_pending: str | None = None
        self._sent = False                      # an alert went out since the last tick
        self._repeat_from_ns: int | None = None  # tick clock: when the last alert went out
        self.events: list[Event] = []
        self.blocks = 0
        self.motion_blocks = 0
        self.clock_steps = 0

    # ------------------------------------------------------------------ input
    def on_imu(self, t_ns: int, accel_mps2, gyro_radps, mono_ns: int | None = None) -> None:
        """One IMU sample at sample time ``t_ns``; ``mono_ns``: the caller's monotonic clock when it came
        (optional: it tells a clock step from a pause of the IMU, whose time counts as still)."""
        if self.t_ns is not None and not 0 <= t_ns - self.t_ns <= STEP_S * NS:
            self._step(t_ns - self.t_ns, None if mono_ns is None or self._mono_ns is None else mono_ns - self._mono_ns)
        self._mono_ns = mono_ns
        blk = self._block
        if blk is None or t_ns - blk.t0 >= self.cfg.block_s * NS or t_ns < blk.t0:
            if blk is not None and blk.n:
                self._close_block(blk, t_ns)
            blk = self._block = _Block(t_ns)
        ax, ay, az = accel_mps2
        wx, wy, wz = gyro_radps
        a = math.sqrt(ax * ax + ay * ay + az * az)
        blk.n += 1
        blk.s_a += a
        blk.s_aa += a * a
        blk.s_w[0] += wx; blk.s_w[1] += wy; blk.s_w[2] += wz
        blk.s_ww += wx * wx + wy * wy + wz * wz
        blk.s_f[0] += ax; blk.s_f[1] += ay; blk.s_f[2] += az
        self.t_ns = t_ns
        if self.last_motion_ns is None:
            self.last_motion_ns = t_ns          # the monitor starts counting when the samples start
        self._tick(t_ns)

    def tick(self, now_ns: int) -> None:
        """Repeat the active alert every ``repeat_s`` of ``now_ns`` (the caller's clock, e.g. the host's
        ``time.time_ns()``; the repeat is stamped with it). Called from the service loop, samples or not;
        a clock that goes back or jumps ahead gives one repeat early, never none."""
        if self._sent or self._repeat_from_ns is None:
            self._sent, self._repeat_from_ns = False, now_ns   # the period starts from the last alert sent
        elif self.state in ACTIVE and not 0 <= now_ns - self._repeat_from_ns < self.cfg.repeat_s * NS:
            self._emit(now_ns, self.state, self.reason)
            self._sent, self._repeat_from_ns = False, now_ns

    def _stamp(self, t_ns: int | None) -> int:
        """A command's time: as given, else the newest sample time, else the host clock (IMU silent)."""
        if t_ns is not None:
            return t_ns
        return self.t_ns if self.t_ns is not None else time.time_ns()

    def clear(self, who: str = "", t_ns: int | None = None) -> None:
        """An explicit clear (the wearer's button, or the station); ``t_ns``: when (see :meth:`_stamp`)."""
        t = self._stamp(t_ns)
        by = f" by {who}" if who else ""
        if self.state == "alarm":
            if self._moved_since_alarm:
                self._to("ok", t, "cleared", f"alarm cleared{by} after motion")
            else:
                self._clear_pending = who
                self._emit(t, "alarm", f"{self.reason}; clear{by} held until the wearer moves")
        elif self.state in ("manual", "pre_alarm"):
            if self.t_ns is not None:
                self.last_motion_ns = self.t_ns  # the still timer (sample clock) starts again from the clear
            self._to("ok", t, "cleared", f"{self.state.replace('_', '-')} cleared{by}")
        else:
            self._emit(t, "cleared", f"nothing to clear{by}")     # an answer for whoever asked

    def manual(self, reason: str = "", t_ns: int | None = None) -> None:
        """A manual alarm (a panic button); ``t_ns``: when (see :meth:`_stamp`)."""
        t = self._stamp(t_ns)
        if self.state != "alarm":
            self._to("manual", t, "manual", reason or "manual alarm")

    # ------------------------------------------------------------------ logic
    def _step(self, jump_ns: int, elapsed_ns: int | None) -> None:
        """The sample clock jumped by ``jump_ns`` while ``elapsed_ns`` really passed (None: unknown, taken
        as none): the timers move with the clock, so that only the time that passed counts (the repeats run
        on the caller's clock, :meth:`tick`)."""
        self.clock_steps += 1
        shift = jump_ns - max(0, elapsed_ns or 0)
        if self.last_motion_ns is not None:
            self.last_motion_ns += shift

    def _close_block(self, blk: _Block, t_end: int) -> None:
        cfg = self.cfg
        n = blk.n
        mean_a = blk.s_a / n
        std_a = math.sqrt(max(blk.s_aa / n - mean_a * mean_a, 0.0))
        mw = [s / n for s in blk.s_w]
        mean_w2 = mw[0] ** 2 + mw[1] ** 2 + mw[2] ** 2
        std_w = math.sqrt(max(blk.s_ww / n - mean_w2, 0.0))
        f = [s / n for s in blk.s_f]
        norm = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2) or 1.0
        g = (f[0] / norm, f[1] / norm, f[2] / norm)
        moved = std_a > cfg.accel_std_mps2 or std_w > cfg.gyro_std_radps or math.sqrt(mean_w2) > cfg.gyro_mean_radps
        if not moved and self._rest_gravity is not None:
            r = self._rest_gravity
            cos = max(-1.0, min(1.0, g[0] * r[0] + g[1] * r[1] + g[2] * r[2]))
            moved = math.degrees(math.acos(cos)) > cfg.tilt_deg
        self.blocks += 1
        if moved:
            self.motion_blocks += 1
            self._rest_gravity = None
            self.last_motion_ns = t_end
            self._on_motion(t_end)
        elif self._rest_gravity is None:
            self._rest_gravity = g

    def _on_motion(self, t: int) -> None:
        if self.state == "pre_alarm":
            self._to("ok", t, "cleared", "motion")
        elif self.state == "alarm":
            self._moved_since_alarm = True
            if self._clear_pending is not None:
                by = f" by {self._clear_pending}" if self._clear_pending else ""
                self._to("ok", t, "cleared", f"alarm cleared{by}, then motion")

    def _tick(self, t: int) -> None:
        cfg = self.cfg
        still_s = (t - self.last_motion_ns) / NS
        if self.state in ("ok", "pre_alarm", "manual") and still_s >= cfg.alarm_s:
            self._moved_since_alarm = False
            self._clear_pending = None
            self._to("alarm", t, "alarm", f"no motion for {cfg.alarm_s:g} s")
        elif self.state == "ok" and still_s >= cfg.pre_alarm_s:
            self._to("pre_alarm", t, "pre_alarm", f"no motion for {cfg.pre_alarm_s:g} s")

    def _to(self, state: str, t: int, kind: str, reason: str) -> None:
        self.state = state
        self.reason = reason if state in ACTIVE else ""
        if state == "ok":
            self._clear_pending = None
        self._emit(t, kind, reason)

    def _emit(self, t: int, kind: str, reason: str) -> None:
        self._sent = True
        self.events.append(Event(t, kind, reason))

    def take(self) -> list[Event]:
        out, self.events = self.events, []
        return out
