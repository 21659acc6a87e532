"""The fusion engine's parts on their own: output predictor, aligner, step detector, field monitor,
delay buffer."""

import math
from types import SimpleNamespace as NS

import numpy as np
import pytest

import geodesy
from services.fusion.align import Aligner
from services.fusion.detectors import GaitDirection, StationaryDetector, StepDetector
from services.fusion.engine import FusionConfig, FusionEngine
from services.fusion.magfield import MagneticFieldMonitor
from services.fusion.predictor import OutputPredictor
from services.fusion.reorder import DelayBuffer
from services.fusion.strapdown import Strapdown, dcm_to_euler, gap_travel_s, quat_to_dcm

LAT, LON = math.radians(52.0), math.radians(5.0)


def _angle_between(q1, q2) -> float:
    w = abs(sum(a * b for a, b in zip(q1, q2)))
    return 2.0 * math.acos(min(1.0, w))


@pytest.mark.parametrize("rate_radps", [0.0, 2.0])
def test_predictor_follows_the_filter_through_a_fast_turn(rate_radps):
    """A 0.8 s horizon and a 2 rad/s turn: the body turns 1.6 rad between the filter's time and
    now. The attitude correction is a navigation-frame rotation, so it still pulls the predictor
    onto the filter (a correction taken in the body frame at the filter's time and applied to the
    body now would act about an axis 90 deg off and not converge)."""
    dt, horizon_n = 0.01, 80
    g = geodesy.gravity_mps2(LAT, 0.0)
    filt = Strapdown(LAT, LON, 0.0, rpy_rad=(math.radians(3.0), math.radians(-2.0), 0.0))   # the truth, to the predictor
    start = Strapdown(LAT, LON, 0.0)
    start.g = filt.g
    pred = OutputPredictor(tau_pos_s=0.25, tau_vel_s=0.25, tau_att_s=0.5, correct_every=1)
    samples = []
    # the filter's body is tilted: the same specific force is what that tilt measures at rest
    C = quat_to_dcm(filt.qa, filt.qb, filt.qc, filt.qd)
    f_b = C.T @ np.array([0.0, 0.0, -g])
    pred.reset(start, 0, [])
    err0 = _angle_between((pred.qa, pred.qb, pred.qc, pred.qd), (filt.qa, filt.qb, filt.qc, filt.qd))
    for k in range(1, 1000):
        t = k * 10_000_000
        # a yaw rate about the navigation vertical, in the tilted body
        w_b = quat_to_dcm(filt.qa, filt.qb, filt.qc, filt.qd).T @ np.array([0.0, 0.0, rate_radps])
        samples.append((t, *f_b, *w_b))
        pred.step(t, dt, *f_b, *w_b)
        if k > horizon_n:
            s = samples[k - horizon_n - 1]
            filt.step(dt, s[4], s[5], s[6], s[1], s[2], s[3])
            pred.correct(filt, s[0])
    hist = {h[0]: h for h in pred._hist}
    h = hist[samples[-horizon_n - 1][0]]
    err = _angle_between(h[7:11], (filt.qa, filt.qb, filt.qc, filt.qd))
    assert err0 > math.radians(3.0)
    assert err < 0.05 * err0, (math.degrees(err0), math.degrees(err))
    assert pred.diff_n > 0


def test_predictor_reset_integrates_the_buffered_samples_to_now():
    ins = Strapdown(LAT, LON, 10.0, v_n=(1.0, 0.5, 0.0), rpy_rad=(0.0, 0.0, 1.0))
    ref = Strapdown(LAT, LON, 10.0, v_n=(1.0, 0.5, 0.0), rpy_rad=(0.0, 0.0, 1.0))
    g = ins.g
    samples = [(k * 10_000_000, 0.3, 0.0, -g, 0.0, 0.0, 0.2, 0.01) for k in range(1, 101)]
    pred = OutputPredictor()
    pred.reset(ins, 0, samples)
    for s in samples:
        ref.step(0.01, s[4], s[5], s[6], s[1], s[2], s[3])
    assert pred.t_ns == samples[-1][0]
    r_n = ref.r_n
    assert abs(pred.lat - ref.lat) * r_n < 1e-3 and abs(pred.lon - ref.lon) * r_n < 1e-3
    assert abs(pred.vn - ref.vn) < 1e-3 and abs(pred.ve - ref.ve) < 1e-3
    assert abs(dcm_to_euler(quat_to_dcm(pred.qa, pred.qb, pred.qc, pred.qd))[2] - ref.euler()[2]) < 1e-4


