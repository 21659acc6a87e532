"""Device error models: seeded statistics against the documented figures."""

import dataclasses
import math

import msgspec
import numpy as np
import pytest

import geodesy
from devices.sparkfun_6dof import Calibration
from simulator import devices, scenario
from simulator.devices import ImuErrorFigures, SiTables, counts_from_si
from simulator.truth import Trajectory


@pytest.fixture(scope="module")
def test2():
    return scenario.load("test2")


NO_GM = ImuErrorFigures(accel_bias_gm_mps2=0.0, gyro_bias_gm_radps=0.0)  # constant biases, to check them


def _imu(sc, seed=1, duration=40.0, figures=ImuErrorFigures(), **imu_changes):
    if imu_changes:
        sc = dataclasses.replace(sc, imu=msgspec.structs.replace(sc.imu, **imu_changes))
    traj = Trajectory(sc)
    return sc, traj, devices.simulate_imu(sc, traj, seed, duration, figures)


def test_imu_noise_bias_and_temperature_drift(test2):
    fig = ImuErrorFigures()
    sc, traj, imu = _imu(test2, seed=4, duration=14.0, figures=NO_GM)  # the first 15 s of test2 are a stop
    f_ideal, w_ideal = traj.ideal_imu(imu.t_s)
    m_a, m_g = np.array(imu.errors["accel_matrix"]), np.array(imu.errors["gyro_matrix"])
    temp = devices.temperature_c(sc, imu.t_s)[:, None] - devices.T_CAL_C
    res_a = imu.f_b - f_ideal @ m_a.T - np.array(imu.errors["accel_bias_tc_mps2_per_c"]) * temp
    res_g = imu.omega_ib_b - w_ideal @ m_g.T - np.array(imu.errors["gyro_bias_tc_radps_per_c"]) * temp
    assert res_a.std(axis=0) == pytest.approx([fig.accel_noise_mps2] * 3, rel=0.1)
    assert res_g.std(axis=0) == pytest.approx([fig.gyro_noise_radps] * 3, rel=0.1)
    assert res_a.mean(axis=0) == pytest.approx(imu.errors["accel_bias_mps2"], abs=3 * fig.accel_noise_mps2 / 30)
    assert res_g.mean(axis=0) == pytest.approx(imu.errors["gyro_bias_radps"], abs=3 * fig.gyro_noise_radps / 30)


def test_bias_follows_the_temperature_profile(test2):
    hot = dataclasses.replace(test2, temperature=msgspec.structs.replace(test2.temperature, start_c=0.0, end_c=40.0,
                                                                      tau_s=60.0))
    sc, traj, imu = _imu(hot, seed=2, duration=test2.duration_s, figures=NO_GM)
    temp = devices.temperature_c(sc, imu.t_s)
    assert temp[0] == pytest.approx(0.0) and temp[-1] > 35.0
    # the turn-on bias seen at rest moves by tc * delta T between the first and the last stop
    f_ideal = traj.ideal_imu(imu.t_s)[0]
    m_a = np.array(imu.errors["accel_matrix"])
    res = imu.f_b - f_ideal @ m_a.T
    first, last = imu.t_s < 14.0, imu.t_s > sc.duration_s - 9.0
    drift = res[last].mean(axis=0) - res[first].mean(axis=0)
    expect = np.array(imu.errors["accel_bias_tc_mps2_per_c"]) * (temp[last].mean() - temp[first].mean())
    assert drift == pytest.approx(expect, abs=0.006)  # 3 sigma of the difference of two means


def test_in_run_bias_instability_is_gauss_markov():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 40000.0, 0.5)
    x = devices.gauss_markov(rng, t, 2.0, 120.0)
    assert x.std(axis=0) == pytest.approx([2.0] * 3, rel=0.1)
    lag = int(120.0 / 0.5)
    corr = [np.corrcoef(x[:-lag, i], x[lag:, i])[0, 1] for i in range(3)]
    assert corr == pytest.approx([math.exp(-1.0)] * 3, abs=0.1)
    # and it is in the IMU output: with everything else switched off, the rate error at rest is the process
    only = ImuErrorFigures(accel_noise_mps2=0, accel_bias_mps2=0, accel_bias_tc_mps2_per_c=0, accel_scale=0,
                           accel_misalign_rad=0, gyro_noise_radps=0, gyro_bias_radps=0, gyro_bias_tc_radps_per_c=0,
                           gyro_scale=0, gyro_misalign_rad=0)
    sc, traj, imu = _imu(scenario.load("test3"), duration=300.0, figures=only)
    err = imu.omega_ib_b - traj.ideal_imu(imu.t_s)[1]
    assert 0.2 * only.gyro_bias_gm_radps < err.std(axis=0).mean() < 2.0 * only.gyro_bias_gm_radps


