"""bus_schema.mcap's one read path against the mcap library's own reader, and its checked open."""

from __future__ import annotations

import random

import pytest
from mcap.reader import make_reader

from bus_schema import codec, keys, mcap
from bus_schema.messages import ImuSample

IMU, GPS = "d2s2/unit1/sensor/imu", "d2s2/unit1/sensor/gps"


def _imu(seq: int, t_ns: int) -> ImuSample:
    return ImuSample(v=1, unit="unit1", src="imu-test", seq=seq, t_ns=t_ns, t_rx_ns=t_ns, count=seq % 65536,
                     accel_mps2=[0.0, 0.0, -9.8], gyro_radps=[0.0, 0.0, 0.0], mag_ut=None, raw=None, temp_c=None)


def _write(path, n=3000, compression="zstd", close=True):
    """Messages whose log times jump back and forth (late GPS, ties), in many small chunks that overlap;
    plus a channel under a foreign schema name and a channel that is not msgpack."""
    rng = random.Random(4)
    writer = mcap.BusMcapWriter(path, chunk_size=2048, compression=compression)
    foreign = writer.register_channel("d2s2/unit1/sensor/compass", "msgpack",
                                      writer.register_schema("other.Compass", "jsonschema", b"{}"))
    junk = writer.register_channel(IMU, "json", 0)
    for seq in range(n):
        t = 1_000_000_000 + seq * 10_000_000 - rng.choice([0, 0, 0, 150_000_000, 10_000_000])
        writer.write(IMU if seq % 5 else GPS, _imu(seq, t))  # GPS carries an ImuSample: the reader does not decode
        if seq % 97 == 0:
            writer.write_channel(foreign, codec.encode(_imu(seq, t)), log_time_ns=t, publish_time_ns=t + 1,
                                 sequence=seq)
            writer.write_channel(junk, b"{}", log_time_ns=t, publish_time_ns=t, sequence=seq)
    if close:
        writer.close()
    else:
        writer.flush()
    return writer


def _library(path, log_time_order: bool, topics=None):
    with open(path, "rb") as stream:
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in make_reader(stream).iter_messages(topics=topics, log_time_order=log_time_order)
                if c.message_encoding == "msgpack"]


def _ours(path, log_time_order: bool, topics=None):
    return [(r.topic, r.log_time_ns, r.publish_time_ns, r.sequence, r.data)
            for r in mcap.iter_records(path, topics, log_time_order=log_time_order)]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("log_time_order", [True, False])
def test_the_same_messages_in_the_same_order_as_the_mcap_library(tmp_path, compression, log_time_order):
    path = tmp_path / "a.mcap"
    _write(path, compression=compression)
    assert len(make_reader(open(path, "rb")).get_summary().chunk_indexes) > 20
    ours = _ours(path, log_time_order)
    assert ours == _library(path, log_time_order)
    times = [t for _, t, *_ in ours]
    assert (times == sorted(times)) is log_time_order            # the file really is out of order
    assert _ours(path, log_time_order, [GPS]) == _library(path, log_time_order, [GPS])


def test_type_names_come_from_the_schema_or_else_the_key(tmp_path):
    path = tmp_path / "a.mcap"
    _write(path, n=200)
    types = {(r.topic, r.type_name) for r in mcap.iter_records(path)}
    assert types == {(IMU, "ImuSample"), (GPS, "ImuSample"), ("d2s2/unit1/sensor/compass", "CompassSample")}


def test_the_fast_path_gives_what_iter_records_gives(tmp_path):
    path = tmp_path / "a.mcap"
    _write(path)
    wanted = [IMU, GPS]
    assert list(mcap.iter_message_data(path, wanted)) == [(r.topic, r.data) for r in mcap.iter_records(path, wanted)]


def test_log_time_order_streams_chunk_by_chunk(tmp_path, monkeypatch):
    path = tmp_path / "a.mcap"
    _write(path)
    chunks = len(make_reader(open(path, "rb")).get_summary().chunk_indexes)
    read = []
    real = mcap._chunk_data
    monkeypatch.setattr(mcap, "_chunk_data", lambda stream, offset: read.append(offset) or real(stream, offset))
    stream = mcap.iter_message_data(path, [IMU])
    for _ in range(500):
        next(stream)
    assert len(read) < chunks / 3      # not the whole file before the first messages


def test_a_file_still_being_written_is_read_from_the_start(tmp_path):
    path = tmp_path / "open.mcap"
    writer = _write(path, close=False)
    try:
        ours = _ours(path, True)
        assert ours and [t for _, t, *_ in ours] == sorted(t for _, t, *_ in ours)
        assert len(_ours(path, False)) == len(ours)
    finally:
        writer.close()
    assert _ours(path, True) == _library(path, True)


