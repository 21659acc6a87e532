"""Pure fusion: mechanization with perfect sensors, EKF consistency, aid gates, bad input."""

import dataclasses
import math
from types import SimpleNamespace as NS

import numpy as np
import pytest

import geodesy
from services.fusion.engine import FusionConfig, FusionEngine
from services.fusion.state import S
from services.fusion.strapdown import Strapdown
from simulator.synth import SynthSpec, generate, truth_at


def _ned_error(lat, lon, h, tlat, tlon, th):
    r_n, r_e = geodesy.radii_m(tlat)
    return np.array([(lat - tlat) * (r_n + th), (lon - tlon) * (r_e + th) * math.cos(tlat), -(h - th)])


def _run_strapdown(spec: SynthSpec) -> tuple[Strapdown, float]:
    lat, lon = math.radians(spec.lat_deg), math.radians(spec.lon_deg)
    ins = Strapdown(lat, lon, spec.h_m, v_n=spec.v_ned_mps, rpy_rad=(0.0, 0.0, math.radians(spec.yaw_deg)))
    last = None
    for kind, msg in generate(spec):
        if kind != "imu":
            continue
        if last is not None:
            ins.step((msg.t_ns - last) * 1e-9, *msg.gyro_radps, *msg.accel_mps2)
        last = msg.t_ns
    return ins, (last - next(generate(spec))[1].t_ns) * 1e-9


@pytest.mark.parametrize("v_ned", [(0.0, 0.0, 0.0), (1.5, 0.0, 0.0), (0.0, 1.5, 0.0), (1.0, -1.0, 0.2)])
def test_mechanization_perfect_sensors_stays_on_truth_60s(v_ned):
    spec = SynthSpec(v_ned_mps=v_ned, yaw_deg=30.0, duration_s=60.01)
    ins, t_end = _run_strapdown(spec)
    err = _ned_error(ins.lat, ins.lon, ins.h, *truth_at(spec, t_end))
    assert np.linalg.norm(err) < 0.01, err          # sub-centimetre over 60 s
    assert np.linalg.norm(ins.v_n() - np.array(v_ned)) < 1e-3


def test_engine_stationary_perfect_sensors_stays_put():
    spec = SynthSpec(duration_s=60.0, compass_sigma_deg=0.0)
    engine = FusionEngine(FusionConfig(initial_position=(spec.lat_deg, spec.lon_deg, spec.h_m)))
    for kind, msg in generate(spec):
        if kind != "truth":
            engine.push(kind, msg)
    engine.finish()
    navs = [o[1] for o in engine.drain() if o[0] == "nav"]
    last = navs[-1]
    assert last["mode"] == "stationary"
    err = _ned_error(math.radians(last["lat_deg"]), math.radians(last["lon_deg"]), last["h_m"],
                     math.radians(spec.lat_deg), math.radians(spec.lon_deg), spec.h_m)
    assert np.linalg.norm(err) < 0.01
    assert navs[0]["mode"] == "initializing"
    times = [n["t_ns"] for n in navs]
    assert times == sorted(times) and all(t % 100_000_000 == 0 for t in times)


def _consistency_run(seed: int):
    spec = SynthSpec(v_ned_mps=(0.9, 0.8, 0.0), yaw_deg=math.degrees(math.atan2(0.8, 0.9)), duration_s=150.0,
                     accel_sigma=0.15, gyro_sigma=0.01, accel_bias=(0.05, -0.04, 0.03),
                     gyro_bias=(0.004, -0.003, 0.002), gps_sigma_m=3.0, compass_sigma_deg=2.0, seed=seed)
    cfg = FusionConfig(pedestrian=False, accel_psd_m2ps3=0.15 ** 2 / 100, gyro_psd_rad2ps=0.01 ** 2 / 100,
                       compass_sigma_deg=2.0, sigma_ba0_mps2=0.1, sigma_bg0_radps=0.01,
                       stationary_accel_std_mps2=0.0)   # a constant-velocity body looks at rest to an IMU
    engine = FusionEngine(cfg)
    truth = {}
    for kind, msg in generate(spec):
        if kind == "truth":
            truth[msg.t_ns] = msg
        else:
            engine.push(kind, msg)
    engine.finish()
    z = []
    for item in engine.drain():
        if item[0] != "nav" or item[1]["mode"] == "initializing" or item[1]["t_ns"] not in truth:
            continue
        nav, tr = item[1], truth[item[1]["t_ns"]]
        if nav["t_ns"] - spec_start(spec) < 30e9:       # after the filter has converged
            continue
        e = _ned_error(math.radians(nav["lat_deg"]), math.radians(nav["lon_deg"]), nav["h_m"],
                       math.radians(tr.lat_deg), math.radians(tr.lon_deg), tr.h_m)
        ev = np.array(nav["vel_ned_mps"]) - np.array(tr.vel_ned_mps)
        z.append(np.concatenate([e / nav["pos_std_ned_m"], ev / nav["vel_std_ned_mps"]]))
    return np.array(z)


def spec_start(spec):
    return next(generate(spec))[1].t_ns


def test_ekf_seeded_simulation_is_consistent():
    z = np.vstack([_consistency_run(seed) for seed in (1, 2, 3)])
    rms = np.sqrt(np.mean(z ** 2, axis=0))
    assert len(z) > 1000
    assert np.all(rms < 1.5), rms      # not over-confident
    assert np.all(rms[:2] > 0.2), rms  # and not sigma inflated beyond use


