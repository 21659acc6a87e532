"""Pure parsers of the three devices: unit tests and property tests (hypothesis)."""

from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from devices.nmea import NmeaDecoder, NmeaParser
from devices.os5000 import CompassParser, encode as encode_compass, to_fields
from devices.sentences import checked_body, frame, xor_checksum
from devices.sparkfun_6dof import AsciiParser, BinaryParser, encode_ascii, encode_binary
from services.gps_reader.gpsd import GpsdDecoder, parse_time

PROPS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
THESIS = b"$C212.4P2.5R-14.0T28.4Mx107977.90My-79422.00Mz173.27Ax0.045Ay-0.245Az0.977*3A\r\n"


def feed_in_pieces(parser, data: bytes, cuts: list[int]):
    out, last = [], 0
    for cut in sorted(c % (len(data) + 1) for c in cuts):
        out += parser.feed(data[last:cut], 0)
        last = cut
    out += parser.feed(data[last:], 0, final=True)
    return out


# ------------------------------------------------------------------ IMU
channel_values = st.integers(0, 1023)
special = st.sampled_from([0x41, 0x5A, 0x4100 >> 8, 0x15A, 0x241, 0x35A, 0, 1023])
frame_values = st.lists(st.one_of(channel_values, special), min_size=9, max_size=9)


@PROPS
@given(st.binary(max_size=400), st.lists(st.integers(0, 10_000), max_size=6))
def test_imu_parsers_never_raise_on_random_bytes(data, cuts):
    for parser in (BinaryParser(9), BinaryParser(6), AsciiParser(9), AsciiParser(3)):
        for frame in feed_in_pieces(parser, data, cuts):
            assert all(0 <= v <= 1023 for v in frame.values) and 0 <= frame.count < 65536


@PROPS
@given(st.integers(0, 65535), st.lists(frame_values, min_size=1, max_size=12),
       st.lists(st.binary(max_size=30), min_size=13, max_size=13), st.lists(st.integers(0, 10_000), max_size=5),
       st.integers(1, 9), st.booleans())
def test_binary_frames_in_garbage_are_all_recovered(start, values, garbage, cuts, n_channels, drop_some):
    """Every valid frame between runs of garbage (holding A/Z bytes, cut frames, anything) comes out, in order."""
    frames = [((start + i * (2 if drop_some else 1)) % 65536, v[:n_channels]) for i, v in enumerate(values)]
    stream = bytearray(garbage[0])
    for k, (count, vals) in enumerate(frames):
        stream += encode_binary(count, vals) + garbage[k + 1]
    got = [(f.count, list(f.values)) for f in feed_in_pieces(BinaryParser(n_channels), bytes(stream), cuts)]
    expected = [(c, list(v)) for c, v in frames]
    positions = [got.index(e) for e in expected]  # raises if one is missing
    assert positions == sorted(positions)


@PROPS
@given(st.lists(frame_values, min_size=2, max_size=10), st.integers(0, 10_000), st.integers(0, 7))
def test_binary_parser_resyncs_after_truncated_frame_and_flipped_bits(values, where, bit):
    frames = [encode_binary(i, v) for i, v in enumerate(values)]
    k = where % len(frames)
    broken = bytearray(frames[k])
    pos = where % len(broken)
    broken[pos] ^= 1 << bit
    stream = b"".join(frames[:k]) + bytes(broken) + b"".join(frames[k + 1:])
    got = [f.count for f in BinaryParser(9).feed(stream, 0, final=True)]
    others = [i for i in range(len(frames)) if i != k]
    assert all(i in got for i in others)  # every untouched frame survives
    assert len(got) <= len(frames)  # the broken one is dropped, or kept (a flip the framing cannot see)
    if 0 < k < len(frames) - 1:
        # in step and with a frame after it, a corrupted counter never comes out of order
        # (at the very end of a stream nothing tells a flipped counter bit from a device restart)
        assert got == sorted(got)
    cut = b"".join(frames[:k]) + frames[k][:pos] + b"".join(frames[k + 1:])  # truncated frame
    got = [f.count for f in BinaryParser(9).feed(cut, 0, final=True)]
    assert all(i in got for i in others)