def test_quantization_goes_through_the_calibration(test2):
    cal = Calibration()
    rng = np.random.default_rng(0)
    f = rng.normal(0, 8, (300, 3))
    w = rng.normal(0, 2, (300, 3))
    m = rng.normal(0, 40, (300, 3))
    counts = counts_from_si(cal, f, w, m)
    for i in range(300):
        assert counts[i, 0:3].tolist() == cal.mag_counts(m[i]).tolist()
        assert counts[i, 3:6].tolist() == cal.accel_counts(f[i]).tolist()
        assert counts[i, 6:9].tolist() == cal.gyro_counts(w[i]).tolist()
    acc, gyr, mag = SiTables(cal).convert(counts)
    for i in range(300):
        assert acc[i].tolist() == cal.accel_mps2(counts[i, 3:6]).tolist()
        assert gyr[i].tolist() == cal.gyro_radps(counts[i, 6:9]).tolist()
        assert mag[i].tolist() == cal.mag_ut(counts[i, 0:3]).tolist()
    _, _, imu = _imu(test2, duration=20.0)
    lsb = 3.3 / 1023 / cal.accel_v_per_g * 9.80665
    back = SiTables(imu.calibration).convert(imu.counts)[0]
    assert np.abs(back - imu.f_b).max() <= lsb / 2 + 1e-9
    assert imu.counts.min() >= 0 and imu.counts.max() <= 1023


def test_counter_wraps_clock_error_and_drops(test2):
    sc, _, imu = _imu(test2, duration=60.0, counter_start=65530, clock_ppm=250.0, drop_rate=0.05)
    assert imu.count[:8].tolist() == [65530, 65531, 65532, 65533, 65534, 65535, 0, 1]
    assert np.diff(imu.t_s).mean() == pytest.approx(1.0 / (100.0 * (1 + 250e-6)), rel=1e-9)
    assert (~imu.sent).mean() == pytest.approx(0.05, abs=0.01)
    frames = imu.frames()
    assert len(frames) == imu.sent.sum() and all(len(f) == 22 for f in frames)
    # transmission time at 115200 baud is in t_rx - t
    assert (imu.t_rx_s - imu.t_s).min() > 22 * 10 / 115200


def _gps_errors(name, seeds):
    sc = scenario.load(name)
    rows = []
    for seed in seeds:
        sim = devices.simulate(sc, seed)
        st = sim.trajectory.state([ep.t_s for ep in sim.gps])
        for k, ep in enumerate(sim.gps):
            if ep.fix is None:
                rows.append((ep.condition, ep.blunder, math.nan, None))
                continue
            n, e = geodesy.local_ne_m(ep.fix["lat_deg"], ep.fix["lon_deg"], st.lat_deg[k], st.lon_deg[k])
            rows.append((ep.condition, ep.blunder, float(np.hypot(n, e)), ep.fix))
    return sim, rows


def test_gps_good_is_4_to_5_m_rms():
    _, rows = _gps_errors("test2", range(6))
    err = np.array([r[2] for r in rows if r[0] == "good"])
    rms = math.sqrt(np.mean(err ** 2))
    assert 3.8 <= rms <= 5.2
    fixes = [r[3] for r in rows if r[0] == "good"]
    assert all(0.8 <= f["hdop"] <= 1.4 and 8 <= f["num_sats"] <= 11 and f["std_lat_m"] == 3.0 for f in fixes)


def test_gps_degraded_has_blunders_of_20_to_60_m():
    sim, rows = _gps_errors("test1", range(4))
    for b in sim.blunders:
        assert 20.0 <= math.hypot(*b.offset_ne_m) <= 60.0
    blunder_err = np.array([r[2] for r in rows if r[1]])
    assert blunder_err.size > 20
    assert 20.0 <= np.median(blunder_err) <= 60.0
    assert np.percentile(blunder_err, 90) <= 70.0
    plain = np.array([r[2] for r in rows if r[0] == "degraded" and not r[1]])
    assert math.sqrt(np.mean(plain ** 2)) < 15.0
    assert all(2.0 <= r[3]["hdop"] <= 4.5 and r[3]["num_sats"] <= 7 for r in rows if r[0] == "degraded")


