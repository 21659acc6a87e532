"""The three readers as real processes: real pseudo-terminals (pyserial opens them), a real router.

The test writes device bytes into the pty master and collects what the
reader publishes through a Zenoh session of its own connected to the
router.
"""

from __future__ import annotations

import json
import os
import re
import socket
import threading
import time
import tty
from pathlib import Path

import pytest

from bus_schema import codec, keys
from bus_schema.messages import CompassSample, DeviceInfo, GpsFix, Health, ImuSample, RawChunk
from devices.os5000 import encode as encode_compass
from devices.sparkfun_6dof import Calibration, encode_ascii, encode_binary
from services.common.bus import BusConfig, open_session
from services.gps_reader.corpus import receiver_lines
from support import NO_ROUTER, ROOT, SHARED, free_port, wait_for

GPSD_DIR = SHARED / "data" / "gpsd"


class Pty:
    """A pseudo-terminal: the test writes to the master; a reader opens ``path`` (the slave)."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # what pyserial will set anyway; no line discipline in between
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class Bus:
    """A Zenoh session of the test's own, collecting everything a unit publishes."""

    def __init__(self, endpoint: str, prefix: str = "d2s2", unit: str = "unit1"):
        self.session = open_session(BusConfig(connect=(endpoint,), prefix=prefix, unit=unit))
        self.lock = threading.Lock()
        self.items: list[tuple[str, object]] = []
        self.sub = self.session.declare_subscriber(keys.unit_all(prefix, unit), self._on)

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        cls = keys.message_type(key)
        if cls is None:
            return
        msg = codec.decode(cls, sample.payload.to_bytes())
        with self.lock:
            self.items.append((key, msg))

    def of(self, cls) -> list:
        with self.lock:
            return [m for _, m in self.items if isinstance(m, cls)]

    def health(self, service: str) -> Health | None:
        found = [h for h in self.of(Health) if h.service == service]
        return found[-1] if found else None

    def wait_health(self, service: str, predicate, timeout: float = 15.0) -> Health:
        def check():
            h = self.health(service)
            return h if h is not None and predicate(h) else None
        return wait_for(check, timeout, what=f"health of {service}")

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture
def bus(router):
    b = Bus(router)
    yield b
    b.close()


@pytest.fixture
def pty():
    p = Pty()
    yield p
    p.close()


def paced(pty: Pty, frames: list[bytes], rate_hz: float = 100.0) -> None:
    """Write frames at the device's rate, as a real IMU would (the clock model measures it)."""
    start = time.monotonic()
    for i, frame in enumerate(frames):
        delay = start + i / rate_hz - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pty.write(frame)


def _reader(procs, module: str, *args: str, router: str):
    return procs.module(module, *args, "--connect", router)


def _imu_reader_on_a_link(procs, router: str, tmp_path: Path):
    """An imu-reader on a udev-style link to a pseudo-terminal, as a USB device is named: (link, pty, reader)."""
    link = tmp_path / "ttyIMU"
    first = Pty()
    os.symlink(first.path, link)
    return link, first, _reader(procs, "services.imu_reader", "--port", str(link), router=router)


def _counts(cal: Calibration, i: int) -> list[int]:
    """Deterministic channel counts that include bytes equal to 'A' (0x41) and 'Z' (0x5A)."""
    base = [0x41, 0x15A, 0x241, 0x35A, 512, 1023, 0, 0x141 + (i % 7), 600 + (i % 50)]
    return [base[k] for k, name in enumerate(("mag_x", "mag_y", "mag_z", "accel_x", "accel_y", "accel_z",
                                               "gyro_x", "gyro_y", "gyro_z")) if name in cal.active]