def test_binary_parser_counts_reasons():
    p = BinaryParser(9)
    bad = bytearray(encode_binary(1, [1] * 9))
    bad[5] = 0xFF  # a channel of 65 281: out of the ADC's range
    frames = p.feed(encode_binary(0, [0x41] * 9) + bytes(bad) + b"xyz" + encode_binary(2, [0x5A] * 9), 0)
    assert [f.count for f in frames] == [0]  # after a gap the parser looks at the next frame first
    frames += p.feed(b"", 0, final=True)
    assert [f.count for f in frames] == [0, 2]
    assert p.bad["range"] == 1
    assert sum(p.bad.values()) >= 1


def test_binary_parser_frame_time_accounts_for_later_bytes():
    p = BinaryParser(9, byte_ns=1000)
    frames = p.feed(encode_binary(0, [1] * 9) + encode_binary(1, [2] * 9), 10_000_000)
    assert [f.t_rx_ns for f in frames] == [10_000_000 - 22 * 1000, 10_000_000]


# Garbage built from the bytes the framings care about (frame and sentence starts and ends, the
# checksum star, digits, blanks, CR LF) mixed with arbitrary bytes, so that A, Z, $ and * do stand
# between valid frames. At most 20 bytes: a valid 9-channel ASCII frame needs 21 (A, ten decimals
# and their separators, Z), so a garbage run can never hold a valid frame of its own. It can open a
# frame ("A 12 3"): the real frame after it starts with its own A, which cuts the open one, so the
# real frame stays unambiguous; likewise an open "$..." is cut by the next sentence's "$".
framing_garbage = st.lists(st.one_of(st.sampled_from([b"A", b"Z", b"$", b"*", b" ", b"7", b"\r\n"]),
                                     st.binary(max_size=4)), max_size=10).map(lambda parts: b"".join(parts)[:20])


@PROPS
@given(st.integers(0, 65535), st.lists(frame_values, min_size=1, max_size=10),
       st.lists(framing_garbage, min_size=11, max_size=11), st.lists(st.integers(0, 10_000), max_size=5),
       st.sampled_from([" ", "\t", "  "]), st.booleans())
def test_ascii_frames_in_garbage_are_all_recovered(start, values, garbage, cuts, sep, z_space):
    stream = bytearray()
    for k, vals in enumerate(values):
        stream += garbage[k]
        stream += encode_ascii(start + k, vals, sep=sep, z_space=z_space)
    stream += garbage[-1]
    got = [(f.count, list(f.values)) for f in feed_in_pieces(AsciiParser(9), bytes(stream), cuts)]
    assert got[:len(values)] == [((start + k) % 65536, list(v)) for k, v in enumerate(values)]


def test_ascii_parser_formats_and_errors():
    p = AsciiParser(3)
    data = (b"A 1 2 3 4 Z\r\n" b"A5 6 7 8Z\r\n" b"A 9 1024 7 8 Z\r\n" b"A 10 1 2 Z\r\n" b"A 11 1 x 3 Z\r\n"
            b"A 1 2 3 4" b"A 12 0 0 0 Z\r\n")
    frames = p.feed(data, 0)
    assert [(f.count, f.values) for f in frames] == [(1, (2, 3, 4)), (5, (6, 7, 8))]
    frames += p.feed(b"", 0, final=True)  # after a gap the parser looks at the next frame first
    assert [(f.count, f.values) for f in frames] == [(1, (2, 3, 4)), (5, (6, 7, 8)), (12, (0, 0, 0))]
    assert p.bad["range"] == 1 and p.bad["parse"] == 2 and p.bad["framing"] == 1