@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 200.0])
def test_aligner_window_is_seconds_at_any_imu_rate(rate_hz):
    al = Aligner(1.0, 0.0, 0.2, 0.05, 0.15, 0.6, 0.35, 0.17, block_n=10)
    g = geodesy.gravity_mps2(LAT, 0.0)
    period = int(round(1e9 / rate_hz))
    t_align = None
    for k in range(int(3 * rate_hz)):
        t = k * period
        if al.add(t, 0.0, 0.0, -g, 0.001, -0.002, 0.0005):
            res = al.try_align(t, True, 0.5, None)
            if res is not None:
                t_align = t
                break
    assert t_align is not None and res.at_rest and res.yaw_known
    # one second of samples, not ten blocks
    assert 0.95 <= t_align * 1e-9 <= 1.0 + 10.0 / rate_hz
    assert res.gyro_bias_radps == pytest.approx((0.001, -0.002, 0.0005))


def test_aligner_waits_while_moving_without_gnss_and_aligns_on_the_move_with_it():
    al = Aligner(1.0, 0.0, 0.2, 0.05, 0.15, 0.6, 0.35, 0.17)
    g = geodesy.gravity_mps2(LAT, 0.0)
    refused = 0
    for k in range(300):
        t = k * 10_000_000
        ph = 2 * math.pi * 1.8 * k * 0.01          # walking: bounce and sway
        if al.add(t, 0.5 * math.sin(ph), 0.3 * math.cos(ph), -g + 2.0 * math.sin(ph), 0.3 * math.sin(ph), 0.2, 0.4):
            res = al.try_align(t, True, None, None)
            assert res is None
            refused += al.refused_moving
    assert refused > 10
    res = al.try_align(t, True, None, (t - 200_000_000, 1.3, 0.7))
    assert res is not None and not res.at_rest and res.yaw_rad == 0.7 and res.gyro_bias_radps == (0.0, 0.0, 0.0)
    assert res.v_n_mps[0] == pytest.approx(1.3 * math.cos(0.7))


@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 200.0])
def test_step_detector_reads_its_rate_from_the_data(rate_hz):
    """The same chest bounce at any IMU rate: the same steps and the same excursion."""
    g = 9.81
    det = StepDetector(g_mps2=g, threshold_mps2=0.35)
    f_step, amp = 1.8, 2.0
    steps = 0
    for k in range(int(20 * rate_hz)):
        t = int(round(k * 1e9 / rate_hz))
        a = g + amp * math.sin(2 * math.pi * f_step * k / rate_hz)
        steps += det.add(t, 0.0, 0.0, -a)
    assert abs(steps - 20 * f_step) <= 2
    expected = 2 * amp / (2 * math.pi * f_step) ** 2        # peak to peak
    assert det.frequency_hz == pytest.approx(f_step, rel=0.02)
    assert det.excursion_m() == pytest.approx(expected, rel=0.06), (det.excursion_m(), expected)


def _rest_then(det, seconds_rest, motion, seconds_motion, rate_hz=100.0, block=10, seed=0, on_block=None):
    """Feed rest, then ``motion(t) -> (fx, fy, fz)``; returns the detector's decision per block
    (``on_block()`` is called after each)."""
    rng = np.random.default_rng(seed)
    g = 9.81
    out = []
    n_rest = int(seconds_rest * rate_hz)
    for k in range(n_rest + int(seconds_motion * rate_hz)):
        t = (k - n_rest) / rate_hz
        f = (0.0, 0.0, -g) if t < 0 else motion(t)
        fx, fy, fz = (v + 0.01 * rng.standard_normal() for v in f)
        det.add(fx, fy, fz, 0.001, -0.001, 0.0, 0.0, 0.0, 0.0)
        if (k + 1) % block == 0:
            out.append((t, det.end_block()))
            if on_block is not None:
                on_block()
    return out