# --------------------------------------------------------------------------- aid gates
@pytest.fixture
def walking_engine():
    """An engine aligned and converged on a constant-velocity walk with GPS and compass."""
    spec = SynthSpec(v_ned_mps=(1.2, 0.0, 0.0), duration_s=40.0, accel_sigma=0.05, gyro_sigma=0.003,
                     gps_sigma_m=2.0, compass_sigma_deg=1.0, seed=7)
    engine = FusionEngine(FusionConfig(pedestrian=False, stationary_accel_std_mps2=0.0))
    for kind, msg in generate(spec):
        if kind != "truth":
            engine.push(kind, msg)
    engine.finish()
    engine.drain()
    return engine


def _gate_pair(engine, aid, good, bad, obs=(0.0,)):
    P = engine.ekf.P.copy()
    ok = engine.apply(aid, engine.t_ns, good, observation=list(obs), fuse=False)
    engine.ekf.P = P
    rej = engine.apply(aid, engine.t_ns, bad, observation=list(obs), fuse=False)
    assert not ok.rejected, (aid.name, ok.test_ratio)
    assert rej.rejected, (aid.name, rej.test_ratio)


def test_gps_position_gate(walking_engine):
    e = walking_engine
    sig = np.array([2.0, 2.0, 3.0])
    rng = np.random.default_rng(3)
    _, H, R = e.aid_gps_pos.matrices(np.zeros(3), sig)
    # normal noise: what the filter expects of the next fix (its innovation covariance)
    noise = rng.normal(0, 1.0, 3) * np.sqrt(np.diag(H @ e.ekf.P @ H.T + R))
    _gate_pair(e, e.aid_gps_pos, e.aid_gps_pos.matrices(noise, sig),
               e.aid_gps_pos.matrices(np.array([35.0, -20.0, 0.0]), sig))


def test_gps_velocity_gate(walking_engine):
    e = walking_engine
    v = e.ins.v_n()
    _gate_pair(e, e.aid_gps_vel, e.aid_gps_vel.matrices(v, 1.25, 0.02), e.aid_gps_vel.matrices(v, 4.0, 1.5))


def test_heading_gate(walking_engine):
    e = walking_engine
    C = e.ins.C_nb()
    yaw = math.atan2(C[1, 0], C[0, 0])
    _gate_pair(e, e.aid_heading, e.aid_heading.matrices(C, yaw + math.radians(2)),
               e.aid_heading.matrices(C, yaw + math.radians(60)))


def test_zupt_and_zaru_gates(walking_engine):
    e = walking_engine
    _gate_pair(e, e.aid_zupt, e.aid_zupt.matrices(e.ins.v_n() - np.array([1.2, 0, 0]) + 0.01),
               e.aid_zupt.matrices(e.ins.v_n()))
    bg = np.array(e.ins.bg)
    w = np.zeros(3)
    _gate_pair(e, e.aid_zaru, e.aid_zaru.matrices(bg + 0.002, bg, w), e.aid_zaru.matrices(bg + 0.3, bg, w))


def _rest_on_counts(hold: str, seconds: float = 40.0):
    """An engine at rest for ``seconds`` on a 10-bit gyro: x dithered by noise of a count (its mean is
    the bias), y reading one count nine samples in ten and none the tenth (its mean, 0.9 count, says
    little: a bias anywhere near the boundary between the two counts reads so with a little noise), z
    (the heading axis) none throughout. At 10 s the y bias estimate is set to 0.5 count, as a walk
    with GNSS might have left it."""
    cfg = FusionConfig(initial_position=(52.0, 5.0, 0.0), gyro_rest_hold=hold)
    lsb = cfg.gyro_lsb_radps
    engine = FusionEngine(cfg)
    rng = np.random.default_rng(3)
    t0 = 1_700_000_000_000_000_000
    g = geodesy.gravity_mps2(math.radians(52.0), 0.0)
    pitch = []
    for k in range(int(seconds * 100)):
        wx = lsb * round(0.3 + rng.normal(0.0, 1.0))
        wy = 0.0 if k % 10 == 0 else lsb
        engine.push("imu", NS(t_ns=t0 + k * 10_000_000, accel_mps2=[0.0, 0.0, -g], gyro_radps=[wx, wy, 0.0]))
        if k == 1000:
            engine.ins.bg[1] = 0.5 * lsb
        if k > 1000 and k % 100 == 0:
            pitch.append(engine.ins.euler()[1])
    engine.finish()
    return engine, lsb, np.array(pitch)


def test_a_gyro_reading_two_counts_at_rest_gives_the_bias_once_and_holds_the_attitude():
    engine, lsb, pitch = _rest_on_counts("tilt")
    sd = np.sqrt(np.diag(engine.ekf.P)[S.bg])
    q_sd = lsb / math.sqrt(12.0)
    # the undithered tilt axis: one rest's worth of information, not every update's
    assert sd[1] > 0.5 * q_sd, sd / q_sd
    # and the rest does not put the counts' mean back over the bias the walk left
    assert engine.ins.bg[1] == pytest.approx(0.5 * lsb, abs=0.01 * lsb)
    # while the body, which does not turn, keeps its attitude
    assert np.ptp(pitch) < math.radians(0.05), np.degrees(np.ptp(pitch))
    # its reports leave that axis out once it is left out of the update, observation and all
    zaru = [o[2] for o in engine.drain() if o[0] == "aid" and o[1] == "zaru"]
    assert all(len(r["observation"]) == len(r["innovation"]) == len(r["innovation_var"]) for r in zaru)
    assert {len(r["innovation"]) for r in zaru} == {2, 3}
    # the dithered axis still learns its bias from the rest, to far better than a count
    assert sd[0] < 0.2 * q_sd and abs(engine.ins.bg[0] - 0.3 * lsb) < 0.1 * lsb, (sd / q_sd, engine.ins.bg[0] / lsb)
    # the heading axis keeps every update (indoors only the compass would teach it otherwise)
    assert sd[2] < 0.1 * q_sd, sd / q_sd
    # fused at every update as independent, the counts' mean becomes the bias, with a false certainty
    before, _, _ = _rest_on_counts("off")
    assert np.sqrt(before.ekf.P[S.index("bg", 1), S.index("bg", 1)]) < 0.1 * q_sd
    assert before.ins.bg[1] == pytest.approx(0.9 * lsb, abs=0.05 * lsb)
    with pytest.raises(ValueError, match="gyro_rest_hold"):
        FusionConfig(gyro_rest_hold="yes")