@PROPS
@given(st.integers(0, 65535), st.integers(1, 8), st.integers(1, 65534), st.lists(st.integers(0, 10_000), max_size=5))
def test_ascii_parser_drops_a_corrupted_counter(start, k, wrong, cuts):
    """ASCII frames have no checksum: a counter that jumps while the next frame continues the
    stream is dropped as ``counter``, never handed to the clock model."""
    counts = [(start + i) % 65536 for i in range(10)]
    sent = list(counts)
    sent[k] = (counts[k] + wrong) % 65536
    stream = b"".join(encode_ascii(c, [512] * 9) for c in sent)
    p = AsciiParser(9)
    got = [f.count for f in feed_in_pieces(p, stream, cuts)]
    assert got == counts[:k] + counts[k + 1:]
    assert p.bad == {"counter": 1}


# ------------------------------------------------------------------ OS5000
def test_thesis_example_parses():
    (s,) = CompassParser().feed(THESIS, 0)
    f = to_fields(s.values)
    assert (f["heading_deg"], f["pitch_deg"], f["roll_deg"], f["temp_c"]) == (212.4, 2.5, -14.0, 28.4)
    assert f["accel_mps2"] == pytest.approx([0.045 * 9.80665, 0.245 * 9.80665, -0.977 * 9.80665])
    assert f["mag_ut"] == pytest.approx([10797.79, 7942.2, -17.327])
    assert to_fields(s.values, mag_units="none")["mag_ut"] is None
    # the axis convention reproduces the compass's own tilt from its accelerometer (bus: x fwd, y right, z down)
    import math
    fx, fy, fz = f["accel_mps2"]
    assert math.degrees(math.atan2(-fy, -fz)) == pytest.approx(-14.0, abs=0.5)
    assert math.degrees(math.atan2(fx, math.hypot(fy, fz))) == pytest.approx(2.5, abs=0.5)


def test_compass_absent_fields_are_none_and_reasons_counted():
    p = CompassParser()
    data = (b"$CP1.5R-2.0*" + b"%02X" % xor_checksum(b"CP1.5R-2.0") + b"\r\n" + THESIS.replace(b"*3A", b"*3B")
            + b"$C212.4P2.5\r\n" + b"$C1.0P?*" + b"%02X" % xor_checksum(b"C1.0P?") + b"\r\n"
            + b"$C400.0*" + b"%02X" % xor_checksum(b"C400.0") + b"\r\n")
    (s,) = p.feed(data, 0)
    f = to_fields(s.values)
    assert f["heading_deg"] is None and f["pitch_deg"] == 1.5 and f["roll_deg"] == -2.0
    assert f["temp_c"] is None and f["mag_ut"] is None and f["accel_mps2"] is None
    assert dict(p.bad) == {"checksum": 1, "no_checksum": 1, "parse": 1, "range": 1}


compass_values = st.fixed_dictionaries({}, optional={
    "heading": st.floats(0, 359.9), "pitch": st.floats(-90, 90), "roll": st.floats(-180, 180),
    "temp": st.floats(-40, 85), "mx": st.floats(-1e5, 1e5), "my": st.floats(-1e5, 1e5),
    "mz": st.floats(-1e5, 1e5), "ax": st.floats(-8, 8), "ay": st.floats(-8, 8), "az": st.floats(-8, 8)})


@PROPS
@given(st.lists(compass_values.filter(bool), min_size=1, max_size=8),
       st.lists(framing_garbage, min_size=9, max_size=9), st.lists(st.integers(0, 10_000), max_size=5))
def test_compass_sentences_in_garbage_are_all_recovered(sentences, garbage, cuts):
    stream = bytearray()
    for k, values in enumerate(sentences):
        stream += garbage[k]
        stream += encode_compass(values)
    stream += garbage[-1]
    got = feed_in_pieces(CompassParser(), bytes(stream), cuts)
    assert len(got) >= len(sentences)
    for s, values in zip(got, sentences):
        assert set(s.values) == set(values)
        for name, v in values.items():
            step = {"m": 0.01, "a": 0.001}.get(name[0], 0.1)  # the digits each field is sent with
            assert s.values[name] == pytest.approx(v, abs=0.51 * step)


