"""The CIM's clock stepping back (set from GPS, corrected by a time service): the filter's time runs
on, nav/fused goes on at once, on the clock the CIM has now."""

from __future__ import annotations

import math

import pytest

from bus_schema import codec, keys
from bus_schema.mcap import iter_records
from services.fusion.engine import FusionConfig, FusionEngine

pytestmark = pytest.mark.timeout(300)

STEP_S = 120.0          # the clock goes back two minutes ...
AT_S = 40.0             # ... this far into the walk, for the compass first:
LAG_S = {"compass": 0.0, "imu": 0.3, "gps": 1.5}   # each reader follows the clock at a moment of its own


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    from simulator.batch import write_batch
    path = write_batch("demo", 7, tmp_path_factory.mktemp("clock"), duration_s=75.0)
    return [(keys.parse(r.topic).name, r) for r in iter_records(path) if keys.parse(r.topic).kind == "sensor"]


def stepped(walk, step_s=STEP_S, lag_s=LAG_S):
    """The walk's sensor messages in the order they came, each stream's times stepped back by
    ``step_s`` from AT_S (plus its lag) on."""
    t0 = walk[0][1].log_time_ns
    out = []
    for kind, rec in walk:
        msg = rec.decode()
        if msg.t_ns - t0 >= (AT_S + lag_s[kind]) * 1e9:
            msg.t_ns -= int(step_s * 1e9)
            msg.t_rx_ns -= int(step_s * 1e9)
        out.append((kind, msg))
    return out


def run(messages):
    engine = FusionEngine(FusionConfig(declination_deg=2.1))
    navs = []
    for kind, msg in messages:
        engine.push(kind, msg)
        navs.extend(item[1] for item in engine.drain() if item[0] == "nav")
    engine.finish()
    navs.extend(item[1] for item in engine.drain() if item[0] == "nav")
    return engine, navs


def _distance_m(a, b):
    return math.hypot((a["lat_deg"] - b["lat_deg"]) * 111_320.0,
                      (a["lon_deg"] - b["lon_deg"]) * 111_320.0 * math.cos(math.radians(a["lat_deg"])))


