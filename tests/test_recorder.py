"""Recorder: pure sink and recovery, then the real thing (router, recorder, publishers as processes)."""

from __future__ import annotations

import json
import os
import signal
import time
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from bus_schema import codec, keys
from bus_schema.mcap import BusMcapWriter, iter_records, read_metadata, topics
from bus_schema.messages import DeviceInfo, GpsFix, Health, ImuSample, RawChunk
from services.recorder import foxglove
from simulator import loadgen
from services.recorder.recover import NotMcapError, recover
from services.recorder.sink import INVALID_ENCODING, RecordingSink, SinkConfig
from support import wait_for

UNIT = "unit1"


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _imu(seq: int, src: str = "imu-reader-aaaaaa", t_ns: int | None = None) -> bytes:
    t = t_ns if t_ns is not None else 1_700_000_000_000_000_000 + seq * 10_000_000
    return codec.encode(ImuSample(v=1, unit=UNIT, src=src, seq=seq, t_ns=t, t_rx_ns=t, count=seq % 65536,
                                  accel_mps2=[0.0, 0.0, -9.8], gyro_radps=[0.0, 0.0, 0.0], mag_ut=None,
                                  raw=None, temp_c=None))


def _all_messages(path) -> list:
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        return [(ch.topic, ch.message_encoding, m.data, m.log_time, m.sequence)
                for _, ch, m in reader.iter_messages(log_time_order=False)]


# -- pure ----------------------------------------------------------------------------------------------------------

def test_sink_accounts_gaps_keeps_bad_bytes_and_describes_devices(tmp_path):
    clock = FakeClock()
    sink = RecordingSink(SinkConfig(path=tmp_path / "a.mcap", fsync=False, foxglove=True), clock=clock)
    key = keys.sensor("d2s2", UNIT, "imu")
    for seq in (0, 1, 2, 5, 5, 6, 4):  # gap of 2 (3, 4), a duplicate, then 4 arrives late
        sink.add(key, _imu(seq), time.time_ns())
    sink.add(key, b"\x93garbage", time.time_ns())
    sink.add("d2s2/unit1/not/a/bus/key", b"x", time.time_ns())
    health = Health(v=1, unit=UNIT, src="imu-reader-aaaaaa", seq=0, t_ns=1_700_000_000_500_000_000,
                    service="imu-reader", status="ok", detail="reading /dev/pts/7 baud=9600 format=ascii",
                    counters={}, rates_hz={"frames_ok": 100.0})
    sink.add(keys.health("d2s2", UNIT, "imu-reader"), codec.encode(health), time.time_ns())
    assert sink.devices.devices[("imu", "imu-reader-aaaaaa")].written is False  # no DeviceInfo yet
    facts = DeviceInfo(v=1, unit=UNIT, src="imu-reader-aaaaaa", seq=0, t_ns=1_700_000_000_600_000_000, device="imu",
                       model="sparkfun-imu-6dof-v4", port="/dev/pts/7", baud=115200, gpsd=None, format="binary",
                       calibration="default", channels=["accel", "gyro"], accel_range_g=1.5, mag_units=None,
                       true_north=None)
    sink.add(keys.device("d2s2", UNIT, "imu"), codec.encode(facts), time.time_ns())
    nav = loadgen.build_messages(loadgen.walk(UNIT, 1_700_000_000_000_000_000,
                                              loadgen.WalkConfig(duration_s=3, raw=False)), UNIT, "fusion-bbbbbb")
    nav_count = 0
    for k, msg in nav:
        if keys.parse(k).kind == "nav":
            sink.add(k, codec.encode(msg), time.time_ns())
            nav_count += msg.source == "fused" and msg.lat_deg is not None
    assert sink.loss.lost == 1 and sink.loss.duplicates == 1 and sink.loss.reordered == 1
    assert sink.bad_messages == 2
    sink.close()

    msgs = _all_messages(tmp_path / "a.mcap")
    imu = [m for m in msgs if m[0] == key and m[1] == "msgpack"]
    assert [m[4] for m in imu] == [0, 1, 2, 5, 6, 4]  # sequence = seq; the duplicate is not written twice
    bad = [m for m in msgs if m[1] == INVALID_ENCODING]
    assert sorted(m[2] for m in bad) == sorted([b"\x93garbage", b"x"])  # bytes as received
    fox = [m for m in msgs if m[1] == "json"]
    assert len(fox) == nav_count > 0
    fix = json.loads(fox[0][2])
    assert set(fix) >= {"timestamp", "latitude", "longitude", "altitude", "position_covariance"}
    assert topics(tmp_path / "a.mcap")[foxglove.topic(keys.nav("d2s2", UNIT, "fused"))] == "foxglove.LocationFix"
    assert topics(tmp_path / "a.mcap")[key] == "ImuSample"  # not the schema-less invalid channel of the same key
    # Readers of bus messages never see the invalid channel.
    assert all(r.decode() for r in iter_records(tmp_path / "a.mcap"))
    meta = read_metadata(tmp_path / "a.mcap")
    device = meta["device"][0]
    # the facts are DeviceInfo's fields; Health's detail is kept as words, never parsed
    assert (device["device"], device["port"], device["baud"], device["format"], device["service"]) == \
        ("imu", "/dev/pts/7", "115200", "binary", "imu-reader")
    assert (device["channels"], device["accel_range_g"], device["true_north"], device["gpsd"]) == \
        ("accel,gyro", "1.5", "", "")
    assert device["detail"] == "reading /dev/pts/7 baud=9600 format=ascii"
    summary = meta["summary"][0]
    assert summary["lost_total"] == "1" and summary["bad_messages"] == "2"
    assert json.loads(summary["messages_per_topic"])[key] == 6
    assert meta["session"][0]["schema_version"] == "1"
    _assert_schemas_and_chunks(tmp_path / "a.mcap", "zstd")