@PROPS
@given(st.binary(max_size=300), st.lists(st.integers(0, 10_000), max_size=5))
def test_compass_and_nmea_never_raise(data, cuts):
    feed_in_pieces(CompassParser(), data, cuts)
    feed_in_pieces(NmeaDecoder(), data, cuts)
    GpsdDecoder().feed(data + b"\n", 0)


@PROPS
@given(st.integers(0, len(THESIS) - 3), st.integers(0, 7))
def test_compass_flipped_bit_is_never_accepted_silently(pos, bit):
    broken = bytearray(THESIS)
    broken[pos] ^= 1 << bit
    p = CompassParser()
    got = p.feed(bytes(broken) + THESIS, 0, final=True)
    assert got and got[-1].values["heading"] == 212.4  # the next good sentence is used
    assert len(got) == 1 or got[0].values == got[-1].values  # a flip is caught (checksum) or was harmless


# ------------------------------------------------------------------ NMEA
def sentence(body: str) -> bytes:
    return b"$" + body.encode() + b"*%02X\r\n" % xor_checksum(body.encode())


EPOCH = [
    "GNGGA,101500.00,5217.9400,N,00514.5800,E,1,09,0.9,48.2,M,43.1,M,,",
    "GNGSA,A,3,01,02,03,04,05,06,,,,,,,1.6,0.9,1.3",
    "GNRMC,101500.00,A,5217.9400,N,00514.5800,E,2.0,45.0,010126,,,A",
    "GNVTG,45.0,T,,M,2.0,N,3.7,K,A",
    "GNGST,101500.00,1.2,2.0,1.5,0.0,1.8,1.6,3.1",
]


sentence_bodies = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters="$*"), max_size=80)


@PROPS
@given(sentence_bodies, st.integers(0, 7), st.data())
def test_sentence_framing_round_trips_and_a_flipped_bit_fails_the_checksum(body, bit, data):
    line = frame(body)
    assert line.startswith(b"$") and line.endswith(b"\r\n") and line[-5:-4] == b"*"
    assert checked_body(line[:-2]) == body.encode() == checked_body(line[:-2], strip_checksum=True)
    if body:
        pos = data.draw(st.integers(1, len(body)))
        broken = bytearray(line[:-2])
        broken[pos] ^= 1 << bit
        assert checked_body(bytes(broken)) == "checksum"  # one flipped bit always changes the XOR


def test_checked_body_reasons_and_the_blank_after_the_checksum():
    assert checked_body(b"$GPGGA,1") == "no_checksum"
    assert checked_body(b"$GPGGA,1*ZZ") == "checksum" and checked_body(b"$GPGGA,1*4") == "checksum"
    line = frame("GPGGA,1")[:-2] + b" "
    # NMEA receivers pad after the checksum; the OS5000 does not, and its parser keeps that strict
    assert checked_body(line) == "checksum" and checked_body(line, strip_checksum=True) == b"GPGGA,1"


def test_epoch_assembly_all_fields():
    dec = NmeaDecoder()
    fixes = dec.feed(b"".join(sentence(s) for s in EPOCH), 0, final=True)
    (fix,) = fixes
    f = fix.fields
    assert f["fix"] == 1 and f["lat_deg"] == pytest.approx(52.299) and f["lon_deg"] == pytest.approx(5.243)
    assert f["alt_msl_m"] == 48.2 and f["geoid_sep_m"] == 43.1 and f["num_sats"] == 9 and f["hdop"] == 0.9
    assert f["speed_mps"] == pytest.approx(2.0 * 1852 / 3600) and f["course_deg"] == 45.0
    assert f["pos_std_m"] == [1.8, 1.6, 3.1]
    assert f["sentences"] == ["GNGGA", "GNGSA", "GNRMC", "GNVTG", "GNGST"]
    assert fix.t_utc_ns == 1767262500 * 10**9


