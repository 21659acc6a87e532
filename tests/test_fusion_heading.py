"""Alignment that is safe and a heading that comes from motion, on the simulator's walk (test2).

test2 stands still for 15 s, then walks north for 45 s and on around a block, with good GPS.
What the engine is given is cut and bent here to make the situations the filter must survive:
no compass at all, a compass 90 degrees wrong at switch-on, and switch-on in mid-walk.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_schema import keys
from bus_schema.messages import CompassSample
from services.fusion.engine import FusionConfig, FusionEngine
from services.fusion.state import S
from services.fusion.strapdown import dcm_to_euler
from simulator import batch, devices, scenario

WALK_STARTS_S = 15.0


@pytest.fixture(scope="module")
def walk():
    sc = scenario.load("test2")
    sim = devices.simulate(sc, 7, 110.0)
    msgs = batch.messages(sim)
    t0 = msgs[0][1].t_ns
    return sc, msgs, t0


def run(msgs, t0, *, keep=lambda kind, t_s, msg: msg, declination=0.0):
    engine = FusionEngine(FusionConfig(declination_deg=declination))
    truth = []
    for topic, msg in msgs:
        key = keys.parse(topic)
        t_s = (msg.t_ns - t0) * 1e-9
        if key.kind == "truth":
            truth.append((t_s, msg.yaw_deg, msg.lat_deg, msg.lon_deg))
            continue
        msg = keep(key.name, t_s, msg)
        if msg is not None:
            engine.push(key.name, msg)
    engine.finish()
    navs = [o[1] for o in engine.drain() if o[0] == "nav" and o[1]["mode"] != "initializing"]
    return engine, navs, np.array(truth)


def feed(engine, msgs):
    """Every sensor message (not the truth) into ``engine``, then finish."""
    for topic, msg in msgs:
        key = keys.parse(topic)
        if key.kind != "truth":
            engine.push(key.name, msg)
    engine.finish()


@pytest.fixture(scope="module")
def indoors():
    """test3's first 150 s, indoors from a known start, no GPS: (scenario, start, messages)."""
    import json as _json
    from pathlib import Path

    data = _json.loads((Path(scenario.__file__).parent / "scenarios" / "test3.json").read_text())
    sc = scenario.parse(data)
    return sc, data["start"], batch.messages(devices.simulate(sc, 7, 150.0))


def yaw_errors_deg(navs, truth, t0, from_s, to_s):
    t = np.array([(n["t_ns"] - t0) * 1e-9 for n in navs])
    yaw = np.array([n["yaw_deg"] for n in navs])
    sel = (t >= from_s) & (t <= to_s)
    true_yaw = np.degrees(np.unwrap(np.radians(truth[:, 1])))
    ref = np.interp(t[sel], truth[:, 0], true_yaw)
    return np.abs((yaw[sel] - ref + 180.0) % 360.0 - 180.0)


def test_no_compass_heading_comes_from_the_gnss_course(walk):
    sc, msgs, t0 = walk
    engine, navs, truth = run(msgs, t0, keep=lambda kind, t, m: None if kind == "compass" else m)
    assert engine.counters["aligned"] == 1 and engine.counters["heading_from_gnss"] == 1
    # while standing without a compass the yaw is unknown, and says so
    standing = [n for n in navs if (n["t_ns"] - t0) * 1e-9 < WALK_STARTS_S - 1]
    assert standing and all(n["att_std_deg"][2] > 90.0 for n in standing)
    # within 20 s of walking the heading is right, and stays right around the block
    err = yaw_errors_deg(navs, truth, t0, WALK_STARTS_S + 20.0, 108.0)
    assert err.size and err.max() < 15.0, err.max()


def test_a_heading_90_degrees_wrong_at_switch_on_converges_while_walking(walk):
    sc, msgs, t0 = walk

    def wrong_compass_then_none(kind, t, msg):
        if kind != "compass":
            return msg
        if t > WALK_STARTS_S - 2.0:
            return None                     # the compass is gone (unplugged, or always disturbed)
        fields = {f: getattr(msg, f) for f in msg.__struct_fields__}
        fields["heading_deg"] = (msg.heading_deg + 90.0) % 360.0
        return CompassSample(**fields)

    engine, navs, truth = run(msgs, t0, keep=wrong_compass_then_none, declination=sc.magnetic.declination_deg)
    early = yaw_errors_deg(navs, truth, t0, 5.0, WALK_STARTS_S - 3.0)
    assert early.size and np.median(early) > 60.0          # it really started wrong
    assert engine.counters["heading_reacquired"] >= 1
    err = yaw_errors_deg(navs, truth, t0, WALK_STARTS_S + 20.0, 108.0)
    assert err.size and err.max() < 15.0, err.max()