def _assert_schemas_and_chunks(path: Path, compression: str) -> None:
    """Every bus channel carries its message type's JSON Schema (what a third party decodes the
    file with, DESIGN §5) and every chunk is compressed as configured (docs/recording.md)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from bus_schema.codec import json_schema
    from bus_schema.mcap import MESSAGE_TYPES

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    bus = 0
    for ch in summary.channels.values():
        schema = summary.schemas.get(ch.schema_id)
        if ch.message_encoding != "msgpack":
            continue
        bus += 1
        assert schema.encoding == "jsonschema", (ch.topic, schema.encoding)
        assert json.loads(schema.data) == json_schema(MESSAGE_TYPES[schema.name]), ch.topic
    assert bus >= 3
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and {c.compression for c in chunks} == {compression}


def test_sink_writes_lz4_chunks_when_asked(tmp_path):
    sink = RecordingSink(SinkConfig(path=tmp_path / "l.mcap", fsync=False, compression="lz4"), clock=FakeClock())
    for k, msg in loadgen.build_messages(loadgen.walk(UNIT, 1_700_000_000_000_000_000,
                                                      loadgen.WalkConfig(duration_s=2, raw=False)),
                                         UNIT, "fusion-bbbbbb"):
        sink.add(k, codec.encode(msg), time.time_ns())
    sink.close()
    _assert_schemas_and_chunks(tmp_path / "l.mcap", "lz4")


def test_sink_learns_devices_from_device_info_seen_before_the_stream_and_unrecorded(tmp_path):
    """DeviceInfo and Health only watched (not recorded), both before the device's first sample."""
    sink = RecordingSink(SinkConfig(path=tmp_path / "d.mcap", fsync=False), clock=FakeClock())
    src = "gps-reader-cccccc"
    facts = DeviceInfo(v=1, unit=UNIT, src=src, seq=0, t_ns=1_700_000_000_000_000_000, device="gps", model="gpsd",
                       port=None, baud=None, gpsd="127.0.0.1:2947", format=None, calibration=None, channels=None,
                       accel_range_g=None, mag_units=None, true_north=None)
    health = Health(v=1, unit=UNIT, src=src, seq=0, t_ns=1_700_000_000_100_000_000, service="gps-reader",
                    status="ok", detail="reading socket://127.0.0.1:2947", counters={}, rates_hz={"fixes": 1.0})
    sink.note(keys.device("d2s2", UNIT, "gps"), codec.encode(facts))
    sink.note(keys.health("d2s2", UNIT, "gps-reader"), codec.encode(health))
    sink.note(keys.device("d2s2", UNIT, "gps"), b"\x93not a DeviceInfo")  # ignored, not recorded
    fix = GpsFix(v=1, unit=UNIT, src=src, seq=0, t_ns=1_700_000_001_000_000_000, t_rx_ns=1_700_000_001_000_000_000,
                 t_utc_ns=None, fix=0, lat_deg=None, lon_deg=None, alt_msl_m=None, geoid_sep_m=None, num_sats=None,
                 hdop=None, speed_mps=None, course_deg=None, pos_std_m=None, sentences=[])
    sink.add(keys.sensor("d2s2", UNIT, "gps"), codec.encode(fix), time.time_ns())
    assert sink.devices.devices[("gps", src)].written  # ready at the first sample: facts and Health known
    sink.close()
    meta = read_metadata(tmp_path / "d.mcap")
    (device,) = meta["device"]
    assert (device["model"], device["gpsd"], device["port"], device["baud"], device["service"],
            device["rate_hz.fixes"]) == ("gpsd", "127.0.0.1:2947", "", "", "gps-reader", "1.000")
    assert set(topics(tmp_path / "d.mcap")) == {keys.sensor("d2s2", UNIT, "gps")}


def test_sink_rotates_by_size_and_time_and_flushes(tmp_path):
    clock = FakeClock()
    sink = RecordingSink(SinkConfig(path=tmp_path / "r.mcap", rotate_bytes=20_000, rotate_s=30.0, fsync=False,
                                    chunk_size=1 << 20), clock=clock)
    key = keys.sensor("d2s2", UNIT, "imu")
    size_before = (tmp_path / "r-000.mcap").stat().st_size
    for seq in range(3000):
        sink.add(key, _imu(seq), time.time_ns())
        clock.t += 0.01
        sink.tick()
        if seq == 60:  # 0.6 s in: the first chunk is on disk
            assert (tmp_path / "r-000.mcap").stat().st_size > size_before
    sink.close()
    assert len(sink.files) >= 3
    assert [f.name for f in sink.files[:2]] == ["r-000.mcap", "r-001.mcap"]
    seqs = []
    for path in sink.files:
        meta = read_metadata(path)
        assert len(meta["session"]) == 1 and len(meta["summary"]) == 1
        seqs += [r.sequence for r in iter_records(path)]
    assert seqs == list(range(3000))


