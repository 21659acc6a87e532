"""The readers' parsers read the simulator's emitters byte for byte (both ways of a device's format)."""

from __future__ import annotations

import numpy as np
import pytest

from devices.nmea import NmeaDecoder
from devices.os5000 import CompassParser, to_fields
from devices.sparkfun_6dof import AsciiParser, BinaryParser
from simulator import emitters

T_UTC_NS = 1_767_270_600_000_000_000  # 2026-01-01T12:30:00Z


@pytest.mark.parametrize("n_channels", [9, 6, 3])
def test_imu_frames_from_the_emitter(n_channels):
    rng = np.random.default_rng(0)
    count = (65500 + np.arange(100)) & 0xFFFF
    counts = rng.integers(0, 1024, (100, n_channels))
    counts[::7] = 0x41  # bytes equal to 'A' and 'Z' inside the data
    counts[3::7] = 0x5A
    binary = emitters.imu_binary_frames(count, counts).tobytes()
    ascii_ = b"".join(emitters.imu_ascii_frames(count, counts))
    for parser, data in ((BinaryParser(n_channels), binary), (AsciiParser(n_channels), ascii_)):
        frames = parser.feed(data, 0, final=True)
        assert [f.count for f in frames] == count.tolist()
        assert [list(f.values) for f in frames] == counts.tolist()
        assert not parser.bad


def test_os5000_from_the_emitter():
    data = (emitters.os5000_sentence(212.4, 2.5, -14.0, 28.4, [480.1, -20.5, 400.0], [0.045, -0.245, 0.977])
            + emitters.os5000_sentence(None, 1.0, None, None))
    a, b = CompassParser().feed(data, 0)
    f = to_fields(a.values)
    assert f["heading_deg"] == 212.4 and f["mag_ut"] == pytest.approx([48.01, 2.05, -40.0])
    g = to_fields(b.values)
    assert g["heading_deg"] is None and g["pitch_deg"] == 1.0 and g["roll_deg"] is None


def test_nmea_epochs_from_the_emitter():
    fix = dict(lat_deg=52.2991234, lon_deg=-5.2431234, alt_msl_m=1.5, geoid_sep_m=47.0, num_sats=8, hdop=0.9,
               pdop=1.5, vdop=1.2, speed_mps=1.4, course_deg=45.0, svs=[1, 2, 3, 4, 5, 6, 7, 8], std_lat_m=2.1,
               std_lon_m=1.9, std_alt_m=3.5, range_rms_m=2.0)
    data = b"".join(b"".join(emitters.nmea_epoch("GN", T_UTC_NS + k * 10**9, fix if k != 2 else None, gst=True))
                    for k in range(4))
    fixes = NmeaDecoder().feed(data, 0, final=True)
    assert [f.t_utc_ns for f in fixes] == [T_UTC_NS + k * 10**9 for k in range(4)]
    good = fixes[0].fields
    assert good["fix"] == 1 and abs(good["lat_deg"] - 52.2991234) < 1e-6 and abs(good["lon_deg"] + 5.2431234) < 1e-6
    assert good["speed_mps"] == pytest.approx(1.4, abs=1e-3) and good["pos_std_m"] == [2.1, 1.9, 3.5]
    none = fixes[2].fields
    assert none["fix"] == 0 and none["lat_deg"] is None and none["speed_mps"] is None and none["hdop"] is None