def test_pedestrian_gates(walking_engine):
    from services.fusion.aids import heading_frame
    e = walking_engine
    c, s, fwd, lat = heading_frame(e.ins.C_nb(), e.ins.v_n())
    _gate_pair(e, e.aid_nhc, e.aid_nhc.matrices(lat + 0.05, 0.02, c, s, 0.0, fwd),
               e.aid_nhc.matrices(lat + 1.5, 0.0, c, s, 0.0, fwd))
    _gate_pair(e, e.aid_step, e.aid_step.matrices(fwd, c, s, fwd + 0.05, 0.3),
               e.aid_step.matrices(fwd, c, s, fwd + 1.5, 0.3))
    _gate_pair(e, e.aid_height, e.aid_height.matrices(e.ins.h, e.ins.h + 0.5, 1.0),
               e.aid_height.matrices(e.ins.h, e.ins.h + 30.0, 1.0))


@pytest.mark.parametrize("rate_hz", [1.0, 4.0, 10.0])
def test_gps_blunder_rejected_then_reacquired(walking_engine, rate_hz):
    """A fix 60 m off is refused; the same offset held for longer than a blunder lasts
    (``gps_reacquire_s`` of fix time, at any GNSS rate) is re-acquired."""
    e = walking_engine
    ins = e.ins
    base = e.counters["aid_gps_pos_rejected"]
    r_n, r_e = geodesy.radii_m(ins.lat)
    lat0, lon0, h0, vn, ve = ins.lat, ins.lon, ins.h, ins.vn, ins.ve
    t0 = e.t_ns

    def fix(k):
        """The k-th fix: where the walker is going, 60 m north of it."""
        dt = k / rate_hz
        lat = lat0 + (60.0 + vn * dt) / (r_n + h0)
        lon = lon0 + ve * dt / ((r_e + h0) * math.cos(lat0))
        return NS(t_ns=t0 + int(round(dt * 1e9)) + 1, fix=1, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon),
                  alt_msl_m=h0, geoid_sep_m=0.0, hdop=1.0, pos_std_m=[2.0, 2.0, 3.0], speed_mps=None,
                  course_deg=None), lat, lon

    def to_fix_m(lat, lon):
        return (lat - ins.lat) * (r_n + ins.h), (lon - ins.lon) * (r_e + ins.h) * math.cos(ins.lat)

    msg, lat, lon = fix(0)
    e.on_gps(msg)
    assert e.counters["aid_gps_pos_rejected"] == base + 1
    assert to_fix_m(lat, lon)[0] == pytest.approx(60.0, abs=0.5)          # the blunder moved nothing
    n_blunder = int(rate_hz * e.cfg.gps_reacquire_s * 0.5)                # half the time: still a blunder
    for k in range(1, n_blunder):
        e.on_gps(fix(k)[0])
    assert e.counters["gps_reacquired"] == 0 and e.counters["aid_gps_pos_rejected"] == base + n_blunder
    # a steady offset that persists is the filter's error, not a blunder: re-acquired
    pos_n, gps_n = S.index("pos", 0), S.index("gps", 0)
    ties = []                 # position / GNSS-bias covariance before each fix, and as the fix is forced in
    apply = e.apply

    def spy(aid, t, zHR, **kw):
        if aid is e.aid_gps_pos:
            ties.append((kw.get("gate", True), float(e.ekf.P[pos_n, gps_n])))
        return apply(aid, t, zHR, **kw)

    e.apply = spy
    for k in range(n_blunder, int(rate_hz * (e.cfg.gps_reacquire_s + 1)) + 1):
        msg, lat, lon = fix(k)
        e.on_gps(msg)
    del e.apply
    assert e.counters["gps_reacquired"] == 1
    # the position was widened, not forgotten: its tie to the GNSS bias is there when the fix goes in
    forced = [i for i, (gated, _) in enumerate(ties) if gated is False]
    assert len(forced) == 1 and ties[forced[0] - 1][1] < 0.0
    assert ties[forced[0]][1] == pytest.approx(ties[forced[0] - 1][1], rel=0.05)
    # ... and the position went to the fix (within the GPS sigma), not just a counter
    north, east = to_fix_m(lat, lon)
    assert abs(north - vn * (msg.t_ns - e.t_ns) * 1e-9) < 3.0 and abs(east - ve * (msg.t_ns - e.t_ns) * 1e-9) < 3.0


def test_bad_and_out_of_order_input_is_counted_not_fatal():
    engine = FusionEngine(FusionConfig(initial_position=(52.0, 5.0, 0.0)))
    t0 = 1_700_000_000_000_000_000
    g = geodesy.gravity_mps2(math.radians(52.0), 0.0)
    for k in range(300):
        engine.push("imu", NS(t_ns=t0 + k * 10_000_000, accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0, 0.0, 0.0]))
    engine.push("imu", NS(t_ns=t0 + 299 * 10_000_000, accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0] * 3))  # dup
    engine.push("imu", NS(t_ns=t0, accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0] * 3))                     # late
    engine.push("imu", NS(t_ns=t0 + 301 * 10_000_000, accel_mps2=[1e6, 0.0, -g], gyro_radps=[0.0] * 3))  # absurd
    engine.push("imu", NS(t_ns=t0 + 302 * 10_000_000, accel_mps2=[math.nan, 0.0, -g], gyro_radps=[0.0] * 3))
    for k in range(303, 800):
        engine.push("imu", NS(t_ns=t0 + k * 10_000_000, accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0] * 3))
    engine.finish()
    c = engine.counters
    # an IMU sample at or before the newest one is out of order, whatever its age
    assert c["imu_out_of_order"] == 2 and c["imu_late"] == 0 and c["imu_absurd"] == 2
    assert engine.latest_nav["mode"] == "stationary"