def test_switched_on_while_walking_aligns_on_the_move_without_a_moving_gyro_bias(walk):
    sc, msgs, t0 = walk
    on_s = 30.0                                            # mid-way along the first straight
    engine, navs, truth = run(msgs, t0, keep=lambda kind, t, m: m if t >= on_s else None,
                              declination=sc.magnetic.declination_deg)
    assert engine.counters["aligned"] == 0 and engine.counters["aligned_moving"] == 1
    first = navs[0]
    assert (first["t_ns"] - t0) * 1e-9 < on_s + 5.0        # it did not wait for a stop
    # the bias did not come from a walking second's mean rate
    assert max(abs(b) for b in first["gyro_bias_radps"]) < math.radians(2.0)
    err = yaw_errors_deg(navs, truth, t0, on_s + 30.0, 108.0)
    assert err.size and err.max() < 15.0, err.max()


def test_a_moving_window_is_never_taken_for_rest():
    """No GNSS velocity, no rest: the engine waits instead of aligning on a turning second."""
    engine = FusionEngine(FusionConfig(initial_position=(52.0, 5.0, 0.0)))
    t0 = 1_767_268_800_000_000_000
    for k in range(800):                                   # 8 s of turning at 20 deg/s, shaking
        t = t0 + k * 10_000_000
        shake = 1.5 * math.sin(2 * math.pi * 1.9 * k / 100.0)
        engine.push("imu", type("M", (), dict(t_ns=t, accel_mps2=[shake, 0.0, -9.81],
                                              gyro_radps=[0.0, 0.0, math.radians(20.0)]))())
    engine.finish()
    assert engine.ins is None and engine.counters["align_waiting"] > 0


def _weak_building_field(heading_offset_deg: float, from_s: float = 40.0):
    """From ``from_s`` on, the compass sees a field 35 % weaker everywhere (a building's steel),
    its heading turned by ``heading_offset_deg``."""
    def keep(kind, t, msg):
        if kind != "compass" or t < from_s or msg.mag_ut is None:
            return msg
        fields = {f: getattr(msg, f) for f in msg.__struct_fields__}
        fields["mag_ut"] = [0.65 * v for v in msg.mag_ut]
        fields["heading_deg"] = (msg.heading_deg + heading_offset_deg) % 360.0
        return CompassSample(**fields)
    return keep


def test_a_building_whose_field_is_weaker_everywhere_becomes_the_reference(walk):
    sc, msgs, t0 = walk
    engine, navs, truth = run(msgs, t0, keep=_weak_building_field(0.0), declination=sc.magnetic.declination_deg)
    c = engine.counters
    assert c["aid_heading_rejected_field"] > 0            # at first: a field off the outdoor reference
    assert c["compass_field_relearnt"] == 1               # then: the compass agrees with the gyros
    fused_late = [o for o in navs if (o["t_ns"] - t0) * 1e-9 > 75.0 and "heading" in o["aiding"]]
    assert fused_late                                     # and the heading is used again


def test_a_weak_field_that_misleads_the_compass_is_not_learnt(walk):
    sc, msgs, t0 = walk
    engine, navs, truth = run(msgs, t0, keep=_weak_building_field(25.0), declination=sc.magnetic.declination_deg)
    assert engine.counters["aid_heading_rejected_field"] > 0
    assert engine.counters["compass_field_relearnt"] == 0
    err = yaw_errors_deg(navs, truth, t0, 40.0, 108.0)
    assert err.max() < 15.0, err.max()                    # the 25 deg lie never reached the yaw


@pytest.mark.parametrize("mount_yaw_deg", [8.0, -6.0])
def test_a_box_strapped_off_the_walking_direction_has_its_offset_estimated(mount_yaw_deg):
    """The chest box sits ``mount_yaw_deg`` off the walking direction: with GPS the mounting state
    learns it (walking direction minus the box's x axis = -offset); a handheld profile does not try."""
    import json as _json
    from pathlib import Path

    data = _json.loads((Path(scenario.__file__).parent / "scenarios" / "test2.json").read_text())
    data.setdefault("gait", {})["mount_yaw_deg"] = mount_yaw_deg
    sc = scenario.parse(data)
    msgs = batch.messages(devices.simulate(sc, 7, 200.0))
    for profile in ("imu-6dof-v4", "imu-consumer-mems"):
        engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg, imu_profile=profile))
        feed(engine, msgs)
        estimate = math.degrees(engine.mount_offset)
        if profile == "imu-6dof-v4":
            assert abs(estimate + mount_yaw_deg) < 3.0, estimate
        else:
            assert estimate == 0.0