@pytest.mark.parametrize("axis_exit", [True, False])
def test_a_rest_ends_when_the_walker_sets_off_though_the_force_magnitude_hardly_moves(axis_exit):
    """Setting off, the walker accelerates forward at 0.5 m/s^2, the gait's forward surge
    growing, before the bounce is any size: |f| = sqrt(g^2 + a^2) moves by a few hundredths of a
    m/s^2, so the magnitude alone says "at rest" all the while (the walker is at 0.5 m/s after a
    second); the spread of the forward axis ends the rest within the window."""
    g = 9.81
    ramp = lambda t: (0.5 * min(t / 0.3, 1.0) + 1.5 * min(t, 1.0) * math.sin(2 * math.pi * 1.8 * t), 0.0, -g)
    decisions = _rest_then(StationaryDetector(0.12, 0.08, axis_exit=axis_exit), 3.0, ramp, 1.0)
    assert all(st for t, st in decisions if -2.4 < t < 0.0)
    moving = [t for t, st in decisions if t >= 0.0 and not st]
    if axis_exit:
        assert moving and moving[0] < 0.4, moving
        assert all(not st for t, st in decisions if t >= moving[0]), "the rest came back while the walk went on"
    else:
        assert not moving, "the magnitude alone was expected to miss this start"


def test_a_rest_that_comes_back_while_the_walker_sets_off_ends_at_the_next_spread():
    """A gentle start (a 0.5 m/s^2 surge): for a moment the forward axis's window is quiet and the
    rest comes back, but only for as long as the axes stay quiet; the grace a stop's rest gets
    while its deceleration is in the window is not given to it."""
    g = 9.81
    gentle = lambda t: (0.5 * min(t / 0.3, 1.0) + 0.5 * min(t, 1.0) * math.sin(2 * math.pi * 1.8 * t), 0.0, -g)
    det = StationaryDetector(0.12, 0.08)
    quiet_axes = []
    decisions = _rest_then(det, 3.0, gentle, 1.5, on_block=lambda: quiet_axes.append(max(det.std_accel_axes) < 0.12))
    first_exit = next(i for i, (t, st) in enumerate(decisions) if t >= 0.0 and not st)
    came_back = [i for i in range(first_exit, len(decisions)) if decisions[i][1]]
    assert came_back, "this start was expected to look quiet on the axes for a moment"
    assert all(quiet_axes[i] for i in came_back), [(decisions[i][0], quiet_axes[i]) for i in came_back]


def test_a_stop_begins_its_rest_on_the_magnitude_though_the_window_holds_the_deceleration():
    """Walking (a 2 m/s^2 bounce at 1.8 Hz, 1.2 m/s^2 forward sway), then a halt: the rest begins
    when the magnitude and the rate are quiet, and the axes, whose window still holds the
    deceleration, do not break it up."""
    g = 9.81
    def walk_then_stop(t):
        if t < 3.0:
            return (1.2 * math.sin(2 * math.pi * 0.9 * t), 0.0, -(g + 2.0 * math.sin(2 * math.pi * 1.8 * t)))
        if t < 3.3:
            return (-0.5, 0.0, -g)           # the last of the deceleration
        return (0.0, 0.0, -g)
    det = StationaryDetector(0.12, 0.08)
    decisions = _rest_then(det, 0.0, walk_then_stop, 6.0)
    rest = [i for i, (t, st) in enumerate(decisions) if st]
    assert rest, "no rest after the stop"
    assert decisions[rest[0]][0] < 4.0
    assert all(st for t, st in decisions[rest[0]:]), "the rest was broken up"


def test_field_monitor_learns_the_reference_and_relearns_a_steady_building_field():
    mon = MagneticFieldMonitor(None, None, 0.1, 5.0, relearn_s=20.0)
    C = np.eye(3)
    outdoor = [20.0, 0.0, 45.0]           # 49 uT, dip 66 deg
    for _ in range(25):
        close, _ = mon.closeness(outdoor, C)
    assert close == pytest.approx(0.0, abs=1e-9) and mon.ref[0] == pytest.approx(math.hypot(20, 45))
    weak = [12.0, 0.0, 27.0]              # the same dip, 40 % weaker: refused for its field ...
    close, field = mon.closeness(weak, C)
    assert close > 1.0
    # ... unless it stays so while the heading agrees with the gyros: then it is the building's
    learnt = False
    for k in range(250):
        learnt = mon.maybe_relearn(k * 100_000_000, field, 0.01, agree_rad=0.1, spread_rad=0.05) or learnt
    assert learnt and mon.closeness(weak, C)[0] < 1.0
    # a field whose heading disagrees with the gyros is a disturbance, never learnt
    mon2 = MagneticFieldMonitor(math.hypot(20, 45), 66.0, 0.1, 5.0, relearn_s=20.0)
    assert not any(mon2.maybe_relearn(k * 100_000_000, field, 0.5, agree_rad=0.1, spread_rad=0.05)
                   for k in range(250))