@pytest.mark.parametrize("fmt", ["binary", "ascii"])
def test_imu_reader_publishes_converted_samples(procs, router, bus, pty, fmt):
    cal = Calibration()
    reader = _reader(procs, "services.imu_reader", "--port", pty.path, "--format", fmt, router=router)
    bus.wait_health("imu-reader", lambda h: h.status == "ok")
    encode = encode_binary if fmt == "binary" else encode_ascii
    frames = [encode(65530 + i, _counts(cal, i)) for i in range(40) if i != 20]  # one dropped, wraps at 65536
    pieces = [b"\x00garbageZA" + frames[0]] + frames[1:10] + [b"AZ\xff" + frames[10]] + frames[11:]
    stream = b"".join(pieces)
    paced(pty, pieces)
    wait_for(lambda: len(bus.of(ImuSample)) >= 39, 10, what="39 IMU samples")
    samples = bus.of(ImuSample)
    assert [s.count for s in samples] == [(65530 + i) % 65536 for i in range(40) if i != 20]
    for s in samples:
        i = (s.count - 65530) % 65536
        counts = _counts(cal, i)
        assert s.raw == counts
        assert s.accel_mps2 == pytest.approx(cal.accel_mps2(counts[3:6]).tolist())
        assert s.gyro_radps == pytest.approx(cal.gyro_radps(counts[6:9]).tolist())
        assert s.mag_ut == pytest.approx(cal.mag_ut(counts[0:3]).tolist())
        assert s.temp_c is None
        assert s.t_ns <= s.t_rx_ns
    raw = b"".join(c.data for c in bus.of(RawChunk) if c.device == "imu")
    assert raw == stream
    health = bus.wait_health("imu-reader", lambda h: h.counters.get("frames_ok", 0) >= 39)
    assert health.counters["dropped"] == 1
    assert health.counters["frames_bad"] >= 1
    assert health.counters["bytes"] == len(stream)
    # the device as declared fields on device/imu (the recorder's "device" record), not in Health's words
    info = bus.of(DeviceInfo)[-1]
    assert info.src == health.src and codec.to_dict(info) == dict(
        codec.to_dict(info), device="imu", model="sparkfun-imu-6dof-v4", port=pty.path, baud=115200, gpsd=None,
        format=fmt, calibration="default", channels=["mag", "accel", "gyro"], accel_range_g=1.5, mag_units=None,
        true_north=None)
    assert health.detail == f"reading {pty.path}"
    reader.signal(15)
    assert reader.wait(10) == 0


def test_imu_reader_with_channels_disabled(procs, router, bus, pty, tmp_path):
    cal_file = tmp_path / "cal.json"
    cal_file.write_text(json.dumps({"active": ["accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z"],
                                    "accel_range_g": 6}))
    cal = Calibration.load(cal_file)
    reader = _reader(procs, "services.imu_reader", "--port", pty.path, "--calibration", str(cal_file),
                     "--no-raw", router=router)
    bus.wait_health("imu-reader", lambda h: h.status == "ok")
    pty.write(b"".join(encode_binary(i, [0x5A, 0x41, 800, 510, 520, 530]) for i in range(20)))
    wait_for(lambda: len(bus.of(ImuSample)) >= 20, 10, what="20 IMU samples")
    s = bus.of(ImuSample)[5]
    assert s.mag_ut is None and s.raw == [0x5A, 0x41, 800, 510, 520, 530]
    assert s.accel_mps2 == pytest.approx(cal.accel_mps2([0x5A, 0x41, 800]).tolist())
    assert not bus.of(RawChunk)
    reader.signal(2)
    assert reader.wait(10) == 0


def test_a_reader_that_gets_only_garbage_says_degraded_and_why(procs, router, bus, pty):
    """A wrong baud or format streams bytes and no valid frame: Health says "degraded" with the
    reason, and "ok" again once valid frames come."""
    import threading

    import numpy as np

    reader = _reader(procs, "services.imu_reader", "--port", pty.path, "--no-raw", router=router)
    bus.wait_health("imu-reader", lambda h: h.status == "ok")
    stop = threading.Event()

    def garbage():          # what an IMU at another baud looks like: bytes, never a frame
        rng = np.random.default_rng(3)
        while not stop.wait(0.05):
            pty.write(bytes(rng.integers(0, 256, 120, dtype=np.uint8).tolist()).replace(b"A", b"a"))

    feeder = threading.Thread(target=garbage, daemon=True)
    feeder.start()
    try:
        bad = bus.wait_health("imu-reader", lambda h: h.status == "degraded", timeout=30)
    finally:
        stop.set()
        feeder.join(timeout=5)
    assert "no valid frame" in bad.detail and "wrong baud" in bad.detail, bad.detail
    paced(pty, [encode_binary(i, [512] * 9) for i in range(300)])
    bus.wait_health("imu-reader", lambda h: h.status == "ok" and h.counters.get("frames_ok", 0) >= 100, timeout=30)
    reader.signal(15)
    assert reader.wait(10) == 0


