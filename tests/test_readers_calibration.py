"""IMU calibration: hand-computed conversions, axis-mapping handedness, and the checks of the file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.sparkfun_6dof import Calibration, CalibrationError

G = 9.80665  # written out on purpose: the test must not take the constant from the code under test
COUNTS_PER_V = 1023 / 3.3  # = 310 exactly: the 10-bit ADC at 3.3 V
ACCEL_ZERO_COUNTS = (1.6 * 310, 1.55 * 310, 1.64 * 310)  # the thesis's zero levels: 496, 480.5, 508.4
GYRO_ZERO_COUNTS = (1.73 * 310, 1.485 * 310, 1.7 * 310)
ONE_G_COUNTS = 0.8 * 310  # 1.5 g range: 0.8 V/g -> 248 counts


def test_accel_hand_computed_values():
    """Sensor x forward, y left, z up (right-handed) -> body x forward, y right, z down."""
    cal = Calibration()
    assert COUNTS_PER_V == pytest.approx(310.0) and ONE_G_COUNTS == pytest.approx(248.0)
    zero = np.array(ACCEL_ZERO_COUNTS)
    assert cal.accel_mps2(zero) == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert cal.accel_mps2(zero + [ONE_G_COUNTS, 0, 0]) == pytest.approx([G, 0.0, 0.0], abs=1e-9)
    assert cal.accel_mps2(zero + [0, ONE_G_COUNTS, 0]) == pytest.approx([0.0, -G, 0.0], abs=1e-9)  # left = -right
    # at rest and level the upward sensor axis reads +1 g: body specific force [0, 0, -g]
    assert cal.accel_mps2(zero + [0, 0, ONE_G_COUNTS]) == pytest.approx([0.0, 0.0, -G], abs=1e-9)
    # integer counts as the board sends them: 496 + 248 = 744 on x is exactly +1 g
    assert cal.accel_mps2([744, 480.5, 508.4])[0] == pytest.approx(G, abs=1e-9)


def test_gyro_handedness_of_the_default_mapping():
    """Yaw right and pitch up are positive rotations in FRD; a right-handed FLU sensor sees them negative."""
    cal = Calibration()
    assert np.linalg.det(cal.mat_bs_gyro) == pytest.approx(1.0)  # a rotation, not a reflection
    assert np.linalg.det(cal.mat_bs_accel) == pytest.approx(1.0)
    ten_counts_dps = 10 / 310 / 0.002  # 10 counts below zero rate: 16.13 deg/s
    zero = np.array(GYRO_ZERO_COUNTS)
    # yaw right = clockwise seen from above = negative rate about the sensor's z (up)
    assert cal.gyro_radps(zero - [0, 0, 10]) == pytest.approx([0, 0, math.radians(ten_counts_dps)], abs=1e-9)
    # nose up = negative rate about the sensor's y (left), positive about body y (right)
    assert cal.gyro_radps(zero - [0, 10, 0]) == pytest.approx([0, math.radians(ten_counts_dps), 0], abs=1e-9)
    # roll right = positive about forward in both
    assert cal.gyro_radps(zero + [10, 0, 0]) == pytest.approx([math.radians(ten_counts_dps), 0, 0], abs=1e-9)


def test_a_body_yaw_right_through_the_counts_gives_positive_gyro_z():
    cal = Calibration()
    omega_b = np.radians([0.0, 0.0, 30.0])
    counts = cal.gyro_counts(omega_b)
    assert counts[2] < GYRO_ZERO_COUNTS[2]  # the upward sensor axis sees a negative rate
    assert cal.gyro_radps(counts)[2] > 0
    assert cal.accel_mps2(cal.accel_counts([0.0, 0.0, -G])) == pytest.approx([0.0, 0.0, -G], abs=0.05)


@pytest.mark.parametrize("axes", [["+x", "+y", "-z"], ["+y", "+x", "+z"], ["-x", "+y", "+z"]])
def test_a_reflection_is_refused_unless_allowed(axes):
    with pytest.raises(CalibrationError, match="reflection"):
        Calibration.from_dict({"axes": axes})
    with pytest.raises(CalibrationError, match="reflection"):
        Calibration.from_dict({"gyro_axes": axes})
    cal = Calibration.from_dict({"axes": axes, "gyro_axes": axes, "allow_reflection": True})
    assert np.linalg.det(cal.mat_bs_accel) == pytest.approx(-1.0)


@pytest.mark.parametrize("data, key", [
    ({"accel_range_g": "abc"}, "accel_range_g"),
    ({"accel_range_g": None}, "accel_range_g"),
    ({"accel_range_g": 3.0}, "accel_range_g"),
    ({"accel_range_g": True}, "accel_range_g"),
    ({"accel_zero_v": 5}, "accel_zero_v"),
    ({"accel_zero_v": ["a", "b", "c"]}, "accel_zero_v"),
    ({"accel_zero_v": [1.6, 1.6]}, "accel_zero_v"),
    ({"gyro_zero_v": [1.6, 1.6, 9.0]}, "gyro_zero_v"),
    ({"mag_zero_v": "1.6"}, "mag_zero_v"),
    ({"axes": ["+x", "+y"]}, "axes"),
    ({"axes": ["+x", "-y", "-z", "+x"]}, "axes"),
    ({"axes": "+x-y-z"}, "axes"),
    ({"axes": ["+x", "-x", "-z"]}, "axes"),
    ({"gyro_axes": [1, 2, 3]}, "gyro_axes"),
    ({"gyro_v_per_dps": 0}, "gyro_v_per_dps"),
    ({"gyro_v_per_dps": -0.002}, "gyro_v_per_dps"),
    ({"gyro_v_per_dps": "x"}, "gyro_v_per_dps"),
    ({"mag_ut_per_v": "x"}, "mag_ut_per_v"),
    ({"mag_ut_per_v": 0.0}, "mag_ut_per_v"),
    ({"mag_ut_per_v": float("inf")}, "mag_ut_per_v"),
    ({"active": "accel_x"}, "active"),
    ({"active": [1, 2]}, "active"),
    ({"allow_reflection": "yes"}, "allow_reflection"),
    ({"bogus": 1}, "bogus"),
])
def test_bad_calibration_values_are_one_line_errors_naming_the_key(data, key):
    with pytest.raises(CalibrationError) as info:
        Calibration.from_dict(data)
    message = str(info.value)
    assert key in message and "\n" not in message


def test_calibration_file_round_trips_and_keeps_defaults(tmp_path):
    cal = Calibration(accel_range_g=4.0, gyro_v_per_dps=0.0021, axes=("-y", "-x", "-z"))
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(cal.to_dict()))
    assert Calibration.load(path) == cal
    path.write_text(json.dumps({"accel_range_g": 2}))
    assert Calibration.load(path) == Calibration(accel_range_g=2.0)


json_values = st.recursive(st.none() | st.booleans() | st.integers(-10, 10) | st.floats(allow_nan=True)
                           | st.text(max_size=4) | st.sampled_from(["+x", "-y", "-z", "+z"]),
                           lambda inner: st.lists(inner, max_size=4), max_leaves=6)
keys = st.sampled_from(["accel_zero_v", "gyro_zero_v", "mag_zero_v", "accel_range_g", "gyro_v_per_dps",
                        "mag_ut_per_v", "axes", "gyro_axes", "active", "allow_reflection"])


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(keys, json_values, max_size=4))
def test_any_json_calibration_is_accepted_or_a_calibration_error(data):
    try:
        cal = Calibration.from_dict(data)
    except CalibrationError as exc:
        assert "\n" not in str(exc)
        return
    # what is accepted converts: finite, right-handed unless explicitly allowed
    assert all(math.isfinite(v) for v in cal.accel_mps2([512, 512, 512]))
    assert all(math.isfinite(v) for v in cal.gyro_radps([512, 512, 512]))
    assert all(math.isfinite(v) for v in cal.mag_ut([512, 512, 512]))
    assert cal.gyro_v_per_dps > 0 and cal.mag_ut_per_v > 0
    if not cal.allow_reflection:
        assert np.linalg.det(cal.mat_bs_gyro) > 0 and np.linalg.det(cal.mat_bs_accel) > 0


def test_the_shipped_example_calibration_is_every_key_at_its_default():
    """config/imu-calibration.example.json, the file a new board's calibration starts from, names
    every key and holds the defaults: a default that changes must change the example too."""
    import dataclasses
    import json

    from devices.sparkfun_6dof import Calibration
    from support import ROOT

    path = ROOT / "config" / "imu-calibration.example.json"
    keys = {f.name for f in dataclasses.fields(Calibration) if f.init} - {"allow_reflection"}
    assert set(json.loads(path.read_text())) == keys
    assert Calibration.load(path) == Calibration()
