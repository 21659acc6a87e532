"""The fusion engine: one class for live and offline, ordered by sample time.

Feed it decoded bus messages with :meth:`FusionEngine.push`. Two clocks run
in it (PX4 EKF2's design):

- the **filter** (strapdown + error-state EKF) fuses on a horizon
  ``horizon_s`` behind the newest IMU sample: IMU samples and measurements
  wait in a :class:`~.reorder.DelayBuffer` and reach it in ``(t_ns, kind,
  arrival)`` order, so a GPS fix that arrives 0.7 s after its fix time is
  still applied at its own time; one older than the horizon is refused
  (``{kind}_late``);
- the **output predictor** (:mod:`.predictor`) integrates every IMU sample
  as it arrives and is pulled toward the filter's state: NavState on a grid
  of IMU time (``rate_hz``) comes from it, right after the IMU sample that
  crosses each output instant, with the filter's covariance.

Live, the service calls :meth:`advance` with the bound below which no GPS or
compass message is still to come; offline every IMU sample is processed as
it is pushed (the recording is sorted). The output is a function of the
input in sample-time order, so live (any arrival order within the horizon),
replay at any speed and ``fusion offline`` give the same NavStates and
AidReports (``outputs``, drained by both).

Modes: ``initializing`` (no alignment yet), ``stationary`` (the stationary
detector fires), ``gps`` (a GPS position fused in the last
``gps_mode_s``), ``dead_reckoning`` otherwise.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from . import aids as A
from . import profiles
from .align import Aligner
from .detectors import GaitDirection, StationaryDetector, StepAccumulator, StepDetector, StepSummary
from .ekf import CHI2, ErrorStateEKF, chi2_threshold
from .magfield import MagneticFieldMonitor
from .predictor import OutputPredictor
from .reorder import ClockSteps, DelayBuffer, FutureGuard
from .state import DOWN, EAST, NORTH, S
from .strapdown import Strapdown, dcm_to_euler, gap_travel_s, quat_to_dcm
UNKNOWN_STD = 1.0e4   # reported sigma while a quantity is not initialised yet
DEG = math.pi / 180.0
MAX_MOUNT_RAD = 30 * DEG   # beyond this the unit is not strapped on facing forward
# a filter correction this large is a jump (re-acquisition, restart): the output predictor starts
# again from the filter instead of smoothing it in over its time constants
PREDICTOR_JUMP_M, PREDICTOR_JUMP_MPS, PREDICTOR_JUMP_RAD = 2.0, 0.5, 2 * DEG


@dataclass
class FusionConfig:
    """Everything that tunes the engine.

    Fields left ``None`` come from the device profiles (:mod:`.profiles`):
    ``imu_profile``, ``gnss_profile``, ``compass_profile`` name a shipped
    profile or a JSON file; a field given here overrides its profile.
    """

    imu_profile: str = profiles.DEFAULTS["imu"]
    gnss_profile: str = profiles.DEFAULTS["gnss"]
    compass_profile: str = profiles.DEFAULTS["compass"]
    aiding: str = "full"                          # "full" | "ins" (ZUPT only)
    pedestrian: bool = True                       # step speed, chest-worn constraints, height hold
    rate_hz: float = 10.0                         # NavState output rate, on a grid of IMU time
    initial_position: tuple[float, float, float] | None = None   # lat_deg, lon_deg, h_m
    initial_position_sigma_m: float = 3.0         # one-sigma of --initial-position, each axis
    declination_deg: float = 0.0                  # true = magnetic + declination
    cov_every: int = 10                           # IMU samples per covariance step
    horizon_s: float | None = None                # the filter runs this far behind the newest IMU sample:
                                                  # the largest measurement delay (None: gps_max_delay_s)
    gps_max_delay_s: float | None = None          # fix time to arrival, at most (GNSS profile)
    predictor_tau_pos_s: float = 0.25             # output predictor time constants (PX4 EKF2_TAU_POS/VEL)
    predictor_tau_vel_s: float = 0.25
    predictor_tau_att_s: float = 0.5
    max_gap_s: float = 0.5                        # longer IMU gaps are not integrated: across one the walker
    gap_velocity_tau_s: float = 5.0               # goes on at a velocity that decorrelates over this (0: stands)
    future_s: float = 5.0                         # a sample this far ahead of its stream is held as suspect
    clock_step_s: float = 2.0                     # the CIM's clock stepped back at least this much: re-based (more
                                                  # than twice the latest a measurement comes, so it is put on its clock)
    clock_step_confirm: int = 5                   # ... when this many IMU samples in a row say so
    align_s: float = 1.0
    yaw_wait_s: float = 3.0                       # wait this long for a compass heading
    # the align window is "at rest" (its gyro mean is the bias) only when it is this quiet
    align_rest_accel_std_mps2: float = 0.2        # std of |f|
    align_rest_gyro_std_radps: float = 0.05       # per-axis std of the rate
    align_rest_gyro_mean_radps: float = 0.15      # no gyro has a bias this large: it is turning
    sigma_bg_motion_radps: float | None = None    # gyro bias sigma when aligned in motion (no rest mean)
    # heading from motion: GNSS course while walking (no compass, or a heading that went wrong)
    heading_min_speed_mps: float = 0.6            # course is trusted above this speed
    heading_sigma_deg: float = 20.0               # yaw from the course: chest vs walking direction, sway
    heading_check_s: float = 3.0                  # window of course-minus-yaw samples
    heading_reset_deg: float = 35.0               # a steady offset this large is a wrong heading
    heading_spread_deg: float = 25.0              # ... when the samples agree this well
    heading_init_s: float = 1.5                   # a course steady over this long gives an unknown yaw
    course_sigma_deg: float = 15.0                # the course as a heading measurement: chest vs walking direction
    course_min_interval_s: float = 1.0            # at most this often, whatever the GNSS rate
    course_max_rate_radps: float = 0.3            # not in a turn (the walking direction lags the chest)
    course_without_compass_s: float = 10.0        # used only when no compass heading was fused this long
    heading_init_spread_deg: float = 15.0
    # process noise (PSDs) and initial sigmas
    accel_psd_m2ps3: float | None = None          # (m/s^2)^2/Hz
    gyro_psd_rad2ps: float | None = None          # (rad/s)^2/Hz
    ba_psd_m2ps5: float | None = None             # (m/s^2)^2/s
    bg_psd_rad2ps3: float | None = None           # (rad/s)^2/s: tracks the gyro bias' temperature drift
    tau_ba_s: float | None = None
    tau_bg_s: float | None = None
    step_psd_m2ps: float = 1e-6
    sigma_ba0_mps2: float | None = None
    sigma_bg0_radps: float | None = None          # rest mean is off by up to half a count
    sigma_att0_rad: tuple[float, float, float] = (2 * DEG, 2 * DEG, 10 * DEG)
    # step length L = K h^p from the chest's vertical excursion h per step: p = 1/2 is the
    # inverted pendulum (Zijlstra & Hof 2003), K = 2 sqrt(2 * 0.95 m) * 1.25 = 3.45
    step_exponent: float = 0.5
    step_k0: float = 3.45
    sigma_step_k0: float = 0.52                   # 15 %: an unknown walker
    step_freeze_s: float = 5.0                    # K learnt only with a GPS position this recent
    # aids
    gps_gate: float = 0.999
    gps_gate_floor_m: float | None = None  # a fix this close to the prediction is never refused (blunders are tens of m)
    tau_gps_s: float | None = None  # correlation time of the GPS error
    # when the receiver's stated sigma changes by more than this fraction from one fix to the
    # next, the GPS bias follows it at once (0: it relaxes to the new sigma over tau)
    gps_bias_follow: float = 0.1
    # the GPS bias estimate decays over tau_gps_s as its error state does: "gaps" while no GNSS
    # position has been fused for step_freeze_s (an outage, a run of refused fixes), counted from
    # the last one fused; "always"; "held": only fixes move it. Between fixes it is held, which the
    # campaign's worst decile prefers (docs/fusion-results.md, eleventh and twelfth rounds)
    gps_bias_decay: str = "gaps"
    gps_uere_m: float | None = None
    gps_speed_uere_mps: float | None = None       # range-rate error: velocity sigma = HDOP x this (GNSS profile)
    gps_lever_m: float | None = None              # antenna to IMU, not modelled: rotation adds rate x this (GNSS profile)
    gps_speed_tau_s: float | None = None          # the receiver's velocity error stays correlated this long (GNSS profile)
    gps_vel_own_gate: bool = True                 # a refused GNSS position keeps its velocity (own gate) while GNSS held the track
    gps_reacquire_s: float = 20.0                 # seconds of consecutive rejections before re-acquisition: longer than a multipath blunder
    gps_reacquire_spread_m: float = 8.0           # max spread of those innovations
    gps_mode_s: float = 2.5
    compass_sigma_deg: float | None = None
    compass_gate: float = 0.999
    compass_min_interval_s: float = 0.2
    compass_spread_deg: float = 6.0               # innovation spread (about its trend) above the compass's own noise
    compass_noisy_factor: float = 3.0             # ... then R is raised to this x spread^2 (samples within a stride agree)
    compass_disturbed_deg: float = 18.0           # innovation spread that means "disturbed": refused
    compass_window_s: float = 2.0                 # innovation spread judged over this long (at least 5 samples)
    compass_reacquire_s: float = 5.0              # rejections this long (at least 5) in a clean field before re-acquisition
    compass_reacquire_spread_deg: float = 3.0     # ... whose innovations agree this well
    compass_reacquire_ratio: float = 0.25         # ... or scatter (about their trend) less than this x their mean
    compass_field_deg: float = 0.0                # R grows by this (x closeness) as the field departs (off: benchmark)
    mag_ref_ut: float | None = None               # reference field strength; learnt when None
    mag_dip_deg: float | None = None              # reference dip; learnt when None
    mag_norm_tol: float | None = None  # relative
    mag_dip_tol_deg: float | None = None
    mag_relearn_s: float = 20.0                   # a steady off-reference field this long, compass agreeing: the building's field
    zupt_sigma_mps: float = 0.02
    zaru_sigma_radps: float = 0.003
    gyro_lsb_radps: float | None = None  # one ADC count of the IDG300 (~1.6 deg/s)
    gyro_rest_hold: str = "tilt"                  # at rest, a tilt axis on its counts holds the attitude, not the bias
                                                  # ("all" axes; "off": none, and the former quantisation rule)
    nhc_lateral_sigma_mps: float = 0.12
    nhc_vertical_sigma_mps: float = 0.15          # stairs: 0.2-0.3 m/s up or down
    step_sigma_mps: float = 0.12
    nostep_sigma_mps: float = 0.25                # horizontal speed when no step for 2 s (not travelling)
    height_sigma0_m: float = 1.0
    height_drift_m2ps: float = 0.1
    stationary_accel_std_mps2: float = 0.12       # slow walking (stairs) bobs more than this
    stationary_gyro_rms_radps: float = 0.08
    stationary_axis_exit: bool = True             # a rest also ends when an axis of f_b spreads (detectors.py)
    step_threshold_mps2: float = 0.35
    adaptive_pedestrian_noise: bool = True        # step / nhc noise raised to what the innovations show
    mount_sigma0_deg: float | None = None         # the unit's offset from the walking direction, prior (0: not estimated)
    mount_psd_rad2ps: float | None = None         # how fast that offset changes
    dr_scale_sigma: bool = True                   # dead reckoning's sigma carries K's and the mounting's uncertainty x the displacement
    dr_scale_on_return: bool = True               # ... and the first GPS fix after it finds that in P
    mount_freeze: bool = True                     # without GPS the offset is a consider state, like K (False: learnt always)
    # the offset measured from the gait (the trunk's fore-aft surge at the step rate), used while the
    # GNSS velocity the offset is otherwise learnt against is poor (its sigma above gait_vel_sigma_mps:
    # few satellites, multipath): one window's sigma besides its own noise's (0: off), how well a gait
    # tells the offset at all (fused only while the offset is less certain), the window, and what a
    # window must show to be used (its noise's sigma at most, its surge at least)
    gait_mount_sigma_deg: float = 2.0
    gait_mount_floor_deg: float = 2.0
    gait_vel_sigma_mps: float = 0.25
    gait_window_s: float = 8.0
    gait_max_sigma_deg: float = 5.0
    gait_min_surge_mps2: float = 0.1
    # walker states ("mount", "step") that a GNSS position fix does not update (Schmidt: kept in P)
    gps_pos_consider: tuple[str, ...] = ("mount",)
    adaptive_max_rho: float = 0.9                 # largest step-to-step correlation credited (R x (1+rho)/(1-rho))

    def __post_init__(self):
        for name in ("gps_gate", "compass_gate"):
            if getattr(self, name) not in CHI2:
                raise ValueError(f"{name} {getattr(self, name)!r}: must be one of the tabled gate "
                                 f"probabilities {', '.join(map(str, sorted(CHI2)))}")
        for kind, name in (("imu", self.imu_profile), ("gnss", self.gnss_profile),
                           ("compass", self.compass_profile)):
            for key, value in profiles.load(kind, name).items():
                if getattr(self, key) is None:
                    setattr(self, key, value)
        self.gps_pos_consider = tuple(self.gps_pos_consider)
        bad = set(self.gps_pos_consider) - {"mount", "step"}
        if bad:
            raise ValueError(f"gps_pos_consider {sorted(bad)!r}: only \"mount\" and \"step\" can be held from GNSS positions")
        if self.gyro_rest_hold not in ("tilt", "all", "off"):
            raise ValueError(f"gyro_rest_hold {self.gyro_rest_hold!r}: must be \"tilt\", \"all\" or \"off\"")
        if not self.compass_reacquire_ratio >= 0.0:
            raise ValueError(f"compass_reacquire_ratio {self.compass_reacquire_ratio!r}: must be 0 (off) or more")
        if self.gps_bias_decay not in ("held", "gaps", "always"):
            raise ValueError(f"gps_bias_decay {self.gps_bias_decay!r}: must be \"held\", \"gaps\" or \"always\"")
        if self.horizon_s is None:
            self.horizon_s = self.gps_max_delay_s


def _plausible(kind: str, msg) -> bool:
    """Values no working GPS receiver or compass reports (the codec already checked types and finiteness)."""
    if kind == "gps":
        return ((msg.alt_msl_m is None or -1000.0 < msg.alt_msl_m < 20000.0)
                and (msg.hdop is None or 0.0 <= msg.hdop < 100.0)
                and (msg.speed_mps is None or 0.0 <= msg.speed_mps < 100.0)
                and (msg.course_deg is None or -360.0 <= msg.course_deg <= 720.0)
                and (msg.pos_std_m is None or all(0.0 <= s < 1e4 for s in msg.pos_std_m)))
    return msg.heading_deg is None or -360.0 <= msg.heading_deg <= 720.0


# Health counters of the messages the engine refuses (each refused message moves exactly one)
REFUSED = tuple(f"{kind}_{why}" for kind in ("imu", "gps", "compass") for why in ("future", "late", "absurd")) + (
    "imu_out_of_order", "gps_out_of_order", "compass_out_of_order")


def _detrended_spread(values) -> float:
    """Standard deviation of ``values`` about their straight-line trend.

    A compass disturbance makes the heading innovations jump about; a yaw that
    drifts between compass updates (gyro bias, a refused run) makes them a
    ramp, which is what the compass is there to correct, not a disturbance:
    judged by the plain spread a ramp would keep the compass refused while the
    yaw runs away.
    """
    y = np.asarray(values, float)
    x = np.arange(len(y), dtype=float)
    x -= x.mean()
    slope = float(np.dot(x, y - y.mean()) / np.dot(x, x))
    return float(np.std(y - y.mean() - slope * x))


class PredictionError:
    """Horizontal distance of each NavState (from the predictor, at time t) from the filter's own
    position at t, once the filter gets there: what publishing now instead of a horizon later costs."""

    def __init__(self):
        self.n, self.sum_sq_m2, self.max_m = 0, 0.0, 0.0
        # (t_ns, lat_deg, lon_deg) of the filter itself at each instant, kept when a list is set here
        # (the benchmarks: a live service runs for hours)
        self.filter_track: list[tuple[int, float, float]] | None = None

    def add(self, dn_m: float, de_m: float) -> None:
        d2 = dn_m * dn_m + de_m * de_m
        self.n += 1
        self.sum_sq_m2 += d2
        self.max_m = max(self.max_m, math.sqrt(d2))

    @property
    def rms_m(self) -> float:
        return math.sqrt(self.sum_sq_m2 / self.n) if self.n else 0.0


class FusionEngine:
    """Strapdown INS + closed-loop error-state EKF with gated aids.

    Outputs are appended to ``outputs`` as ``("nav", fields)`` and
    ``("aid", name, fields)``; ``fields`` are the message fields without
    ``v``/``unit``/``src``/``seq``. ``counters`` counts what was skipped.
    """

    def __init__(self, config: FusionConfig | None = None, *, auto_release: bool = True, smoother_log=None):
        self.cfg = cfg = config or FusionConfig()
        self.auto_release = auto_release
        if cfg.aiding not in ("full", "ins"):
            raise ValueError(f"aiding must be full or ins, not {cfg.aiding!r}")
        self.full = cfg.aiding == "full"
        self.source = "fused" if self.full else "ins"
        self.counters: Counter = Counter()
        self.outputs: list = []
        self.latest_nav: dict | None = None
        if not 0.0 <= cfg.horizon_s <= 10.0:
            raise ValueError(f"horizon_s must be within 0-10 s, not {cfg.horizon_s}")
        self._future = FutureGuard(int(cfg.future_s * 1e9))
        # the IMU against its own newest sample: one sample stamped ahead (a counter misread, a clock
        # outlier) is refused unless the next one follows it; a real gap costs its first sample
        self._imu_lead = FutureGuard(int(cfg.max_gap_s * 1e9))
        self._horizon_ns = int(round(cfg.horizon_s * 1e9))
        self._buffer = DelayBuffer()
        self._arrived: deque = deque()        # admitted IMU samples not processed yet (live: waiting for advance)
        self._newest_imu_t: int | None = None
        self._newest_imu_count: int | None = None
        self._measured_since_imu: list[int] = []    # GPS and compass times taken since the newest IMU sample
        self._gap_ns = int(cfg.max_gap_s * 1e9)
        # the latest step ahead (steps so far, its offset change, the newest IMU time then), for a
        # caller holding times of its own (the live service's watermark)
        self.clock_rebased: tuple[int, int, int] | None = None
        self._imu_interval_ns = 10_000_000      # the latest IMU sample interval (a step back is re-based by it)
        self._imu_mean_interval_ns = 10_000_000.0   # and its mean over about 100 (what a counter step is worth)
        self._clock = ClockSteps(int(cfg.clock_step_s * 1e9), cfg.clock_step_confirm)
        # what the prediction costs: each output's position against the filter's when it gets there
        self._emitted: deque = deque()        # (t_ns, lat, lon) of NavStates the filter has not reached yet
        self.prediction_error = PredictionError()
        # fusion smooth: the filter's own state at the output instants, for the backward pass
        self.smoother_log = smoother_log
        self._next_log_ns: int | None = None
        self.predictor = OutputPredictor(cfg.predictor_tau_pos_s, cfg.predictor_tau_vel_s, cfg.predictor_tau_att_s,
                                         max_gap_s=cfg.max_gap_s, gap_velocity_tau_s=cfg.gap_velocity_tau_s,
                                         correct_every=cfg.cov_every)
        self._predictor_reset = False
        self._period_ns = int(round(1e9 / cfg.rate_hz))
        self._next_out_ns: int | None = None
        # aids
        self.aid_gps_pos = A.GpsPosition("gps_pos", cfg.gps_gate, gate_floor=cfg.gps_gate_floor_m, uere_m=cfg.gps_uere_m)
        self.aid_gps_vel = A.GpsVelocity("gps_vel", cfg.gps_gate, uere_mps=cfg.gps_speed_uere_mps, lever_m=cfg.gps_lever_m,
                                          tau_s=cfg.gps_speed_tau_s)
        self.aid_heading = A.CompassHeading("heading", cfg.compass_gate, sigma_rad=cfg.compass_sigma_deg * DEG)
        self.aid_zupt = A.ZeroVelocity("zupt", 0.9999, sigma_mps=cfg.zupt_sigma_mps)
        self.aid_zaru = A.ZeroRate("zaru", 0.9999, sigma_radps=cfg.zaru_sigma_radps)
        self.aid_nhc = A.PedestrianConstraint("nhc", 0.999, lateral_sigma_mps=cfg.nhc_lateral_sigma_mps,
                                              vertical_sigma_mps=cfg.nhc_vertical_sigma_mps)
        # steps are the forward-speed reference indoors: a gate that locks out lets the
        # free-inertial velocity run away, so a run of rejections re-acquires (see _step_update)
        self.aid_step = A.StepSpeed("step", 0.9999, sigma_mps=cfg.step_sigma_mps)
        self._step_rejects = 0
        # the pedestrian aids' real accuracy depends on the walker and the mounting: learnt against GPS
        self._adaptive = {name: A.AdaptiveNoise(size, max_rho=cfg.adaptive_max_rho)
                          for name, size in (("step", 1), ("nhc", 2))} \
            if cfg.adaptive_pedestrian_noise else {}
        # the GNSS course while walking straight is a (loose) measurement of the heading
        self.aid_course = A.CompassHeading("course", 0.999, sigma_rad=cfg.course_sigma_deg * DEG)
        self._last_course_t = -(1 << 62)
        self.aid_nostep = A.ZeroVelocity("nostep", 0.999, sigma_mps=cfg.nostep_sigma_mps)
        self.aid_height = A.HeightHold("height", 0.999, sigma0_m=cfg.height_sigma0_m,
                                       drift_m2ps=cfg.height_drift_m2ps)
        self.stationary = StationaryDetector(cfg.stationary_accel_std_mps2, cfg.stationary_gyro_rms_radps,
                                             axis_exit=cfg.stationary_axis_exit)
        self.steps = StepDetector(threshold_mps2=cfg.step_threshold_mps2)
        self.aid_gait = A.GaitMount("gait", 0.999, sigma_rad=cfg.gait_mount_sigma_deg * DEG,
                                    floor_rad=cfg.gait_mount_floor_deg * DEG)
        self.gait = GaitDirection(cfg.gait_window_s)
        # only for a unit whose offset is estimated at all (a strapped one: mount_sigma0_deg > 0)
        self._gait_on = cfg.gait_mount_sigma_deg > 0.0 and cfg.mount_sigma0_deg > 0.0
        self._gait_result = None
        # state
        self.ins: Strapdown | None = None
        self.ekf: ErrorStateEKF | None = None
        self.step_k = cfg.step_k0
        self.gps_bias = [0.0, 0.0, 0.0]       # estimated GPS error, NED, m
        self._pos_from_gps = cfg.initial_position is None
        self._yaw_known = False               # False: yaw is a guess until the compass or the GNSS course gives it
        self._vel_candidate: tuple[int, float, float] | None = None   # t_ns, speed, course of the last fix
        self._course_diffs: deque = deque()   # (t_ns, course - yaw) while walking with GNSS
        self.mount_offset = 0.0               # walking direction minus the unit's x axis, rad (state "mount")
        self._mount_cs = (1.0, 0.0)
        self.t_ns: int | None = None          # time of the INS state (last IMU sample)
        self._n_in_block = 0
        self.aligner = Aligner(cfg.align_s, cfg.yaw_wait_s, cfg.align_rest_accel_std_mps2,
                               cfg.align_rest_gyro_std_radps, cfg.align_rest_gyro_mean_radps,
                               cfg.heading_min_speed_mps, cfg.heading_sigma_deg * DEG, cfg.sigma_att0_rad[DOWN],
                               block_n=cfg.cov_every)
        # (lat, lon, h, sigma horizontal, sigma vertical, share of the variance that is slow bias)
        self._pos_candidate: tuple[float, float, float, float, float, float] | None = None
        if cfg.initial_position is not None:
            lat, lon, h = cfg.initial_position
            self._pos_candidate = (lat * DEG, lon * DEG, float(h), cfg.initial_position_sigma_m,
                                   2.0 * cfg.initial_position_sigma_m, self.aid_gps_pos.correlated_fraction)
        self._yaw_candidate: float | None = None
        self._last_fused: dict[str, int] = {}
        self._gps_rejects: list = []
        self._last_gps_t: int | None = None
        self._gps_interval_s = 1.0            # the GNSS fix interval, learnt from the fixes
        self._last_gps_pos_fused_t: int | None = None
        self._last_vel_sigma: tuple[int, float] | None = None     # (time, sigma) of the last GNSS velocity used
        self._bias_decayed_t = 0              # the GPS bias estimate is brought to this time (gps_bias_decay)
        # the first fix refused since the last fused one (not _gps_rejects[0]: re-acquisition clears that)
        self._refused_since_t: int | None = None
        self._dr_disp = np.zeros(2)           # horizontal displacement since the walker was last observed, m
        self._h_ref: float | None = None
        self._h_ref_t: int | None = None
        self._last_height_t = 0
        self._last_compass_t: int | None = None
        self._last_compass_fuse_t = -(1 << 62)
        # the compass's windows are seconds at its rate (1-10 Hz, fused at most every
        # compass_min_interval_s): counted in samples, a 1 Hz compass would wait 25 s to re-acquire
        self._compass_interval_s: float | None = None
        self._compass_hist: deque = deque(maxlen=self._compass_window_n(cfg.compass_window_s))
        self._compass_reacq: deque = deque(maxlen=self._compass_window_n(cfg.compass_reacquire_s))
        self.field = MagneticFieldMonitor(cfg.mag_ref_ut, cfg.mag_dip_deg, cfg.mag_norm_tol, cfg.mag_dip_tol_deg,
                                          cfg.mag_relearn_s)
        self._step_acc = StepAccumulator()
        self._pending_step: StepSummary | None = None
        self._last_nostep_t = 0
        self.dist_m = 0.0
        self._block_start_t: int | None = None

    # ------------------------------------------------------------------ input
    def push(self, kind: str, msg) -> bool:
        """Take one decoded sensor message (ImuSample / CompassSample / GpsFix).

        Returns True when the message was taken, False when it was refused:
        ``{kind}_future`` (ahead of its own receipt time or of its stream, see
        :class:`~.reorder.FutureGuard`), ``{kind}_absurd``, ``{kind}_late``
        (older than the filter's horizon), ``imu_out_of_order``; each refusal
        moves exactly one of the :data:`REFUSED` counters. A refused message
        must not advance a watermark either. (GPS and compass messages out of
        order among themselves are counted when they reach the filter.)

        A taken message's ``t_ns`` is set to the filter's time, which differs
        from the CIM's clock only after that clock stepped
        (:class:`~.reorder.ClockSteps`, counted in ``clock_steps``): IMU
        samples that make a step back are held (False) until enough of them
        say so, then taken together (True); one that makes a step ahead is
        held until the next follows it.
        """
        t_rx = getattr(msg, "t_rx_ns", None)
        # ahead of its own receipt time (the very first message of all included)
        if t_rx is not None and msg.t_ns - t_rx > self._future.ahead_ns:
            self.counters[f"{kind}_future"] += 1
            return False
        clock = self._clock
        if kind == "imu":
            newest = self._newest_imu_t
            if newest is not None and msg.t_ns + clock.offset <= newest:
                released = clock.hold(msg, newest, self._imu_interval_ns)
                if clock.dropped:                       # a run held before this one was out of order
                    self.counters["imu_out_of_order"] += clock.take_dropped()
                if released is None:
                    self.counters["imu_out_of_order"] += 1
                    return False
                if not released:
                    return False                    # held: taken or counted out of order later
                self.counters["clock_steps"] += 1
                return [self._push_imu(m, m.t_ns + clock.offset) for m in released][-1]
            if clock.held or clock.dropped:
                self.counters["imu_out_of_order"] += clock.drop_held()
            if (newest is not None and msg.t_ns + clock.offset - newest > self._gap_ns
                    and self._newest_imu_count is not None):
                before = clock.offset
                taken = clock.ahead(msg, newest, self._newest_imu_count, int(self._imu_mean_interval_ns),
                                    self._gap_ns, self._measured_since_imu)
                if taken is not None:
                    if not taken:
                        if clock.ahead_refused:
                            self.counters["imu_future"] += clock.take_ahead_refused()
                        return False                # waits for the next sample: a step, or alone ahead
                    self._stepped_ahead(newest, clock.offset - before)
                    return [self._push_imu(m, m.t_ns + clock.offset) for m in taken][-1]
            if clock.ahead_waiting is not None or clock.ahead_refused:
                self.counters["imu_future"] += clock.forget_ahead()
            return self._push_imu(msg, msg.t_ns + clock.offset)
        t = clock.measurement_t(msg.t_ns, self._newest_imu_t)
        if not self._future.admit(kind, t):           # ahead of every stream
            self.counters[f"{kind}_future"] += 1
            return False
        msg.t_ns = t
        if not _plausible(kind, msg):
            self.counters[f"{kind}_absurd"] += 1
            return False
        if not self._buffer.add(kind, msg):
            self.counters[f"{kind}_late"] += 1      # older than the filter's horizon
            return False
        self._measured_since_imu.append(t)
        return True

    def _stepped_ahead(self, newest: int, delta: int) -> None:
        """The clock stepped ahead (:meth:`ClockSteps.ahead`), the filter's time by ``delta`` against
        it: the measurements already waiting on the new clock move with the filter's time, and the
        future guard starts again from the newest."""
        self.counters["clock_steps"] += 1
        _, late = self._buffer.rebase(newest, delta)
        for kind in late:
            self.counters[f"{kind}_late"] += 1
        self._future.rebase(max(newest, self._buffer.newest_t()))
        self.clock_rebased = (self.counters["clock_steps"], delta, newest)

    def _push_imu(self, msg, t: int) -> bool:
        """An IMU message in order, at filter time ``t``: the future guard, the plausibility check, taken."""
        in_line = self._imu_lead.admit("imu", t)       # both see every sample: a gap confirms in both
        if not (self._future.admit("imu", t) and in_line):
            self.counters["imu_future"] += 1
            return False
        last = self._newest_imu_t
        a, g = msg.accel_mps2, msg.gyro_radps
        fx, fy, fz, wx, wy, wz = a[0], a[1], a[2], g[0], g[1], g[2]
        if not (abs(fx) < 200.0 and abs(fy) < 200.0 and abs(fz) < 200.0
                and abs(wx) < 40.0 and abs(wy) < 40.0 and abs(wz) < 40.0):   # also false for NaN
            self.counters["imu_absurd"] += 1
            return False
        msg.t_ns = t
        if last is not None and t - last <= self._imu_interval_ns * 4:
            self._imu_interval_ns = t - last
            self._imu_mean_interval_ns += (t - last - self._imu_mean_interval_ns) * 0.01
        self._newest_imu_t = t
        self._newest_imu_count = getattr(msg, "count", None)     # None: a caller's own message type
        if self._measured_since_imu:
            self._measured_since_imu = []
        self._arrived.append((t, fx, fy, fz, wx, wy, wz, 0.0 if last is None else (t - last) * 1e-9))
        if self.auto_release:
            self.advance()
        return True

    def advance(self, bound_t: int | None = None) -> None:
        """Process the IMU samples waiting, up to the one whose horizon passes ``bound_t``.

        ``bound_t``: no GPS or compass message still to come is older (the live
        service's watermark); None: no limit (offline, sorted input).
        """
        arrived = self._arrived
        horizon = self._horizon_ns
        while arrived and (bound_t is None or arrived[0][0] - horizon <= bound_t):
            self._on_imu_sample(arrived.popleft())

    def finish(self) -> None:
        """Process everything still buffered (end of a recording, or an idle live input). IMU samples
        still waiting to make a step (back or ahead) are given up, each counted as refused."""
        clock = self._clock
        if clock.ahead_waiting is not None or clock.ahead_refused:
            self.counters["imu_future"] += clock.forget_ahead()
        if clock.held or clock.dropped:
            self.counters["imu_out_of_order"] += clock.drop_held()
        self.advance()
        self._run_filter(self._buffer.newest_t())

    def _run_filter(self, upto_t: int) -> None:
        """Move the filter's horizon to ``upto_t``: every buffered sample up to it, in time order."""
        buf = self._buffer
        if buf.next_measurement_t() > upto_t:       # the common case: IMU samples only
            imu = buf.imu
            while imu and imu[0][0] <= upto_t:
                self.on_imu(*imu.popleft())
            buf.advance_horizon(upto_t)
            return
        for kind, item in buf.pop_until(upto_t):
            if kind == "imu":
                self.on_imu(*item)
            elif kind == "gps":
                self.on_gps(item)
            else:
                self.on_compass(item)

    def _on_imu_sample(self, sample: tuple) -> None:
        """One IMU sample at the current time: the filter to its horizon, the predictor to now, the output."""
        t, dt = sample[0], sample[7]
        self.counters["imu"] += 1
        self._buffer.add_imu(sample)
        self._run_filter(t - self._horizon_ns)
        pred = self.predictor
        if self.ins is not None and (self._predictor_reset or not pred.active):
            self._predictor_reset = False
            pred.reset(self.ins, self.t_ns, self._buffer.imu)
        elif pred.active:
            pred.step(t, dt, sample[1], sample[2], sample[3], sample[4], sample[5], sample[6])
            if self._yaw_known:
                pred.correct(self.ins, self.t_ns)
            else:
                pred.coast(self.ins, self.t_ns)
        if self._next_out_ns is None:
            self._next_out_ns = (t // self._period_ns + 1) * self._period_ns
        if t >= self._next_out_ns:
            self._emit_nav(t)

    # ------------------------------------------------------------------ IMU
    def on_imu(self, t: int, fx: float, fy: float, fz: float, wx: float, wy: float, wz: float, dt: float) -> None:
        """The filter's IMU step at its horizon (``dt`` since the previous sample; 0 for the first)."""
        if dt <= 0.0:
            return
        ins = self.ins
        if dt > self.cfg.max_gap_s:
            self.counters["imu_gaps"] += 1
            if ins is not None:
                self._propagate_cov()              # the samples before the gap, at their time
                travel = gap_travel_s(dt, self.cfg.gap_velocity_tau_s)
                self.t_ns = t
                self.ekf.propagate_gap(dt, travel, t_ns=t)
                ins.coast(travel)
                if self._block_start_t is not None:
                    # the block's distance and dead reckoning's displacement count the gap as travel
                    self._block_start_t += int(round((dt - travel) * 1e9))
                # what was being summed over a step, and the gait's window, span the gap: forgotten;
                # the time without a step counts from here (the walker's steps went on unseen)
                self.steps.gap(t)
                self._step_acc.clear()
                self._pending_step = None
                if self.gait.start_ns is not None:
                    self.gait.reset()
            self.t_ns = t
            return
        if ins is None:
            self._align_add(t, fx, fy, fz, wx, wy, wz)
            return
        ins.step(dt, wx, wy, wz, fx, fy, fz)
        self.t_ns = t
        bg = ins.bg
        self.stationary.add(fx, fy, fz, wx, wy, wz, bg[0], bg[1], bg[2])
        if self.full:
            # chest heading (C11, C21) and the velocity resolved in it, summed over the step
            qa, qb, qc, qd = ins.qa, ins.qb, ins.qc, ins.qd
            c = qa * qa + qb * qb - qc * qc - qd * qd
            s_ = 2.0 * (qb * qc + qa * qd)
            inv = 1.0 / math.sqrt(c * c + s_ * s_)
            c *= inv; s_ *= inv
            if self._gait_on:
                self._gait_add(t, c, s_)
            mc_, ms_ = self._mount_cs
            c, s_ = c * mc_ - s_ * ms_, s_ * mc_ + c * ms_    # the walking direction, not the unit's x axis
            self._step_acc.add(c, s_, ins.vn, ins.ve, ins.vd)
            if self.steps.add(t, fx, fy, fz):
                self._pending_step = self._step_acc.close(c, s_)
        if self.smoother_log is not None and t >= self._next_log_ns:
            self._next_log_ns = (t // self._period_ns + 1) * self._period_ns
            self.smoother_log.nav(t, self._filter_nav(t))
        emitted = self._emitted
        if emitted and emitted[0][0] <= t:
            while emitted and emitted[0][0] < t:
                emitted.popleft()               # an output instant the filter skipped (a gap)
            if emitted:
                t_out, lat, lon = emitted.popleft()
                if self.prediction_error.filter_track is not None:
                    self.prediction_error.filter_track.append((t_out, math.degrees(ins.lat), math.degrees(ins.lon)))
                self.prediction_error.add((lat - ins.lat) * (ins.r_n + ins.h),
                                          (lon - ins.lon) * (ins.r_e + ins.h) * ins.cos_lat)
        self._n_in_block += 1
        if self._n_in_block >= self.cfg.cov_every:
            self._n_in_block = 0
            self._block(t)

    def _align_add(self, t, fx, fy, fz, wx, wy, wz) -> None:
        if not self.aligner.add(t, fx, fy, fz, wx, wy, wz):
            return
        al = self.aligner.try_align(t, self._pos_candidate is not None, self._yaw_candidate, self._vel_candidate)
        if al is None:
            if self.aligner.refused_moving:
                # a moving window's mean rate is no gyro bias and its mean force no level: wait for
                # rest, or for the GNSS velocity that lets the unit align on the move
                self.counters["align_waiting"] += 1
            return
        cfg = self.cfg
        lat, lon, h, sig_pos, sig_v, frac = self._pos_candidate
        ins = Strapdown(lat, lon, h, v_n=al.v_n_mps, rpy_rad=(al.roll_rad, al.pitch_rad, al.yaw_rad))
        # the gyro mean at rest is the first bias estimate (Earth rate is below one count);
        # on the move it is not, and the bias starts at zero with a wide sigma
        ins.bg = list(al.gyro_bias_radps)
        self.ins = ins
        self._yaw_known = al.yaw_known
        att0 = list(cfg.sigma_att0_rad)
        if not al.at_rest:
            att0[NORTH] = att0[EAST] = 5 * DEG           # level from a walking mean
        att0[DOWN] = al.yaw_sigma_rad
        self.ekf = ErrorStateEKF.aligned(
            dict(accel_psd_m2ps3=cfg.accel_psd_m2ps3, gyro_psd_rad2ps=cfg.gyro_psd_rad2ps,
                 ba_psd_m2ps5=cfg.ba_psd_m2ps5, bg_psd_rad2ps3=cfg.bg_psd_rad2ps3, tau_ba_s=cfg.tau_ba_s,
                 tau_bg_s=cfg.tau_bg_s, step_psd_m2ps=cfg.step_psd_m2ps, tau_gps_s=cfg.tau_gps_s,
                 mount_psd_rad2ps=cfg.mount_psd_rad2ps),
            pos_sigma_m=sig_pos, vertical_sigma_m=sig_v, pos_from_gps=self._pos_from_gps, gps_bias_share=frac,
            vel_sigma_mps=0.3,
            att_sigma_rad=att0, ba_sigma_mps2=cfg.sigma_ba0_mps2,
            bg_sigma_radps=cfg.sigma_bg0_radps if al.at_rest else cfg.sigma_bg_motion_radps,
            step_sigma_m=cfg.sigma_step_k0, mount_sigma_rad=cfg.mount_sigma0_deg * DEG)
        self.t_ns = self._bias_decayed_t = t
        k = S.index("pos", DOWN)
        self._h_ref, self._h_ref_t, self._h_ref_var = h, t, float(self.ekf.P[k, k])
        self._block_start_t = t
        self.counters["aligned" if al.at_rest else "aligned_moving"] += 1
        self._predictor_reset = True
        if self.smoother_log is not None:
            self.ekf.log = self.smoother_log
            self._next_log_ns = (t // self._period_ns + 1) * self._period_ns

    # ------------------------------------------------------------------ filter steps
    def _walker_observed(self, t_ns: int) -> bool:
        """Whether a GPS position was fused lately enough that the walker's own states (step
        coefficient, mounting offset) are learnt; otherwise they are consider states."""
        gps_t = self._last_gps_pos_fused_t
        return gps_t is not None and t_ns - gps_t <= self.cfg.step_freeze_s * 1e9

    def _dr_scale_var(self) -> np.ndarray:
        """Position variance (N, E, D) that the walker's consider states give dead reckoning,
        beyond what the filter's own covariance still holds of them.

        Without GPS, K and the mounting offset are consider states: every step's speed carries
        the same relative error and every step's direction the same angle, so the position is off
        by the displacement since GPS scaled and turned by them (a walker whose steps are 10 %
        long ends 10 % of the way too far). In ``P`` those ties fade: the velocity aids (zero
        velocity at a stop, the chest constraint, the steps themselves) each read a little of the
        consider states' share of the velocity error as measured, and their share of the position
        with it (campaign walk 1016: 1.2 m of K's left after 261 m, while its track came out 22 %
        short, 14 m). The displacement is what their errors scale, whatever the filter made of it."""
        extra = np.zeros(3)
        if not self.cfg.dr_scale_sigma or not self._dr_disp.any():
            return extra
        P = self.ekf.P
        k, m = S.index("step"), S.index("mount")
        dn, de = self._dr_disp
        # the scale moves the position along the displacement; the mounting offset (a consider
        # state too) turns it: the same displacement rotated a right angle
        parts = []
        if P[k, k] > 0.0 and self.step_k > 0.0:
            parts.append((k, P[k, k] / self.step_k ** 2, (dn, de)))
        if self.cfg.mount_freeze and P[m, m] > 0.0:
            parts.append((m, P[m, m], (-de, dn)))
        for j, var, lever in parts:
            for i in (NORTH, EAST):
                p = S.index("pos", i)
                extra[i] += max(0.0, var * lever[i] ** 2 - P[p, j] ** 2 / P[j, j])
        return extra

    def _decay_gps_bias(self) -> None:
        """The GPS bias estimate brought to the filter's time as its error state's transition says
        (``exp(-T / tau)``), where ``gps_bias_decay`` lets it decay.

        While fixes are fused the estimate is held (the default): a slowly learnt part of the
        receiver's error that stays until fixes move it, which the campaign's worst decile
        prefers ("Results, eleventh round"). Across a gap in them nothing holds it: held through a
        two-minute outage, the bias of the fixes before it was taken out of the first fixes after
        it, whose own error had long since been drawn anew ("Results, twelfth round")."""
        mode, now = self.cfg.gps_bias_decay, self.t_ns
        if mode == "held" or (mode == "gaps" and self._walker_observed(now)):
            return
        since = self._bias_decayed_t
        if mode == "gaps" and self._last_gps_pos_fused_t is not None:
            since = max(since, self._last_gps_pos_fused_t)
        if now > since:
            a = math.exp(-(now - since) * 1e-9 / self.ekf.noise["tau_gps_s"])
            self.gps_bias = [b * a for b in self.gps_bias]
        self._bias_decayed_t = now

    def _propagate_cov(self) -> None:
        ins = self.ins
        dv, T = ins.take_accumulated()
        self._decay_gps_bias()
        if T > 0.0:
            f_n = dv / T
            w_in = ins.omega_in_n()
            cor = w_in + np.array([ins.wie_n, 0.0, ins.wie_d])
            held = None if ins.bg_hold is None else np.array([h is not None for h in ins.bg_hold])
            self.ekf.propagate(T, f_n, ins.C_nb(), w_in, cor, t_ns=self.t_ns, bg_held=held)

    def _block(self, t: int) -> None:
        """Every ``cov_every`` IMU samples: covariance step, detectors, periodic aids."""
        ins = self.ins
        T_block = (t - self._block_start_t) * 1e-9 if self._block_start_t is not None else 0.0
        self._block_start_t = t
        self._propagate_cov()
        stationary = self.stationary.end_block()
        if not stationary:
            self.dist_m += math.hypot(ins.vn, ins.ve) * T_block
        if self._walker_observed(t):
            self._dr_disp[:] = 0.0
        elif self.full and self.cfg.pedestrian:
            self._dr_disp += (ins.vn * T_block, ins.ve * T_block)
        if stationary:
            self.apply(self.aid_zupt, t, self.aid_zupt.matrices(ins.v_n()), observation=[0.0, 0.0, 0.0])
            if self.full:
                self._zero_rate(t)
        else:
            ins.bg_hold = None
        if not (self.full and self.cfg.pedestrian):
            return
        if not self._yaw_known:
            # steps and the chest constraints act along the heading: not before it is known
            self._pending_step = None
        elif self._pending_step is not None:
            step = self._pending_step
            self._pending_step = None
            if not stationary and self.steps.intervals:
                f = self.steps.frequency_hz
                root_h = min(max(self.steps.excursion_m(), 0.002), 0.25) ** self.cfg.step_exponent
                speed = self.step_k * root_h * f
                self.apply(self.aid_nhc, t, self.aid_nhc.matrices(step.lat_mps, step.vd_mps, step.cos_mean, step.sin_mean,
                                                                  step.turn_rad, speed, step.fwd_mps),
                           observation=[0.0, 0.0])
                self._step_update(t, self.aid_step.matrices(step.fwd_mps, step.cos_mean, step.sin_mean, speed, root_h * f),
                                  speed)
        elif not stationary and self.steps.idle_s(t) > 2.0 and t - self._last_nostep_t >= 500_000_000:
            # not stepping and not quiet (standing, fidgeting, turning on the spot): not travelling
            self._last_nostep_t = t
            z, H, R = self.aid_nostep.matrices(ins.v_n())
            self.apply(self.aid_nostep, t, (z[:2], H[:2], R[:2, :2]), observation=[0.0, 0.0])
        if self._gait_result is not None:
            self._gait_update(t)
        gps_recent = self._last_gps_pos_fused_t is not None and t - self._last_gps_pos_fused_t < 2_000_000_000
        if not gps_recent and t - self._last_height_t >= 1_000_000_000:
            self._last_height_t = t
            age = (t - self._h_ref_t) * 1e-9
            z, H, R = self.aid_height.matrices(ins.h, self._h_ref, age)
            # the reference height is the filter's own estimate then: its variance comes along,
            # so the hold keeps the height from wandering without making it look better known
            # (and the hold is fused only while the height is less certain than that: a
            # common reference error fused again and again would otherwise look like news)
            R = R + self._h_ref_var
            k = S.index("pos", DOWN)
            if self.ekf.P[k, k] > R[0, 0]:
                self.apply(self.aid_height, t, (z, H, R), observation=[self._h_ref])

    def _gait_wanted(self, t: int) -> bool:
        """Whether the gait is to measure the mounting offset now: while the GNSS velocity is poor.

        The offset is the angle between the box and its velocity, which the chest constraint
        measures against the GNSS-aided velocity; a poor GNSS velocity (``gait_vel_sigma_mps``) puts
        its own errors into it (campaign test1 walk 1015: 7-8 deg learnt against 3 deg true, then the
        track turned off by that). With good GNSS the offset learnt against it is the better one, and
        without GNSS the one learnt with it is held: it carries the heading's own error, which keeps
        an outage's track right ("Results, seventeenth round")."""
        last = self._last_vel_sigma
        return last is not None and t - last[0] <= 2_000_000_000 and last[1] > self.cfg.gait_vel_sigma_mps

    def _gait_add(self, t: int, c: float, s_: float) -> None:
        """One IMU sample for the gait's walking direction (``c``, ``s_``: the unit's heading)."""
        gait, steps = self.gait, self.steps
        if steps.idle_s(t) > 1.0 or self.stationary.stationary or not self._gait_wanted(t):
            if gait.start_ns is not None:
                gait.reset()                    # a window is of walking only, with a poor GNSS velocity
            return
        f = self.ins.f_n
        if gait.add(t, c * f[0] + s_ * f[1], c * f[1] - s_ * f[0], steps.steps):
            if steps.steps - gait.steps_at_start >= gait.window_s:      # at least a step a second throughout
                self._gait_result = gait.direction(steps.frequency_hz)
            gait.reset()

    def _gait_update(self, t: int) -> None:
        """Fuse the gait's walking direction as the mounting offset, while that is less certain than
        the gait can tell (``gait_mount_floor_deg``); a window without a clear surge is only counted
        (``gait_weak``)."""
        angle, sigma, amplitude = self._gait_result
        self._gait_result = None
        cfg, k = self.cfg, S.index("mount")
        if self.ekf.P[k, k] <= self.aid_gait.floor_rad ** 2:
            return
        if sigma > cfg.gait_max_sigma_deg * DEG or amplitude < cfg.gait_min_surge_mps2:
            self.counters["gait_weak"] += 1     # no clear surge: a unit in the hand, a shuffle, stairs
            return
        z, H, R = self.aid_gait.matrices(self.mount_offset, angle)
        self.apply(self.aid_gait, t, (z, H, R + sigma * sigma), observation=[angle / DEG])

    def _zero_rate(self, t: int) -> None:
        """At rest the mean gyro is the bias plus Earth rate (ZARU), to within what its counts allow.

        A 10-bit gyro reads counts of 1.6 deg/s. With noise of a count or more the mean of a rest's
        readings is the bias; with less it is pulled towards the nearest count: one count read
        throughout says the bias is within half a count of it, whatever the rest's length. With
        noise ``sigma_n`` that pull swings by ``(lsb / pi) exp(-2 pi^2 sigma_n^2 / lsb^2)`` about
        the bias, so its variance is taken as ``lsb^2 / 12 x exp(-4 pi^2 sigma_n^2 / lsb^2)``, with
        ``sigma_n^2`` the readings' variance less the quantisation's own ``lsb^2 / 12``
        (Sheppard): the whole ``lsb^2 / 12`` for one count, three quarters of it for nine readings
        in ten on one count and the tenth on the next, nothing for a well-dithered axis.

        That error is the same at every update of the rest, so fused ten times a second as if
        independent it sets the bias to the count with a false certainty, and the walk after the
        rest turns at the difference (a pitch 1.5 deg off within 8 s, "Results, fourteenth
        round"). On the tilt axes (``gyro_rest_hold`` "tilt"; "all": every axis; "off": none, and the
        former rule: the whole ``lsb^2 / 12`` where the readings spread less than 0.3 count) a
        rest updates the bias only while the bias is less certain than that, and the strapdown
        meanwhile integrates the readings' own mean as the rate at rest: the body does not turn,
        so its attitude holds whatever the bias. The heading axis keeps the updates: indoors only
        the compass would teach its bias otherwise, and a disturbed field teaches it a turn.
        """
        ins, cfg = self.ins, self.cfg
        C = ins.C_nb()
        omega_ie_b = C.T @ np.array([ins.wie_n, 0.0, ins.wie_d])
        mg = np.array(self.stationary.mean_gyro)
        z, H, R = self.aid_zaru.matrices(mg, np.array(ins.bg), omega_ie_b)
        lsb2 = cfg.gyro_lsb_radps ** 2
        keep, hold = [], [None, None, None]
        for i, sd in enumerate(self.stationary.std_gyro):
            q = 0.0
            if lsb2 > 0.0 and cfg.gyro_rest_hold == "off":     # the former rule
                q = lsb2 / 12.0 if sd < 0.3 * cfg.gyro_lsb_radps else 0.0
            elif lsb2 > 0.0:
                noise2 = max(sd * sd - lsb2 / 12.0, 0.0)
                q = lsb2 / 12.0 * math.exp(-4.0 * math.pi ** 2 * noise2 / lsb2)
            R[i, i] += q
            tilt_axis = abs(C[2, i]) < 0.7                     # more than 45 deg from the vertical
            held = q > self.aid_zaru.sigma_radps ** 2 and (
                cfg.gyro_rest_hold == "all" or (cfg.gyro_rest_hold == "tilt" and tilt_axis))
            if held:
                hold[i] = float(mg[i] - omega_ie_b[i])
                k = S.index("bg", i)
                if self.ekf.P[k, k] <= q:
                    continue
            keep.append(i)
        ins.bg_hold = hold if any(h is not None for h in hold) else None
        if keep:
            # the axes a rest has already given its count's worth are left out, report and all
            # (docs/bus.md, AidReport): dropped rows, not rows of no information, so the gate
            # counts only the axes tested
            self.apply(self.aid_zaru, t, (z[keep], H[keep], R[np.ix_(keep, keep)]), observation=list(mg[keep]))

    def _step_update(self, t: int, zHR, speed: float) -> None:
        """Step speed, gated; after 3 rejections in a row the velocity is re-acquired from the steps."""
        res = self.apply(self.aid_step, t, zHR, observation=[speed])
        if res.fused:
            self._step_rejects = 0
            return
        self._step_rejects += 1
        if self._step_rejects >= 3:
            self._step_rejects = 0
            z = float(zHR[0][0])
            vel = [S.index("vel", NORTH), S.index("vel", EAST)]
            self.ekf.reset_block(vel, np.diag(self.ekf.P)[vel] + z * z)
            self.counters["step_reacquired"] += 1
            self.apply(self.aid_step, t, zHR, observation=[speed], gate=False)

    def apply(self, aid: A.Aid, t_ns: int, zHR, observation, fuse: bool = True, gate: bool = True,
              refuse: str | None = None):
        """Gate, fuse, feed back and report one measurement ``(z, H, R)``; returns the Correction.

        ``refuse`` names why a sample is refused before the gate (``field``,
        ``disturbed``, ...): it is reported (innovation and all) as rejected for
        that reason, counted as ``aid_{name}_rejected_{reason}``, and not fused.
        """
        if refuse is not None:
            fuse = False
        if zHR is None:
            return None
        z, H, R = zHR
        adapt = self._adaptive.get(aid.name)
        if adapt is not None:
            R = adapt.inflate(R)
        thr = chi2_threshold(aid.gate_prob, len(z)) if (gate and aid.gate_prob is not None) else None
        # the walker's step-length coefficient and the unit's mounting offset are learnt only
        # against GPS: without it the INS velocity would teach them its own errors (Schmidt
        # "consider" states: kept in P, not updated). An offset "learnt" indoors from the chest
        # constraint alone wandered (campaign walk 1004: +4.6 deg against -3.6 true) while its
        # sigma shrank from 5 to 2.8 deg
        gps_t = self._last_gps_pos_fused_t
        frozen = []
        if not self._walker_observed(t_ns):
            frozen.append(S.index("step"))
            if self.cfg.mount_freeze and aid is not self.aid_gait:
                frozen.append(S.index("mount"))
        if aid is self.aid_gps_pos:
            # the walker's states a GNSS position does not teach (``gps_pos_consider``): the offset
            # is the angle between the box and the velocity, which the chest constraint measures
            # against the GNSS velocity; the position's slow error, wandering, moved it through the
            # tie each constraint update leaves between it and the velocity, and so the position
            # (campaign test5 walk 1001: +5.3 deg from the constraint, -3.0 deg from the
            # positions, against 5.6 deg true)
            frozen.extend(S.index(name) for name in self.cfg.gps_pos_consider)
        if not self._yaw_known:
            # an unknown yaw is far outside the linear range: no update may "estimate" it
            frozen.append(S.index("att", DOWN))
        res = self.ekf.correct(z, H, R, thr, fuse=fuse, frozen=frozen or None, gate_floor_var=aid.gate_floor ** 2)
        if res.fused and not self._yaw_known and self.smoother_log is not None:
            self.smoother_log.hold()        # a consider update the smoother cannot run back through
        if adapt is not None and gps_t is not None and t_ns - gps_t < 1_000_000_000:
            adapt.learn(np.asarray(z, float), res.innovation_var, R)
        if res.fused:
            dx = res.dx
            self.ins.correct(dx[S.pos], dx[S.vel], dx[S.att], dx[S.ba], dx[S.bg])
            if (abs(dx[S.att]).max() > PREDICTOR_JUMP_RAD or abs(dx[S.pos]).max() > PREDICTOR_JUMP_M
                    or abs(dx[S.vel]).max() > PREDICTOR_JUMP_MPS):
                self._predictor_reset = True    # a re-acquisition: the output jumps with the filter
            self.step_k -= float(dx[S.index("step")])
            self._set_mount(self.mount_offset - float(dx[S.index("mount")]))
            gb = self.gps_bias
            for i in range(3):
                gb[i] -= float(dx[S.index("gps", i)])
            self._last_fused[aid.name] = t_ns
        reason = refuse if refuse is not None else ("gate" if res.rejected else None)
        if reason is not None and reason != "gate":
            self.counters[f"aid_{aid.name}_rejected_{reason}"] += 1
        else:
            self.counters[f"aid_{aid.name}_{'fused' if res.fused else 'rejected' if res.rejected else 'skipped'}"] += 1
        self.outputs.append(("aid", aid.name, dict(
            t_ns=int(t_ns), aid=aid.name, observation=[float(v) for v in observation],
            innovation=[float(v) for v in res.innovation], innovation_var=[float(v) for v in res.innovation_var],
            test_ratio=float(res.test_ratio) if math.isfinite(res.test_ratio) else 1e9,
            rejected=res.rejected or reason is not None, fused=res.fused, reason=reason)))
        return res

    # ------------------------------------------------------------------ GPS
    def _follow_gps_sigma(self, sigma_b: np.ndarray) -> None:
        """The GPS bias model follows the receiver's stated sigma (``sigma_b``: its correlated
        part) when that changes by more than ``gps_bias_follow`` from one fix to the next.

        Grown (conditions worsen: multipath in a street, RTK fixed to float): the error gains a
        new part at once, independent of the slow one it had; its variance is added to the bias
        state now, not over tau. Shrunk (open sky again, RTK fixed): the error collapses with
        the receiver's sigma; the bias and its variance shrink by the same ratio, and what was
        known of how the bias and the position went together is forgotten (that was a bias
        which is gone), so the fixes that follow move the position, not an old bias.
        """
        ekf = self.ekf
        old = ekf.gps_sigma
        ekf.gps_sigma = np.array(sigma_b, float)
        follow = self.cfg.gps_bias_follow
        if follow <= 0.0:
            return
        idx = np.arange(S.N)[S.gps]
        grown = sigma_b > (1.0 + follow) * old           # per axis
        shrunk = sigma_b < old / (1.0 + follow)
        if grown.any():
            ekf.add_noise(idx[grown], (sigma_b ** 2 - old ** 2)[grown], t_ns=self.t_ns)
            self.counters["gps_bias_grown"] += 1
        if shrunk.any():
            ratio = sigma_b[shrunk] / old[shrunk]
            ekf.reset_block(idx[shrunk], np.diag(ekf.P)[idx[shrunk]] * ratio ** 2, t_ns=self.t_ns)
            for i, r in zip(np.flatnonzero(shrunk), ratio):
                self.gps_bias[i] = float(self.gps_bias[i] * r)
            self.counters["gps_bias_shrunk"] += 1

    def on_gps(self, msg) -> None:
        t = msg.t_ns
        if self._last_gps_t is not None and t <= self._last_gps_t:
            self.counters["gps_out_of_order"] += 1
            return
        if self._last_gps_t is not None:
            # the receiver's rate, read from the data (1-10 Hz): windows counted in fixes scale with it
            dt_fix = (t - self._last_gps_t) * 1e-9
            if dt_fix < 5.0:
                self._gps_interval_s += 0.1 * (dt_fix - self._gps_interval_s)
        self._last_gps_t = t
        if msg.fix == 0 or msg.lat_deg is None or msg.lon_deg is None:
            self.counters["gps_nofix"] += 1
            return
        h = None
        if msg.alt_msl_m is not None:
            h = msg.alt_msl_m + (msg.geoid_sep_m or 0.0)
        lat, lon = msg.lat_deg * DEG, msg.lon_deg * DEG
        sigma = self.aid_gps_pos.sigma(msg.fix, msg.hdop, msg.pos_std_m)
        if msg.speed_mps is not None and msg.course_deg is not None:
            self._vel_candidate = (t, float(msg.speed_mps), A.wrap_pi(msg.course_deg * DEG))
        if self.ins is None:
            if self.cfg.initial_position is None and (msg.hdop is None or msg.hdop < 5.0):
                self._pos_candidate = (lat, lon, h if h is not None else 0.0, float(sigma[0]), float(sigma[2]),
                                       self.aid_gps_pos.correlated(msg.fix))
            return
        if not self.full:
            return
        self._propagate_cov()
        ins = self.ins
        # the state is at the last IMU sample, at most one sample from the fix time
        d = self.aid_gps_pos.innovation(ins, lat, lon, h, (self.t_ns - t) * 1e-9, self.gps_bias)
        self._follow_gps_sigma(sigma * math.sqrt(self.aid_gps_pos.correlated(msg.fix)))
        if self.cfg.dr_scale_on_return and self._dr_disp.any():
            # back from dead reckoning: the step scale's and the mounting's share of the position
            # error becomes the filter's own, so that this fix is judged (and weighted) against all of it
            extra = self._dr_scale_var()
            if extra.any():
                self.ekf.add_noise([S.index("pos", NORTH), S.index("pos", EAST)], extra[:2], t_ns=self.t_ns)
                self.counters["dr_scale_widened"] += 1
            self._dr_disp[:] = 0.0
        z, H, R = self.aid_gps_pos.matrices(d, sigma, msg.fix)
        obs = [msg.lat_deg, msg.lon_deg, h if h is not None else ins.h]
        if h is None:
            z, H, R = z[:2], H[:2], R[:2, :2]
            obs = obs[:2]
        res = self.apply(self.aid_gps_pos, t, (z, H, R), observation=obs, fuse=True)
        if res.fused:
            self._gps_rejects.clear()
            self._last_gps_pos_fused_t = t
            self._refused_since_t = None
            self._h_ref, self._h_ref_t = ins.h, t
            k = S.index("pos", DOWN)
            self._h_ref_var = float(self.ekf.P[k, k])
        else:
            if self._refused_since_t is None:
                self._refused_since_t = t
            self._gps_rejects.append((t, d[:2].copy()))
            self._maybe_reacquire(t, z, H, R, obs)
        if msg.speed_mps is not None and msg.course_deg is not None:
            self._heading_from_course(t, float(msg.speed_mps), A.wrap_pi(msg.course_deg * DEG))
        if msg.speed_mps is not None and msg.course_deg is not None and (res.fused or self._velocity_alone_ok()):
            rate = math.sqrt(self.stationary.rate2)      # the body's, at the last IMU sample
            self._last_vel_sigma = (t, self.aid_gps_vel.sigma(msg.hdop, rate))
            zHR = self.aid_gps_vel.matrices(ins.v_n(), msg.speed_mps, msg.course_deg * DEG, msg.hdop, rate,
                                            self._gps_interval_s)
            self.apply(self.aid_gps_vel, t, zHR, observation=[msg.speed_mps, msg.course_deg])

    def _maybe_reacquire(self, t, z, H, R, obs) -> None:
        """After ``gps_reacquire_s`` of rejected fixes, trust GPS again (at any fix rate).

        A multipath blunder lasts seconds; a filter that drifted sees GPS
        offset for as long as it is wrong. When the rejected innovations agree
        (spread below ``gps_reacquire_spread_m``) the position covariance is
        widened by their mean offset; when they keep growing along a smooth
        curve the filter has diverged (velocity or heading wrong, not only
        position): the position starts again from where that curve is now,
        the velocity wide, and the heading is taken anew from the GNSS course. Either way the fix is then
        fused without the gate. Innovations scattered about any curve (more
        than the spread) are bad GNSS, not a lost filter: counted
        (``gps_rejects_scattered``), and the gate goes on deciding.
        """
        cfg = self.cfg
        rej = self._gps_rejects
        if len(rej) < 3 or (rej[-1][0] - rej[0][0]) * 1e-9 < cfg.gps_reacquire_s:
            return
        arr = np.array([d for _, d in rej])
        spread = float(np.sqrt(np.mean(np.sum((arr - arr.mean(axis=0)) ** 2, axis=1))))
        pos_n, pos_e = S.index("pos", NORTH), S.index("pos", EAST)
        if spread <= cfg.gps_reacquire_spread_m:
            off = arr.mean(axis=0)
            # the filter was over-confident: its position has an error the covariance did not
            # allow for. Widened, not forgotten: what it knew of the position's ties to the other
            # states (the GNSS bias, the velocity) stays true, and for the smoother this is a
            # step x+ = x + w that the fixes after it reach back across
            self.ekf.add_noise([pos_n, pos_e], off ** 2 + np.diag(R)[:2])
            self.counters["gps_reacquired"] += 1
        else:
            # a diverged filter's innovations grow smoothly (a wrong heading or velocity: a curve
            # in time); a bad stretch of GNSS (multipath blunders over a fast error) scatters them
            # about any curve, and the filter that refused them is not what is wrong
            tt = np.array([(ti - rej[0][0]) * 1e-9 for ti, _ in rej])
            A = np.vander(tt, 3)
            coef = np.linalg.lstsq(A, arr, rcond=None)[0]
            scatter = float(np.sqrt(np.mean(np.sum((arr - A @ coef) ** 2, axis=1))))
            if scatter > cfg.gps_reacquire_spread_m:
                self.counters["gps_rejects_scattered"] += 1
                rej.clear()
                return
            at = A[-1] @ coef             # where the curve is now, not one fix that may be a blunder
            self.ekf.reset_block([pos_n, pos_e], at ** 2 + np.diag(R)[:2])
            self.ekf.reset_block([S.index("vel", NORTH), S.index("vel", EAST)], 1.0)
            self._yaw_known = False
            self.ekf.reset_block([S.index("att", DOWN)], math.pi ** 2)
            self.counters["gps_restarted"] += 1
        rej.clear()
        res = self.apply(self.aid_gps_pos, t, (z, H, R), observation=obs, gate=False)
        if res is not None and res.fused:
            self._last_gps_pos_fused_t = t
            self._refused_since_t = None

    def _velocity_alone_ok(self) -> bool:
        """Whether a fix whose position was refused still gives its velocity (to the velocity's own gate).

        Yes when the refusals began while GNSS held the position (``gps_mode_s``): a multipath
        blunder moves the position, not the Doppler velocity, and the velocity keeps dead reckoning
        through it on the track. No when they began as GNSS came back after dead reckoning: then the
        filter's own position may be what is wrong, and while it waits, its position sigma must go
        on growing with the velocity's until the fixes pass the gate, not be held by the velocity
        (fused, it holds the sigma and the honest fixes wait for the re-acquisition, 20 s).
        """
        last, since = self._last_gps_pos_fused_t, self._refused_since_t
        return (self.cfg.gps_vel_own_gate and last is not None and since is not None
                and since - last <= self.cfg.gps_mode_s * 1e9)

    def _set_mount(self, offset: float) -> None:
        """Feed back the mounting offset (rad), within what a strapped unit can be off."""
        self.mount_offset = max(-MAX_MOUNT_RAD, min(MAX_MOUNT_RAD, offset))
        self._mount_cs = (math.cos(self.mount_offset), math.sin(self.mount_offset))

    def _heading_from_course(self, t: int, speed: float, course: float) -> None:
        """Heading from motion: the GNSS course while walking.

        Without a known yaw (no compass) the first course above
        ``heading_min_speed_mps`` gives it. With one, a watchdog compares the
        course with the chest's heading over ``heading_check_s``: a steady
        offset larger than ``heading_reset_deg`` (and than 3 sigma) is a wrong
        heading (a compass that misled the alignment, a filter that
        diverged), and the heading starts again from the course. Without a
        compass lately, a straight walk's course is also fused as a loose
        heading measurement (``course``).
        """
        cfg = self.cfg
        if not self.full or speed < cfg.heading_min_speed_mps or self.stationary.stationary:
            return
        C = self.ins.C_nb()
        yaw = math.atan2(C[1, 0], C[0, 0])
        # where the unit's x axis points when walking this way (the mounting offset off)
        offset = self.mount_offset
        axis = A.wrap_pi(course - offset)
        # that minus the heading the filter believes; while the yaw is unknown the gyros still carry
        # its changes, so a window of these differences is steady through turns when the course is right
        diffs = self._course_diffs
        diffs.append((t, A.wrap_pi(axis - yaw)))
        window = cfg.heading_check_s if self._yaw_known else cfg.heading_init_s
        window = max(window, 2.2 * self._gps_interval_s)    # three fixes at least, at any rate
        while diffs and t - diffs[0][0] > window * 1e9:
            diffs.popleft()
        if len(diffs) < 3 or (t - diffs[0][0]) < 0.6 * window * 1e9:
            return
        sn = sum(math.sin(d) for _, d in diffs) / len(diffs)
        cs = sum(math.cos(d) for _, d in diffs) / len(diffs)
        mean, r = math.atan2(sn, cs), math.hypot(sn, cs)
        spread = math.sqrt(-2.0 * math.log(min(max(r, 1e-12), 1.0)))   # r rounds above 1 on a steady course
        if not self._yaw_known:
            if spread < cfg.heading_init_spread_deg * DEG:
                self._set_heading(yaw + mean, speed, course)
                self.counters["heading_from_gnss"] += 1
            return
        k = S.index("att", DOWN)
        sig = math.sqrt(max(self.ekf.P[k, k], 0.0))
        if abs(mean) > max(cfg.heading_reset_deg * DEG, 3.0 * sig) and spread < cfg.heading_spread_deg * DEG:
            self._set_heading(yaw + mean, speed, course)
            self.counters["heading_reacquired"] += 1
            return
        # walking straight without a compass: the course says where the chest points, to the
        # mounting's accuracy (with a compass fused lately it adds nothing but the gait's sway)
        w = self.stationary.mean_gyro
        compass_t = self._last_fused.get("heading")
        if compass_t is not None and t - compass_t < cfg.course_without_compass_s * 1e9:
            return
        if (t - self._last_course_t >= cfg.course_min_interval_s * 1e9 and spread < cfg.heading_spread_deg * DEG
                and abs(w[2] - self.ins.bg[2]) < cfg.course_max_rate_radps):
            self._last_course_t = t
            self._propagate_cov()
            self.apply(self.aid_course, t, self.aid_course.matrices(C, axis), observation=[math.degrees(course)])

    def _set_heading(self, yaw: float, speed: float, course: float) -> None:
        """Start the heading (and the horizontal velocity) again from the GNSS course."""
        ins = self.ins
        roll, pitch, _ = dcm_to_euler(ins.C_nb())
        ins.set_attitude(roll, pitch, yaw)
        ins.vn, ins.ve = speed * math.cos(course), speed * math.sin(course)
        ekf = self.ekf
        ekf.reset_block([S.index("att", DOWN)], (self.cfg.heading_sigma_deg * DEG) ** 2)
        ekf.reset_block([S.index("vel", NORTH), S.index("vel", EAST)], 0.3 ** 2)
        self._yaw_known = True
        self._course_diffs.clear()
        self._predictor_reset = True        # a jump, not an error to smooth away
        # the step being summed was resolved in the old heading
        self._step_acc.clear()
        self._pending_step = None

    # ------------------------------------------------------------------ compass
    def on_compass(self, msg) -> None:
        t = msg.t_ns
        if self._last_compass_t is not None and t <= self._last_compass_t:
            self.counters["compass_out_of_order"] += 1
            return
        self._last_compass_t = t
        if msg.heading_deg is None:
            return
        yaw_obs = msg.heading_deg * DEG
        if not msg.true_north:
            yaw_obs += self.cfg.declination_deg * DEG
        yaw_obs = A.wrap_pi(yaw_obs)
        if self.ins is None:
            self._yaw_candidate = yaw_obs
            return
        if not self.full or t - self._last_compass_fuse_t < int(self.cfg.compass_min_interval_s * 1e9):
            return
        self._follow_compass_rate((t - self._last_compass_fuse_t) * 1e-9)
        self._last_compass_fuse_t = t
        self._propagate_cov()
        C = self.ins.C_nb()
        closeness, field = self.field.closeness(msg.mag_ut, C)
        z, H, R = self.aid_heading.matrices(C, yaw_obs)
        # a field a little off the reference is a little disturbed: widen R with it (a field far off
        # is refused below; no field at all, closeness inf, must not make R NaN)
        if closeness <= 1.0:
            R = R + (closeness * self.cfg.compass_field_deg * DEG) ** 2
        zHR = (z, H, R)
        innov = float(z[0])
        reacq = self._compass_reacq
        if closeness > 1.0:
            # field strength or dip off the reference: a disturbed field (steel, indoors) ...
            self._compass_hist.clear()
            reacq.clear()
            self.apply(self.aid_heading, t, zHR, observation=[msg.heading_deg], refuse="field")
            # ... unless the whole building is like that: judged by the heading's agreement with
            # the gyro-propagated yaw, not by distance from the outdoor field alone
            k = S.index("att", DOWN)
            agree = max(self.cfg.compass_sigma_deg * DEG, 2.0 * math.sqrt(max(self.ekf.P[k, k], 0.0)))
            if self.field.maybe_relearn(t, field, innov, agree, self.cfg.compass_reacquire_spread_deg * DEG):
                self.counters["compass_field_relearnt"] += 1
            return
        self.field.clean()
        hist = self._compass_hist
        hist.append(innov)
        spread = _detrended_spread(hist) if len(hist) >= 5 else 0.0
        if spread > self.cfg.compass_disturbed_deg * DEG:
            # innovations jump around: a disturbance the field check did not see
            reacq.clear()
            self.apply(self.aid_heading, t, zHR, observation=[msg.heading_deg], refuse="disturbed")
            return
        if spread > self.cfg.compass_spread_deg * DEG:
            # noisier than the compass's own sigma but about the trend: the tilt compensation under a
            # bouncing gait, zero-mean over a stride. Refused, it would leave the yaw to the gyros;
            # fused at the noise shown (its samples within a stride are not independent: x3) it holds
            # the mean heading
            zHR = (z, H, R + self.cfg.compass_noisy_factor * spread ** 2)
        res = self.apply(self.aid_heading, t, zHR, observation=[msg.heading_deg])
        if res.fused or closeness > 0.5:
            reacq.clear()
            return
        reacq.append(innov)
        if len(reacq) == reacq.maxlen and self._compass_agrees(reacq):
            # a clean field and a steady offset for seconds: the filter's heading drifted, not the compass
            mean = float(np.mean(reacq))
            self.ekf.reset_block([S.index("att", DOWN)], mean ** 2 + (self.cfg.compass_sigma_deg * DEG) ** 2)
            self.counters["compass_reacquired"] += 1
            reacq.clear()
            self.apply(self.aid_heading, t, zHR, observation=[msg.heading_deg], gate=False)

    def _compass_agrees(self, innovations) -> bool:
        """Whether refused heading innovations agree among themselves more than with the yaw.

        Within ``compass_reacquire_spread_deg`` of each other always; a larger offset may
        scatter up to a ``compass_reacquire_ratio`` of itself about its trend (a chest
        compass under a bouncing gait scatters several degrees from sample to sample, and a
        yaw that drifts makes a ramp). A yaw tens of degrees off that claims a sigma of a few
        has the gate refuse every sample, though the field check finds the field clean."""
        spread = float(np.std(innovations))
        if spread < self.cfg.compass_reacquire_spread_deg * DEG:
            return True
        ratio = self.cfg.compass_reacquire_ratio
        return ratio > 0.0 and _detrended_spread(innovations) < ratio * abs(float(np.mean(innovations)))

    def _compass_window_n(self, seconds: float) -> int:
        """Samples in ``seconds`` of compass at the rate it is fused (at least 5)."""
        interval = self._compass_interval_s or self.cfg.compass_min_interval_s
        return max(5, int(round(seconds / max(interval, self.cfg.compass_min_interval_s))))

    def _follow_compass_rate(self, dt_s: float) -> None:
        """The compass's interval read from the data; its windows resized to keep their seconds."""
        if not 0.0 < dt_s < 5.0:
            return
        if self._compass_interval_s is None:
            self._compass_interval_s = dt_s
        else:
            self._compass_interval_s += 0.1 * (dt_s - self._compass_interval_s)
        for name, seconds in (("_compass_hist", self.cfg.compass_window_s),
                              ("_compass_reacq", self.cfg.compass_reacquire_s)):
            n = self._compass_window_n(seconds)
            window = getattr(self, name)
            if window.maxlen != n:
                setattr(self, name, deque(window, maxlen=n))

    # ------------------------------------------------------------------ output
    def mode(self, t: int) -> str:
        if self.ins is None:
            return "initializing"
        if self.stationary.stationary:
            return "stationary"
        if self._last_gps_pos_fused_t is not None and t - self._last_gps_pos_fused_t < self.cfg.gps_mode_s * 1e9:
            return "gps"
        return "dead_reckoning"

    def _filter_nav(self, t: int) -> dict:
        """NavState fields of the filter's own state at ``t`` (its time), with the radii and dead
        reckoning's step-scale variance (:meth:`_dr_scale_var`, outside ``P``) for the smoother."""
        ins = self.ins
        roll, pitch, yaw = dcm_to_euler(ins.C_nb())
        d = np.sqrt(np.maximum(np.diag(self.ekf.P), 0.0))
        aiding = sorted(name for name, tf in self._last_fused.items() if t - tf <= 1_000_000_000)
        return dict(t_ns=int(t), source=self.source, mode=self.mode(t), aiding=aiding,
                    lat_deg=math.degrees(ins.lat), lon_deg=math.degrees(A.wrap_pi(ins.lon)), h_m=ins.h,
                    vel_ned_mps=[ins.vn, ins.ve, ins.vd], roll_deg=math.degrees(roll),
                    pitch_deg=math.degrees(pitch), yaw_deg=math.degrees(yaw) % 360.0,
                    pos_std_ned_m=d[S.pos].tolist(), vel_std_ned_mps=d[S.vel].tolist(),
                    att_std_deg=np.degrees(d[S.att]).tolist(), gyro_bias_radps=list(ins.bg),
                    accel_bias_mps2=list(ins.ba), dist_m=self.dist_m, _radii=(ins.r_n + ins.h, ins.r_e + ins.h),
                    _dr_var=self._dr_scale_var().tolist())

    def _emit_nav(self, t: int) -> None:
        """NavState at ``t`` (the newest IMU sample) from the output predictor, with the filter's sigmas."""
        self._next_out_ns = (t // self._period_ns + 1) * self._period_ns
        pred = self.predictor
        if not pred.active:
            nav = dict(t_ns=int(t), source=self.source, mode="initializing", aiding=[], lat_deg=None, lon_deg=None,
                       h_m=None, vel_ned_mps=[0.0, 0.0, 0.0], roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0,
                       pos_std_ned_m=[UNKNOWN_STD] * 3, vel_std_ned_mps=[UNKNOWN_STD] * 3,
                       att_std_deg=[180.0] * 3, gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=0.0)
        else:
            ins, t_f = self.ins, self.t_ns
            aiding = sorted(name for name, tf in self._last_fused.items() if t_f - tf <= 1_000_000_000)
            roll, pitch, yaw = dcm_to_euler(quat_to_dcm(pred.qa, pred.qb, pred.qc, pred.qd))
            var = np.maximum(np.diag(self.ekf.P), 0.0)
            d = np.sqrt(var)
            # the filter's sigma is at its horizon; the prediction since carries its velocity error along
            ahead = (t - t_f) * 1e-9
            pos_std = np.sqrt(var[S.pos] + self._dr_scale_var() + var[S.vel] * ahead * ahead)
            nav = dict(t_ns=int(t), source=self.source, mode=self.mode(t_f), aiding=aiding,
                       lat_deg=math.degrees(pred.lat), lon_deg=math.degrees(A.wrap_pi(pred.lon)), h_m=pred.h,
                       vel_ned_mps=[pred.vn, pred.ve, pred.vd],
                       roll_deg=math.degrees(roll), pitch_deg=math.degrees(pitch), yaw_deg=math.degrees(yaw) % 360.0,
                       pos_std_ned_m=pos_std.tolist(), vel_std_ned_mps=d[S.vel].tolist(),
                       att_std_deg=np.degrees(d[S.att]).tolist(), gyro_bias_radps=list(ins.bg),
                       accel_bias_mps2=list(ins.ba), dist_m=self.dist_m)
        if pred.active and self._horizon_ns > 0:
            self._emitted.append((t, pred.lat, pred.lon))
        self.latest_nav = nav
        self.outputs.append(("nav", nav))

    def drain(self) -> list:
        """The outputs since the last drain, their times on the CIM's clock (see :meth:`host_time`)."""
        out = self.outputs
        self.outputs = []
        if self._clock.steps:
            host = self._clock.host_time
            out = [item[:-1] + (dict(item[-1], t_ns=host(item[-1]["t_ns"])),) for item in out]
        return out

    def host_time(self, t_ns: int) -> int:
        """A time of the filter on the CIM's clock of its moment (they differ after the clock stepped back)."""
        return self._clock.host_time(t_ns)