def test_compass_reader(procs, router, bus, pty):
    reader = _reader(procs, "services.compass_reader", "--port", pty.path, router=router)
    bus.wait_health("compass-reader", lambda h: h.status == "ok")
    example = b"$C212.4P2.5R-14.0T28.4Mx107977.90My-79422.00Mz173.27Ax0.045Ay-0.245Az0.977*3A\r\n"
    partial = encode_compass({"heading": 10.0, "roll": 1.5})
    bad = example.replace(b"*3A", b"*3B")
    pty.write(example + b"$C1*zz\r\n" + partial + bad + b"$C10.0P1.0" + example)
    wait_for(lambda: len(bus.of(CompassSample)) >= 3, 10, what="3 compass samples")
    first, second, third = bus.of(CompassSample)
    assert first.heading_deg == 212.4 and first.pitch_deg == 2.5 and first.roll_deg == -14.0
    assert first.temp_c == 28.4 and first.true_north is False
    assert first.accel_mps2 == pytest.approx([0.045 * 9.80665, 0.245 * 9.80665, -0.977 * 9.80665])
    assert first.mag_ut == pytest.approx([10797.79, 7942.2, -17.327])
    # 79 bytes at 19200 baud, 10 bits per byte
    assert first.t_rx_ns - first.t_ns == 79 * round(10e9 / 19200)
    assert second.heading_deg == 10.0 and second.roll_deg == 1.5
    assert second.pitch_deg is None and second.mag_ut is None and second.accel_mps2 is None
    health = bus.wait_health("compass-reader", lambda h: h.counters.get("frames_ok", 0) >= 3)
    assert health.counters["frames_bad_checksum"] == 2
    assert health.counters["frames_bad_framing"] == 1
    reader.stop()
    assert reader.popen.returncode == 0


def test_gps_reader_through_pty_agrees_with_gpsd(procs, router, bus, pty):
    """A real capture through a pty into a real gps-reader; fixes agree with gpsd's TPVs."""
    log = GPSD_DIR / "mt3339.log"
    reader = _reader(procs, "services.gps_reader", "--port", pty.path, router=router)
    bus.wait_health("gps-reader", lambda h: h.status == "ok")
    lines = receiver_lines(log)
    pty.write(b"".join(lines))
    expected = [json.loads(l) for l in Path(str(log) + ".chk").read_text().splitlines() if l.startswith("{")]
    tpv = [r for r in expected if r.get("class") == "TPV" and r.get("mode", 0) >= 2]
    wait_for(lambda: len(bus.of(GpsFix)) >= 30, 15, what="30 fixes")
    fixes = bus.of(GpsFix)
    for r in tpv:
        assert any(abs(f.lat_deg - r["lat"]) <= 1e-6 and abs(f.lon_deg - r["lon"]) <= 1e-6 for f in fixes)
    first = fixes[0]
    assert first.fix == 2 and first.num_sats == 10 and first.hdop == 0.98 and first.alt_msl_m == 1127.7
    assert first.geoid_sep_m == -19.6 and first.pos_std_m is None
    assert first.speed_mps == pytest.approx(0.03 * 1852 / 3600) and first.course_deg == 225.97
    assert first.t_utc_ns == 1428956800 * 10**9 and first.sentences == ["GPGGA", "GPGSA", "GPRMC", "GPZDA"]
    reader.stop()
    assert reader.popen.returncode == 0


def test_gps_reader_counts_bad_sentences(procs, router, bus, pty):
    reader = _reader(procs, "services.gps_reader", "--port", pty.path, "--baud", "9600", router=router)
    bus.wait_health("gps-reader", lambda h: h.status == "ok")
    good = b"$GPGGA,202640.000,4404.1306,N,12118.8515,W,2,10,0.98,1127.7,M,-19.6,M,0000,0000*6C\r\n"
    pty.write(b"$GPGGA,202639.000,4404.1306,N,12118.8515,W,2,10,0.98,1127.7,M,-19.6,M,0000,0000\r\n"
              + good.replace(b"*6C", b"*6D") + b"$GPGGA,12a519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*"
              + b"%02X" % _xor(b"GPGGA,12a519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") + b"\r\n"
              + good)
    wait_for(lambda: bus.of(GpsFix), 10, what="a fix")  # published after 1.5 s without sentences
    fix, = bus.of(GpsFix)
    assert fix.lat_deg == pytest.approx(44.0688433333) and fix.t_utc_ns is None  # no date was ever sent
    assert fix.speed_mps is None and fix.course_deg is None and fix.pos_std_m is None
    health = bus.wait_health("gps-reader", lambda h: h.counters.get("frames_bad", 0) >= 3)
    assert health.counters["frames_bad_no_checksum"] == 1
    assert health.counters["frames_bad_checksum"] == 1
    assert health.counters["frames_bad_parse"] == 1
    reader.stop()