def test_sink_rotates_by_time_alone_and_every_segment_stands_on_its_own(tmp_path):
    """``rotate_s`` alone rolls the file every that many seconds of the recorder's clock; each
    segment repeats the devices known so far and names the file before it."""
    clock = FakeClock()
    sink = RecordingSink(SinkConfig(path=tmp_path / "t.mcap", rotate_s=1.0, fsync=False), clock=clock)
    facts = DeviceInfo(v=1, unit=UNIT, src="imu-reader-aaaaaa", seq=0, t_ns=1_700_000_000_000_000_000, device="imu",
                       model="sparkfun-imu-6dof-v4", port="/dev/pts/7", baud=115200, gpsd=None, format="binary",
                       calibration="default", channels=["accel", "gyro"], accel_range_g=1.5, mag_units=None,
                       true_north=None)
    sink.add(keys.device("d2s2", UNIT, "imu"), codec.encode(facts), time.time_ns())
    key = keys.sensor("d2s2", UNIT, "imu")
    for seq in range(450):                  # 4.5 s at 100 Hz
        sink.add(key, _imu(seq), time.time_ns())
        clock.t += 0.01
        sink.tick()
    sink.close()
    assert [f.name for f in sink.files] == [f"t-{i:03d}.mcap" for i in range(5)]
    seqs = []
    for i, path in enumerate(sink.files):
        meta = read_metadata(path)
        assert meta["session"][0]["previous_file"] == (sink.files[i - 1].name if i else "")
        assert [d["port"] for d in meta["device"]] == ["/dev/pts/7"], (path.name, meta["device"])
        part = [r.sequence for r in iter_records(path, topics=[key])]
        assert (40 <= len(part) <= 55) if i == 4 else (95 <= len(part) <= 105), (path.name, len(part))
        seqs += part
    assert seqs == list(range(450))


def test_recover_salvages_every_complete_chunk_of_a_cut_file(tmp_path):
    clock = FakeClock()
    path = tmp_path / "whole.mcap"
    sink = RecordingSink(SinkConfig(path=path, fsync=False), clock=clock)
    key = keys.sensor("d2s2", UNIT, "imu")
    flushed_at = []  # (file size after a flush, messages written by then)
    for seq in range(2000):
        sink.add(key, _imu(seq), time.time_ns())
        clock.t += 0.01
        before = sink._writer.size_bytes
        sink.tick()
        if sink._writer.size_bytes != before:
            flushed_at.append((sink._writer.size_bytes, seq + 1))
    sink.close()
    data = path.read_bytes()
    for size, expected in flushed_at[::7] + [(flushed_at[-1][0] + 5, flushed_at[-1][1])]:
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:size])
        report = recover(cut, tmp_path / "fixed.mcap")
        got = [r.sequence for r in iter_records(tmp_path / "fixed.mcap")]
        assert got == list(range(expected)), size
        assert report.messages == expected and not report.complete
        assert report.bytes_dropped == (5 if size > flushed_at[-1][0] else 0)
    report = recover(path, tmp_path / "again.mcap")
    assert report.complete and report.messages == 2000 and report.bytes_dropped == 0
    assert read_metadata(tmp_path / "again.mcap")["session"]
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(NotMcapError):
        recover(tmp_path / "junk.mcap", tmp_path / "out.mcap")


def test_replay_leaves_alert_commands_out_unless_asked(tmp_path):
    """A recorded clear replayed onto a bus where the unit is live would end its real alarm."""
    from bus_schema.messages import Alert, AlertCommand
    from services.recorder.replay import ReplayConfig, plan

    path = tmp_path / "mission.mcap"
    t_ns = 1_797_000_000_000_000_000
    with BusMcapWriter(path) as writer:
        writer.write(keys.alert_cmd("d2s2", UNIT), AlertCommand(v=1, unit=UNIT, src="bft-abc", seq=0, t_ns=t_ns,
                                                               command="clear"))
        writer.write(keys.alert("d2s2", UNIT), Alert(v=1, unit=UNIT, src="pass-monitor-abc", seq=0, t_ns=t_ns,
                                                     kind="cleared", reason="", lat_deg=None, lon_deg=None, h_m=None))
        writer.write(keys.sensor("d2s2", UNIT, "imu"), codec.decode(ImuSample, _imu(0)))
    assert plan(ReplayConfig(path=path, bus=None, speed=None)) == (
        [keys.alert("d2s2", UNIT), keys.sensor("d2s2", UNIT, "imu")], [])
    asked = ReplayConfig(path=path, bus=None, speed=None, topics=("d2s2/*/alert/**",))
    assert plan(asked) == ([keys.alert("d2s2", UNIT), keys.alert_cmd("d2s2", UNIT)], [])


def test_replay_pacing_follows_log_time_scaled_by_speed():
    from services.recorder.replay import Pacer

    clock = FakeClock()
    clock.t = 100.0
    pacer = Pacer(4.0, clock=clock)
    t0 = 1_700_000_000_000_000_000
    assert pacer.delay_s(t0) == 0.0
    assert pacer.delay_s(t0 + 2_000_000_000) == pytest.approx(0.5)  # 2 s of log time at 4x
    clock.t = 100.7  # a late sleeper: the next record is due relative to the start, not to the last send
    assert pacer.delay_s(t0 + 3_000_000_000) == pytest.approx(0.05)
    assert Pacer(None, clock=clock).delay_s(t0 + 10**12) == 0.0


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory) -> bytes:
    """A recording of 600 IMU messages in about 12 chunks, as the recorder writes it."""
    path = tmp_path_factory.mktemp("small") / "small.mcap"
    clock = FakeClock()
    sink = RecordingSink(SinkConfig(path=path, fsync=False), clock=clock)
    for seq in range(600):
        sink.add(keys.sensor("d2s2", UNIT, "imu"), _imu(seq), time.time_ns())
        clock.t += 0.01
        sink.tick()
    sink.close()
    return path.read_bytes()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), flip=st.one_of(st.none(), st.floats(0.0, 1.0)))