def test_without_gps_the_mounting_offset_is_considered_not_learnt():
    """Indoors nothing measures the walking direction against the box: the chest constraint alone
    would teach the mounting state the INS velocity's own errors. GPS until 90 s, then none: the
    offset learnt by then is kept, and so is its uncertainty (a consider state, like K)."""
    import json as _json
    from pathlib import Path

    data = _json.loads((Path(scenario.__file__).parent / "scenarios" / "test2.json").read_text())
    data.setdefault("gait", {})["mount_yaw_deg"] = -6.0
    sc = scenario.parse(data)
    msgs = batch.messages(devices.simulate(sc, 7, 200.0))
    t0 = msgs[0][1].t_ns
    im = S.index("mount")
    results = {}
    for freeze in (True, False):
        engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg, mount_freeze=freeze))
        at_100 = None
        for topic, msg in msgs:
            key = keys.parse(topic)
            t_s = (msg.t_ns - t0) * 1e-9
            if at_100 is None and t_s > 100.0:
                at_100 = (engine.mount_offset, engine.ekf.P[im, im])
            if key.kind == "truth" or (key.name == "gps" and t_s > 90.0):
                continue
            engine.push(key.name, msg)
        engine.finish()
        results[freeze] = (at_100, (engine.mount_offset, engine.ekf.P[im, im]))
    (off_then, var_then), (off_end, var_end) = results[True]
    assert math.degrees(off_then) > 1.0, math.degrees(off_then)   # learning it with GPS (+6 deg)
    assert off_end == off_then and var_end >= var_then    # (it grows by the offset's own process noise)
    # learnt always (the old rule), the same walk moves it without any GPS: the test can fail
    (off_then, var_then), (off_end, var_end) = results[False]
    assert abs(math.degrees(off_end - off_then)) > 0.2 or var_end < 0.9 * var_then


def _mounted(name: str, mount_yaw_deg: float, seconds: float):
    import json as _json
    from pathlib import Path

    data = _json.loads((Path(scenario.__file__).parent / "scenarios" / f"{name}.json").read_text())
    data.setdefault("gait", {})["mount_yaw_deg"] = mount_yaw_deg
    sc = scenario.parse(data)
    return sc, batch.messages(devices.simulate(sc, 7, seconds))


@pytest.mark.parametrize("mount_yaw_deg", [7.0, -5.0])
def test_with_a_poor_gnss_velocity_the_gait_measures_the_mounting_offset(mount_yaw_deg):
    """test1: good GNSS for 20 s, then degraded (few satellites, multipath blunders), the box
    strapped ``mount_yaw_deg`` off. The offset learnt against a poor GNSS velocity takes up its
    errors; the trunk's surge at the step rate measures it apart from GNSS. With good GNSS
    (test2) the gait is not used, and the offset is what the GNSS velocity alone teaches."""
    im = S.index("mount")
    for name, used in (("test1", True), ("test2", False)):
        sc, msgs = _mounted(name, mount_yaw_deg, 150.0)
        final = {}
        for sigma in (2.0, 0.0):
            engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg, gait_mount_sigma_deg=sigma))
            feed(engine, msgs)
            final[sigma] = (math.degrees(engine.mount_offset), math.degrees(math.sqrt(engine.ekf.P[im, im])),
                            engine.counters["aid_gait_fused"])
        (offset, sigma, fused), (off_without, _, _) = final[2.0], final[0.0]
        # the offset is the walking direction less the box's x axis: -mount_yaw_deg
        error, error_without = abs(offset + mount_yaw_deg), abs(off_without + mount_yaw_deg)
        if used:
            assert fused >= 1 and error < error_without and error < 2.0 * sigma, (name, final)
        else:
            assert fused == 0 and offset == off_without, (name, final)