def _xor(body: bytes) -> int:
    value = 0
    for b in body:
        value ^= b
    return value


class FakeGpsd:
    """A small TCP server speaking gpsd's JSON: waits for ?WATCH, then sends a capture's .chk reports."""

    def __init__(self, lines: list[str]):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.lines = lines
        self.watch = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        self.sock.settimeout(20)
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        with conn:
            conn.sendall(b'{"class":"VERSION","release":"3.20","proto_major":3,"proto_minor":14}\n')
            conn.settimeout(20)
            data = b""
            while b"?WATCH" not in data:
                chunk = conn.recv(1024)
                if not chunk:
                    return
                data += chunk
            self.watch.set()
            conn.sendall(b"not json\n")
            for line in self.lines:
                conn.sendall(line.encode() + b"\n")
            time.sleep(5)

    def close(self) -> None:
        self.sock.close()


def test_gps_reader_gpsd_mode(procs, router, bus):
    chk = GPSD_DIR / "haicom-305N.log.chk"
    reports = [l for l in chk.read_text().splitlines() if l.startswith("{")]
    server = FakeGpsd(reports)
    try:
        reader = _reader(procs, "services.gps_reader", "--gpsd", f"127.0.0.1:{server.port}", router=router)
        tpv = [json.loads(l) for l in reports if '"TPV"' in l]
        wait_for(lambda: len(bus.of(GpsFix)) >= len(tpv), 15, what="one fix per TPV")
        assert server.watch.is_set()
        fixes = bus.of(GpsFix)
        for r, f in zip(tpv, fixes):
            if r.get("mode", 0) >= 2:
                assert f.fix >= 1 and abs(f.lat_deg - r["lat"]) <= 1e-6 and abs(f.lon_deg - r["lon"]) <= 1e-6
            else:
                assert f.fix == 0 and f.lat_deg is None and f.lon_deg is None
        assert not bus.of(RawChunk)
        health = bus.wait_health("gps-reader", lambda h: h.counters.get("fixes", 0) >= len(tpv))
        assert health.counters["frames_bad_parse"] == 1
        info = bus.of(DeviceInfo)[-1]
        assert (info.device, info.model, info.gpsd, info.port, info.baud) == \
            ("gps", "gpsd", f"127.0.0.1:{server.port}", None, None)
        reader.stop()
        assert reader.popen.returncode == 0
    finally:
        server.close()


def test_gps_reader_through_a_real_gpsd(procs, router, bus, pty, tmp_path):
    """Debian's gpsd reads a receiver's real capture from a pseudo-terminal; gps-reader --gpsd
    turns its reports into GpsFix: every position is one gpsd's own regression output (.chk) has."""
    import shutil

    gpsd = shutil.which("gpsd") or next((p for p in ("/usr/sbin/gpsd", "/sbin/gpsd") if os.path.exists(p)), None)
    if gpsd is None:
        pytest.skip("no gpsd: `make test` installs Debian's gpsd as root")
    port = free_port()
    procs.start([gpsd, "-N", "-n", "-b", "-S", str(port), "-F", str(tmp_path / "gpsd.sock"), pty.path])
    log = GPSD_DIR / "haicom-305N.log"
    sentences = [line for line in log.read_bytes().splitlines(keepends=True) if line.startswith(b"$")]
    expected = {(round(r["lat"], 6), round(r["lon"], 6))
                for r in (json.loads(line) for line in log.with_suffix(".log.chk").read_text().splitlines()
                          if '"TPV"' in line) if r.get("mode", 0) >= 2}
    stop = threading.Event()

    def receiver():         # the capture at about its own pace, over and over, until the test has enough
        while not stop.is_set():
            for line in sentences:
                if stop.wait(0.01):
                    return
                pty.write(line)

    feeder = threading.Thread(target=receiver, daemon=True)
    feeder.start()
    try:
        reader = _reader(procs, "services.gps_reader", "--gpsd", f"127.0.0.1:{port}", router=router)
        wait_for(lambda: sum(f.lat_deg is not None for f in bus.of(GpsFix)) >= 30, 60, what="30 fixes from gpsd")
    finally:
        stop.set()
        feeder.join(timeout=5)
    fixes = [f for f in bus.of(GpsFix) if f.lat_deg is not None]
    assert all(f.fix >= 1 and (round(f.lat_deg, 6), round(f.lon_deg, 6)) in expected for f in fixes), \
        [(f.lat_deg, f.lon_deg) for f in fixes if (round(f.lat_deg, 6), round(f.lon_deg, 6)) not in expected][:3]
    assert len({(f.lat_deg, f.lon_deg) for f in fixes}) >= 10
    info = bus.of(DeviceInfo)[-1]
    assert (info.model, info.gpsd) == ("gpsd", f"127.0.0.1:{port}")
    reader.stop()
    assert reader.popen.returncode == 0