def test_delay_buffer_merges_in_time_order_and_refuses_what_the_horizon_passed():
    buf = DelayBuffer()
    for t in (10, 20, 30, 40):
        buf.add_imu((t,))
    assert buf.add("gps", NS(t_ns=20)) and buf.add("compass", NS(t_ns=5)) and buf.add("gps", NS(t_ns=35))
    out = [(kind, item[0] if kind == "imu" else item.t_ns) for kind, item in buf.pop_until(30)]
    assert out == [("compass", 5), ("imu", 10), ("imu", 20), ("gps", 20), ("imu", 30)]
    assert not buf.add("gps", NS(t_ns=30)) and buf.add("gps", NS(t_ns=31))
    assert buf.newest_t() == 40


def test_engine_output_runs_ahead_of_its_filter_by_the_horizon():
    """nav/fused is stamped at the newest IMU sample, while the filter is horizon_s behind."""
    engine = FusionEngine(FusionConfig(initial_position=(52.0, 5.0, 0.0), horizon_s=0.5))
    g = geodesy.gravity_mps2(LAT, 0.0)
    t0 = 1_700_000_000_000_000_000
    for k in range(800):
        engine.push("imu", NS(t_ns=t0 + k * 10_000_000, t_rx_ns=t0 + k * 10_000_000,
                              accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0] * 3))
    navs = [fields for kind, *rest in engine.drain() if kind == "nav" for fields in rest]
    assert navs[-1]["t_ns"] == t0 + 790 * 10_000_000
    assert engine.t_ns == t0 + 749 * 10_000_000          # 50 samples behind the newest
    assert navs[-1]["mode"] == "stationary" and abs(navs[-1]["lat_deg"] - 52.0) < 1e-6


def test_nav_history_keeps_its_window_and_answers_at_a_period():
    from services.fusion.service import NavHistory
    published = iter(range(0, 1 << 40, 100_000_000))
    hist = NavHistory(keep_s=60.0, clock=lambda: next(published))
    for k in range(1000):                       # 100 s of nav at 10 Hz
        hist.add(k * 100_000_000, bytes([k % 256]))
    assert len(hist.between(0, 1 << 62)) == 601          # the last 60 s only (both ends)
    got = hist.between(50_000_000_000, 60_000_000_000, period_s=1.0)
    assert len(got) == 9 and got[0] == bytes([510 % 256])   # exclusive ends, one per second
    assert hist.between(95_000_000_000, 96_000_000_000) == [bytes([k % 256]) for k in range(951, 960)]
    # the CIM's clock steps an hour ahead: what was published before is still there to be asked for
    hour = 3600 * 10**9
    for k in range(1000, 1100):
        hist.add(hour + k * 100_000_000, bytes([k % 256]))
    assert hist.between(95_000_000_000, 96_000_000_000) == [bytes([k % 256]) for k in range(951, 960)]
    assert len(hist.between(0, 1 << 62)) == 601 and len(hist.between(hour, 1 << 62)) == 100