def test_a_step_back_of_the_clock_neither_stops_nor_moves_the_track(walk):
    t0 = walk[0][1].log_time_ns
    _, plain = run([(kind, rec.decode()) for kind, rec in walk])
    engine, navs = run(stepped(walk))
    assert engine.counters["clock_steps"] == 1
    assert engine.counters["imu_out_of_order"] == 0
    step = int(STEP_S * 1e9)
    at = t0 + int((AT_S + LAG_S["imu"]) * 1e9)
    before = [n for n in navs if at - step // 2 <= n["t_ns"] < at]
    after = [n for n in navs if n["t_ns"] < at - step // 2]
    # every output the clean run made, before the step on the old clock, after it on the new one
    assert len(before) + len(after) == len(navs) and len(navs) >= len(plain) - 2
    assert len(after) > 300 and all(a["t_ns"] < b["t_ns"] for a, b in zip(after, after[1:]))
    clean = {n["t_ns"]: n for n in plain}
    moved = [_distance_m(n, clean[n["t_ns"] + step]) for n in after
             if n["t_ns"] + step in clean and n["lat_deg"] is not None]
    assert len(moved) > 300 and max(moved) < 0.5, max(moved)
    # the compass samples stamped on the new clock before the IMU followed it are all it lost
    assert 0 < engine.counters["compass_late"] <= 5


def _on_new_clock(t_ns, t0, step_s):
    """Whether an output at ``t_ns`` is on the clock after a step of ``step_s`` (back when positive)."""
    since_step = t_ns - (t0 + int(AT_S * 1e9))
    return since_step < -step_s / 2 * 1e9 if step_s > 0 else since_step > -step_s / 2 * 1e9


def _sigma_h(nav):
    return math.hypot(*nav["pos_std_ned_m"][:2])


@pytest.mark.parametrize("step_s", [-3.0, -3600.0])
def test_a_step_ahead_of_the_clock_neither_stops_nor_moves_the_track(walk, step_s):
    """The clock set ahead (a CIM without a real-time clock, set from GPS or a time service an hour
    after it booted): the IMU's frame counter says no sample was lost, so it is a step, not a gap.
    Taken as a gap, dead reckoning stopped for the step's length and the covariance grew by it."""
    t0 = walk[0][1].log_time_ns
    _, plain = run([(kind, rec.decode()) for kind, rec in walk])
    engine, navs = run(stepped(walk, step_s=step_s))
    assert engine.counters["clock_steps"] == 1
    assert engine.counters["imu_gaps"] == 0 and engine.counters["imu_out_of_order"] == 0
    assert len(navs) >= len(plain) - 2 and all(a["t_ns"] < b["t_ns"] for a, b in zip(navs, navs[1:]))
    after = [n for n in navs if _on_new_clock(n["t_ns"], t0, step_s)]
    assert len(after) > 300
    clean = {n["t_ns"]: n for n in plain}
    step = int(step_s * 1e9)
    pairs = [(n, clean[n["t_ns"] + step]) for n in after if n["t_ns"] + step in clean and n["lat_deg"] is not None]
    assert len(pairs) > 300
    assert max(_distance_m(n, c) for n, c in pairs) < 0.5
    assert max(abs(_sigma_h(n) - _sigma_h(c)) for n, c in pairs) < 0.1     # no gap's worth of doubt


def test_samples_lost_are_a_gap_the_walker_crosses_at_their_velocity(walk):
    """Three seconds of IMU frames lost while walking (the counter moves on by 300; a reader
    restarted): a gap, not a step of the clock. The position goes on at the velocity before it, and
    the steps after it are not taken for a stop: the track within two metres of the run
    that lost nothing. Left standing where the gap began, as before, it was 3-4 m behind."""
    msgs = [(kind, rec.decode()) for kind, rec in walk]
    imu = [i for i, (kind, _) in enumerate(msgs) if kind == "imu"]
    lost = set(imu[4000:4300])
    t_back = msgs[imu[4300]][1].t_ns
    _, plain = run([(kind, rec.decode()) for kind, rec in walk])
    clean = {n["t_ns"]: n for n in plain}

    def behind(config):
        engine = FusionEngine(config)
        for kind, msg in (m for i, m in enumerate(msgs) if i not in lost):
            engine.push(kind, codec.decode(type(msg), codec.encode(msg)))
        engine.finish()
        navs = [item[1] for item in engine.drain() if item[0] == "nav"]
        assert engine.counters["imu_gaps"] == 1 and engine.counters["clock_steps"] == 0
        assert all(a["t_ns"] < b["t_ns"] for a, b in zip(navs, navs[1:]))
        after = [_distance_m(n, clean[n["t_ns"]]) for n in navs if n["t_ns"] >= t_back and n["t_ns"] in clean]
        assert len(after) > 100
        return after[:20]                  # the first two seconds back

    assert max(behind(FusionConfig(declination_deg=2.1))) < 2.0
    assert behind(FusionConfig(declination_deg=2.1, gap_velocity_tau_s=0.0))[0] > 2.5     # standing still


@pytest.mark.parametrize("lost_s", [0.6, 0.8])
def test_a_short_gap_on_a_jittery_imu_is_a_gap(walk, lost_s):
    """Sample intervals that jitter (4-16 ms, as the real walk's consumer IMU), a little over half a
    second of frames lost: the counter explains the lead, so it is a gap, not a clock step."""
    import random
    rng = random.Random(3)
    msgs = [(kind, rec.decode()) for kind, rec in walk]
    for kind, msg in msgs:
        if kind == "imu":
            msg.t_ns += rng.randint(-3_000_000, 3_000_000)
    imu = [i for i, (kind, _) in enumerate(msgs) if kind == "imu"]
    lost = set(imu[4000:4000 + int(lost_s * 100)])
    engine, _ = run([m for i, m in enumerate(msgs) if i not in lost])
    assert engine.counters["clock_steps"] == 0 and engine.counters["imu_gaps"] == 1


def test_a_gap_the_counter_does_not_show_is_a_gap_when_the_others_went_on(walk):
    """Ten seconds without IMU, and a counter that goes on as if nothing was lost (a device that
    restarted, a silence of whole counter wraps): the compass and GPS messages stamped inside the
    jump say the time passed, so it is a gap, not a step of the clock."""
    msgs = [(kind, rec.decode()) for kind, rec in walk]
    imu = [i for i, (kind, _) in enumerate(msgs) if kind == "imu"]
    lost = set(imu[4000:5000])
    count = msgs[imu[3999]][1].count
    for k, i in enumerate(imu[5000:]):
        msgs[i][1].count = (count + 1 + k) % 65536
    engine, _ = run([m for i, m in enumerate(msgs) if i not in lost])
    assert engine.counters["imu_gaps"] == 1 and engine.counters["clock_steps"] == 0


def test_a_step_ahead_under_two_seconds_is_a_gap(walk):
    """A step ahead as short as a fix can be late is not re-based (a fix could land on the wrong
    clock): the filter takes it as a gap and crosses it at the walker's velocity."""
    engine, navs = run(stepped(walk, step_s=-1.2, lag_s={k: 0.0 for k in LAG_S}))
    assert engine.counters["clock_steps"] == 0 and engine.counters["imu_gaps"] == 1
    assert all(a["t_ns"] < b["t_ns"] for a, b in zip(navs, navs[1:]))


def test_a_sample_waiting_ahead_at_the_end_is_counted(walk):
    """The recording ends on a sample that could start a step ahead: it is refused and counted, so
    the IMU counters add up to what was sent."""
    msgs = [(kind, rec.decode()) for kind, rec in walk if kind == "imu"][:500]
    msgs[-1][1].t_ns += 3_600 * 10**9
    engine, _ = run(msgs)
    assert engine.counters["imu"] + engine.counters["imu_future"] == 500
    assert engine.counters["imu_future"] == 1


def test_samples_out_of_order_are_refused_not_taken_for_a_step(walk):
    msgs = [(kind, rec.decode()) for kind, rec in walk]
    imu = [i for i, (kind, _) in enumerate(msgs) if kind == "imu"]
    late = msgs[imu[3000]][1]
    for j in range(4):               # four samples from two minutes ago, between the real ones
        old = codec.decode(type(late), codec.encode(late))
        old.t_ns -= int(STEP_S * 1e9) - j * 10_000_000
        msgs.insert(imu[3000] + 1 + j, ("imu", old))
    engine, navs = run(msgs)
    assert engine.counters["clock_steps"] == 0 and engine.counters["imu_out_of_order"] == 4
    assert all(a["t_ns"] < b["t_ns"] for a, b in zip(navs, navs[1:]))


def test_a_short_step_back_loses_no_more_than_its_length(walk):
    engine, navs = run(stepped(walk, step_s=0.5, lag_s={k: 0.0 for k in LAG_S}))
    assert engine.counters["clock_steps"] == 0
    assert 0 < engine.counters["imu_out_of_order"] <= 51


@pytest.mark.parametrize("step_s", [STEP_S, -STEP_S])
def test_live_fusion_goes_on_through_a_step(procs, router, walk, step_s):
    """The service, a real process behind a real router, given the readers' messages with the step
    (back, then ahead)."""
    from services.common.bus import BusConfig, open_session
    from services.common.service import Publisher
    from bus_schema.messages import Health, NavState
    from support import PYTHON, wait_for
    from test_fusion_live import Collector, _wait_fusion_ready

    messages = stepped(walk, step_s=step_s)
    _, offline = run(stepped(walk, step_s=step_s))
    fusion = procs.start([PYTHON, "-m", "services.fusion", "--connect", router, "--declination-deg", "2.1"])
    fusion.wait_line("running on", timeout=30)
    with open_session(BusConfig(connect=(router,))) as session:
        col = Collector(session, keys.nav("d2s2", "unit1", "fused"))
        health = []
        hsub = session.declare_subscriber(keys.health("d2s2", "unit1", "fusion"),
                                          lambda s: health.append(codec.decode(Health, s.payload.to_bytes())))
        _wait_fusion_ready(session)
        pubs = {kind: Publisher(session, keys.sensor("d2s2", "unit1", kind), type(msg), unit="unit1", src="test")
                for kind, msg in messages}
        for kind, msg in messages:
            pubs[kind].put_bytes(codec.encode(msg))
        imu_sent = sum(1 for kind, _ in messages if kind == "imu")
        wait_for(lambda: health and sum(health[-1].counters.get(n, 0) for n in ("imu", "imu_out_of_order"))
                 >= imu_sent, 120, what="fusion to take (or refuse) every IMU sample")
        wait_for(lambda: col.count() >= health[-1].counters.get("nav_out", 0) > 0, 30, what="its nav")
        counters = health[-1].counters
        hsub.undeclare()
    assert counters["clock_steps"] == 1 and counters.get("imu_out_of_order", 0) == 0
    assert counters.get("imu_gaps", 0) == 0
    t0 = walk[0][1].log_time_ns
    new_clock = [m for m in col.items if _on_new_clock(m.t_ns, t0, step_s)]
    assert len(new_clock) > 300
    same = {n["t_ns"]: n for n in offline}
    moved = [_distance_m(codec.to_dict(m), same[m.t_ns]) for m in new_clock if m.t_ns in same and m.lat_deg is not None]
    assert len(moved) > 300 and max(moved) < 0.5, max(moved)


@pytest.mark.parametrize("lead_s", [0.7, 4.0])
def test_one_imu_sample_stamped_ahead_costs_that_sample(walk, lead_s):
    """A sample a few seconds ahead of the IMU's own (a misread counter, a clock outlier) is refused
    when the next one does not follow it: nothing pauses, nothing moves."""
    _, plain = run([(kind, rec.decode()) for kind, rec in walk])
    msgs = [(kind, rec.decode()) for kind, rec in walk]
    outlier = [msg for kind, msg in msgs if kind == "imu"][4000]
    outlier.t_ns += int(lead_s * 1e9)
    outlier.t_rx_ns += int(lead_s * 1e9)
    engine, navs = run(msgs)
    assert engine.counters["imu_future"] == 1 and engine.counters["clock_steps"] == 0
    assert engine.counters["imu_out_of_order"] == 0 and engine.counters["imu_gaps"] == 0
    assert len(navs) == len(plain)
    clean = {n["t_ns"]: n for n in plain}
    moved = [_distance_m(n, clean[n["t_ns"]]) for n in navs
             if n["t_ns"] in clean and n["lat_deg"] is not None and clean[n["t_ns"]]["lat_deg"] is not None]
    assert len(moved) > 600 and max(moved) < 0.2


def _write_recording(path, pairs):
    from bus_schema.mcap import BusMcapWriter

    with BusMcapWriter(path) as writer:
        for (kind, msg), (_, rec) in pairs:
            writer.write_bytes(keys.sensor("d2s2", "unit1", kind), codec.encode(msg), log_time_ns=msg.t_ns,
                               publish_time_ns=rec.publish_time_ns, type_name=type(msg).__name__)


def test_a_step_between_two_files_of_a_restarted_recorder(walk, tmp_path):
    """The CIM rebooted with its clock behind: the recorder's first run ends on the old clock, its
    second (cim-001.mcap) starts on the new one. Given as a shell glob sorts them (cim-001.mcap before
    cim.mcap), they are read in the order recorded and give what one recording across the step gives."""
    from services.fusion.offline import run_offline

    messages = stepped(walk, lag_s={k: 0.0 for k in LAG_S})
    t0 = walk[0][1].log_time_ns
    cut = next(i for i, (_, msg) in enumerate(messages) if msg.t_ns < t0)     # the first on the new clock
    pairs = list(zip(messages, walk))
    _write_recording(tmp_path / "cim.mcap", pairs[:cut])
    _write_recording(tmp_path / "cim-001.mcap", pairs[cut:])
    _write_recording(tmp_path / "whole.mcap", pairs)
    results = {}
    for name, inputs in (("whole", [tmp_path / "whole.mcap"]),
                         ("parts", sorted(tmp_path.glob("cim*.mcap")))):
        assert name == "whole" or [p.name for p in inputs] == ["cim-001.mcap", "cim.mcap"]
        out = tmp_path / f"{name}-out.mcap"
        res = run_offline(inputs, out, FusionConfig(declination_deg=2.1))
        assert res.stepped and res.counters["clock_steps"] == 1
        results[name] = [r.data for r in iter_records(out) if r.topic.endswith("/nav/fused")]
    assert len(results["whole"]) > 600 and results["parts"] == results["whole"]


def test_a_recording_across_the_step_is_renavigated_as_it_came(walk, tmp_path):
    """The recorder files messages by t_ns, and a file across a step back holds the same two minutes
    twice; fusion offline reads it in the order it was recorded and gives what the live fusion gave."""
    import subprocess

    from bus_schema.mcap import BusMcapWriter
    from support import PYTHON

    messages = stepped(walk)
    recording = tmp_path / "cim.mcap"
    with BusMcapWriter(recording) as writer:
        for (kind, msg), (_, rec) in zip(messages, walk):
            writer.write_bytes(keys.sensor("d2s2", "unit1", kind), codec.encode(msg), log_time_ns=msg.t_ns,
                               publish_time_ns=rec.publish_time_ns, type_name=type(msg).__name__)
    _, live = run(stepped(walk))
    for command in ("offline", "smooth"):
        out = tmp_path / f"{command}.mcap"
        proc = subprocess.run([PYTHON, "-m", "services.fusion", command, str(recording), "-o", str(out),
                               "--declination-deg", "2.1"], capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stderr
        assert "clock stepped back in" in proc.stdout
        navs = {}
        for rec in iter_records(out):
            if "/nav/" in rec.topic and "/aid/" not in rec.topic:
                navs.setdefault(keys.parse(rec.topic).name, []).append(codec.to_dict(rec.decode()))
        fused = sorted(navs["fused"], key=lambda n: n["t_ns"])
        assert [(n["t_ns"], n["lat_deg"], n["lon_deg"]) for n in fused] == \
            sorted((n["t_ns"], n["lat_deg"], n["lon_deg"]) for n in live)
    smoothed = navs["smoothed"]
    t0 = walk[0][1].log_time_ns
    assert sum(n["t_ns"] < t0 + int((AT_S - STEP_S / 2) * 1e9) for n in smoothed) > 300   # on the new clock
    clean = {n["t_ns"]: n for n in fused if n["lat_deg"] is not None}
    moved = [_distance_m(n, clean[n["t_ns"]]) for n in smoothed if n["t_ns"] in clean]
    assert len(moved) > 600 and max(moved) < 10.0


@pytest.mark.parametrize("silent_s, lost", [(1.5, 0), (3.0, 2)])
def test_a_gap_in_the_imu_just_after_the_step_still_makes_one_step(walk, silent_s, lost):
    """Two samples on the new clock, then the IMU silent (a reader reopening its port): a short gap
    stays in the run held, a long one breaks it and the next run makes the step; either way one step,
    and only the two samples before a long gap are lost."""
    messages = stepped(walk)
    t0 = walk[0][1].log_time_ns
    at = t0 + int((AT_S + LAG_S["imu"] - STEP_S) * 1e9)
    imu_after = [i for i, (kind, msg) in enumerate(messages) if kind == "imu" and at <= msg.t_ns < t0]
    silent = set(imu_after[2:2 + int(silent_s * 100)])
    engine, navs = run([m for i, m in enumerate(messages) if i not in silent])
    assert engine.counters["clock_steps"] == 1 and engine.counters["imu_out_of_order"] == lost
    assert sum(n["t_ns"] < t0 + int((AT_S - STEP_S / 2) * 1e9) for n in navs) > 300


def test_the_track_across_a_step_is_drawn_without_a_jump_back_and_forth(walk, tmp_path):
    """The CIM's recording across a step of 20 s holds the live nav on the new clock repeating those
    20 s, which log-time order interleaves with the old: the GPX and the report follow it as
    recorded, a new segment where time goes back."""
    import subprocess

    from bus_schema.messages import NavState
    from services.fusion.outputs import OutputStamper
    from support import PYTHON
    from test_gpx_exporter import gpx_valid
    import xml.etree.ElementTree as ET

    messages = stepped(walk, step_s=20.0)
    engine = FusionEngine(FusionConfig(declination_deg=2.1))
    stamper = OutputStamper("d2s2", "unit1", "fusion-live", "fused")
    recording = tmp_path / "cim.mcap"
    from bus_schema.mcap import BusMcapWriter
    with BusMcapWriter(recording) as writer:     # as the recorder has it: each message as it came
        for (kind, msg), (_, rec) in zip(messages, walk):
            data = codec.encode(msg)             # before the engine sets its own time on it
            engine.push(kind, msg)
            writer.write_bytes(keys.sensor("d2s2", "unit1", kind), data, log_time_ns=codec.decode(type(msg), data).t_ns,
                               publish_time_ns=rec.publish_time_ns, type_name=type(msg).__name__)
            for key, nav in stamper.messages(engine.drain()):
                if isinstance(nav, NavState):
                    writer.write(key, nav)
    gpx = tmp_path / "cim.gpx"
    proc = subprocess.run([PYTHON, "-m", "services.gpx_exporter", str(recording), "-o", str(gpx)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "clock stepped back" in proc.stdout
    ok, why = gpx_valid(gpx)
    assert ok, why
    ns = "{http://www.topografix.com/GPX/1/1}"
    for trk in ET.parse(gpx).getroot().findall(f"{ns}trk"):
        if trk.find(f"{ns}name").text != "fused":
            continue
        segments = trk.findall(f"{ns}trkseg")
        assert len(segments) >= 2
        for seg in segments:
            pts = [(float(p.get("lat")), float(p.get("lon"))) for p in seg.findall(f"{ns}trkpt")]
            jumps = [_distance_m({"lat_deg": a[0], "lon_deg": a[1]}, {"lat_deg": b[0], "lon_deg": b[1]})
                     for a, b in zip(pts, pts[1:])]
            assert max(jumps) < 5.0, max(jumps)
    from services.gpx_exporter import report
    units, _ = report.read([recording])
    track = units["unit1"].fused
    steps = [_distance_m({"lat_deg": a[1], "lon_deg": a[2]}, {"lat_deg": b[1], "lon_deg": b[2]})
             for a, b in zip(track, track[1:])]
    assert len(track) > 600 and max(steps) < 5.0, max(steps)
