"""End to end with the simulator: device-sim on ptys feeds the three real readers through a real router.

The values are checked against the simulator's own model of the same run:
``simulate(scenario, seed)`` with the start time device-sim printed gives
the exact counts, sentences and epochs it wrote.

Nothing here depends on how fast the machine is: the simulator runs long enough for readers that
start late and is stopped once they have published what the checks need; a host receive time is
only held to what the simulator had written by then (never earlier), and the timestamps the
readers derive are held to the simulator's truth by the clock models' own rules.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import signal

import numpy as np
import pytest

from bus_schema.messages import CompassSample, GpsFix, ImuSample, RawChunk
from devices.constants import STANDARD_GRAVITY_MPS2
from devices.sparkfun_6dof import Calibration
from services.common.reader import byte_time_ns
from support import PYTHON, wait_for
from test_readers import Bus

from simulator import devices as simulator
from simulator import scenario as scenario_mod

SCENARIO, SEED = "demo", 3
#: device-sim's run: long enough for readers that start late; it is stopped once they have ENOUGH
RUN_S = 60.0
ENOUGH = {ImuSample: 1000, CompassSample: 100, GpsFix: 8}   # about 10 s of each device
#: the simulator maps its scenario clock onto the host clock once, from two readings: a few ms cover
#: that and the clocks' slew over a run, when a receive time is held to the write it cannot precede
SLACK_NS = 20_000_000


def _jitter(t: np.ndarray, ideal: np.ndarray) -> tuple[float, float]:
    """(std, peak-to-peak) of t - ideal after removing its mean, in ms."""
    d = (t - ideal).astype(float)
    d -= d.mean()
    return float(np.std(d) / 1e6), float(np.ptp(d) / 1e6)


def _settled(t_rx: np.ndarray, ideal: np.ndarray, warm: int) -> int:
    """The first sample from which the reader's timestamps can be held to the simulator's ideal.

    The reader places its line under the frames' arrival times; it cannot be right before frames
    have arrived on time. The simulator is a process on a loaded test machine, not a crystal: when
    it starts late it writes its first frames late (then catches up), and until the reader has
    seen two frames on time (within 0.5 ms of the best delivery of the run) at least 2 s apart, its
    line may sit on the late ones. From there (and not before ``warm``) nothing excuses jitter. (With
    2 ms for "on time", a line settled on frames 2 ms late moved down by as much when the first
    frame on time came, and the 1 ms bound below failed on a loaded machine.)
    """
    delay = (t_rx - ideal).astype(float)
    on_time = np.flatnonzero(delay <= delay.min() + 0.5e6)
    later = on_time[on_time >= on_time[0] + 200]
    return max(warm, int(later[0]) if later.size else len(t_rx) // 2)


def test_simulated_devices_end_to_end(procs, router, tmp_path):
    bus = Bus(router)
    try:
        _run(procs, router, bus, tmp_path)
    finally:
        bus.close()


def _run(procs, router, bus, tmp_path):
    ports_file = tmp_path / "ports.json"
    sim = procs.start([PYTHON, "-m", "simulator", "--scenario", SCENARIO, "--seed", str(SEED),
                       "--ports-file", str(ports_file), "--duration", str(RUN_S), "--connect", router])
    wait_for(ports_file.exists, 20, what="the ports file")
    ports = json.loads(ports_file.read_text())
    sc = scenario_mod.load(SCENARIO)
    readers = [
        procs.module("services.imu_reader", "--port", ports["imu"], "--baud", str(sc.imu.baud),
                     "--format", sc.imu.format, "--connect", router),
        procs.module("services.compass_reader", "--port", ports["compass"], "--baud", str(sc.compass.baud),
                     "--connect", router),
        procs.module("services.gps_reader", "--port", ports["gps"], "--baud", str(sc.gps.baud), "--connect", router),
    ]
    line = sim.wait_line("streaming", timeout=20)
    start_ns = int(re.search(r"from t_ns (\d+)", line).group(1))
    # however late the readers came: once each has published about 10 s, what they published while
    # the devices streamed is what is checked (the deadline is only against a hang: the run's end)
    wait_for(lambda: all(len(bus.of(cls)) >= n for cls, n in ENOUGH.items()), RUN_S + 10,
             what=f"{ENOUGH} from the readers: {[(c.__name__, len(bus.of(c))) for c in ENOUGH]}")
    samples, got, fixes, chunks = bus.of(ImuSample), bus.of(CompassSample), bus.of(GpsFix), bus.of(RawChunk)
    health = {name: bus.wait_health(name, lambda h: h.counters.get("frames_ok", 0) > 0)
              for name in ("imu-reader", "compass-reader", "gps-reader")}
    sim.signal(signal.SIGTERM)
    assert sim.wait(20) == 0, sim.output
    for r in readers:
        r.stop()
        assert r.popen.returncode == 0

    model = simulator.simulate(dataclasses.replace(sc, start_ns=start_ns), SEED, RUN_S)
    report = {}

    # ---------------------------------------------------------------- IMU
    imu = model.imu
    sent = np.flatnonzero(imu.sent)
    by_count = {int(imu.count[i]): i for i in sent}
    cal = Calibration(accel_range_g=sc.imu.accel_range_g, active=sc.imu.active)
    idx = np.array([by_count[s.count] for s in samples])
    active = imu.active_idx
    for s, i in zip(samples[::37], idx[::37]):
        counts = imu.counts[i][active].tolist()
        assert s.raw == counts
        assert s.accel_mps2 == pytest.approx(cal.accel_mps2(imu.counts[i][3:6]).tolist())
        assert s.gyro_radps == pytest.approx(cal.gyro_radps(imu.counts[i][6:9]).tolist())
        assert s.mag_ut == pytest.approx(cal.mag_ut(imu.counts[i][0:3]).tolist())
    # the readers start while the simulator already streams (late on a loaded machine): from the first
    # frame a reader published on, it publishes every one
    assert [s.count for s in samples] == [int(imu.count[i]) for i in sent[sent >= idx[0]]][:len(samples)]
    t_true = start_ns + imu.t_s[idx] * 1e9
    t_ns = np.array([s.t_ns for s in samples])
    t_rx = np.array([s.t_rx_ns for s in samples])
    # a frame is never received before the simulator wrote it (how much later is the machine's doing)
    early = np.flatnonzero(t_rx < start_ns + imu.t_rx_s[idx] * 1e9 - SLACK_NS)
    assert early.size == 0, ("IMU frames received before they were written", early[:10])
    warm = _settled(t_rx, t_true, samples.__len__() // 5)
    std_ns, ptp_ns = _jitter(t_ns[warm:], t_true[warm:])
    std_rx, ptp_rx = _jitter(t_rx[warm:], t_true[warm:])
    true_rate = sc.imu.rate_hz * (1 + sc.imu.clock_ppm * 1e-6)
    rate = health["imu-reader"].rates_hz["sample_rate_hz"]
    report["imu"] = dict(samples=len(samples), rate_hz=rate, true_rate_hz=true_rate, t_ns_jitter_ms=(std_ns, ptp_ns),
                         t_rx_jitter_ms=(std_rx, ptp_rx), dropped=health["imu-reader"].counters.get("dropped", 0))
    assert ptp_ns < 1.0, (report["imu"], "from sample", warm, "of", len(samples),
                          "clock resets", health["imu-reader"].counters.get("clock_resets"))
    assert abs(rate - true_rate) / true_rate < 0.01
    measured = (len(samples) - 1 + 0.0) / ((t_ns[-1] - t_ns[0]) / 1e9)
    assert abs(measured - true_rate) / true_rate < 0.01

    # ---------------------------------------------------------------- compass
    comp = model.compass
    sim_rx = start_ns + comp.t_rx_s * 1e9
    byte_ns = byte_time_ns(sc.compass.baud)
    # the first sample: the sentence with its values nearest in time; then they follow one by one
    same = [k for k in range(comp.t_s.size) if comp.heading_deg[k] == got[0].heading_deg
            and comp.pitch_deg[k] == got[0].pitch_deg and comp.roll_deg[k] == got[0].roll_deg]
    k0 = min(same, key=lambda k: abs(sim_rx[k] - got[0].t_rx_ns))
    for i, c in enumerate(got):          # from its first sample on, every sentence, as the IMU
        k = k0 + i
        # received when the simulator had written it or later; stamped when its first byte was sent
        assert c.t_rx_ns >= sim_rx[k] - SLACK_NS, (i, k, (sim_rx[k] - c.t_rx_ns) / 1e6, "ms early")
        assert c.t_rx_ns - c.t_ns == len(comp.sentences[k]) * byte_ns, (i, k)
        assert c.heading_deg == pytest.approx(float(comp.heading_deg[k]))
        assert c.pitch_deg == pytest.approx(float(comp.pitch_deg[k])) and c.roll_deg == pytest.approx(float(comp.roll_deg[k]))
        fx, fy, fz = comp.accel_g[k]
        assert c.accel_mps2 == pytest.approx([fx * STANDARD_GRAVITY_MPS2, -fy * STANDARD_GRAVITY_MPS2,
                                              -fz * STANDARD_GRAVITY_MPS2])
        mx, my, mz = comp.mag_mg[k]
        assert c.mag_ut == pytest.approx([mx * 0.1, -my * 0.1, -mz * 0.1])
    # its t_ns is a host receive time less the sentence's time on the wire: its rate is the host's
    # scheduling as much as the compass's, so it is reported, not bounded (every sentence is there, above)
    t_c = np.array([c.t_ns for c in got], float)
    compass_rate = (len(got) - 1) / ((t_c[-1] - t_c[0]) / 1e9)
    report["compass"] = dict(samples=len(got), rate_hz=compass_rate, true_rate_hz=sc.compass.rate_hz)

    # ---------------------------------------------------------------- GPS
    epochs = {ep.t_utc_ns: ep for ep in model.gps}
    from_first = sorted(t for t in epochs if t >= fixes[0].t_utc_ns)        # from its first fix on, as the IMU
    assert [f.t_utc_ns for f in fixes] == from_first[:len(fixes)]
    for f in fixes:
        ep = epochs[f.t_utc_ns]
        if ep.fix is None:
            assert f.fix == 0 and f.lat_deg is None
            continue
        assert f.fix == 1
        assert abs(f.lat_deg - ep.fix["lat_deg"]) < 1e-6 and abs(f.lon_deg - ep.fix["lon_deg"]) < 1e-6
        assert f.speed_mps == pytest.approx(ep.fix["speed_mps"], abs=0.01)
        # the satellites come in GGA: a reader that opened its port mid-epoch has a first fix without it
        assert f.num_sats == ep.fix["num_sats"] or (f is fixes[0] and "GPGGA" not in f.sentences), f
        assert (f.pos_std_m is not None) == sc.gps.gst
        # the epoch is received once the simulator has written its last sentence; it is stamped with
        # its fix time on the host clock, after the receiver's latency and before its receipt
        assert f.t_rx_ns >= start_ns + ep.t_rx_s[-1] * 1e9 - SLACK_NS, f
        assert f.t_utc_ns + sc.gps.latency_s * 1e9 - SLACK_NS <= f.t_ns <= f.t_rx_ns, f
    # t_ns = UTC + the least delay seen so far (serial and scheduling only ever delay): an epoch that came
    # late never moves the offset up, so how late the machine made any of them does not show in t_ns
    offsets = np.array([f.t_ns - f.t_utc_ns for f in fixes])
    assert np.all(np.diff(offsets) <= 0), offsets
    t_g = np.array([f.t_ns for f in fixes], float)
    gps_rate = (len(fixes) - 1) / ((t_g[-1] - t_g[0]) / 1e9)
    report["gps"] = dict(fixes=len(fixes), rate_hz=gps_rate, true_rate_hz=sc.gps.rate_hz,
                         t_ns_minus_utc_ms=(float(offsets.min()) / 1e6, float(offsets.max()) / 1e6))

    raw = b"".join(c.data for c in chunks if c.device == "gps")
    assert raw.count(b"$") >= 4 * len(fixes)
    print("\nend-to-end:", json.dumps(report, indent=1))


def test_devices_served_on_tcp_ports_as_ser2net_does(procs, router, tmp_path):
    """device-sim --serve: the three readers open socket://HOST:PORT (compose.yaml's sim profile) and
    publish what the devices send, as from a pty."""
    bus = Bus(router)
    try:
        urls_file = tmp_path / "urls.json"
        sim = procs.start([PYTHON, "-m", "simulator", "--scenario", SCENARIO, "--seed", str(SEED),
                           "--serve", "127.0.0.1:0", "--urls-file", str(urls_file), "--duration", str(RUN_S)])
        wait_for(urls_file.exists, 20, what="the URLs file")
        urls = json.loads(urls_file.read_text())
        assert all(u.startswith("socket://127.0.0.1:") for u in urls.values()), urls
        sc = scenario_mod.load(SCENARIO)
        procs.module("services.imu_reader", "--port", urls["imu"], "--baud", str(sc.imu.baud),
                     "--format", sc.imu.format, "--connect", router)
        procs.module("services.compass_reader", "--port", urls["compass"], "--baud", str(sc.compass.baud),
                     "--connect", router)
        procs.module("services.gps_reader", "--port", urls["gps"], "--baud", str(sc.gps.baud), "--connect", router)
        wait_for(lambda: len(bus.of(ImuSample)) > 300 and len(bus.of(CompassSample)) > 20
                 and any(g.fix for g in bus.of(GpsFix)), RUN_S + 10, what="samples of all three devices over TCP")
        sim.signal(signal.SIGTERM)
        assert sim.wait(20) == 0, sim.output
        imu = bus.of(ImuSample)
        assert all(abs(math.sqrt(sum(a * a for a in m.accel_mps2)) - 9.81) < 3.0 for m in imu[:50])
    finally:
        bus.close()