def test_prediction_error_is_each_navstate_against_the_filter_at_the_same_instant(tmp_path):
    """PredictionError keeps the delayed filter's own track at nav/fused's instants (the accuracy
    benchmark scores it beside nav/fused): each point is the one the predictor's output is compared with."""
    from bus_schema import codec, keys
    from bus_schema.mcap import iter_records
    from bus_schema.messages import NavState
    from services.fusion.offline import run_offline
    from simulator.batch import write_batch

    batch = write_batch("test2", 7, tmp_path, duration_s=60.0)
    cfg = FusionConfig()
    engine = FusionEngine(cfg)
    assert engine.prediction_error.filter_track is None      # not kept unless asked (a live service runs for hours)
    engine.prediction_error.filter_track = []
    run_offline(batch, tmp_path / "out.mcap", cfg, engine=engine)
    nav = {}
    for rec in iter_records(tmp_path / "out.mcap"):
        key = keys.parse(rec.topic)
        if key.kind == "nav" and key.name == "fused":
            m = codec.decode(NavState, rec.data)
            if m.lat_deg is not None:
                nav[m.t_ns] = (m.lat_deg, m.lon_deg)
    track = engine.prediction_error.filter_track
    assert len(track) == engine.prediction_error.n > 300
    sq = []
    for t, lat, lon in track:
        p_lat, p_lon = nav[t]
        dn, de = geodesy.local_ne_m(p_lat, p_lon, lat, lon)
        sq.append(dn * dn + de * de)
    assert math.sqrt(np.mean(sq)) == pytest.approx(engine.prediction_error.rms_m, rel=1e-3)
    assert 0.0 < engine.prediction_error.rms_m < 2.0


@pytest.mark.parametrize("walking_deg", [6.0, -8.0, 0.5])
def test_gait_direction_is_the_surge_at_the_step_rate_not_the_wider_sway(walking_deg):
    """A chest surges along the walking direction once per step and sways across it once per
    stride. The sway here is the larger acceleration (a principal axis of the raw samples would
    point across the path); at the step rate only the surge remains."""
    rng = np.random.default_rng(3)
    step_hz, rate = 1.9, 100.0
    th = math.radians(walking_deg)
    g = GaitDirection(8.0)
    t_s, full = 0.0, False
    while not full:
        surge = 0.8 * math.sin(2 * math.pi * step_hz * t_s + 0.7)
        sway = 1.5 * math.sin(math.pi * step_hz * t_s)
        ax = surge * math.cos(th) - sway * math.sin(th) + rng.normal(0, 0.3)
        ay = surge * math.sin(th) + sway * math.cos(th) + rng.normal(0, 0.3)
        full = g.add(int(t_s * 1e9), ax, ay, steps=int(t_s * step_hz))
        t_s += 1.0 / rate
    # the detector's step rate is a few per cent off: the search finds the surge's own
    angle, sigma, amplitude = g.direction(step_hz * 1.06)
    # the accelerometer's 0.3 m/s^2 of noise tilts an 8 s window's line by a degree or two, and
    # the window says so
    assert abs(math.degrees(angle) - walking_deg) < 3.0 * math.degrees(sigma), (math.degrees(angle), sigma)
    assert math.degrees(sigma) < 3.0 and abs(amplitude - 0.8) < 0.1, (sigma, amplitude)
    # a unit with no surge (held in a hand, shuffling): no line, or no amplitude, to speak of
    g.reset()
    for i in range(900):
        g.add(i * 10_000_000, rng.normal(0, 0.3), rng.normal(0, 0.3), steps=i // 50)
    _, sigma, amplitude = g.direction(step_hz)
    assert math.degrees(sigma) > 5.0 or amplitude < 0.1, (sigma, amplitude)


def test_a_gap_is_crossed_at_a_velocity_that_decorrelates():
    """The walker keeps going through a short gap and covers at most tau seconds of it in a long
    one; tau 0 leaves them standing."""
    assert gap_travel_s(1.0, 5.0) == pytest.approx(5.0 * (1.0 - math.exp(-0.2)))
    assert 0.9 < gap_travel_s(1.0, 5.0) < 1.0
    assert gap_travel_s(600.0, 5.0) == pytest.approx(5.0)
    assert gap_travel_s(3.0, 0.0) == 0.0


def test_the_step_detector_counts_no_stop_across_a_gap():
    """After samples were lost the time without a step counts from the gap's end, and the first
    step after it does not make an interval with the last one before."""
    det = StepDetector()
    t = 0
    for k in range(400):                 # 4 s of a 2 Hz bounce: steps
        t = k * 10_000_000
        a = 9.81 + 3.0 * math.sin(2 * math.pi * 2.0 * k / 100.0)
        det.add(t, 0.0, 0.0, -a)
    assert det.intervals and det.idle_s(t) < 1.0
    back = t + 3_000_000_000
    det.gap(back)
    assert det.idle_s(back + 500_000_000) == pytest.approx(0.5)
    assert not det.intervals and not det.walking(back)
