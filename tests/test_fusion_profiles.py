"""Device profiles: shipped files complete and used, bad files refused in one line; RTK used as such."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.fusion import profiles
from services.fusion.aids import GpsPosition, GpsVelocity
from services.fusion.engine import FusionConfig
from support import PYTHON, ROOT


@pytest.mark.parametrize("path", sorted(profiles.PROFILE_DIR.glob("*.json")), ids=lambda p: p.stem)
def test_every_shipped_profile_is_complete(path):
    kind = path.stem.split("-", 1)[0]
    values = profiles.load(kind, path.stem)
    assert set(values) == profiles.FIELDS[kind]


def test_profiles_set_the_config_and_an_explicit_value_wins():
    default, consumer = FusionConfig(), FusionConfig(imu_profile="consumer-mems")
    assert default.gyro_lsb_radps == pytest.approx(0.02815) and consumer.gyro_lsb_radps == 0.0
    assert consumer.bg_psd_rad2ps3 < default.bg_psd_rad2ps3
    assert FusionConfig(imu_profile="imu-consumer-mems", accel_psd_m2ps3=0.5).accel_psd_m2ps3 == 0.5


@pytest.mark.parametrize("content, needle", [
    ("{", "bad JSON"),
    ('{"kind": "gnss"}', "not 'imu'"),
    ('{"kind": "imu", "accel_psd_m2ps3": "x"}', "accel_psd_m2ps3 must be a finite number"),
    ('{"kind": "imu", "warp_drive": 1}', "unknown key 'warp_drive'"),
    ('{"kind": "imu", "accel_psd_m2ps3": 1e-3}', "missing"),
    ('{"kind": "imu", "tau_ba_s": 0}', "tau_ba_s is a time constant and must be above 0"),
    ('{"kind": "imu", "accel_psd_m2ps3": 1' + "0" * 400 + '}', "accel_psd_m2ps3 must be a finite number"),
    ('{"kind": "imu", "name": "caf\u00e9"}'.encode("utf-16"), "not UTF-8 text"),
    ("[" * 100_000, "nested too deep"),
    ('{"kind": "gnss", "gps_max_delay_s": 20}', "gps_max_delay_s must be within 0..10"),
], ids=["truncated", "other-kind", "string", "unknown-key", "missing", "tau-zero", "huge-int", "utf16", "deep",
        "delay-beyond-horizon"])
def test_a_bad_profile_stops_fusion_with_one_line(tmp_path, content, needle):
    import subprocess

    path = tmp_path / "profile.json"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    kind = "gnss" if '"gnss"' in str(content) and "max_delay" in str(content) else "imu"
    out = subprocess.run([PYTHON, "-m", "services.fusion", f"--{kind}-profile", str(path), "--connect",
                          "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr


def test_an_unknown_profile_name_lists_the_shipped_ones():
    with pytest.raises(profiles.ProfileError, match="imu-6dof-v4"):
        profiles.load("imu", "no-such-imu")


def test_rtk_fixes_are_used_at_their_stated_accuracy():
    gps = GpsPosition("gps_pos")
    rtk = gps.sigma(4, 0.6, [0.01, 0.012, 0.02])
    assert np.allclose(rtk, [0.02, 0.02, 0.02])                    # floor 2 cm, not 0.5 m
    assert gps.correlated(4) < 0.5 <= gps.correlated(1)            # RTK error is close to white
    assert gps.sigma(1, 1.0, None)[0] == pytest.approx(3.0)        # stand-alone: HDOP x UERE
    assert gps.sigma(4, 0.62, None)[0] == pytest.approx(0.093)     # RTK from GGA alone: HDOP x UERE x 0.05
    assert json.loads((profiles.PROFILE_DIR / "gnss-nmea-generic.json").read_text())["kind"] == "gnss"


def test_the_gnss_velocity_sigma_is_hdop_times_the_range_rate_error_and_grows_with_the_bodys_rate():
    generic, rtk = FusionConfig(), FusionConfig(gnss_profile="ublox-rtk")
    assert generic.gps_speed_uere_mps == pytest.approx(0.15) and rtk.gps_speed_uere_mps == pytest.approx(0.05)
    assert generic.gps_lever_m == pytest.approx(0.1) and rtk.gps_lever_m == pytest.approx(0.05)
    vel = GpsVelocity("gps_vel", uere_mps=0.1, lever_m=0.2)
    assert vel.sigma(1.2) == pytest.approx(0.12)
    assert vel.sigma(None) == pytest.approx(0.2)                   # no HDOP: as if 2
    assert vel.sigma(0.3) == pytest.approx(GpsVelocity.MIN_SIGMA_MPS)
    # turning at 2 rad/s, an antenna 0.2 m from the IMU moves 0.4 m/s the IMU does not
    assert vel.sigma(1.2, rate_radps=2.0) == pytest.approx(np.hypot(0.12, 0.4))
    # along the track the speed's sigma, across it the course's too; a worse sky weighs it less
    _, _, good = vel.matrices(np.zeros(3), 1.3, 0.0, hdop=1.0)
    _, _, poor = vel.matrices(np.zeros(3), 1.3, 0.0, hdop=4.0)
    assert good[0, 0] == pytest.approx(0.1 ** 2) and good[1, 1] > good[0, 0]
    assert poor[0, 0] == pytest.approx(16 * good[0, 0])


def test_a_gate_probability_outside_the_chi_square_table_is_refused_at_configuration():
    with pytest.raises(ValueError, match="gps_gate 0.95"):
        FusionConfig(gps_gate=0.95)
