"""Truth trajectory: a real gait, and ideal IMU output consistent with WGS-84 strapdown physics."""

import math

import numpy as np
import pytest

import geodesy
from simulator import reference_ins, scenario, truth

DT = 0.01
N = 6001  # 60 s at 100 Hz


@pytest.fixture(scope="module")
def walk():
    """60 s of test4 (straight walk, a turn, a stop), latitude 52 deg."""
    sc = scenario.load("test4")
    traj = truth.Trajectory(sc)
    t = 10.0 + np.arange(N) * DT
    st = traj.state(t)
    f_b, omega_ib_b = traj.ideal_imu(t, st)
    return sc, traj, st, f_b, omega_ib_b


def _integrate_error(walk, **switches):
    sc, _, st, f_b, omega_ib_b = walk
    out = reference_ins.integrate(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n[0], st.C_nb[0], f_b, omega_ib_b,
                                  DT, **switches)
    k = np.arange(0, N, 2)
    n, e = geodesy.local_ne_m(np.degrees(out["lat_rad"]), np.degrees(out["lon_rad"]), sc.lat_deg, sc.lon_deg)
    n0, e0 = geodesy.local_ne_m(st.lat_deg[k], st.lon_deg[k], sc.lat_deg, sc.lon_deg)
    horiz = np.hypot(n - n0, e - e0)
    vert = np.abs(out["h_m"] - st.h_m[k])
    vel = np.linalg.norm(out["v_n"] - st.v_n[k], axis=1)
    att = np.array([np.linalg.norm(reference_ins.C_to_quat(a.T @ b)[1:]) * 2
                    for a, b in zip(out["C_nb"][::50], st.C_nb[k][::50])])
    return horiz.max(), vert.max(), vel.max(), att.max()


def test_ideal_imu_integrates_back_to_the_truth_to_centimetres(walk):
    horiz, vert, vel, att = _integrate_error(walk)
    assert horiz < 0.01 and vert < 0.01
    assert vel < 1e-3 and att < 1e-6


@pytest.mark.parametrize("switch", ["coriolis", "transport_rate", "earth_rate", "gravity_height"])
def test_the_check_fails_without_each_physical_term(walk, switch):
    horiz, vert, _, _ = _integrate_error(walk, **{switch: False})
    assert max(horiz, vert) > 0.04, f"dropping {switch} should break the centimetre agreement"


def test_gait_steps_bob_and_sway_like_a_chest_worn_unit(walk):
    sc, traj, st, f_b, _ = walk
    walking = slice(1000, 4000)  # 20-50 s of the test4 walk: straight, 1.4 m/s
    fz = f_b[walking, 2] - f_b[walking, 2].mean()
    spectrum = np.abs(np.fft.rfft(fz))
    freqs = np.fft.rfftfreq(fz.size, DT)
    assert 1.8 <= freqs[np.argmax(spectrum)] <= 2.0  # steps
    fy = f_b[walking, 1] - f_b[walking, 1].mean()
    spec_y = np.abs(np.fft.rfft(fy))
    assert 0.85 <= freqs[np.argmax(spec_y)] <= 1.05  # sway at the stride frequency
    bob = st.h_m[walking] - np.convolve(st.h_m[walking], np.ones(105) / 105, mode="same")
    assert 0.01 < np.ptp(bob[200:-200]) / 2 < 0.05  # a few centimetres
    roll = np.degrees(st.roll_rad[walking])
    assert 0.5 < np.ptp(roll) / 2 < 3.0


def test_stops_are_still_and_level_at_rest():
    sc = scenario.load("demo")
    traj = truth.Trajectory(sc)
    t = np.linspace(0.5, 9.5, 50)  # the first 10 s are a stop
    st = traj.state(t)
    f_b, omega_ib_b = traj.ideal_imu(t, st)
    assert np.abs(st.v_n).max() == 0.0
    g = geodesy.gravity_mps2(st.lat_rad, st.h_m)
    assert np.linalg.norm(f_b, axis=1) == pytest.approx(g, abs=1e-6)  # only gravity (plus Earth-rate terms ~1e-9)
    assert np.linalg.norm(omega_ib_b, axis=1) == pytest.approx(geodesy.OMEGA_IE_RADPS, rel=1e-9)


def test_truth_arrays_and_distance():
    sc = scenario.load("test2")
    arr = truth.truth_arrays(sc, rate_hz=10.0)
    assert arr["t_s"].size == int(sc.duration_s * 10) + 1
    assert arr["t_ns"][0] == sc.start_ns
    walked = sum(s.speed_mps * s.duration_s for s in sc.segments)
    assert arr["dist_m"][-1] == pytest.approx(walked, rel=0.02)
    # heading follows the path: east after the first right turn, south after the second, north at the end
    yaw = arr["yaw_deg"]
    assert yaw[int(80 * 10)] == pytest.approx(90.0, abs=4.0)
    assert yaw[int(120 * 10)] == pytest.approx(180.0, abs=4.0)
    assert min(yaw[-1], 360.0 - yaw[-1]) < 4.0
    assert math.isclose(arr["h_m"][0], sc.h_m)


def test_stairs_climb_and_descend():
    sc = scenario.load("test3")
    traj = truth.Trajectory(sc)
    t_end = np.cumsum([s.duration_s for s in sc.segments])
    kinds = [s.kind for s in sc.segments]
    up, down = [i for i, k in enumerate(kinds) if k == "stairs"]
    top = traj.state([t_end[up] + 20.0]).h_m[0]  # walking on the upper floor
    assert top == pytest.approx(sc.h_m + sc.segments[up].rise_m, abs=0.3)
    assert traj.state([sc.duration_s]).h_m[0] == pytest.approx(sc.h_m, abs=0.05)


def test_cadence_follows_speed():
    sc = scenario.load("test3")  # 1.1 m/s corridors
    traj = truth.Trajectory(sc)
    t = 25.0 + np.arange(2400) * DT  # inside the first 30 s walk at 1.1 m/s (after its ramp)
    fz = traj.ideal_imu(t)[0][:, 2]
    freqs = np.fft.rfftfreq(t.size, DT)
    peak = freqs[np.argmax(np.abs(np.fft.rfft(fz - fz.mean())))]
    assert peak == pytest.approx(1.9 * (truth.CADENCE_BASE + truth.CADENCE_SLOPE * 1.1 / 1.4), abs=0.05)
    assert 1.6 < peak < 1.8  # about 0.65 m steps at 1.1 m/s