def _still_imu(engine, t_ns, g):
    engine.push("imu", NS(t_ns=t_ns, accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0, 0.0, 0.0]))


@pytest.mark.parametrize("auto_release", [True, False])
def test_one_sample_an_hour_ahead_is_refused_not_a_watermark(auto_release):
    engine = FusionEngine(FusionConfig(initial_position=(52.0, 5.0, 0.0)), auto_release=auto_release)
    t0 = 1_700_000_000_000_000_000
    g = geodesy.gravity_mps2(math.radians(52.0), 0.0)
    for k in range(300):
        _still_imu(engine, t0 + k * 10_000_000, g)
        if not auto_release:
            engine.advance(t0 + k * 10_000_000)
    engine.push("imu", NS(t_ns=t0 + 3600 * 10**9, accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0] * 3))
    for k in range(300, 800):
        _still_imu(engine, t0 + k * 10_000_000, g)
        if not auto_release:
            engine.advance(t0 + k * 10_000_000)
    engine.finish()
    c = engine.counters
    assert c["imu_future"] == 1 and c["imu_late"] == 0 and c["imu"] == 800, c
    assert engine.t_ns == t0 + 799 * 10_000_000


def test_a_real_gap_is_followed_after_one_refused_sample():
    engine = FusionEngine(FusionConfig(initial_position=(52.0, 5.0, 0.0)))
    t0 = 1_700_000_000_000_000_000
    g = geodesy.gravity_mps2(math.radians(52.0), 0.0)
    for k in range(300):
        _still_imu(engine, t0 + k * 10_000_000, g)
    t1 = t0 + 60 * 10**9              # unplugged for a minute
    for k in range(300):
        _still_imu(engine, t1 + k * 10_000_000, g)
    engine.finish()
    c = engine.counters
    assert c["imu_future"] == 1 and c["imu"] == 599 and c["imu_late"] == 0, c
    assert engine.t_ns == t1 + 299 * 10_000_000


def _offset_fixes(e, offsets_ne):
    """Fixes at 1 Hz where the walker is going, each off by ``offsets_ne[k]`` (m)."""
    ins = e.ins
    r_n, r_e = geodesy.radii_m(ins.lat)
    lat0, lon0, h0, vn, ve, t0 = ins.lat, ins.lon, ins.h, ins.vn, ins.ve, e.t_ns
    for k, (dn, de) in enumerate(offsets_ne):
        lat = lat0 + (dn + vn * k) / (r_n + h0)
        lon = lon0 + (de + ve * k) / ((r_e + h0) * math.cos(lat0))
        yield NS(t_ns=t0 + k * 10**9 + 1, fix=1, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon),
                 alt_msl_m=h0, geoid_sep_m=0.0, hdop=1.0, pos_std_m=[2.0, 2.0, 3.0], speed_mps=None,
                 course_deg=None)


def test_scattered_gnss_is_not_a_lost_filter(walking_engine):
    """25 s of multipath blunders (30-50 m, every direction) are all refused, longer than the
    re-acquisition wait: their innovations scatter about any curve, so the filter, which was
    right, is not restarted onto one of them."""
    e = walking_engine
    rng = np.random.default_rng(4)
    ang = rng.uniform(0.0, 2 * math.pi, 26)
    mag = rng.uniform(30.0, 50.0, 26)
    before = e.ins.lat, e.ins.lon
    for msg in _offset_fixes(e, np.column_stack([mag * np.cos(ang), mag * np.sin(ang)])):
        e.on_gps(msg)
    assert e.counters["gps_restarted"] == 0 and e.counters["gps_reacquired"] == 0
    assert e.counters["gps_rejects_scattered"] == 1
    r_n, _ = geodesy.radii_m(e.ins.lat)
    assert abs(e.ins.lat - before[0]) * r_n < 3.0          # it did not move onto a blunder


def test_innovations_that_grow_smoothly_restart_the_filter(walking_engine):
    """A filter gone wrong sees the fixes run away from it along a smooth curve: after the
    re-acquisition wait it starts again from where that curve is now."""
    e = walking_engine
    ramp = [(0.0, 30.0 + 1.5 * k) for k in range(26)]
    for msg in _offset_fixes(e, ramp):
        e.on_gps(msg)
    assert e.counters["gps_restarted"] == 1 and e.counters["gps_rejects_scattered"] == 0
    ins = e.ins
    r_n, r_e = geodesy.radii_m(ins.lat)
    east_of_start = (math.radians(msg.lon_deg) - ins.lon) * (r_e + ins.h) * math.cos(ins.lat)
    assert abs(east_of_start) < 5.0          # 67 m away before: now on the fix, within its sigma and bias