def test_epoch_boundaries_learnt_and_missing_date_handled():
    dec = NmeaDecoder()
    out = []
    for second in range(4):
        for body in ("GPGGA,1015%02d.00,5217.9400,N,00514.5800,E,1,09,0.9,48.2,M,43.1,M,," % second,
                     "GPVTG,45.0,T,,M,2.0,N,3.7,K,A"):
            out += dec.feed(sentence(body), 0)
    # after two epochs closed by a time change, the cycle's last sentence (VTG) closes the next one at once
    assert len(out) == 4 and out[-1].tod.second == 3  # the last epoch is out without waiting for the next
    assert [f.fields["speed_mps"] for f in out] == [pytest.approx(3.7 / 3.6)] * 4
    assert all(f.t_utc_ns is None for f in out)  # no RMC/ZDA ever: no date, no time
    gll = dec.feed(sentence("GPGLL,5217.9400,N,00514.5800,E,101600.00,V,N"), 0, final=True)
    assert gll[-1].fields["lat_deg"] is None and gll[-1].fields["fix"] == 0


def test_nmea_bad_sentences_counted_by_reason():
    p = NmeaParser()
    good = sentence(EPOCH[0])
    data = (b"$GPGGA,101500.00,5217.9400,N,00514.5800,E,1,09,0.9,48.2,M,43.1,M,,\r\n"
            + good.replace(good[-4:-2], b"00" if good[-4:-2] != b"00" else b"11")
            + sentence("GPGGA,1015x0.00,5217.9400,N,00514.5800,E,1,09,0.9,48.2,M,43.1,M,,")
            + sentence("GPGSV,1,1,01,01,40,083,46") + b"\x00\xffjunk" + good + b"$GPGGA,1015" + good)
    got = p.feed(data, 0)
    assert len(got) == 2
    assert dict(p.bad) == {"no_checksum": 1, "checksum": 1, "parse": 1, "framing": 2}
    assert p.ignored["GSV"] == 1


def test_any_talker():
    for talker in ("GP", "GN", "GL", "GA", "BD", "GB"):
        p = NmeaParser()
        (s,) = p.feed(sentence(talker + EPOCH[0][2:]), 0)
        assert s.kind == "GGA" and s.talker == talker


@PROPS
@given(st.lists(st.sampled_from(EPOCH), min_size=1, max_size=10), st.binary(max_size=40),
       st.integers(0, 10_000), st.integers(0, 7))
def test_nmea_flipped_bits_never_raise_and_good_sentences_survive(bodies, junk, where, bit):
    lines = [sentence(b) for b in bodies]
    k = where % len(lines)
    broken = bytearray(lines[k])
    broken[where % len(broken)] ^= 1 << bit
    stream = b"".join(lines[:k]) + junk.replace(b"$", b"#") + b"\r\n" + bytes(broken) + b"".join(lines[k + 1:])
    p = NmeaParser()
    got = p.feed(stream, 0, final=True)
    assert len(got) >= len(lines) - 2  # at most the broken sentence and its neighbour (a flipped LF) are lost


def test_gpsd_tpv():
    dec = GpsdDecoder()
    data = (b'{"class":"SKY","hdop":1.2,"satellites":[{"PRN":1,"used":true},{"PRN":2,"used":false}]}\n'
            b'{"class":"GST","time":"2015-04-13T20:26:40.000Z","lat":1.5,"lon":1.2,"alt":3.0}\n'
            b'{"class":"TPV","mode":3,"status":2,"time":"2015-04-13T20:26:40.000Z","lat":44.0,"lon":-121.0,'
            b'"altMSL":1127.7,"geoidSep":-19.6,"speed":0.5,"track":12.0}\n'
            b'{"class":"TPV","mode":1}\n[1,2]\n')
    a, b = dec.feed(data, 7)
    assert a.fields["fix"] == 2 and a.fields["lat_deg"] == 44.0 and a.fields["alt_msl_m"] == 1127.7
    assert a.fields["hdop"] == 1.2 and a.fields["num_sats"] == 1 and a.fields["pos_std_m"] == [1.5, 1.2, 3.0]
    assert a.t_utc_ns == 1428956800 * 10**9 and parse_time("nonsense") is None
    assert b.fields["fix"] == 0 and b.fields["lat_deg"] is None and b.t_utc_ns is None
    assert dec.bad["parse"] == 1


