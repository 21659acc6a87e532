"""Byte-exact emitters: 6DOF v4 binary and ASCII frames, OS5000 $C sentences, NMEA via pynmeagps."""

import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pynmeagps import NMEAReader

from devices.sentences import checksum_hex, xor_checksum
from simulator import emitters


def test_binary_frame_layout():
    frame = emitters.imu_binary_frame(0x1234, [1, 2, 3, 1023, 512, 0, 7, 8, 9])
    assert len(frame) == 22
    assert frame[0:1] == b"A" and frame[-1:] == b"Z"
    assert struct.unpack(">H9H", frame[1:21]) == (0x1234, 1, 2, 3, 1023, 512, 0, 7, 8, 9)


@given(st.lists(st.tuples(st.integers(0, 70000), st.lists(st.integers(0, 1023), min_size=6, max_size=6)),
                min_size=1, max_size=20))
def test_binary_frames_vectorised_equal_one_by_one(rows):
    count = np.array([r[0] for r in rows])
    counts = np.array([r[1] for r in rows])
    block = emitters.imu_binary_frames(count, counts)
    assert block.shape == (len(rows), 16)
    for (c, values), row in zip(rows, block):
        assert bytes(row) == b"A" + struct.pack(">H6H", c % 65536, *values) + b"Z"


def test_ascii_frame():
    assert emitters.imu_ascii_frame(65536 + 5, [1, 22, 333]) == b"A 5 1 22 333 Z\r\n"
    frame = emitters.imu_ascii_frame(7, list(range(9)))
    assert frame.startswith(b"A 7 0 1 2") and frame.endswith(b"8 Z\r\n")


def test_os5000_checksum_reproduces_the_thesis_example():
    sentence = emitters.os5000_sentence(212.4, 2.5, -14.0, 28.4, (107977.90, -79422.00, 173.27),
                                        (0.045, -0.245, 0.977))
    assert sentence == b"$C212.4P2.5R-14.0T28.4Mx107977.90My-79422.00Mz173.27Ax0.045Ay-0.245Az0.977*3A\r\n"
    assert emitters.os5000_sentence(320.5, 0.2, -18.3, 19.0) == b"$C320.5P0.2R-18.3T19.0*3C\r\n"  # manual's 2nd


def test_os5000_fields_may_be_absent():
    assert emitters.os5000_sentence(10.0, None, None, None).startswith(b"$C10.0*")


FIX = dict(lat_deg=52.2995123, lon_deg=-5.2437456, alt_msl_m=1.23, geoid_sep_m=47.0, num_sats=9, hdop=1.1,
           pdop=1.8, vdop=1.4, speed_mps=1.4, course_deg=123.45, svs=[3, 5, 7, 12, 21],
           std_lat_m=3.2, std_lon_m=3.3, std_alt_m=5.0, range_rms_m=2.2)


def test_nmea_epoch_parses_back_with_valid_checksums():
    sentences = emitters.nmea_epoch("GP", 1767268800_000000000, FIX, gst=True)
    parsed = [NMEAReader.parse(s, validate=1) for s in sentences]  # validate=1: checksum checked
    assert [m.msgID for m in parsed] == ["GGA", "RMC", "GSA", "VTG", "GST"]
    assert all(s.startswith(b"$GP") and s.endswith(b"\r\n") for s in sentences)
    gga, rmc, gsa, vtg, gst = parsed
    assert gga.lat == pytest.approx(FIX["lat_deg"], abs=1e-6) and gga.lon == pytest.approx(FIX["lon_deg"], abs=1e-6)
    assert gga.quality == 1 and gga.numSV == 9 and gga.HDOP == 1.1
    assert rmc.status == "A" and rmc.spd * emitters.MPS_PER_KNOT == pytest.approx(1.4, abs=1e-3)
    assert rmc.cog == 123.5 and vtg.cogt == 123.5
    assert gsa.navMode == 3 and gsa.svid_05 == 21 and gsa.svid_06 == ""
    assert (gst.stdLat, gst.stdLong, gst.stdAlt) == (3.2, 3.3, 5.0)
    assert str(gga.time) == "12:00:00" and str(rmc.date) == "2026-01-01"


def test_nmea_no_fix_and_other_talker():
    sentences = emitters.nmea_epoch("GN", 1767268801_000000000, None, gst=True)
    parsed = [NMEAReader.parse(s, validate=1) for s in sentences]
    assert [m.msgID for m in parsed] == ["GGA", "RMC", "GSA", "VTG"]
    assert all(s.startswith(b"$GN") for s in sentences)
    assert parsed[0].quality == 0 and parsed[0].lat == "" and parsed[1].status == "V"


def test_xor_checksum():
    assert checksum_hex("GPGGA,") == "{:02X}".format(
        ord("G") ^ ord("P") ^ ord("G") ^ ord("G") ^ ord("A") ^ ord(","))
    assert xor_checksum(b"GPGGA,") == ord("G") ^ ord("P") ^ ord("G") ^ ord("G") ^ ord("A") ^ ord(",")