def test_the_gps_bias_follows_the_receivers_stated_sigma_at_once(walking_engine):
    """When the receiver's stated sigma doubles (conditions worsen) its error gains a new part at
    once: the bias the filter allows for grows at the next fix, not over the correlation time."""
    import copy

    def after_fix(engine, std_m):
        ins = engine.ins
        msg = NS(t_ns=engine.t_ns + 1, fix=1, lat_deg=math.degrees(ins.lat), lon_deg=math.degrees(ins.lon),
                 alt_msl_m=ins.h, geoid_sep_m=0.0, hdop=1.0, pos_std_m=[std_m, std_m, std_m], speed_mps=None,
                 course_deg=None)
        engine.on_gps(msg)
        return engine.ekf.std(S.gps)[:2]

    stated = walking_engine.ekf.gps_sigma[0] / math.sqrt(walking_engine.aid_gps_pos.correlated(1))
    kept = copy.deepcopy(walking_engine)
    kept.cfg = FusionConfig(**{**kept.cfg.__dict__, "gps_bias_follow": 0.0})
    same_sd = after_fix(copy.deepcopy(walking_engine), stated)
    doubled_sd = after_fix(walking_engine, 2.0 * stated)
    old_sd = after_fix(kept, 2.0 * stated)
    assert walking_engine.counters["gps_bias_grown"] >= 1
    # (the fix itself then takes a larger share of a larger bias: less than twice after it)
    assert np.all(doubled_sd > 1.25 * same_sd), (doubled_sd, same_sd)
    assert np.all(old_sd < 1.1 * same_sd), (old_sd, same_sd)        # the old model: over tau


def test_a_receiver_whose_sigma_holds_never_moves_the_bias_model(walking_engine):
    """Aligned on a fix, then 40 s of fixes with the same stated sigma: the bias model never
    jumps (the start height's variance is the fix's own vertical sigma, not twice the
    horizontal, which once counted the first fix as a collapse of the vertical error)."""
    e = walking_engine
    assert e.counters["gps_bias_shrunk"] == 0 and e.counters["gps_bias_grown"] == 0
    stated = e.ekf.gps_sigma / math.sqrt(e.aid_gps_pos.correlated(1))
    assert stated[2] == pytest.approx(stated[0], rel=0.3)      # the synthetic receiver: 2 m on every axis


def test_the_gps_bias_collapses_with_the_receivers_sigma(walking_engine):
    """RTK fixed after a float or stand-alone stretch: the receiver's sigma drops twentyfold and
    so does the slow error it had; the bias the filter holds goes with it, so the next fixes move
    the position (the old model kept a 2 m bias for minutes and let the track trail it)."""
    e = walking_engine
    ins = e.ins
    before, shrunk = e.ekf.std(S.gps)[:2], e.counters["gps_bias_shrunk"]
    msg = NS(t_ns=e.t_ns + 1, fix=4, lat_deg=math.degrees(ins.lat), lon_deg=math.degrees(ins.lon),
             alt_msl_m=ins.h, geoid_sep_m=0.0, hdop=1.0, pos_std_m=[0.02, 0.02, 0.04], speed_mps=None,
             course_deg=None)
    e.on_gps(msg)
    assert e.counters["gps_bias_shrunk"] == shrunk + 1
    assert np.all(e.ekf.std(S.gps)[:2] < 0.05 * before), (e.ekf.std(S.gps)[:2], before)


def test_noise_added_at_once_is_a_step_of_its_own():
    from services.fusion.ekf import ErrorStateEKF
    from services.fusion.smoother import SmootherLog

    rng = np.random.default_rng(2)
    A = rng.normal(size=(S.N, S.N))
    ekf = ErrorStateEKF.__new__(ErrorStateEKF)
    ekf.N, ekf.P, ekf.log = S.N, A @ A.T + np.eye(S.N), SmootherLog()
    P0 = ekf.P.copy()
    q = np.zeros(S.N)
    q[S.gps] = [4.0, 9.0, 1.0]
    ekf.add_noise(np.arange(S.N)[S.gps], q[S.gps], t_ns=5)
    assert np.allclose(ekf.P, P0 + np.diag(q))
    assert ekf.log.steps == 1 and int(ekf.log._get(ekf.log._t, 0)) == 5
    assert np.allclose(ekf.log._get(ekf.log._q, 0), q)


def test_the_first_fix_after_a_gps_outage_is_fused():
    """A GPS outage indoors is one stream's gap while the IMU goes on: the fix that ends it is
    in line with the IMU and goes to the filter (it was once held as "future" and lost)."""
    from services.fusion.engine import REFUSED
    engine = FusionEngine(FusionConfig(initial_position=(52.0, 5.0, 0.0)))
    t0 = 1_700_000_000_000_000_000
    g = geodesy.gravity_mps2(math.radians(52.0), 0.0)
    seen = []
    on_gps = engine.on_gps
    engine.on_gps = lambda msg: (seen.append(msg.t_ns), on_gps(msg))
    fixes = [s for s in range(1, 60) if not 10 < s <= 40]          # a 30 s outage
    for k in range(6000):
        t = t0 + k * 10_000_000
        _still_imu(engine, t, g)
        if k % 100 == 0 and k // 100 in fixes:
            assert engine.push("gps", _gps(t, t_rx_ns=t + 300_000_000)), k
    engine.finish()
    assert not any(engine.counters[n] for n in REFUSED), {n: engine.counters[n] for n in REFUSED if engine.counters[n]}
    assert seen == [t0 + s * 10**9 for s in fixes]


def test_state_layout_named_blocks():
    assert S.N == 20
    assert (S.step, S.gps, S.mount) == (slice(15, 16), slice(16, 19), slice(19, 20))
    assert (S.pos, S.vel, S.att, S.ba, S.bg) == (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15))
    assert S.index("vel", 2) == 5