def test_dead_reckoning_sigma_carries_the_step_scale(indoors):
    """Indoors from a known start, no GPS: every step's length has the same relative error (K's
    sigma over K) and the walking direction the same mounting error, so the reported horizontal
    sigma must cover those errors times the displacement. The filter's own covariance loses that
    tie to the velocity aids; the old output reported 8 m where the step scale alone is 10.7 m
    after 150 s."""
    sc, start, msgs = indoors
    k, m = S.index("step"), S.index("mount")
    covered = {}
    for flag in (True, False):
        engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg, dr_scale_sigma=flag,
                                           initial_position=(start["lat_deg"], start["lon_deg"], start["h_m"])))
        feed(engine, msgs)
        navs = [o[1] for o in engine.drain() if o[0] == "nav" and o[1]["mode"] != "initializing"]
        displacement = float(np.hypot(*engine._dr_disp))
        assert displacement > 30.0                        # it walked away from the start
        scale_sigma = math.hypot(math.sqrt(engine.ekf.P[k, k]) / engine.step_k,
                                 math.sqrt(engine.ekf.P[m, m])) * displacement
        sigma_h = float(np.hypot(*navs[-1]["pos_std_ned_m"][:2]))
        covered[flag] = sigma_h >= scale_sigma
    assert covered == {True: True, False: False}


def test_a_recording_that_ends_in_dead_reckoning_keeps_the_step_scale_in_the_smoothed_sigma(indoors):
    """The same walk smoothed: with nothing after the outage the smoother has no more to say about
    the step scale than the filter, so the smoothed sigma at the end must cover it too (it held
    only what P still had of it, 8.1 m against 12.4 m)."""
    from services.fusion.smoother import SmootherLog, smoothed_navs

    sc, start, msgs = indoors
    k, m = S.index("step"), S.index("mount")
    log = SmootherLog()
    engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg,
                                       initial_position=(start["lat_deg"], start["lon_deg"], start["h_m"])),
                          smoother_log=log)
    feed(engine, msgs)
    scale_sigma = math.hypot(math.sqrt(engine.ekf.P[k, k]) / engine.step_k,
                             math.sqrt(engine.ekf.P[m, m])) * float(np.hypot(*engine._dr_disp))
    smoothed = [n for n in smoothed_navs(log, engine.ekf.P) if n.get("lat_deg") is not None]
    assert smoothed and all("_dr_var" not in n and "_radii" not in n for n in smoothed)
    assert float(np.hypot(*smoothed[-1]["pos_std_ned_m"][:2])) >= scale_sigma > 5.0


@pytest.fixture(scope="module")
def back_from_indoors():
    """test5, seed 5: 120 s without GNSS, then GNSS again: (scenario, messages)."""
    sc = scenario.load("test5")
    return sc, batch.messages(devices.simulate(sc, 5, None))


def test_the_smoothed_sigma_inside_an_outage_keeps_the_dead_reckoning_share(back_from_indoors):
    """GNSS comes back after the outage, but the backward pass corrects it only through P's own tie
    to K and the mounting (the rest of the return fix's mismatch goes into the position widened
    at that fix): the share the filter adds from outside P stays in the smoothed sigma."""
    from services.fusion.smoother import SmootherLog, smooth, smoothed_navs

    sc, msgs = back_from_indoors
    log = SmootherLog()
    engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg), smoother_log=log)
    feed(engine, msgs)
    assert engine.counters["dr_scale_widened"] >= 1          # GNSS came back after the outage
    _, var_all = smooth(log, engine.ekf.P)
    inside = [(t, k, nav, out) for (t, k, nav), out in zip(log.navs, smoothed_navs(log, engine.ekf.P))
              if any(nav.get("_dr_var") or ()) and out.get("lat_deg") is not None]
    assert len(inside) > 100
    for t, k, nav, out in inside:
        ahead = (t - int(log._get(log._t, k))) * 1e-9
        var = np.maximum(var_all[k], 0.0)
        own = var[S.pos][:2] + var[S.vel][:2] * ahead * ahead
        assert np.asarray(out["pos_std_ned_m"][:2]) ** 2 - own == pytest.approx(nav["_dr_var"][:2], abs=1e-6)