@pytest.mark.parametrize("rate_hz, baud", [(4.0, 19200), (10.0, 38400)])
def test_gps_at_a_receivers_rate_sends_every_epoch_in_time(rate_hz, baud):
    """5-10 Hz receivers: epochs 1/rate apart on the UTC grid, each epoch's sentences on the line
    before the next's (the baud check), the decoder's fixes at the same instants; the velocity noise
    correlated over ``speed_tau_s`` as a navigation filter's output is."""
    sc = scenario.load("test2")
    sc = dataclasses.replace(sc, gps=msgspec.structs.replace(sc.gps, rate_hz=rate_hz, baud=baud, speed_tau_s=1.0))
    sim = devices.simulate(sc, 2, 120.0)
    t = np.array([ep.t_s for ep in sim.gps])
    assert np.allclose(np.diff(t), 1.0 / rate_hz)
    assert all((ep.t_utc_ns - sc.start_ns) % round(1e9 / rate_hz) == 0 for ep in sim.gps)
    assert all(ep.t_rx_s[-1] < nxt.t_rx_s[0] for ep, nxt in zip(sim.gps, sim.gps[1:]))
    from devices.nmea import NmeaDecoder
    decoded = []
    dec = NmeaDecoder()
    for ep in sim.gps:
        for s in ep.sentences:
            decoded += dec.feed(s, 0)
        decoded += dec.flush()
    assert [f.t_utc_ns for f in decoded] == [ep.t_utc_ns for ep in sim.gps]
    # velocity noise: speed along the truth's direction less the truth's speed, lag-one correlation
    st = sim.trajectory.state(t)
    truth_v = st.v_n[:, :2]
    fix_v = np.array([[ep.fix["speed_mps"] * math.cos(math.radians(ep.fix["course_deg"])),
                       ep.fix["speed_mps"] * math.sin(math.radians(ep.fix["course_deg"]))] for ep in sim.gps])
    noise = (fix_v - truth_v)[:, 0]
    rho = np.corrcoef(noise[:-1], noise[1:])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0 / rate_hz), abs=0.1)
    assert np.std(noise) == pytest.approx(sc.gps.good.speed_sigma_mps, rel=0.3)


def test_gps_absent_gives_no_fix_but_keeps_sending():
    sim = devices.simulate(scenario.load("test3"), 1)
    assert len(sim.gps) == pytest.approx(sim.duration_s, abs=1.5)
    assert all(ep.fix is None and ep.condition == "absent" and len(ep.sentences) == 4 for ep in sim.gps)


def test_compass_noise_outdoors_and_disturbance_indoors():
    sc = scenario.load("test3")
    sim = devices.simulate(sc, 3)
    cp = sim.compass
    st = sim.trajectory.state(cp.t_s)
    expect = st.yaw_deg - sc.magnetic.declination_deg
    err = (cp.heading_deg - expect + 180.0) % 360.0 - 180.0
    still = (cp.t_s < 19.0)
    assert 0.35 <= err[still].std() <= 0.65  # 0.5 deg nominal (OS5000 datasheet)
    assert np.abs(err[still].mean()) < 0.3
    clean = ~cp.disturbed & (sim.trajectory.speed(cp.t_s) > 0.5)
    assert math.sqrt(np.mean(err[clean] ** 2)) < 3.0
    assert np.abs(err[cp.disturbed]).max() > 20.0
    # the field magnitude changes where the heading is disturbed (what fusion's detector looks at)
    field = np.linalg.norm(cp.mag_mg, axis=1) / 10.0
    assert np.abs(field[~cp.disturbed] - sc.magnetic.field_ut).max() < 2.0
    assert np.abs(field[cp.disturbed] - sc.magnetic.field_ut).max() > 8.0


def test_same_seed_same_bytes_other_seed_other_bytes(test2):
    a = devices.simulate(test2, 9, 5.0)
    b = devices.simulate(test2, 9, 5.0)
    c = devices.simulate(test2, 10, 5.0)
    assert a.imu.frames() == b.imu.frames() and a.compass.sentences == b.compass.sentences
    assert a.imu.frames() != c.imu.frames()