MODELS = {"imu": "sparkfun-imu-6dof-v4 (binary)", "compass": "oceanserver-os5000", "gps": "nmea-0183"}
BAUDS = {"imu": 115200, "compass": 19200, "gps": 4800}


def _documented_counters(reader: str) -> list[str]:
    """The Health counters docs/devices.md's table lists for ``reader`` (``frames_bad_{a,b}`` expanded)."""
    row = next(line for line in (ROOT / "docs" / "devices.md").read_text().splitlines()
               if line.startswith(f"| {reader} |"))
    column = re.sub(r"\([^)]*\)", "", row.split("|")[3])         # "frames_ok (sentences used)"
    names = []
    for stem, reasons in re.findall(r"([a-z_]+)(?:\{([a-z_,]+)\})?", column):
        names += [stem + r for r in reasons.split(",")] if reasons else [stem]
    return names


def test_a_fresh_reader_says_what_it_reads_and_reports_every_documented_counter_at_zero(procs, router, bus):
    """At start each reader prints one line: its device, its port, the keys it publishes. Before any
    byte comes, its first Health has every counter docs/devices.md lists, at zero: a monitoring
    script indexes ``counters["port_errors"]`` and never meets a missing key."""
    ptys = {name: Pty() for name in ("imu-reader", "compass-reader", "gps-reader")}
    try:
        readers = [_reader(procs, f"services.{name.replace('-', '_')}", "--port", p.path, router=router)
                   for name, p in ptys.items()]
        for name in ptys:
            bus.wait_health(name, lambda h: True, timeout=20)
            first = next(h for h in bus.of(Health) if h.service == name)
            documented = _documented_counters(name)
            assert len(documented) >= 10 and "frames_bad_invalid" in documented, documented
            assert {c: first.counters.get(c) for c in documented} == dict.fromkeys(documented, 0), first.counters
        for (name, p), reader in zip(ptys.items(), readers):
            assert reader.stop(timeout=10) == 0, reader.output
            device = name.removesuffix("-reader")
            assert reader.stdout_lines[:1] == [f"{name}: {MODELS[device]} on {p.path} at {BAUDS[device]} baud -> "
                                               f"d2s2/unit1/sensor/{device}, d2s2/unit1/raw/{device}"], reader.output
    finally:
        for p in ptys.values():
            p.close()


def test_missing_port_keeps_retrying_then_reads(procs, router, bus, tmp_path):
    """A port that does not exist at start is not a configuration error: degraded, then it appears."""
    link = tmp_path / "ttyCOMPASS"
    reader = _reader(procs, "services.compass_reader", "--port", str(link), router=router)
    h = bus.wait_health("compass-reader", lambda h: h.counters.get("open_failures", 0) >= 2)
    assert h.status == "degraded" and h.detail.startswith(f"cannot open {link}")
    # the reader describes its device while the port is missing; repeated, so a late subscriber learns it
    infos = wait_for(lambda: [i for i in bus.of(DeviceInfo) if i.src == h.src][1:] or None, 10,
                     what="a repeated DeviceInfo")
    assert (infos[0].device, infos[0].model, infos[0].port, infos[0].baud, infos[0].mag_units,
            infos[0].true_north, infos[0].format) == ("compass", "oceanserver-os5000", str(link), 19200, "mG", False,
                                                     None)
    dev = Pty()
    try:
        os.symlink(dev.path, link)
        bus.wait_health("compass-reader", lambda h: h.status == "ok")
        dev.write(encode_compass({"heading": 1.0}))
        wait_for(lambda: bus.of(CompassSample), 10, what="a compass sample")
        assert bus.health("compass-reader").counters.get("reconnects", 0) == 0
    finally:
        reader.stop()
        dev.close()