def test_no_hand_written_offsets_into_the_state():
    """STYLE rule 5: indices come from the layout (S.index, slices), never S.<block>.start + k."""
    import re
    from pathlib import Path
    import services.fusion as pkg
    for path in Path(pkg.__file__).parent.glob("*.py"):
        if path.name != "state.py":
            hits = re.findall(r"S\.\w+\.(?:start|stop)\b", path.read_text())
            assert not hits, (path.name, hits)


def _gps(t_ns, **kw):
    fields = dict(t_ns=t_ns, t_rx_ns=t_ns + 500_000_000, t_utc_ns=None, fix=1, lat_deg=52.0, lon_deg=5.0,
                  alt_msl_m=0.0, geoid_sep_m=0.0, num_sats=8, hdop=1.0, speed_mps=None, course_deg=None,
                  pos_std_m=None)
    fields.update(kw)
    return NS(**fields)


def _compass(t_ns, **kw):
    fields = dict(t_ns=t_ns, t_rx_ns=t_ns + 40_000_000, heading_deg=10.0, true_north=True, pitch_deg=0.0,
                  roll_deg=0.0, temp_c=None, mag_ut=None, accel_mps2=None)
    fields.update(kw)
    return NS(**fields)


def test_every_refused_message_moves_one_counter():
    """Each kind of bad message the engine can be given is refused and counted exactly once,
    the very first message of all included; every good sample is still used."""
    from services.fusion.engine import REFUSED
    engine = FusionEngine(FusionConfig(initial_position=(52.0, 5.0, 0.0)))
    t0 = 1_700_000_000_000_000_000
    g = geodesy.gravity_mps2(math.radians(52.0), 0.0)
    hour = 3600 * 10**9

    def imu(t, **kw):
        return NS(**dict(dict(t_ns=t, t_rx_ns=t + 2_000_000, accel_mps2=[0.0, 0.0, -g], gyro_radps=[0.0] * 3), **kw))

    bad = 0
    assert not engine.push("imu", imu(t0 + hour, t_rx_ns=t0))     # first of all, an hour ahead of its receipt
    bad += 1
    good = 0
    for k in range(1000):
        t = t0 + k * 10_000_000
        assert engine.push("imu", imu(t))
        good += 1
        if k % 100 == 50:
            refused = [
                ("imu", imu(t)),                                               # duplicate
                ("imu", imu(t - 2_000_000_000)),                               # far out of order
                ("imu", imu(t + 5_000_000, accel_mps2=[1e6, 0.0, -g])),        # absurd
                ("imu", imu(t + 5_000_000, gyro_radps=[math.nan, 0.0, 0.0])),
                ("imu", imu(t + hour, t_rx_ns=t + hour)),                      # an hour ahead of its stream
                ("gps", _gps(t - 3_000_000_000)),                              # older than the horizon
                ("gps", _gps(t, alt_msl_m=1e7)),                               # absurd
                ("gps", _gps(t, hdop=-1.0)),
                ("gps", _gps(t, t_rx_ns=t - hour)),                            # ahead of its receipt
                ("compass", _compass(t - 3_000_000_000)),
                ("compass", _compass(t, heading_deg=1e5)),
            ]
            for kind, msg in refused:
                assert not engine.push(kind, msg), (kind, msg)
            bad += len(refused)
        if k == 700:      # two compass samples of one time: the second is out of order in the filter
            assert engine.push("compass", _compass(t)) and engine.push("compass", _compass(t))
            bad += 1
    engine.finish()
    c = engine.counters
    assert sum(c[name] for name in REFUSED) == bad, {n: c[n] for n in REFUSED if c[n]}
    assert c["imu"] == good
    assert {n for n in REFUSED if c[n]} >= {"imu_future", "imu_out_of_order", "imu_absurd", "gps_late",
                                             "gps_absurd", "gps_future", "compass_late", "compass_absurd",
                                             "compass_out_of_order"}


def _gps_vel_innovation_var(engine, hdop, rate_radps):
    """The GNSS velocity's innovation variance (per axis) for the next fix of ``engine``'s walk,
    with the receiver's HDOP and the unit turning at ``rate_radps`` when it comes."""
    import copy

    e = copy.deepcopy(engine)
    ins = e.ins
    e.on_imu(e.t_ns + 10_000_000, 0.0, 0.0, -ins.g, ins.bg[0], ins.bg[1], ins.bg[2] + rate_radps, 0.01)
    lat, lon = math.degrees(ins.lat), math.degrees(ins.lon)
    e.outputs.clear()
    e.on_gps(NS(t_ns=e.t_ns, fix=1, lat_deg=lat, lon_deg=lon, alt_msl_m=ins.h, geoid_sep_m=0.0,
                hdop=hdop, pos_std_m=None, speed_mps=1.2, course_deg=0.0))
    (report,) = [out for kind, name, out in e.outputs if kind == "aid" and name == "gps_vel"]
    return np.array(report["innovation_var"])


def test_the_gnss_velocity_is_weighed_by_the_hdop_and_the_units_turn_rate(walking_engine):
    """Doppler noise grows with HDOP; an antenna off the IMU (``gps_lever_m``) moves at the body's
    rate times that lever more than the IMU, so a turning unit trusts the receiver's velocity less."""
    e = walking_engine
    uere, lever = e.cfg.gps_speed_uere_mps, e.cfg.gps_lever_m
    straight = _gps_vel_innovation_var(e, 1.0, 0.0)
    poor = _gps_vel_innovation_var(e, 4.0, 0.0)
    turning = _gps_vel_innovation_var(e, 1.0, 2.0)
    at_1hz = e.aid_gps_vel.correlation_factor(1.0)      # the walk's fixes are 1 s apart
    assert poor[0] - straight[0] == pytest.approx(at_1hz * ((4.0 * uere) ** 2 - uere ** 2), rel=0.05)
    assert turning[0] - straight[0] == pytest.approx(at_1hz * (2.0 * lever) ** 2, rel=0.05)


