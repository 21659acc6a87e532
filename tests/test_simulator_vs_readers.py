"""The batch messages are what the readers' own parsers make of the simulated bytes.

Batch mode does not emit-then-parse (for speed); this test feeds the same
simulation's bytes through imu_reader's, compass_reader's and gps_reader's
pure parsers and checks the values agree field by field.
"""

import msgspec
import numpy as np
import pytest

from devices.nmea import EpochAssembler, NmeaParser
from devices.os5000 import CompassParser, to_fields
from devices.sparkfun_6dof import make_parser
from services.imu_reader.cli import ImuConverter
from simulator import batch, devices, scenario


@pytest.fixture(scope="module")
def sim():
    return devices.simulate(scenario.load("test4"), 8, duration_s=130.0)  # good GPS, then the door, then none


@pytest.fixture(scope="module")
def published(sim):
    out = {"imu": [], "compass": [], "gps": []}
    for topic, msg in batch.messages(sim):
        kind = topic.rsplit("/", 1)[-1]
        if kind in out:
            out[kind].append(msg)
    return out


def test_imu_reader_parses_the_same_samples(sim, published):
    parser = make_parser("binary", len(sim.imu.calibration.active))
    conv = ImuConverter(sim.imu.calibration)
    frames = []
    for chunk in sim.imu.frames():
        frames.extend(parser.feed(chunk))
    frames.extend(parser.feed(b"", final=True))
    assert len(frames) == len(published["imu"])
    for frame, msg in zip(frames[::7], published["imu"][::7]):
        fields = conv.fields(frame)
        assert fields["count"] == msg.count and fields["raw"] == msg.raw
        assert fields["accel_mps2"] == msg.accel_mps2 and fields["gyro_radps"] == msg.gyro_radps
        assert fields["mag_ut"] == msg.mag_ut


def test_compass_reader_parses_the_same_values(sim, published):
    parser = CompassParser()
    got = []
    for s in sim.compass.sentences:
        got.extend(parser.feed(s))
    assert len(got) == len(published["compass"])
    for sentence, msg in zip(got, published["compass"]):
        fields = to_fields(sentence.values)
        for name in ("heading_deg", "pitch_deg", "roll_deg", "temp_c", "true_north"):
            assert fields[name] == getattr(msg, name)
        assert fields["mag_ut"] == pytest.approx(msg.mag_ut, abs=1e-12)
        assert fields["accel_mps2"] == pytest.approx(msg.accel_mps2, abs=1e-12)


def test_gps_reader_assembles_the_same_fixes(sim, published):
    parser, assembler = NmeaParser(), EpochAssembler()
    fixes = []
    for ep in sim.gps:
        for s in ep.sentences:
            for sentence in parser.feed(s):
                fixes.extend(assembler.push(sentence))
    fixes.extend(assembler.flush())
    assert len(fixes) == len(published["gps"])
    assert {m.fix for m in published["gps"]} == {0, 1}
    for fix, msg in zip(fixes, published["gps"]):
        assert fix.t_utc_ns == msg.t_utc_ns
        for name, value in fix.fields.items():
            assert getattr(msg, name) == (pytest.approx(value, abs=1e-12) if isinstance(value, float) else value), name
    assert np.isfinite([m.lat_deg for m in published["gps"] if m.fix]).all()


def test_ascii_frames_with_drops_and_partial_channels():
    import dataclasses
    sc = scenario.load("demo")
    active = ("accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z")
    sc = dataclasses.replace(sc, imu=msgspec.structs.replace(sc.imu, format="ascii", drop_rate=0.03, active=active))
    sim = devices.simulate(sc, 5, duration_s=20.0)
    frames = sim.imu.frames()
    assert all(f.startswith(b"A ") and f.endswith(b" Z\r\n") and len(f.split()) == 2 + 6 + 1 for f in frames)
    parser = make_parser("ascii", 6)
    got = []
    for chunk in frames:
        got.extend(parser.feed(chunk))
    got.extend(parser.feed(b"", final=True))
    msgs = [m for t, m in batch.messages(sim) if t.endswith("sensor/imu")]
    assert len(got) == len(msgs) == int(sim.imu.sent.sum())
    assert [f.count for f in got] == [m.count for m in msgs]
    assert all(m.mag_ut is None and len(m.raw) == 6 for m in msgs)
    gaps = np.diff([m.count for m in msgs]) % 65536
    assert (gaps > 1).sum() == pytest.approx(0.03 * len(msgs), abs=15)
    conv = ImuConverter(sim.imu.calibration)
    for frame, msg in zip(got[::11], msgs[::11]):
        fields = conv.fields(frame)
        assert fields["accel_mps2"] == msg.accel_mps2 and fields["gyro_radps"] == msg.gyro_radps
