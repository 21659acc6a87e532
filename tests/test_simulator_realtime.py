"""device-sim in real time as a real process: ptys, a ports file, paced frames, clean exits."""

import dataclasses
import json
import re
import signal
import struct
import time

import numpy as np
import pytest
import serial
from pynmeagps import NMEAReader

from devices.sentences import checksum_hex
from support import PYTHON, wait_for

SIM = [PYTHON, "-m", "simulator"]
#: the simulator maps its scenario clock onto the host clock once, from two readings; a few ms
#: cover that and the clocks' slew over a run (a simulator writing ahead is seconds early)
EARLY_SLACK_NS = 20_000_000


def _imu_frames(data: bytes) -> list[int]:
    """Counters of the valid 22-byte binary frames, resynchronising on A ... Z with continuous counters."""
    counters, i = [], 0
    while i + 22 <= len(data):
        if data[i] == ord("A") and data[i + 21] == ord("Z"):
            count = struct.unpack(">H", data[i + 1:i + 3])[0]
            values = struct.unpack(">9H", data[i + 3:i + 21])
            if max(values) <= 1023 and (not counters or count == (counters[-1] + 1) % 65536):
                counters.append(count)
                i += 22
                continue
            if not counters:
                counters.append(count)
                i += 22
                continue
        i += 1
    return counters


def test_ptys_stream_valid_frames_at_the_scenario_rates(procs, tmp_path):
    """Each port carries the model's bytes for this seed, in order, none of them before its time.

    The pacing is checked on the side a loaded machine cannot blur: a byte read at host time T was
    written no later than T, so no frame may be read before its scheduled arrival (a simulator that
    wrote ahead of the scenario clock, or all at once, fails). How late frames come is the machine's
    business, not the simulator's: the read goes on until the first seconds of every device are in."""
    from simulator import devices, realtime, scenario

    ports_file = tmp_path / "ports.json"
    sim = procs.start([*SIM, "--scenario", "demo", "--seed", "2", "--ports-file", str(ports_file),
                       "--duration", "30"])
    for dev in ("imu", "compass", "gps"):
        sim.wait_line(f"device-sim: {dev} on /dev/pts/", timeout=20)
    ports = json.loads(ports_file.read_text())
    assert set(ports) == {"imu", "compass", "gps"} and all(p.startswith("/dev/pts/") for p in ports.values())
    lines = {d: serial.serial_for_url(p, baudrate=b, timeout=0.05)
             for (d, p), b in zip(ports.items(), (115200, 19200, 4800))}
    # enough to see every device at work: 6 s of IMU frames and compass sentences, six GPS epochs
    enough = {"imu": lambda b: len(b) >= 600 * 22, "compass": lambda b: b.count(b"\r\n") >= 60,
              "gps": lambda b: b.count(b"GGA,") >= 6}
    got = {d: bytearray() for d in lines}
    reads = {d: [] for d in lines}    # (host time just after the read, bytes read so far)
    try:
        deadline = time.monotonic() + 60          # only against a hang
        while not all(enough[d](got[d]) for d in got) and time.monotonic() < deadline:
            for d, line in lines.items():
                chunk = line.read(4096)
                if chunk:
                    got[d] += chunk
                    reads[d].append((time.time_ns(), len(got[d])))
    finally:
        for line in lines.values():
            line.close()
    assert all(enough[d](got[d]) for d in got), {d: len(b) for d, b in got.items()}
    start_ns = int(re.search(r"from t_ns (\d+)", sim.wait_line("device-sim: streaming", timeout=20)).group(1))

    # byte for byte what the model emits for this seed and start (the GPS sentences carry the time)
    model = devices.simulate(dataclasses.replace(scenario.load("demo"), start_ns=start_ns), 2, 30.0)
    plan = realtime.schedule(model)
    for k, d in enumerate(realtime.DEVICES):
        idx = np.flatnonzero(plan.dev == k)
        expected = b"".join(plan.data[i] for i in idx)
        assert bytes(got[d]) == expected[:len(got[d])], d
        # none early: the write that holds the last byte of each read was due by the time of the read
        ends = np.cumsum([len(plan.data[i]) for i in idx])
        due_ns = start_ns + plan.t_s[idx] * 1e9
        early = [(t_read, n, due_ns[np.searchsorted(ends, n)] - t_read) for t_read, n in reads[d]
                 if due_ns[np.searchsorted(ends, n)] > t_read + EARLY_SLACK_NS]
        assert not early, (d, "read before they were due (host ns, bytes, ns early):", early[:5])
    counters = _imu_frames(bytes(got["imu"]))
    assert len(counters) == len(got["imu"]) // 22
    assert counters == [c % 65536 for c in range(counters[0], counters[0] + len(counters))]
    compass = [s for s in bytes(got["compass"]).split(b"\r\n") if s.startswith(b"$C") and b"*" in s]
    assert len(compass) >= 60
    for s in compass:
        body, cc = s[1:].split(b"*")
        assert checksum_hex(body) == cc.decode()
    nmea = [s + b"\r\n" for s in bytes(got["gps"]).split(b"\r\n") if s.startswith(b"$GP")]
    ids = [NMEAReader.parse(s, validate=1).msgID for s in nmea]
    assert ids.count("GGA") >= 6 and "RMC" in ids and "GST" in ids
    sim.signal(signal.SIGTERM)
    assert sim.wait(timeout=15) == 0
    assert "device-sim: done (stopped)" in sim.output