def test_fast_fixes_do_not_claim_more_velocity_information_than_the_receiver_has(walking_engine):
    """A receiver's velocity error stays correlated over ``gps_speed_tau_s`` (its navigation filter):
    at 10 Hz each fix is weighed as its independent part, so that a second of fixes carries about
    what one independent fix would, not ten times that."""
    import copy

    e = copy.deepcopy(walking_engine)
    tau = e.cfg.gps_speed_tau_s
    assert tau > 0.0
    ins = e.ins
    for _ in range(80):                          # 8 s of fixes at 10 Hz, the IMU at 100 Hz between
        for _ in range(10):
            e.on_imu(e.t_ns + 10_000_000, 0.0, 0.0, -ins.g, ins.bg[0], ins.bg[1], ins.bg[2], 0.01)
        e.on_gps(NS(t_ns=e.t_ns, fix=1, lat_deg=math.degrees(ins.lat), lon_deg=math.degrees(ins.lon),
                    alt_msl_m=ins.h, geoid_sep_m=0.0, hdop=1.0, pos_std_m=None, speed_mps=1.2, course_deg=0.0))
    assert e._gps_interval_s == pytest.approx(0.1, rel=0.05)      # the rate, learnt from the fixes
    fast = _gps_vel_innovation_var(e, 1.0, 0.0)
    slow = _gps_vel_innovation_var(walking_engine, 1.0, 0.0)
    sigma2 = e.aid_gps_vel.sigma(1.0) ** 2
    phi = math.exp(-0.1 / tau)
    assert e.aid_gps_vel.correlation_factor(0.1) == pytest.approx((1 + phi) / (1 - phi))
    raised = (e.aid_gps_vel.correlation_factor(0.1) - e.aid_gps_vel.correlation_factor(1.0)) * sigma2
    assert fast[0] - slow[0] > 0.8 * raised
    white = copy.deepcopy(e.aid_gps_vel)
    white.tau_s = 0.0
    assert white.correlation_factor(0.1) == 1.0


def _walk_through_a_blunder(engine, seconds: int, offset_e_m: float, knock_mps: float = 0.4) -> float:
    """``seconds`` of 1 Hz fixes ``offset_e_m`` east of the walker (a multipath blunder: the
    position is off, the Doppler velocity is not), the IMU at 100 Hz between, after the unit's
    velocity was knocked ``knock_mps`` east; returns its east error at the end, m."""
    ins = engine.ins
    r_e = geodesy.radii_m(ins.lat)[1]
    lat0, lon0, vn, t0 = ins.lat, ins.lon, ins.vn, engine.t_ns
    ins.ve += knock_mps
    for _ in range(seconds):
        for _ in range(100):
            engine.on_imu(engine.t_ns + 10_000_000, 0.0, 0.0, -ins.g, ins.bg[0], ins.bg[1], ins.bg[2], 0.01)
        north = vn * (engine.t_ns - t0) * 1e-9
        lat = lat0 + north / geodesy.radii_m(lat0)[0]
        lon = lon0 + offset_e_m / (r_e * math.cos(lat0))
        engine.on_gps(NS(t_ns=engine.t_ns, fix=1, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon),
                         alt_msl_m=ins.h, geoid_sep_m=0.0, hdop=1.0, pos_std_m=[2.0, 2.0, 3.0],
                         speed_mps=vn, course_deg=0.0))
    return (ins.lon - lon0) * r_e * math.cos(lat0)


def test_a_refused_position_does_not_take_the_velocity_with_it(walking_engine):
    """A multipath blunder moves the receiver's position, not its Doppler velocity: the velocity
    is judged by its own gate, so the track holds through the blunder instead of dead reckoning
    on a velocity gone wrong. Dropped with the position (the old rule), it drifts."""
    import copy

    seconds = 8
    e = copy.deepcopy(walking_engine)
    base_vel, base_pos = e.counters["aid_gps_vel_fused"], e.counters["aid_gps_pos_rejected"]
    held = _walk_through_a_blunder(e, seconds, 40.0)
    assert e.counters["aid_gps_pos_rejected"] - base_pos == seconds       # every position refused
    assert e.counters["aid_gps_vel_fused"] - base_vel == seconds          # every velocity fused
    assert abs(held) < 1.5
    old = copy.deepcopy(walking_engine)
    old.cfg = dataclasses.replace(old.cfg, gps_vel_own_gate=False)
    drifted = _walk_through_a_blunder(old, seconds, 40.0)
    assert abs(drifted) > 0.8 * 0.4 * seconds and abs(drifted) > 2 * abs(held)


def test_fixes_refused_as_gnss_returns_do_not_hold_the_sigma_with_their_velocity(walking_engine):
    """Refusals that begin as GNSS comes back after dead reckoning may be the filter's own error:
    their velocity is not fused, so the position sigma goes on growing until the fixes pass the
    gate (held by the velocity, the honest fixes would wait for the re-acquisition)."""
    import copy

    e = copy.deepcopy(walking_engine)
    ins = e.ins
    for _ in range(1000):                      # 10 s without a fix: dead reckoning
        e.on_imu(e.t_ns + 10_000_000, 0.0, 0.0, -ins.g, ins.bg[0], ins.bg[1], ins.bg[2], 0.01)
    assert e.mode(e.t_ns) == "dead_reckoning"
    base_vel, base_pos = e.counters["aid_gps_vel_fused"], e.counters["aid_gps_pos_rejected"]
    sigma = []
    for _ in range(4):
        _walk_through_a_blunder(e, 1, 300.0, knock_mps=0.0)
        sigma.append(math.sqrt(e.ekf.P[S.index("pos", 1), S.index("pos", 1)]))
    assert e.counters["aid_gps_pos_rejected"] - base_pos == 4
    assert e.counters["aid_gps_vel_fused"] == base_vel
    assert sigma == sorted(sigma) and sigma[-1] > sigma[0]