def test_pty_closed_and_reopened_reconnects_once_and_loses_nothing(procs, router, bus, tmp_path):
    link, first, reader = _imu_reader_on_a_link(procs, router, tmp_path)
    cal = Calibration()
    try:
        bus.wait_health("imu-reader", lambda h: h.status == "ok")
        t_first = time.monotonic()
        paced(pty=first, frames=[encode_binary(i, _counts(cal, i)) for i in range(50)])
        wait_for(lambda: len(bus.of(ImuSample)) >= 50, 10, what="50 samples before the close")
        # The device disappears (cable pulled, Bluetooth dropped) and udev removes its link. Keeping the
        # link would point it at a /dev/pts number the kernel may give to another process's pty meanwhile.
        link.unlink()
        first.close()
        bus.wait_health("imu-reader", lambda h: h.status == "degraded")
        time.sleep(2.0)
        second = Pty()
        os.symlink(second.path, link)  # the device comes back, maybe under another /dev/pts number
        try:
            h = bus.wait_health("imu-reader", lambda h: h.status == "ok" and h.counters.get("reconnects", 0) >= 1)
            # the device kept counting while it was away
            resume = round((time.monotonic() - t_first) * 100.0)
            paced(second, [encode_binary(i, _counts(cal, i)) for i in range(resume, resume + 100)])
            wait_for(lambda: len(bus.of(ImuSample)) >= 150, 10, what="100 samples after the reopen")
            time.sleep(0.3)
            counts = [s.count for s in bus.of(ImuSample)]
            assert counts == list(range(50)) + list(range(resume, resume + 100))
            h = bus.wait_health("imu-reader", lambda h: h.counters.get("frames_ok", 0) >= 150)
            assert h.counters["reconnects"] == 1
            assert h.counters["dropped"] == resume - 50
            assert h.counters.get("clock_resets", 0) == 0
        finally:
            second.close()
    finally:
        reader.stop()
        first.close()


def test_reopened_port_never_splices_old_and_new_bytes_into_a_frame(procs, router, bus, tmp_path):
    """The device goes away in the middle of a frame; the new connection starts in the middle of
    another. Neither half makes a sample with the other: the parser starts afresh on reopen."""
    link, first, reader = _imu_reader_on_a_link(procs, router, tmp_path)
    cal = Calibration()
    try:
        bus.wait_health("imu-reader", lambda h: h.status == "ok")
        paced(first, [encode_binary(i, _counts(cal, i)) for i in range(50)])
        first.write(encode_binary(50, [100] * 9)[:10])  # half a frame, then the cable is pulled
        wait_for(lambda: len(bus.of(ImuSample)) >= 50, 10, what="50 samples before the close")
        link.unlink()
        first.close()
        bus.wait_health("imu-reader", lambda h: h.status == "degraded")
        second = Pty()
        os.symlink(second.path, link)
        try:
            bus.wait_health("imu-reader", lambda h: h.status == "ok" and h.counters.get("reconnects", 0) >= 1)
            # the restarted device, first read mid-frame: the tail of frame 0 completes the old half
            # into 22 bytes that look like a frame with count 50, continuing the old stream
            tail = encode_binary(0, [900] * 9)[10:]
            paced(second, [tail] + [encode_binary(i, [900] * 9) for i in range(1, 60)])
            wait_for(lambda: any(s.count == 59 for s in bus.of(ImuSample)), 10, what="the new device's samples")
            after = [s for s in bus.of(ImuSample)[50:]]
            assert all(s.raw == [900] * 9 for s in after), [s.count for s in after if s.raw != [900] * 9]
            assert [s.count for s in after] == list(range(3, 60))  # a restart: the clock restarts on 1, 2, 3
            h = bus.wait_health("imu-reader", lambda h: h.counters.get("frames_ok", 0) >= 107)
            assert h.counters["frames_bad_framing"] >= 1 and h.counters["clock_resets"] == 1
        finally:
            second.close()
    finally:
        reader.stop()
        first.close()