def test_the_first_fix_after_dead_reckoning_is_judged_against_the_step_scale(back_from_indoors):
    """test5, seed 5: 120 s without GNSS, then GNSS again. The fixes after the outage are off by what
    the step scale and the mounting gave the dead reckoning; judged against the filter's own
    covariance alone they failed the gate and waited for the re-acquisition (20 s of refused
    fixes). With that share added to P on return they are fused at once. (The GNSS velocity is
    weighed at 0.3 m/s and white, as before it followed HDOP and its correlation, the GNSS bias
    estimate is held across the outage, as before it decayed there, a rest ends on the force's
    magnitude alone, as before the axes could end it, and a rest's gyro counts update the bias at
    every update, as before the tilt axes held their attitude instead, and the gait does not measure
    the mounting offset, as before it did while the velocity is poor, which 0.27 m/s makes it always:
    with any of these as shipped, this walk's fixes come back close enough to pass either way.)"""
    sc, msgs = back_from_indoors
    counters = {}
    for flag in (True, False):
        engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg, dr_scale_on_return=flag,
                                           gps_speed_uere_mps=0.27, gps_lever_m=0.0, gps_speed_tau_s=0.0,
                                           gps_bias_decay="held", stationary_axis_exit=False,
                                           gyro_rest_hold="off", gait_mount_sigma_deg=0.0))
        feed(engine, msgs)
        counters[flag] = engine.counters
    assert counters[True]["dr_scale_widened"] >= 1
    assert counters[True]["gps_reacquired"] == 0
    assert counters[True]["aid_gps_pos_rejected"] < 10
    assert counters[False]["gps_reacquired"] == 1               # the old way: locked out for 20 s


def test_innovation_spread_is_judged_about_the_trend():
    from services.fusion.engine import _detrended_spread

    ramp = np.radians(np.linspace(0.0, 10.0, 10))           # a yaw drifting between compass updates
    assert _detrended_spread(ramp) < 1e-9
    jumpy = np.radians([8.0, -8.0] * 5)                      # a compass jumping about
    assert math.degrees(_detrended_spread(jumpy)) > 7.0


def test_a_compass_noisy_under_the_gait_still_holds_the_yaw(walk):
    """A bouncing gait shakes a tilt-compensated compass by +-10 deg about the right heading.
    Fused at the noise it shows, it holds the yaw; refused as disturbed (the old rule, a spread
    over 6 deg) the yaw is left to the gyros, which drift."""
    sc, msgs, t0 = walk
    rng = np.random.default_rng(11)
    shake = {}

    def shaken(kind, t, msg):
        if kind != "compass" or t < WALK_STARTS_S:
            return msg
        if msg.t_ns not in shake:       # the same shake for the same sample, whichever engine reads it
            shake[msg.t_ns] = 10.0 * math.sin(2.0 * math.pi * 0.85 * t) + rng.normal(0.0, 5.0)
        fields = {f: getattr(msg, f) for f in msg.__struct_fields__}
        fields["heading_deg"] = (msg.heading_deg + shake[msg.t_ns]) % 360.0
        return CompassSample(**fields)

    def no_gps(kind, t, msg):           # dead reckoning: only the compass can hold the heading
        return None if kind == "gps" and t > WALK_STARTS_S + 30.0 else shaken(kind, t, msg)

    engine, navs, truth = run(msgs, t0, keep=no_gps, declination=sc.magnetic.declination_deg)
    assert engine.counters["aid_heading_fused"] > 400
    err = yaw_errors_deg(navs, truth, t0, WALK_STARTS_S + 30.0, 108.0)
    strict = FusionConfig(declination_deg=sc.magnetic.declination_deg, compass_disturbed_deg=6.0)
    old = FusionEngine(strict)
    old_navs = []
    for topic, msg in msgs:
        key = keys.parse(topic)
        if key.kind != "truth":
            m = no_gps(key.name, (msg.t_ns - t0) * 1e-9, msg)
            if m is not None:
                old.push(key.name, m)
                old_navs += [o[1] for o in old.drain() if o[0] == "nav" and o[1]["mode"] != "initializing"]
    old.finish()
    old_navs += [o[1] for o in old.drain() if o[0] == "nav" and o[1]["mode"] != "initializing"]
    old_err = yaw_errors_deg(old_navs, truth, t0, WALK_STARTS_S + 30.0, 108.0)
    assert old.counters["aid_heading_rejected_disturbed"] > 100
    # held by the shaken compass: never 5 deg off (dead reckoning, 60 s without GNSS); the old rule's
    # refusals let it wander half as far again
    assert err.size and err.max() < 5.0 and err.max() < 0.75 * old_err.max(), (err.max(), old_err.max())