def test_a_course_steady_to_the_last_bit_is_no_crash(walking_engine):
    """The course check's mean resultant length of identical differences rounds above 1 (for about
    a fifth of all angles and window lengths): the spread is zero, not the square root of a
    negative number (``ValueError``, which stopped the fusion)."""
    import copy

    for d in (-3.0752, 0.4, 1.1):
        e = copy.deepcopy(walking_engine)
        C = e.ins.C_nb()
        yaw = math.atan2(C[1, 0], C[0, 0])
        course = yaw + e.mount_offset + d
        for k in range(40):                    # 20 s of fixes on the same course, the unit not turning
            e._heading_from_course(e.t_ns + k * 500_000_000, 1.2, course)
        assert len(e._course_diffs) >= 3


def test_the_gps_bias_estimate_is_held_between_fixes_and_decays_across_a_gap(walking_engine):
    """The GPS bias estimate the fixes taught is held while fixes come (a slowly learnt part of
    the receiver's error, which the campaign's worst decile prefers) and decays as its error
    state's transition does, ``exp(-T / tau_gps_s)`` counted from the last fix fused, once none
    has been for ``step_freeze_s`` (the default, ``gaps``): held through a two-minute outage, the
    bias of the fixes before it was taken out of the first fixes after it. ``held`` never lets it
    decay, ``always`` decays it between fixes too."""
    import copy

    assert walking_engine.cfg.gps_bias_decay == "gaps"
    engines, learnt = {}, {}
    for mode in ("held", "gaps", "always"):
        engine = copy.deepcopy(walking_engine)
        engine.cfg = dataclasses.replace(engine.cfg, gps_bias_decay=mode)
        _walk_through_a_blunder(engine, 20, 3.0, knock_mps=0.0)  # fixes 3 m east: some of it learnt as bias
        engines[mode], learnt[mode] = engine, np.array(engine.gps_bias[:2])
    assert abs(learnt["gaps"][1]) > 0.1
    assert np.allclose(learnt["gaps"], learnt["held"])        # fixes 1 s apart: held between them
    tau = walking_engine.ekf.noise["tau_gps_s"]

    def without_fixes(engine, seconds):
        ins = engine.ins
        for _ in range(int(round(seconds * 100))):
            engine.on_imu(engine.t_ns + 10_000_000, 0.0, 0.0, -ins.g, ins.bg[0], ins.bg[1], ins.bg[2], 0.01)
        return np.array(engine.gps_bias[:2])

    short = walking_engine.cfg.step_freeze_s - 1.0            # a fix or two missing: no gap yet
    assert np.allclose(without_fixes(engines["held"], short), learnt["held"])
    assert np.allclose(without_fixes(engines["gaps"], short), learnt["gaps"])
    assert np.allclose(without_fixes(engines["always"], short), learnt["always"] * math.exp(-short / tau), rtol=0.02)
    # a minute more: the gap's decay counts from the last fix fused, not from when the gap was seen
    decay = math.exp(-(short + 60.0) / tau)
    assert np.allclose(without_fixes(engines["held"], 60.0), learnt["held"])
    for mode in ("gaps", "always"):
        assert np.allclose(without_fixes(engines[mode], 60.0), learnt[mode] * decay, rtol=0.02, atol=1e-3), mode
    with pytest.raises(ValueError, match="gps_bias_decay"):
        FusionConfig(gps_bias_decay="sometimes")


def test_a_gnss_position_does_not_teach_the_mounting_offset(walking_engine):
    """The mounting offset is the angle between the box and its velocity: the chest constraint
    measures it against the GNSS velocity. A GNSS position, whose slow error wanders, moved it
    through the tie to the velocity, and so the position, that the constraint's updates leave in P
    (``gps_pos_consider``: held, not updated, its variance kept); the position itself still moves."""
    import copy

    def after_fix(consider):
        e = copy.deepcopy(walking_engine)
        e.cfg = dataclasses.replace(e.cfg, gps_pos_consider=consider)
        P, p, m = e.ekf.P, S.index("pos", 1), S.index("mount")
        P[p, m] = P[m, p] = 0.5 * math.sqrt(P[p, p] * P[m, m])     # a tie to the east position
        before_mount, before_lon, var_m = e.mount_offset, e.ins.lon, P[m, m]
        ins = e.ins
        east = 2.0 / (geodesy.radii_m(ins.lat)[1] * math.cos(ins.lat))
        e.on_gps(NS(t_ns=e.t_ns + 1, fix=1, lat_deg=math.degrees(ins.lat), lon_deg=math.degrees(ins.lon + east),
                    alt_msl_m=ins.h, geoid_sep_m=0.0, hdop=1.0, pos_std_m=[2.0, 2.0, 3.0], speed_mps=None,
                    course_deg=None))                           # a fix 2 m east, its position alone
        assert e.counters["aid_gps_pos_fused"] == walking_engine.counters["aid_gps_pos_fused"] + 1
        return e.mount_offset - before_mount, e.ins.lon - before_lon, e.ekf.P[m, m] / var_m

    held, moved_e, var_ratio = after_fix(("mount",))
    taught, _, _ = after_fix(())
    assert held == 0.0 and moved_e > 0.0 and var_ratio > 0.95
    assert abs(taught) > 1e-4            # without it the fix turns the offset
    with pytest.raises(ValueError, match="gps_pos_consider"):
        FusionConfig(gps_pos_consider=("yaw",))