@pytest.mark.parametrize("args", [
    ["services.imu_reader", "--port", "nope://x"],
    ["services.imu_reader", "--port", "/dev/null", "--baud", "-1"],
    ["services.imu_reader", "--port", "/dev/null", "--channels", "mag"],
    ["services.compass_reader", "--port", ""],
    ["services.gps_reader", "--gpsd", "nohostport"],
    ["services.gps_reader", "--gpsd", "::1:2947"],  # an IPv6 host without its brackets
    ["services.gps_reader", "--gpsd", "[::1]2947"],
    ["services.gps_reader", "--gpsd", "host/x:2947"],
    ["services.gps_reader", "--gpsd", "h?x=1:2947"],
    ["services.gps_reader", "--gpsd", "h x:2947"],
    ["services.gps_reader", "--gpsd", "host:\u0663"],  # an Arabic-Indic 3 is a digit to str.isdigit
    ["services.gps_reader"],
    ["services.imu_reader", "--port", "/dev/null", "--format", "hex"],
    ["services.compass_reader", "--port", "/dev/tty\udcff"],     # a path that is not UTF-8 (os.fsdecode)
    ["services.imu_reader", "--port", "/dev/null", "--calibration", "/nonexistent.json"],
])
def test_bad_configuration_exits_2_with_one_line(procs, args):
    proc = procs.module(*args, "--connect", NO_ROUTER)
    assert proc.wait(20) == 2
    lines = [l for l in proc.stderr_lines if l.strip()]
    assert len(lines) == 1 and "error" in lines[0]


@pytest.mark.parametrize("text, url", [("localhost:2947", "socket://localhost:2947"),
                                       ("[::1]:2947", "socket://[::1]:2947"), ("10.0.0.2:02947", "socket://10.0.0.2:2947")])
def test_gpsd_host_port_forms(text, url):
    from services.gps_reader.cli import config_from_args, parse_args
    assert config_from_args(parse_args(["--gpsd", text])).port.url == url


BAD_NETWORK_URLS = ["socket://nohost", "socket://h:99999", "socket://h:0", "rfc2217://nohost", "rfc2217://h:99999",
                    "rfc2217://h:80?bogus=1"]


@pytest.mark.parametrize("module, url", [("services.imu_reader", url) for url in BAD_NETWORK_URLS]
                         + [(m, url) for m in ("services.compass_reader", "services.gps_reader")
                            for url in ("socket://nohost", "rfc2217://h:99999")])
def test_bad_network_port_exits_2_with_one_line(procs, module, url):
    proc = procs.module(module, "--port", url)
    assert proc.wait(20) == 2
    lines = [l for l in proc.stderr_lines if l.strip()]
    assert len(lines) == 1 and "error" in lines[0] and url in lines[0], lines


@pytest.mark.parametrize("content, key", [
    ({"accel_range_g": "abc"}, "accel_range_g"), ({"accel_range_g": None}, "accel_range_g"),
    ({"accel_zero_v": 5}, "accel_zero_v"), ({"accel_zero_v": ["a", "b", "c"]}, "accel_zero_v"),
    ({"axes": ["+x", "+y"]}, "axes"), ({"axes": ["+x", "+y", "-z"]}, "axes"),
    ({"gyro_v_per_dps": 0}, "gyro_v_per_dps"), ({"mag_ut_per_v": "x"}, "mag_ut_per_v"),
    ([1, 2, 3], "object"),
])
def test_bad_calibration_file_exits_2_with_one_line(procs, tmp_path, content, key):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(content))
    proc = procs.module("services.imu_reader", "--port", "/dev/null", "--calibration", str(path))
    assert proc.wait(20) == 2
    lines = [l for l in proc.stderr_lines if l.strip()]
    assert len(lines) == 1 and "error" in lines[0] and key in lines[0], lines


@pytest.mark.parametrize("content, reason", [
    (json.dumps({"accel_range_g": 2.0}).encode("utf-16"), "not UTF-8"),  # Windows Notepad's "Unicode"
    (b"[" * 100_000, "nested too deeply"),
    (b"\xff\xfe\x00garbage", "not UTF-8"),
], ids=["utf16", "deep", "binary"])
def test_calibration_file_that_is_not_utf8_json_exits_2_with_one_line(procs, tmp_path, content, reason):
    path = tmp_path / "cal.json"
    path.write_bytes(content)
    proc = procs.module("services.imu_reader", "--port", "/dev/null", "--calibration", str(path))
    assert proc.wait(20) == 2
    lines = [l for l in proc.stderr_lines if l.strip()]
    assert len(lines) == 1 and reason in lines[0] and str(path) in lines[0], lines


