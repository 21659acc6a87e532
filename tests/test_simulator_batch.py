"""Batch mode: the MCAP reads back, every message decodes, rates and metadata match the scenario."""

import json
from collections import Counter

import numpy as np
import pytest

from bus_schema.mcap import iter_records, read_metadata, topics
from devices.sparkfun_6dof import Calibration
from simulator import scenario
from simulator.batch import write_batch


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    return write_batch("demo", 3, tmp_path_factory.mktemp("batch"), raw=True)


def test_file_name_and_channels(demo_file):
    assert demo_file.name == "demo-s3.mcap"
    assert topics(demo_file) == {
        "d2s2/unit1/sensor/imu": "ImuSample", "d2s2/unit1/sensor/compass": "CompassSample",
        "d2s2/unit1/sensor/gps": "GpsFix", "d2s2/unit1/truth": "Truth",
        "d2s2/unit1/raw/imu": "RawChunk", "d2s2/unit1/raw/compass": "RawChunk", "d2s2/unit1/raw/gps": "RawChunk"}


def test_every_message_decodes_and_rates_match(demo_file):
    sc = scenario.load("demo")
    counts, last_t, seqs = Counter(), {}, {}
    imu_counts = []
    for rec in iter_records(demo_file):
        msg = rec.decode()
        counts[rec.topic] += 1
        assert rec.log_time_ns == msg.t_ns
        assert last_t.get(rec.topic, 0) <= msg.t_ns
        last_t[rec.topic] = msg.t_ns
        assert msg.seq == seqs.get(rec.topic, -1) + 1
        seqs[rec.topic] = msg.seq
        if rec.topic.endswith("sensor/imu"):
            imu_counts.append(msg.count)
            assert msg.t_rx_ns > msg.t_ns
    span = sc.duration_s
    rate = sc.imu.rate_hz * (1 + sc.imu.clock_ppm * 1e-6)
    assert counts["d2s2/unit1/sensor/imu"] == pytest.approx(rate * span, abs=2)
    assert counts["d2s2/unit1/sensor/compass"] == pytest.approx(sc.compass.rate_hz * span, abs=2)
    assert counts["d2s2/unit1/sensor/gps"] == pytest.approx(span, abs=2)
    assert counts["d2s2/unit1/truth"] == pytest.approx(10 * span, abs=2)
    # the counter wraps at 65536 and never skips (no drops configured)
    steps = np.diff(np.array(imu_counts)) % 65536
    assert set(steps.tolist()) == {1}
    assert 0 in imu_counts and 65535 in imu_counts


def test_imu_values_are_the_readers_conversion_of_the_raw_counts(demo_file):
    cal = Calibration.from_dict(json.loads(read_metadata(demo_file)["device"][0]["calibration"]))
    n = 0
    for rec in iter_records(demo_file, topics=["d2s2/unit1/sensor/imu"]):
        msg = rec.decode()
        raw = np.array(msg.raw)
        assert msg.mag_ut == cal.mag_ut(raw[0:3]).tolist()
        assert msg.accel_mps2 == cal.accel_mps2(raw[3:6]).tolist()
        assert msg.gyro_radps == cal.gyro_radps(raw[6:9]).tolist()
        n += 1
        if n > 500:
            break


def test_gps_fix_absent_indoors_and_metadata_windows(demo_file):
    meta = read_metadata(demo_file)
    assert set(meta) == {"session", "device", "scenario"}
    assert meta["session"][0]["scenario"] == "demo" and meta["session"][0]["seed"] == "3"
    assert [d["device"] for d in meta["device"]] == ["imu", "compass", "gps"]
    windows = json.loads(meta["scenario"][0]["gps_windows"])
    assert [w["condition"] for w in windows] == ["good", "absent"]
    boundary = windows[0]["end_ns"]
    for rec in iter_records(demo_file, topics=["d2s2/unit1/sensor/gps"]):
        msg = rec.decode()
        if msg.t_ns < boundary:
            assert msg.fix == 1 and msg.lat_deg is not None and msg.pos_std_m == [3.0, 3.0, 5.0]
            assert msg.sentences == ["GPGGA", "GPRMC", "GPGSA", "GPVTG", "GPGST"]
        else:
            assert msg.fix == 0 and msg.lat_deg is None and msg.speed_mps is None


def test_deterministic(tmp_path):
    a = write_batch("demo", 5, tmp_path / "a", duration_s=20)
    b = write_batch("demo", 5, tmp_path / "b", duration_s=20)
    c = write_batch("demo", 6, tmp_path / "c", duration_s=20)
    data = lambda p: [r.data for r in iter_records(p)]  # noqa: E731
    assert data(a) == data(b)
    assert data(a) != data(c)


def test_without_gst_the_fix_has_no_std_and_other_prefix_unit(tmp_path):
    from importlib import resources
    data = json.loads((resources.files("simulator") / "scenarios" / "demo.json").read_text())
    data["name"] = "nogst"
    data["gps"]["gst"] = False
    data["gps"]["talker"] = "GN"
    path = tmp_path / "nogst.json"
    path.write_text(json.dumps(data))
    out = write_batch(str(path), 1, tmp_path, duration_s=10, prefix="team/a", unit="u7")
    assert out.name == "nogst-s1.mcap"
    fixes = [r.decode() for r in iter_records(out, topics=["team/a/u7/sensor/gps"])]
    assert len(fixes) == 11 and all(f.unit == "u7" for f in fixes)
    assert all(f.pos_std_m is None and f.sentences == ["GNGGA", "GNRMC", "GNGSA", "GNVTG"] for f in fixes)
    assert set(topics(out)) == {"team/a/u7/sensor/imu", "team/a/u7/sensor/compass", "team/a/u7/sensor/gps",
                                "team/a/u7/truth"}