def test_random_garbage_between_corpus_lines_keeps_every_sentence():
    from services.gps_reader.corpus import receiver_lines
    from support import SHARED
    lines = receiver_lines(SHARED / "data" / "gpsd" / "mt3339.log")
    rng = random.Random(3)
    clean = NmeaParser()
    n_clean = len(clean.feed(b"".join(lines), 0, final=True))
    noisy = bytearray()
    for line in lines:
        noisy += bytes(rng.choice(b"AZ*,\x00\xff\r\n#abc") for _ in range(rng.randint(0, 8))) + b"\n" + line
    dirty = NmeaParser()
    assert len(dirty.feed(bytes(noisy), 0, final=True)) == n_clean


def test_absurd_position_is_dropped_and_counted():
    dec = NmeaDecoder()
    (fix,) = dec.feed(sentence("GPGGA,101500.00,9500.0000,N,00514.5800,E,1,09,0.9,48.2,M,43.1,M,,"), 0, final=True)
    assert fix.fields["lat_deg"] is None and fix.fields["lon_deg"] is None
    assert dec.assembler.range_errors == 1


GOOD_GGA = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
GOOD_RMC = "GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"


@pytest.mark.parametrize("bodies, nil", [
    ([GOOD_GGA.replace(",0.9,", ",-5,"), GOOD_RMC], "hdop"),
    ([GOOD_GGA.replace(",545.4,", ",1e300,"), GOOD_RMC], "alt_msl_m"),
    ([GOOD_GGA.replace(",46.9,", ",-4690,"), GOOD_RMC], "geoid_sep_m"),
    ([GOOD_GGA, GOOD_RMC.replace(",084.4,", ",999.4,")], "course_deg"),
    ([GOOD_GGA, GOOD_RMC.replace(",084.4,", ",-84.4,")], "course_deg"),
    ([GOOD_GGA, GOOD_RMC.replace(",022.4,", ",-22.4,")], "speed_mps"),
])
def test_impossible_field_is_nil_and_counted_the_position_kept(bodies, nil):
    """A valid checksum does not make a value sensible: the field alone is lost, and counted."""
    dec = NmeaDecoder()
    (fix,) = dec.feed(b"".join(sentence(b) for b in bodies), 0, final=True)
    assert fix.fields[nil] is None and dec.assembler.range_errors == 1
    assert fix.fields["fix"] == 1 and fix.fields["lat_deg"] == pytest.approx(48.1173)
    assert fix.fields["lon_deg"] == pytest.approx(11.5166666667)


@pytest.mark.parametrize("gga", [
    GOOD_GGA.replace("4807.038", "4899.999"),  # 99 minutes
    GOOD_GGA.replace("01131.000", "01160.000"),  # 60 minutes
    GOOD_GGA.replace(",N,", ",X,"), GOOD_GGA.replace(",E,", ",Q,"),  # no such hemisphere
    GOOD_GGA.replace(",E,1,", ",E,-1,"), GOOD_GGA.replace(",E,1,", ",E,12,"),  # no such quality
])
def test_impossible_position_gives_no_position_and_is_counted(gga):
    dec = NmeaDecoder()
    (alone,) = dec.feed(sentence(gga), 0, final=True)
    assert alone.fields["lat_deg"] is None and alone.fields["lon_deg"] is None and alone.fields["fix"] == 0
    assert dec.assembler.range_errors == 1
    dec = NmeaDecoder()  # the RMC of the same epoch still gives the position, and the fix its quality
    (fix,) = dec.feed(sentence(gga) + sentence(GOOD_RMC), 0, final=True)
    assert fix.fields["lat_deg"] == pytest.approx(48.1173) and fix.fields["fix"] == 1
    assert dec.assembler.range_errors == 1