def test_calibration_file_with_a_byte_order_mark_is_read(tmp_path):
    path = tmp_path / "cal.json"
    path.write_bytes(json.dumps({"accel_range_g": 2.0}).encode("utf-8-sig"))
    assert Calibration.load(path).accel_range_g == 2.0


def test_gps_reader_a_satellite_count_beyond_any_receiver_costs_only_that_field(procs, router, bus, pty):
    """A satellite count beyond 64 bits (which the bus cannot even carry) is nil and counted; the
    fix and its position are published as the others are."""
    reader = _reader(procs, "services.gps_reader", "--port", pty.path, "--baud", "9600", router=router)
    bus.wait_health("gps-reader", lambda h: h.status == "ok")
    sats = ["08", "99999999999999999999999", "09", "99999999999999999999999", "10", "11"]
    data = b""
    for k, n in enumerate(sats):
        gga = f"GPGGA,12000{k}.00,4807.038,N,01131.000,E,1,{n},0.9,545.4,M,46.9,M,,".encode()
        rmc = f"GPRMC,12000{k}.00,A,4807.038,N,01131.000,E,0.0,0.0,230394,,,A".encode()
        data += b"".join(b"$" + body + b"*%02X\r\n" % _xor(body) for body in (gga, rmc))
    pty.write(data)  # one write: the fixes arrive in one or few chunks
    wait_for(lambda: len(bus.of(GpsFix)) >= 5, 10, what="5 fixes")    # the sixth's epoch is still open
    health = bus.wait_health("gps-reader", lambda h: h.counters.get("fixes", 0) >= 5)
    fixes = bus.of(GpsFix)
    assert [f.num_sats for f in fixes[:5]] == [8, None, 9, None, 10]
    assert all(f.fix == 1 and f.lat_deg is not None for f in fixes)
    assert health.counters.get("frames_bad_range") == 2 and health.counters.get("frames_bad_invalid", 0) == 0
    reader.stop()
    assert not any("Traceback" in line for line in reader.stderr_lines)


class TcpDevice:
    """A device behind a TCP serial server (``socket://``), which the test can stop and restart on its port."""

    def __init__(self, port: int = 0):
        self.server = socket.socket()
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", port))
        self.server.listen(1)
        self.server.settimeout(20)
        self.port = self.server.getsockname()[1]
        self.conn = None

    def accept(self) -> None:
        self.conn, _ = self.server.accept()

    def write(self, data: bytes) -> None:
        self.conn.sendall(data)

    def close(self) -> None:
        for s in (self.conn, self.server):
            if s is not None:
                s.close()


def test_socket_port_server_restart_reconnects_once(procs, router, bus):
    dev = TcpDevice(free_port())    # outside the ephemeral range: nothing else takes it while the server is away
    reader = _reader(procs, "services.compass_reader", "--port", f"socket://127.0.0.1:{dev.port}", router=router)
    try:
        dev.accept()
        bus.wait_health("compass-reader", lambda h: h.status == "ok")  # pyserial flushes input when it opens
        dev.write(b"".join(encode_compass({"heading": float(k)}) for k in range(5)))
        wait_for(lambda: len(bus.of(CompassSample)) >= 5, 10, what="5 sentences")
        dev.close()  # the serial server goes away...
        time.sleep(2.0)
        dev = TcpDevice(dev.port)  # ...and comes back on the same port
        dev.accept()
        bus.wait_health("compass-reader", lambda h: h.counters.get("reconnects", 0) >= 1)
        dev.write(b"".join(encode_compass({"heading": float(k)}) for k in range(5, 20)))
        wait_for(lambda: len(bus.of(CompassSample)) >= 20, 10, what="15 more sentences")
        assert [c.heading_deg for c in bus.of(CompassSample)] == [float(k) for k in range(20)]
        h = bus.wait_health("compass-reader", lambda h: h.counters.get("frames_ok", 0) >= 20)
        assert h.counters["reconnects"] == 1
    finally:
        reader.stop()
        dev.close()
    assert reader.popen.returncode == 0