def test_recover_never_fails_on_a_cut_or_corrupted_file(small_recording, tmp_path, cut, flip):
    data = bytearray(small_recording[: max(8, int(len(small_recording) * cut))])
    if flip is not None and len(data) > 8:
        data[8 + int((len(data) - 9) * flip)] ^= 0xFF
    src, dst = tmp_path / "in.mcap", tmp_path / "out.mcap"
    src.write_bytes(bytes(data))
    report = recover(src, dst)
    seqs = [r.sequence for r in iter_records(dst)]  # the output is always a valid, readable file
    assert len(seqs) == report.messages and seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    if flip is None:
        assert seqs == list(range(len(seqs)))  # a cut keeps a prefix
    assert report.good_bytes + report.bytes_dropped == len(data)


def test_recover_and_replay_cli_give_one_line_errors(tmp_path, procs, small_recording):
    (tmp_path / "junk.mcap").write_bytes(b"\x00" * 100)
    (tmp_path / "empty.mcap").write_bytes(b"")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(small_recording[: len(small_recording) // 2])
    os.link(cut, tmp_path / "cut-alias.mcap")
    finished = tmp_path / "finished.mcap"
    finished.write_bytes(small_recording)
    out = str(tmp_path / "o.mcap")
    nowhere = "tcp/127.0.0.1:1"  # never reached: every case fails before a session
    cases = [["recover", str(tmp_path / "junk.mcap"), "-o", out],
             ["recover", str(tmp_path / "missing.mcap"), "-o", out],
             ["recover", str(cut), "-o", "/proc/x.mcap"],  # was a FileNotFoundError traceback
             ["recover", str(cut), "-o", str(cut)],
             ["recover", str(cut), "-o", str(tmp_path / "cut-alias.mcap")],
             ["replay", str(tmp_path / "empty.mcap")],
             ["replay", str(tmp_path / "junk.mcap"), "--speed", "max"],
             ["replay", str(finished), "--speed", "nan", "--connect", nowhere],
             ["replay", str(finished), "--speed", "inf", "--connect", nowhere],
             ["replay", str(finished), "--hold-s", "nan", "--connect", nowhere],
             ["replay", str(finished), "--start-delay", "inf", "--connect", nowhere],
             ["--rotate-mb", "-1"]]
    for option in ("--rotate-mb", "--rotate-s", "--flush-s"):
        for value in ("nan", "inf", "-inf", "0", "-1"):
            cases.append(["-o", out, option, value, "--connect", nowhere])
    running = [(args, procs.module("services.recorder", *args)) for args in cases]
    for args, proc in running:
        assert proc.wait(timeout=20) == 2, (args, proc.output)
        err = [line for line in proc.stderr_lines if line.strip()]
        prog = f"recorder {args[0]}" if args[0] in ("recover", "replay") else "recorder"   # named as in --help
        assert len(err) == 1 and err[0].startswith(f"{prog}: error:"), (args, proc.output)
        assert "Traceback" not in proc.output
    assert cut.read_bytes() == small_recording[: len(small_recording) // 2]
    assert not (tmp_path / "o.mcap").exists()


def test_open_recording_raises_a_typed_error_naming_the_file(tmp_path, small_recording):
    from bus_schema.mcap import RecordingError, open_recording

    cases = {"missing.mcap": None, "empty.mcap": b"", "junk.mcap": b"\x00" * 100,
             "cut.mcap": small_recording[: len(small_recording) // 2]}
    reasons = {}
    for name, data in cases.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        with pytest.raises(RecordingError) as info:
            open_recording(tmp_path / name)
        assert info.value.path == tmp_path / name and str(info.value).startswith(f"{tmp_path / name}: ")
        assert "\n" not in str(info.value)
        reasons[name] = info.value.reason
    assert reasons["missing.mcap"] == "no such file" and reasons["empty.mcap"] == "empty file"
    assert "no MCAP magic" in reasons["junk.mcap"] and "recorder recover" in reasons["cut.mcap"]
    (tmp_path / "whole.mcap").write_bytes(small_recording)
    assert open_recording(tmp_path / "whole.mcap").channels


# -- real processes ------------------------------------------------------------------------------------------------

def _recorder(procs, router, out: Path, *extra: str):
    proc = procs.module("services.recorder", "-o", str(out), "--connect", router, *extra)
    proc.wait_line("recorder: recording", timeout=20)
    return proc


def _loadgen(procs, router, *args: str):
    return procs.module("simulator.loadgen", "--connect", router, "--wait-for", "recorder", *args)


def _published(proc) -> dict:
    line = proc.wait_line('"published"', timeout=60)
    return json.loads(line)


def _stop(proc) -> None:
    proc.signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0, proc.output


def test_a_service_prints_its_threads_stacks_on_sigusr1_and_goes_on(procs, router, tmp_path):
    rec = _recorder(procs, router, tmp_path / "rec.mcap")
    rec.signal(signal.SIGUSR1)
    rec.wait_line("Current thread", timeout=10, stream="stderr")   # faulthandler's dump of the main thread
    assert rec.popen.poll() is None
    _stop(rec)


def test_records_a_walk_across_rotated_files(procs, router, tmp_path):
    rec = _recorder(procs, router, tmp_path / "walk.mcap", "--rotate-mb", "0.1", "--foxglove")
    gen = _loadgen(procs, router, "--mode", "walk", "--duration-s", "60")
    report = _published(gen)
    assert gen.wait(timeout=20) == 0
    _stop(rec)
    files = sorted(tmp_path.glob("walk-*.mcap"))
    assert len(files) >= 2
    counts: Counter = Counter()
    for path in files:
        last = None
        for record in iter_records(path):
            msg = record.decode()  # every message decodes with bus_schema
            assert record.log_time_ns == msg.t_ns and record.sequence == msg.seq
            assert last is None or record.log_time_ns >= last  # log_time order
            last = record.log_time_ns
            if msg.src == report["src"] and keys.parse(record.topic).kind != "health":
                counts[record.topic] += 1
        meta = read_metadata(path)
        assert meta["session"][0]["software"] == "d2s2-nav"
        assert meta["summary"][0]["lost_total"] == "0"
    assert dict(counts) == report["published"]
    devices = {d["device"] for path in files for d in read_metadata(path).get("device", [])}
    assert devices == {"imu", "compass", "gps"}
    fused = keys.nav("d2s2", UNIT, "fused")
    with_position = sum(1 for path in files for r in iter_records(path, topics=[fused]) if r.decode().lat_deg)
    fixes = [m for path in files for m in _all_messages(path) if m[0] == foxglove.topic(fused)]
    assert len(fixes) == with_position > 0 and all(m[1] == "json" for m in fixes)


def test_seq_gaps_are_reported_in_health_and_summary(procs, router, tmp_path):
    from services.common import BusConfig, open_session
    from services.common.service import Counters, Subscriber

    key = keys.sensor("d2s2", UNIT, "imu")
    source = tmp_path / "gappy.mcap"
    with BusMcapWriter(source) as writer:
        for seq in [s for s in range(200) if not 50 <= s < 60]:  # 10 lost upstream
            msg = codec.decode(ImuSample, _imu(seq))
            writer.write(key, msg)
    session = open_session(BusConfig(connect=(router,)))
    health: list[dict] = []
    try:
        Subscriber(session, keys.health("d2s2", UNIT, "recorder"), Counters(),
                   callback=lambda item: health.append(item.msg.counters))
        rec = _recorder(procs, router, tmp_path / "out.mcap")
        replay = procs.module("services.recorder", "replay", str(source), "--speed", "max", "--connect", router)
        assert replay.wait(timeout=30) == 0, replay.output
        session.put(keys.sensor("d2s2", UNIT, "compass"), b"\xc1 not msgpack")  # a broken publisher
        wait_for(lambda: health and health[-1].get("lost") == 10 and health[-1].get("recorded", 0) >= 190
                 and health[-1].get("bad_messages") == 1, 15, what="Health counting 10 lost and 1 bad message")
        _stop(rec)
    finally:
        session.close()
    summary = read_metadata(tmp_path / "out.mcap")["summary"][0]
    assert summary["lost_total"] == "10" and summary["bad_messages"] == "1"
    kept = [m for m in _all_messages(tmp_path / "out.mcap") if m[1] == INVALID_ENCODING]
    assert [(m[0], m[2]) for m in kept] == [(keys.sensor("d2s2", UNIT, "compass"), b"\xc1 not msgpack")]
    pubs = [p for p in json.loads(summary["publishers"]) if p["key"] == key]
    assert pubs == [{"key": key, "src": "imu-reader-aaaaaa", "first_seq": 0, "last_seq": 199, "received": 190,
                     "lost": 10, "reordered": 0, "duplicates": 0}]


def test_burst_of_20000_messages_is_recorded_whole(procs, router, tmp_path):
    rec = _recorder(procs, router, tmp_path / "burst.mcap")
    gen = _loadgen(procs, router, "--mode", "burst", "--count", "20000")
    report = _published(gen)
    assert gen.wait(timeout=20) == 0
    key = keys.sensor("d2s2", UNIT, "imu")

    def all_arrived():  # peek at the live file through recover (it is flushed every 0.5 s)
        recover(tmp_path / "burst.mcap", tmp_path / "peek.mcap")
        return sum(1 for _ in iter_records(tmp_path / "peek.mcap", topics=[key])) >= 20000

    wait_for(all_arrived, 20, interval=0.5, what="20000 messages in the file")
    _stop(rec)
    seqs = [r.sequence for r in iter_records(tmp_path / "burst.mcap", topics=[key])
            if r.decode().src == report["src"]]
    assert sorted(seqs) == list(range(20000))
    assert read_metadata(tmp_path / "burst.mcap")["summary"][0]["lost_total"] == "0"


def test_sigterm_on_a_live_100hz_bus_keeps_everything_received(procs, router, tmp_path):
    out = tmp_path / "live.mcap"
    key = keys.sensor("d2s2", UNIT, "imu")
    rec = _recorder(procs, router, out, "--keys", key)
    gen = _loadgen(procs, router, "--mode", "burst", "--count", "1000000", "--rate", "200", "--progress", "100")
    wait_for(lambda: sum('"progress"' in line for line in gen.stdout_lines) >= 4, 30, what="400 messages out")
    rec.signal(signal.SIGTERM)  # the publisher keeps streaming: the queue never stays empty
    assert rec.wait(timeout=20) == 0, rec.output
    gen.stop()
    # Behaviour, not a stopwatch: the old drain ran into its deadline on a live bus and lost
    # what was still queued without counting it; now nothing received is dropped.
    line = next(line for line in rec.stdout_lines if line.startswith("recorder: received"))
    received = int(line.split()[2])
    assert "0 dropped at shutdown" in line, line
    seqs = sorted(r.sequence for r in iter_records(out, topics=[key]))
    assert received >= 400 and len(seqs) == received, line
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing missing in between
    summary = read_metadata(out)["summary"][-1]
    assert summary["dropped"] == "0" and summary["messages"] == str(received)


def test_sigkill_then_recover_keeps_everything_the_recorder_had_flushed(procs, router, tmp_path):
    """kill -9 loses at most the last flush interval: everything the recorder's Health reported as
    flushed before the kill is in the salvaged file (a behavioural check, no wall-clock bound)."""
    from services.common import BusConfig, open_session
    from services.common.service import Counters, Subscriber

    broken = tmp_path / "killed.mcap"
    health: list[dict] = []
    session = open_session(BusConfig(connect=(router,)))
    try:
        Subscriber(session, keys.health("d2s2", UNIT, "recorder"), Counters(),
                   callback=lambda item: health.append(item.msg.counters))
        rec = _recorder(procs, router, broken)
        gen = _loadgen(procs, router, "--mode", "burst", "--count", "100000", "--rate", "2000", "--progress", "500")
        wait_for(lambda: health and health[-1].get("flushed", 0) >= 3000, 60, what="3000 messages flushed")
        flushed_before_kill = max(h.get("flushed", 0) for h in health)
        os.killpg(rec.pid, signal.SIGKILL)
        rec.wait(timeout=10)
        gen.stop()
    finally:
        session.close()
    fixed = tmp_path / "fixed.mcap"
    proc = procs.module("services.recorder", "recover", str(broken), "-o", str(fixed))
    assert proc.wait(timeout=30) == 0, proc.output
    assert any("salvaged" in line for line in proc.stdout_lines)
    assert any("dropped at the tail" in line for line in proc.stdout_lines)
    with open(fixed, "rb") as stream:
        assert make_reader(stream).get_summary() is not None  # a finished, indexed file
    key = keys.sensor("d2s2", UNIT, "imu")
    records = list(iter_records(fixed, topics=[key]))
    seqs = sorted(r.sequence for r in records)
    assert seqs == list(range(len(seqs)))  # nothing missing in what was kept
    kept = sum(1 for _ in iter_records(fixed))  # every topic: "flushed" counts all recorded messages
    assert kept >= flushed_before_kill, (kept, flushed_before_kill)


def _simulated_run(tmp_path, raw: bool, duration_s: float) -> Path:
    from simulator.batch import write_batch

    return write_batch("demo", 3, tmp_path / "sim", duration_s=duration_s, raw=raw)


def _bus_messages(path, unit: str | None = None) -> Counter:
    out: Counter = Counter()
    for r in iter_records(path):
        parsed = keys.parse(r.topic)
        if parsed.kind == "health" or (unit and parsed.unit != unit):
            continue
        out[(r.topic, r.data, r.log_time_ns, r.sequence)] += 1
    return out


def test_replay_at_max_speed_into_a_recorder_gives_the_same_messages(procs, router, tmp_path):
    original = _simulated_run(tmp_path, raw=True, duration_s=30)
    rec = _recorder(procs, router, tmp_path / "again.mcap")
    replay = procs.module("services.recorder", "replay", str(original), "--speed", "max", "--connect", router)
    assert replay.wait(timeout=60) == 0, replay.output
    replay2 = procs.module("services.recorder", "replay", str(original), "--speed", "max", "--unit", "unit9",
                           "--topics", "d2s2/*/sensor/**", "--connect", router)
    assert replay2.wait(timeout=60) == 0, replay2.output
    _stop(rec)
    want = _bus_messages(original)
    assert sum(want.values()) > 5000
    assert _bus_messages(tmp_path / "again.mcap", unit="unit1") == want
    # the replayer's own health and alive keys are under the unit it replays to as well; how many of
    # them a replay this fast gets out depends on the machine's load
    moved = [r for r in iter_records(tmp_path / "again.mcap")
             if keys.parse(r.topic).unit == "unit9" and keys.parse(r.topic).kind == "sensor"]
    sensors = [r for r in iter_records(original) if keys.parse(r.topic).kind == "sensor"]
    assert len(moved) == len(sensors)
    assert {r.decode().unit for r in moved} == {"unit9"}
    assert sorted((r.topic.replace("unit9", "unit1"), r.log_time_ns) for r in moved) == \
        sorted((r.topic, r.log_time_ns) for r in sensors)


def test_raw_to_pty_writes_the_recorded_bytes(procs, router, tmp_path):
    import serial

    original = _simulated_run(tmp_path, raw=True, duration_s=10)
    expected: dict[str, bytearray] = {}
    for r in iter_records(original):
        if keys.parse(r.topic).kind == "raw":
            chunk = r.decode()
            assert isinstance(chunk, RawChunk)
            expected.setdefault(chunk.device, bytearray()).extend(chunk.data)
    ports_file = tmp_path / "ports.json"
    replay = procs.module("services.recorder", "replay", str(original), "--raw-to-pty", "--speed", "max",
                          "--ports-file", str(ports_file), "--connect", router)
    wait_for(ports_file.exists, 20, what="ports file")
    ports = json.loads(ports_file.read_text())
    assert set(ports) == set(expected) == {"imu", "compass", "gps"}
    got = {}
    handles = {d: serial.serial_for_url(p, baudrate=115200, timeout=0.05) for d, p in ports.items()}
    try:
        deadline = time.monotonic() + 30
        got = {d: bytearray() for d in ports}
        while time.monotonic() < deadline and any(len(got[d]) < len(expected[d]) for d in ports):
            for d, h in handles.items():
                got[d] += h.read(65536)
    finally:
        for h in handles.values():
            h.close()
    for device in ports:
        assert got[device] == expected[device], device
    assert replay.wait(timeout=30) == 0, replay.output
    assert any("raw chunks to 3 pseudo-terminals" in line for line in replay.stdout_lines)


def test_raw_to_pty_through_the_readers_reproduces_the_sensor_messages(procs, router, tmp_path):
    """Recorded raw bytes -> pseudo-terminals -> the real readers -> the same sensor values as recorded."""
    original = _simulated_run(tmp_path, raw=True, duration_s=20)
    rec = _recorder(procs, router, tmp_path / "rerun.mcap", "--keys", "d2s2/*/sensor/**")
    ports_file = tmp_path / "ports.json"
    replay = procs.module("services.recorder", "replay", str(original), "--raw-to-pty", "--speed", "10",
                          "--ports-file", str(ports_file), "--hold-s", "60", "--connect", router)
    wait_for(ports_file.exists, 20, what="ports file")
    ports = json.loads(ports_file.read_text())
    bauds = {"imu": "115200", "compass": "19200", "gps": "4800"}
    readers = [procs.module(f"services.{device}_reader", "--port", port, "--baud", bauds[device], "--connect", router)
               for device, port in ports.items()]
    replay.wait_line("holding the terminals open", timeout=60)
    want_counts = Counter(r.topic for r in iter_records(original) if keys.parse(r.topic).kind == "sensor")
    seen: list = []

    def all_arrived():  # read the live recording through recover: it is flushed every 0.5 s
        recover(tmp_path / "rerun.mcap", tmp_path / "peek.mcap")
        seen[:] = [Counter(r.topic for r in iter_records(tmp_path / "peek.mcap"))]
        return seen[0] == want_counts

    try:
        wait_for(all_arrived, 30, interval=0.5, what="the readers' last messages in the recording")
    except AssertionError:
        raise AssertionError(f"recorded {dict(seen[0]) if seen else None}, expected {dict(want_counts)}") from None
    replay.signal(signal.SIGTERM)
    assert replay.wait(timeout=20) == 0, replay.output
    for reader in readers:
        reader.stop()
    _stop(rec)

    def values(path):
        out = {"imu": [], "compass": [], "gps": []}
        for r in iter_records(path):
            parsed = keys.parse(r.topic)
            if parsed.kind != "sensor":
                continue
            m = r.decode()
            if parsed.name == "imu":
                out["imu"].append((m.seq, (m.count, tuple(m.raw or ()), tuple(round(a, 6) for a in m.accel_mps2),
                                           tuple(round(g, 6) for g in m.gyro_radps))))
            elif parsed.name == "compass":
                out["compass"].append((m.seq, (m.heading_deg, m.pitch_deg, m.roll_deg, m.temp_c)))
            else:
                out["gps"].append((m.seq, (m.fix, m.lat_deg, m.lon_deg, m.alt_msl_m, m.num_sats, m.hdop)))
        return {k: [v for _, v in sorted(items)] for k, items in out.items()}

    want, got = values(original), values(tmp_path / "rerun.mcap")
    for device in ("imu", "compass", "gps"):
        assert len(want[device]) > 10
        assert got[device] == want[device], device
    # The recorder learnt each reader's port from its Health although it recorded only sensor keys.
    devices = {d["device"]: d for d in read_metadata(tmp_path / "rerun.mcap")["device"]}
    assert {d: devices[d]["port"] for d in ports} == ports
    assert {devices[d]["service"] for d in ports} == {"imu-reader", "compass-reader", "gps-reader"}


def test_sigterm_before_the_router_answers_ends_cleanly_with_a_finished_file(procs, tmp_path):
    import socket

    # A "router" that accepts the TCP connection and never answers: once the recorder has connected
    # it is certainly inside zenoh.open, waiting for the handshake.
    with socket.create_server(("127.0.0.1", 0)) as silent:
        silent.settimeout(20)
        port = silent.getsockname()[1]
        out = tmp_path / "norouter.mcap"
        rec = procs.module("services.recorder", "-o", str(out), "--connect", f"tcp/127.0.0.1:{port}")
        conn, _ = silent.accept()
        with conn:
            assert out.exists()  # the file comes before the session
            rec.signal(signal.SIGTERM)
            assert rec.wait(timeout=15) == 0, rec.output
    meta = read_metadata(out)  # finished: summary section and footer readable
    assert meta["summary"][0]["messages"] == "0"


def test_sink_counts_a_payload_nested_too_deep_and_goes_on(tmp_path):
    """One garbled message nested deeper than the decoder recurses is kept as received on the
    invalid channel and counted; the recording goes on."""
    sink = RecordingSink(SinkConfig(path=tmp_path / "deep.mcap", fsync=False), clock=FakeClock())
    key = keys.sensor("d2s2", UNIT, "imu")
    deep = b"\x91" * 200_000 + b"\xc0"
    assert sink.add(key, deep, time.time_ns()) == "bad"
    msgs = loadgen.build_messages(loadgen.walk(UNIT, 1_700_000_000_000_000_000,
                                               loadgen.WalkConfig(duration_s=1, raw=False)), UNIT, "imu-reader-aaaaaa")
    good = [(k, m) for k, m in msgs if k == key]
    for k, m in good:
        assert sink.add(k, codec.encode(m), time.time_ns()) == "ok"
    sink.close()
    got = _all_messages(tmp_path / "deep.mcap")
    assert [m[2] for m in got if m[1] == INVALID_ENCODING] == [deep]
    assert sum(m[0] == key and m[1] == "msgpack" for m in got) == len(good) > 0
    assert sink.bad_messages == 1


def test_a_full_disk_stops_the_recorder_with_one_line_and_keeps_what_was_flushed(procs, router, tmp_path):
    """A write that fails (here the file-size limit, the same OSError as a full disk) ends the
    recorder with exit status 1 and one line saying what is in the file; what was flushed before
    stays readable and `recorder recover` salvages it."""
    from support import PYTHON

    out = tmp_path / "full.mcap"
    limited = ("import resource, runpy, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000)); "
               f"sys.argv = ['recorder', '-o', {str(out)!r}, '--connect', {router!r}]; "
               "runpy.run_module('services.recorder', run_name='__main__')")
    rec = procs.start([PYTHON, "-c", limited])
    rec.wait_line("recorder: recording", timeout=20)
    _loadgen(procs, router, "--mode", "burst", "--count", "30000", "--rate", "5000")
    assert rec.wait(timeout=60) == 1, rec.output
    err = [line for line in rec.stderr_lines if line.strip()]
    assert len(err) == 1 and err[0].startswith("recorder: error: cannot write") and "recorder recover" in err[0], err
    assert "Traceback" not in rec.output
    fixed = tmp_path / "fixed.mcap"
    proc = procs.module("services.recorder", "recover", str(out), "-o", str(fixed))
    assert proc.wait(timeout=30) == 0, proc.output
    flushed = int(err[0].split("; ")[1].split()[0])
    assert sum(1 for _ in iter_records(fixed)) >= flushed > 1000


def test_sink_keeps_distinct_messages_that_repeat_a_seq_and_drops_only_true_duplicates(tmp_path):
    """A publisher whose seq is stuck loses nothing (counted as repeated_seq); the same bytes
    twice (overlapping key expressions) are written once."""
    sink = RecordingSink(SinkConfig(path=tmp_path / "seq.mcap", fsync=False), clock=FakeClock())
    key = keys.sensor("d2s2", UNIT, "gps")
    fixes = [GpsFix(v=1, unit=UNIT, src="acme-gps", seq=0, t_ns=1_700_000_000_000_000_000 + i * 1_000_000_000,
                    t_rx_ns=1_700_000_000_000_000_000 + i * 1_000_000_000, t_utc_ns=None, fix=1,
                    lat_deg=52.0 + i * 1e-5, lon_deg=5.0, alt_msl_m=1.0, geoid_sep_m=None, num_sats=8, hdop=1.0,
                    speed_mps=None, course_deg=None, pos_std_m=None, sentences=["GGA"]) for i in range(5)]
    outcomes = [sink.add(key, codec.encode(f), time.time_ns()) for f in fixes]
    outcomes.append(sink.add(key, codec.encode(fixes[-1]), time.time_ns()))
    assert outcomes == ["ok", "repeated", "repeated", "repeated", "repeated", "duplicate"]
    sink.close()
    lats = [codec.decode(GpsFix, r.data).lat_deg for r in iter_records(tmp_path / "seq.mcap", topics=[key])]
    assert lats == [f.lat_deg for f in fixes]
    summary = read_metadata(tmp_path / "seq.mcap")["summary"][0]
    assert (summary["repeated_seq_total"], summary["duplicates_total"]) == ("4", "1")


@pytest.mark.parametrize("rotate_s", [None, 1.0], ids=["one-file", "rotating"])
def test_a_restarted_recorder_never_overwrites_what_an_earlier_run_recorded(tmp_path, rotate_s):
    """A supervisor (systemd, compose) or a reboot starts the recorder again with the same -o: it goes
    on in the next free file, and every file of the earlier run stays byte for byte as it was."""
    key = keys.sensor("d2s2", UNIT, "imu")

    def run(first_seq: int) -> list[Path]:
        clock = FakeClock()
        sink = RecordingSink(SinkConfig(path=tmp_path / "cim.mcap", rotate_s=rotate_s, fsync=False), clock=clock)
        for seq in range(first_seq, first_seq + 250):
            sink.add(key, _imu(seq), time.time_ns())
            clock.t += 0.01
            sink.tick()
        sink.close()
        return sink.files

    first = run(0)
    kept = {path: path.read_bytes() for path in first}
    second = run(1000)
    assert not set(first) & set(second)
    assert {path: path.read_bytes() for path in first} == kept
    names = [p.name for p in first + second]
    if rotate_s:
        assert names == [f"cim-{i:03d}.mcap" for i in range(len(names))]
    else:
        assert names == ["cim.mcap", "cim-001.mcap"]
    assert [r.sequence for p in second for r in iter_records(p)] == list(range(1000, 1250))
    assert read_metadata(second[0])["session"][0]["previous_file"] == first[-1].name
    # the earlier run's first file moved away (copied off the CIM): the next run still goes on after the
    # highest, so the newest recording is never the lowest name
    first[0].unlink()
    third = run(2000)
    assert third[0].name == f"cim-{len(names):03d}.mcap"


def test_the_station_recorder_notices_a_silence_on_the_cims_new_clock_after_it_stepped_back():
    """The radio-cut recovery asks for what a silence of a unit's nav missed. After the CIM's clock
    stepped back an hour, its nav comes stamped an hour earlier: a silence then must still be seen."""
    from services.recorder.service import Recovery

    key = keys.nav("d2s2", UNIT, "fused")
    watch = Recovery(None, None, gap_s=2.0, period_s=1.0)
    t = 1_700_000_000_000_000_000
    second = 1_000_000_000
    assert [watch.missed(key, t + i * second // 10) for i in range(20)] == [None] * 20
    assert watch.missed(key, t + 10 * second) == (t + 19 * second // 10, t + 10 * second)   # a radio cut
    back = t + 10 * second - 3600 * second                    # the clock stepped back an hour
    assert [watch.missed(key, back + i * second // 10) for i in range(10)] == [None] * 10
    assert watch.missed(key, back + 8 * second) == (back + 9 * second // 10, back + 8 * second)