def test_keys_of_channels_without_a_bus_type_are_skipped():
    assert mcap.bus_type_name("d2s2/unit1/sensor/imu", "json", "ImuSample") is None
    assert mcap.bus_type_name("not a key", "msgpack", "foo") is None
    assert mcap.bus_type_name(keys.sensor("d2s2", "u", "gps"), "msgpack", "x.Gps") == "GpsFix"


def _copy(path, records):
    with mcap.BusMcapWriter(path, chunk_size=2048) as writer:
        for r in records:
            writer.write_bytes(r.topic, r.data, log_time_ns=r.log_time_ns, publish_time_ns=r.publish_time_ns,
                               sequence=r.sequence, type_name=r.type_name)
    return path


def test_several_files_read_as_one_in_log_time_order_each_message_once(tmp_path):
    """A recording cut in segments, given out of order, and a second file that holds some of the same
    messages (another unit's nav that crossed the radio into it): read as the whole file was."""
    whole = tmp_path / "whole.mcap"
    _write(whole)
    records = list(mcap.iter_records(whole))
    times = sorted({r.log_time_ns for r in records})
    cut1, cut2 = times[len(times) // 3], times[2 * len(times) // 3]
    first = _copy(tmp_path / "000.mcap", [r for r in records if r.log_time_ns < cut1])
    second = _copy(tmp_path / "001.mcap", [r for r in records if cut1 <= r.log_time_ns < cut2])
    third = _copy(tmp_path / "002.mcap", [r for r in records if r.log_time_ns >= cut2])
    echo = _copy(tmp_path / "echo.mcap", records[::7])
    merged = list(mcap.iter_merged([third, first, second, echo]))
    # the whole file's messages, each once, in log-time order; a tie keeps the order of the files given
    # (the segments do not share a time), then each file's own
    assert sorted(merged, key=lambda r: r.log_time_ns) == merged
    assert sorted(merged, key=lambda r: (r.topic, r.log_time_ns, r.data)) == \
        sorted(records, key=lambda r: (r.topic, r.log_time_ns, r.data))
    assert [(r.topic, r.data) for r in merged if r.topic == IMU] == \
        [(r.topic, r.data) for r in mcap.iter_records(whole, [IMU])]
    assert list(mcap.iter_message_data([second, first, third, echo], [IMU])) == \
        list(mcap.iter_message_data(whole, [IMU]))
    # a file given twice is read once
    assert list(mcap.iter_merged([whole, whole], [GPS])) == list(mcap.iter_records(whole, [GPS]))


def test_messages_that_differ_are_all_kept_when_merged(tmp_path):
    """Only the same bytes make a duplicate: the same time and seq with another payload is another message."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    with mcap.BusMcapWriter(a) as writer:
        writer.write(IMU, _imu(1, 5_000))
    with mcap.BusMcapWriter(b) as writer:
        other = _imu(1, 5_000)
        other.temp_c = 21.0
        writer.write(IMU, other)
        writer.write(IMU, _imu(1, 5_000))
    merged = list(mcap.iter_merged([a, b]))
    assert [codec.decode(ImuSample, r.data).temp_c for r in merged] == [None, 21.0]


def test_a_damaged_chunk_of_one_file_is_noted_under_its_path(tmp_path):
    good, bad = tmp_path / "good.mcap", tmp_path / "bad.mcap"
    _write(good, n=500)
    _copy(bad, [mcap.Record(r.topic.replace("unit1", "unit2"), r.type_name, r.data, r.log_time_ns,
                            r.publish_time_ns, r.sequence) for r in mcap.iter_records(good)])
    chunk = make_reader(open(bad, "rb")).get_summary().chunk_indexes[3]
    with open(bad, "r+b") as f:               # flip bytes inside one chunk's records
        f.seek(chunk.chunk_start_offset + chunk.chunk_length - 40)
        f.write(b"\xff" * 8)
    with pytest.raises(mcap.RecordingError, match="damaged chunk"):
        list(mcap.iter_merged([good, bad]))
    damaged: dict = {}
    merged = list(mcap.iter_merged([good, bad], damaged=damaged))
    assert damaged[good] == [] and len(damaged[bad]) == 1
    twice: dict = {}
    assert len(list(mcap.iter_merged([good, bad, bad], damaged=twice))) == len(merged)
    assert len(twice[bad]) == 1                        # a file named twice is read, and warned of, once
    kept = len(list(mcap.iter_records(bad, damaged=[])))
    assert kept < len(list(mcap.iter_records(good))) and len(merged) == len(list(mcap.iter_records(good))) + kept