def test_gpsd_impossible_field_is_nil_and_counted_the_position_kept():
    dec = GpsdDecoder()
    data = (b'{"class":"SKY","hdop":-3.0,"uSat":7}\n'
            b'{"class":"TPV","mode":3,"time":"2015-04-13T20:26:40.000Z","lat":44.0,"lon":-121.0,'
            b'"altMSL":1e300,"speed":0.5,"track":-720.0}\n')
    (fix,) = dec.feed(data, 0)
    f = fix.fields
    assert f["alt_msl_m"] is None and f["course_deg"] is None and f["hdop"] is None
    assert f["lat_deg"] == 44.0 and f["lon_deg"] == -121.0 and f["fix"] == 1 and f["num_sats"] == 7
    assert f["speed_mps"] == 0.5 and dec.bad["range"] == 3


def test_a_date_no_receiver_means_is_no_date_and_a_huge_satellite_count_no_count():
    """A ZDA's two-digit year (94 AD), gpsd's year 1 and a satellite count beyond 64 bits would make
    a fix the bus cannot carry (or a t_utc_ns before 1970): each is nil and counted, the position
    kept, and the fix encodes."""
    from bus_schema import GpsFix, codec

    def encodes(fix):
        codec.encode(GpsFix(v=1, unit="u", src="s", seq=0, t_ns=1, t_rx_ns=1, t_utc_ns=fix.t_utc_ns, **fix.fields))

    dec = NmeaDecoder()
    zda = "GPZDA,123519.00,23,03,94,00,00"
    (fix,) = dec.feed(sentence(GOOD_GGA.replace(",08,", ",99999999999999999999999,")) + sentence(zda), 0, final=True)
    f = fix.fields
    assert f["num_sats"] is None and fix.t_utc_ns is None and dec.assembler.range_errors == 2
    assert f["lat_deg"] == pytest.approx(48.1173) and f["fix"] == 1
    encodes(fix)
    dec = GpsdDecoder()
    data = (b'{"class":"SKY","hdop":0.9,"uSat":1000000000000000000000000000000}\n'
            b'{"class":"TPV","mode":3,"time":"0001-01-01T00:00:00Z","lat":44.0,"lon":-121.0,"altMSL":10.0}\n')
    (fix,) = dec.feed(data, 0)
    f = fix.fields
    assert f["num_sats"] is None and fix.t_utc_ns is None and dec.bad["range"] == 2
    assert f["lat_deg"] == 44.0 and f["fix"] == 1
    encodes(fix)


def test_reset_drops_the_unfinished_frame_and_closes_the_epoch():
    """What the readers do when the port is reopened: nothing of the old connection joins the new one's bytes."""
    dec = NmeaDecoder()
    assert dec.feed(sentence(GOOD_GGA) + sentence(GOOD_RMC)[:20], 0) == []
    (fix,) = dec.reset()  # the open epoch is published as it stands
    assert fix.fields["sentences"] == ["GPGGA"] and dec.parser.bad["framing"] == 1
    assert dec.feed(sentence(GOOD_RMC)[20:] + sentence(GOOD_RMC), 0, final=True)[0].fields["sentences"] == ["GPRMC"]
    compass = CompassParser()
    compass.feed(THESIS[:30], 0)
    compass.reset()
    assert compass.feed(THESIS[30:], 0) == [] and compass.bad["framing"] == 2  # the half, then the other half
    imu = BinaryParser(9)
    imu.feed(encode_binary(0, [1] * 9) + encode_binary(1, [1] * 9) + encode_binary(2, [100] * 9)[:10], 0)
    imu.reset()
    assert imu.last_count is None and imu.bad["framing"] == 1
    assert [f.count for f in imu.feed(encode_binary(7, [900] * 9)[10:] + encode_binary(8, [900] * 9), 0, final=True)] == [8]