def test_unread_ports_never_block_and_the_run_ends_by_itself(procs, tmp_path):
    ports_file = tmp_path / "ports.json"
    sim = procs.start([*SIM, "--scenario", "test3", "--ports-file", str(ports_file), "--duration", "4"])
    wait_for(ports_file.exists, 20, what="ports file")
    assert sim.wait(timeout=30) == 0
    done = [line for line in sim.stdout_lines if "device-sim: done (scenario over)" in line]
    assert done and "dropped" in done[0]


def test_sigint_ends_cleanly(procs, tmp_path):
    ports_file = tmp_path / "ports.json"
    sim = procs.start([*SIM, "--scenario", "test1", "--ports-file", str(ports_file)])
    sim.wait_line("device-sim: streaming", timeout=20)
    sim.signal(signal.SIGINT)
    assert sim.wait(timeout=15) == 0


@pytest.mark.parametrize("args, reason", [
    (["--scenario", "nope", "--batch", "x"], "unknown scenario 'nope'"),
    (["--scenario", "demo"], "one of the arguments --ports-file --batch --serve is required"),
    (["--scenario", "demo", "--batch", "x", "--duration", "-1"], "--duration must be > 0"),
    (["--scenario", "demo", "--ports-file", "/nonexistent/dir/p.json"], "no such directory"),
    (["--scenario", "demo", "--ports-file", "p.json", "--raw"], "--raw needs --batch"),
])
def test_bad_options_exit_2_with_one_line(procs, args, reason):
    proc = procs.start([*SIM, *args])
    assert proc.wait(timeout=30) == 2
    assert len(proc.stderr_lines) == 1 and reason in proc.stderr_lines[0]


def test_batch_cli_writes_the_file(procs, tmp_path):
    proc = procs.start([*SIM, "--scenario", "demo", "--seed", "4", "--batch", str(tmp_path), "--duration", "5"])
    assert proc.wait(timeout=60) == 0
    assert (tmp_path / "demo-s4.mcap").stat().st_size > 10000


def test_publish_truth_through_a_real_router(procs, router, tmp_path):
    from bus_schema import codec, keys
    from bus_schema.messages import Truth
    from services.common import BusConfig, open_session

    received = []
    with open_session(BusConfig(connect=(router,))) as session:
        sub = session.declare_subscriber(keys.truth("d2s2", "unit1"),
                                         lambda s: received.append(codec.decode(Truth, s.payload.to_bytes())))
        sim = procs.start([*SIM, "--scenario", "demo", "--ports-file", str(tmp_path / "p.json"), "--duration", "3",
                           "--publish-truth", "--connect", router])
        assert sim.wait(timeout=40) == 0
        wait_for(lambda: len(received) >= 25, 10, what="truth messages")
        sub.undeclare()
    assert [m.seq for m in received] == list(range(len(received)))
    assert all(m.gps == "good" and m.src.startswith("device-sim") for m in received)
    step = np.diff([m.t_ns for m in received])
    assert set(step.tolist()) == {100_000_000}
