"""The real walk (shared/data/realwalk: consumer MEMS IMU, u-blox RTK, no compass) through the product.

What must hold on data the filter was not tuned on: it aligns by itself (heading from the GNSS
course), uses every RTK fix (none refused), and after a 30 s outage reports a sigma that covers
the error. The accuracy itself is measured by ``python -m bench.realwalk`` (make bench).
"""

from __future__ import annotations

import pytest

from bench import realwalk

pytestmark = pytest.mark.skipif(not realwalk.DATA.is_dir(), reason="../shared/data/realwalk not present")


@pytest.fixture(scope="module")
def walk():
    return realwalk.load_walk()


def test_the_walk_converts_to_body_frame_samples_and_fixes(walk):
    imu, gnss = walk.imu, walk.gnss
    assert 95 < len(imu) / (imu[-1, 0] - imu[0, 0]) < 110            # duplicates gone: ~100 Hz
    rest = imu[: 500]                                                  # standing at the start
    assert abs(rest[:, 3].mean() + 9.8) < 0.3 and abs(rest[:, 1:3].mean(axis=0)).max() < 0.5
    assert 500 < len(gnss) < 560 and set(gnss[:, 4]) <= {1.0, 2.0, 5.0}


def test_outage30_aligns_by_itself_fuses_every_rtk_fix_and_sigma_covers_the_error(walk, tmp_path):
    res = realwalk.run_case(walk, "outage30", 0, tmp_path)
    c = res["counters"]
    assert c.get("aligned") == 1 and c.get("heading_from_gnss") == 1
    assert c.get("aid_gps_pos_rejected", 0) == 0
    assert res["rms_outside_m"] < 1.0
    (end,) = res["window_ends"]
    assert end["end_error_m"] <= 2.5 * end["sigma_h_m"], end


def test_the_smoothed_track_before_the_heading_is_known_is_the_filters_own(walk, tmp_path):
    """Until the GNSS course gives the heading, the yaw is held as a consider state (+-180 deg): the
    filter's covariance after those updates is not below its prior, and a backward pass run
    through them made the track metres worse than the RTK fixes the filter held to centimetres,
    with sigmas larger than the filter's. The smoothed track there is the filter's own."""
    import numpy as np

    from bench.evaluate import load
    from geodesy.frames import local_ne_m
    from services.fusion.engine import FusionConfig, FusionEngine
    from services.fusion.offline import run_smooth
    from services.fusion.smoother import SmootherLog

    rec, out = tmp_path / "walk.mcap", tmp_path / "smoothed.mcap"
    realwalk.write_recording(rec, walk, seed=1, **realwalk.CASES["outages3x15"])
    engine = FusionEngine(FusionConfig(imu_profile=realwalk.IMU_PROFILE, gnss_profile=realwalk.GNSS_PROFILE),
                          smoother_log=SmootherLog())
    run_smooth(rec, out, engine.cfg, engines=[engine])
    assert engine.counters["heading_from_gnss"] == 1
    tracks = load(out)
    fused, smoothed = tracks.nav["fused"], tracks.nav["smoothed"]
    fixed = walk.gnss[walk.gnss[:, 4] == 1]
    lat0, lon0 = float(fixed[0, 1]), float(fixed[0, 2])
    t_rel = walk.rel(fixed[:, 0])
    before = fixed[(t_rel < 15.0) & (fixed[:, 0] * 1e9 >= smoothed[0, 0])]    # the heading comes at 15.7 s
    assert len(before) > 20
    t = before[:, 0] * 1e9
    n_t, e_t = local_ne_m(before[:, 1], before[:, 2], lat0, lon0)

    def errors(track):
        n, e = local_ne_m(np.interp(t, track[:, 0], track[:, 1]), np.interp(t, track[:, 0], track[:, 2]), lat0, lon0)
        return np.hypot(n - n_t, e - e_t), np.hypot(np.interp(t, track[:, 0], track[:, 4]),
                                                    np.interp(t, track[:, 0], track[:, 5]))

    err_f, sig_f = errors(fused)
    err_s, sig_s = errors(smoothed)
    assert err_f.max() < 0.5                           # the filter holds to the RTK fixes
    assert err_s.max() < 0.5 and (sig_s <= sig_f * 1.05 + 0.01).all()


def test_the_receivers_velocity_error_is_correlated_over_a_fraction_of_a_second(walk):
    """What the u-blox profile's ``gps_speed_tau_s`` is measured from: its 4 Hz Doppler velocity
    against the RTK-fixed track; the same fixes with white velocity errors show none."""
    import dataclasses

    import numpy as np

    measured = realwalk.velocity_error_correlation(walk)
    assert measured["epochs"] > 300 and measured["dt_s"] == pytest.approx(0.25)
    assert measured["rho"][0] > 0.5 and measured["rho"][2] < measured["rho"][0]
    assert 0.3 < measured["tau_equiv_s"] < 0.7
    from services.fusion.profiles import load

    assert load("gnss", "ublox-rtk")["gps_speed_tau_s"] == pytest.approx(measured["tau_equiv_s"], abs=0.1)
    # the reference itself: the velocity replaced by the track's own central difference plus white noise
    g = walk.gnss.copy()
    n, e = realwalk.local_ne_m(g[:, 1], g[:, 2], g[0, 1], g[0, 2])
    rng = np.random.default_rng(1)
    g[1:-1, 8] = (n[2:] - n[:-2]) / (g[2:, 0] - g[:-2, 0]) + rng.normal(0.0, 0.1, len(g) - 2)
    g[1:-1, 9] = (e[2:] - e[:-2]) / (g[2:, 0] - g[:-2, 0]) + rng.normal(0.0, 0.1, len(g) - 2)
    white = realwalk.velocity_error_correlation(dataclasses.replace(walk, gnss=g))
    assert abs(white["rho"][0]) < 0.15 and white["tau_equiv_s"] < 0.2
    assert white["std_mps"] == pytest.approx(0.1, rel=0.15)


def test_imu_samples_lost_in_the_real_walk_are_a_gap_for_fusion(walk, tmp_path):
    """The real walk with 3 s of IMU samples not recorded (``imu_lost``, bench.gaps): the frame
    counter moves on past them as a device's does, so fusion counts a gap, not a clock step."""
    from bus_schema.mcap import iter_records
    from services.fusion.engine import FusionConfig
    from services.fusion.offline import run_offline

    rec = tmp_path / "lost.mcap"
    realwalk.write_recording(rec, walk, imu_lost=((60.0, 63.0),), **realwalk.CASES["outage30"])
    imu = [r.decode() for r in iter_records(rec) if r.topic.endswith("/sensor/imu")]
    jumps = [((b.count - a.count) % 65536, (b.t_ns - a.t_ns) / 1e9) for a, b in zip(imu, imu[1:])
             if b.t_ns - a.t_ns > 500_000_000]
    assert len(jumps) == 1 and 200 < jumps[0][0] < 320 and 2.9 < jumps[0][1] < 3.1, jumps
    res = run_offline(rec, tmp_path / "out.mcap", FusionConfig(imu_profile=realwalk.IMU_PROFILE,
                                                               gnss_profile=realwalk.GNSS_PROFILE))
    assert res.counters["imu_gaps"] == 1 and res.counters.get("clock_steps", 0) == 0