@pytest.mark.parametrize("rate_hz", [1.0, 2.0, 5.0, 10.0])
def test_the_compass_reacquires_a_drifted_heading_in_seconds_at_any_compass_rate(walk, rate_hz):
    """Indoors (no GPS from 50 s), the filter's yaw is knocked 30 deg off at 60 s: the clean-field
    compass disagrees steadily, fails the gate, and re-acquires the heading after its window of
    seconds, whatever the compass's rate (1-10 Hz; the windows were counted in samples at 5 Hz,
    so a 1 Hz compass waited 25 s)."""
    sc, msgs, t0 = walk
    every_s = 1.0 / rate_hz
    last = {"t": -1e9}

    def keep(kind, t_s, msg):
        if kind == "gps" and t_s > 50.0:
            return None
        if kind == "compass":
            if t_s - last["t"] < every_s - 1e-3:
                return None
            last["t"] = t_s
        return msg

    engine = FusionEngine(FusionConfig(declination_deg=sc.magnetic.declination_deg))
    knocked = reacquired = None
    before = 0
    for topic, msg in msgs:
        key = keys.parse(topic)
        if key.kind == "truth":
            continue
        t_s = (msg.t_ns - t0) * 1e-9
        if knocked is None and t_s >= 60.0 and engine.ins is not None:
            ins = engine.ins
            roll, pitch, yaw = dcm_to_euler(ins.C_nb())
            ins.set_attitude(roll, pitch, yaw + math.radians(30.0))
            knocked, before = t_s, engine.counters["compass_reacquired"]
        msg = keep(key.name, t_s, msg)
        if msg is not None:
            engine.push(key.name, msg)
        if knocked is not None and reacquired is None and engine.counters["compass_reacquired"] > before:
            reacquired = t_s
        if t_s > 100.0:
            break
    assert knocked is not None and reacquired is not None, engine.counters
    assert reacquired - knocked < 9.0, (reacquired - knocked, engine.counters)


def _knocked_under_a_shaking_compass(msgs, t0, cfg):
    """Indoors (no GPS from 50 s), the compass shaken +-4.5 deg by the gait, the yaw knocked 30 deg
    off at 60 s: (seconds to the re-acquisition or None, yaw errors from 70 to 88 s)."""
    rng = np.random.default_rng(5)
    shake = {}
    engine = FusionEngine(cfg)
    knocked = reacquired = None
    truth, navs = [], []
    for topic, msg in msgs:
        key = keys.parse(topic)
        t_s = (msg.t_ns - t0) * 1e-9
        if key.kind == "truth":
            truth.append((t_s, msg.yaw_deg))
            continue
        if key.name == "gps" and t_s > 50.0:
            continue
        if key.name == "compass" and t_s > WALK_STARTS_S:
            noise = shake.setdefault(msg.t_ns, rng.normal(0.0, 4.5))
            fields = {f: getattr(msg, f) for f in msg.__struct_fields__}
            fields["heading_deg"] = (msg.heading_deg + noise) % 360.0
            msg = CompassSample(**fields)
        if knocked is None and t_s >= 60.0 and engine.ins is not None:
            roll, pitch, yaw = dcm_to_euler(engine.ins.C_nb())
            engine.ins.set_attitude(roll, pitch, yaw + math.radians(30.0))
            knocked = t_s
        engine.push(key.name, msg)
        navs += [o[1] for o in engine.drain() if o[0] == "nav" and o[1]["mode"] != "initializing"]
        if knocked is not None and reacquired is None and engine.counters["compass_reacquired"]:
            reacquired = t_s
    assert knocked is not None
    return (None if reacquired is None else reacquired - knocked), \
        yaw_errors_deg(navs, np.array(truth), t0, 70.0, 88.0)


def test_a_compass_shaken_by_the_gait_reacquires_a_heading_30_degrees_off(walk):
    """Walking, a chest compass scatters a few degrees from sample to sample, more than the 3 deg
    within which refused innovations once had to agree: a yaw knocked 30 deg off stayed off, its
    sigma a few degrees, every compass sample refused by the gate (campaign walk 1009: 50 deg off
    for 50 s, until a stop). Innovations that agree among themselves far better than with the yaw
    (scatter under a quarter of their mean) re-acquire it within seconds."""
    sc, msgs, t0 = walk
    cfg = FusionConfig(declination_deg=sc.magnetic.declination_deg)
    after_s, err = _knocked_under_a_shaking_compass(msgs, t0, cfg)
    assert after_s is not None and after_s < 9.0, after_s
    assert err.size and err.max() < 6.0, err.max()
    # the 3 deg rule alone: the heading stays 30 deg off until a lucky window half a minute later
    old_after, old_err = _knocked_under_a_shaking_compass(
        msgs, t0, FusionConfig(declination_deg=sc.magnetic.declination_deg, compass_reacquire_ratio=0.0))
    assert (old_after is None or old_after > 28.0) and old_err.min() > 20.0, (old_after, old_err.min())
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="compass_reacquire_ratio"):
            FusionConfig(compass_reacquire_ratio=bad)
