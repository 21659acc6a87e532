"""Live fusion as a real process behind a real router: replay == offline, bad input survives."""

import threading
import time

import pytest
import zenoh

from bus_schema import codec, keys
from bus_schema.mcap import iter_records
from bus_schema.messages import CompassSample, GpsFix, Health, ImuSample, NavState
from services.common.bus import BusConfig, open_session
from services.common.service import Publisher
from services.fusion.engine import REFUSED, FusionConfig
from services.fusion.offline import run_offline
from services.fusion.service import LiveConfig
from support import PYTHON, wait_for, wait_subscribed

pytestmark = pytest.mark.timeout(120)


class Collector:
    def __init__(self, session, key):
        self.items = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        msg = codec.decode(NavState, sample.payload.to_bytes())
        with self.lock:
            self.items.append(msg)

    def count(self):
        with self.lock:
            return len(self.items)


def _settled(collector, quiet_s=1.5, timeout=60.0):
    """Wait until messages stop arriving (and at least one came)."""
    last = [-1, time.monotonic()]

    def quiet():
        n = collector.count()
        if n != last[0]:
            last[0], last[1] = n, time.monotonic()
            return False
        return n > 0 and time.monotonic() - last[1] > quiet_s

    wait_for(quiet, timeout, interval=0.1, what="nav messages to settle")


def _fields(msg: NavState) -> dict:
    d = codec.to_dict(msg)
    d.pop("src")
    d.pop("seq")
    return d


def _assert_close(a, b, path=""):
    if isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, abs=1e-9, rel=0), path
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_close(a[k], b[k], f"{path}.{k}")
    else:
        assert a == b, path


def _replay(session, path, speed=None, arrival_order=False):
    """Publish a recording's sensor messages in t_ns order (bytes as recorded), paced at ``speed``
    times real time by their ``t_rx_ns`` (publish_time), or as fast as possible.

    ``recorder replay --speed`` does the same; publishing here keeps this test about fusion.
    With ``arrival_order`` they go out in the order the readers published them (a GPS fix
    0.4-0.7 s after the IMU samples of its time), as on the CIM. Returns how many went out per device.
    """
    pubs = {}
    sent: dict[str, int] = {}
    start = None
    records = list(iter_records(path))
    if arrival_order:
        records.sort(key=lambda r: r.publish_time_ns)
    for rec in records:
        key = keys.parse(rec.topic)
        if key.kind != "sensor":
            continue
        pub = pubs.get(rec.topic)
        if pub is None:
            pub = pubs[rec.topic] = Publisher(session, rec.topic, keys.SENSOR_TYPES[key.name], unit=key.unit,
                                              src="test-replay")
        if speed is not None:
            if start is None:
                start = (rec.publish_time_ns, time.monotonic())
            due = start[1] + (rec.publish_time_ns - start[0]) / 1e9 / speed
            pause = due - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        pub.put_bytes(rec.data)
        sent[key.name] = sent.get(key.name, 0) + 1
    for pub in pubs.values():
        pub.close()
    return sent


def _wait_fusion_ready(session, service="fusion", prefix="d2s2", unit="unit1"):
    """Instead of sleeping: wait until the fusion service can hear us and we can hear it.

    Its sensor subscribers match probe publishers on our session, and a health message of
    it reaches a subscriber declared after every subscriber of the test (declarations go
    through the router in order, so those have reached the service too).
    """
    wait_subscribed(session, [keys.sensor(prefix, unit, dev) for dev in keys.DEVICES], 30, "fusion's sensor subscribers")
    heard = []
    sub = session.declare_subscriber(keys.health(prefix, unit, service), lambda s: heard.append(1))
    wait_for(lambda: heard, 30, what=f"{service} health")
    sub.undeclare()


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from simulator.batch import write_batch
    return write_batch("demo", 3, tmp_path_factory.mktemp("rec"), duration_s=60.0)


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory):
    from simulator.batch import write_batch
    return write_batch("demo", 4, tmp_path_factory.mktemp("rec"), duration_s=20.0)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("speed", [None, 20.0, 1.0], ids=["max", "x20", "x1-arrival-order"])
def test_live_from_replay_equals_offline(procs, router, recording, short_recording, tmp_path, speed):
    real_time = speed == 1.0
    if real_time:       # in real time and in the readers' own order: the GPS arrives late, within the horizon
        recording = short_recording
    offline_out = tmp_path / "offline.mcap"
    run_offline(recording, offline_out, FusionConfig())
    expected = [codec.decode(NavState, r.data) for r in iter_records(offline_out)
                if keys.parse(r.topic).kind == "nav"]

    fusion = procs.start([PYTHON, "-m", "services.fusion", "--connect", router])
    fusion.wait_line("running on", timeout=30)
    with open_session(BusConfig(connect=(router,))) as session:
        col = Collector(session, keys.nav("d2s2", "unit1", "fused"))
        health = []
        hsub = session.declare_subscriber(keys.health("d2s2", "unit1", "fusion"),
                                          lambda s: health.append(s.payload.to_bytes()))
        _wait_fusion_ready(session)
        sent = _replay(session, recording, speed, arrival_order=real_time)

        def counters():
            return codec.decode(Health, health[-1]).counters if health else {}

        def imu_done():
            c = counters()
            return c.get("imu", 0) + sum(c.get(n, 0) for n in REFUSED if n.startswith("imu_"))

        # fusion has taken (or refused) every IMU sample replayed, its last outputs included, and what it
        # says it published has arrived; only then wait for the quiet (a slow machine lags behind the replay)
        wait_for(lambda: imu_done() >= sent["imu"], 60,
                 what=f"fusion to process the {sent['imu']} IMU samples replayed: {counters()}")
        wait_for(lambda: col.count() >= counters().get("nav_out", 0), 30,
                 what=f"the nav fusion published: {col.count()} of {counters()}")
        _settled(col)
        hsub.undeclare()
        live = list(col.items)
        # nav/last answers with the latest NavState
        replies = list(session.get(keys.nav_last("d2s2", "unit1"), timeout=5.0))
        assert replies and replies[0].ok is not None
        last = codec.decode(NavState, replies[0].ok.payload.to_bytes())
        assert last.t_ns == live[-1].t_ns
    assert len(live) == len(expected), (len(live), len(expected))
    assert any(m.mode == "gps" for m in live)
    assert real_time or any(m.mode == "dead_reckoning" for m in live)
    for a, b in zip(live, expected):
        _assert_close(_fields(a), _fields(b))


def test_live_survives_malformed_and_out_of_order(procs, router):
    """Every kind of bad message, through the router: each one moves exactly one counter
    (``bad_messages`` for what does not decode, the engine's refusals for the rest),
    and every good sample is still used."""
    fusion = procs.start([PYTHON, "-m", "services.fusion", "--connect", router, "--initial-position", "52,5,0"])
    fusion.wait_line("running on", timeout=30)
    g = 9.81
    with open_session(BusConfig(connect=(router,))) as session:
        col = Collector(session, keys.nav("d2s2", "unit1", "fused"))
        health = []
        hsub = session.declare_subscriber(keys.health("d2s2", "unit1", "fusion"),
                                          lambda s: health.append(s.payload.to_bytes()))
        _wait_fusion_ready(session)
        imu_key = keys.sensor("d2s2", "unit1", "imu")
        pub = Publisher(session, imu_key, ImuSample, unit="unit1", src="test")
        gps_pub = Publisher(session, keys.sensor("d2s2", "unit1", "gps"), GpsFix, unit="unit1", src="test")
        compass_pub = Publisher(session, keys.sensor("d2s2", "unit1", "compass"), CompassSample,
                                unit="unit1", src="test")
        # raw bytes, as reliable as the Publisher's (a dropped one would go uncounted, rightly)
        qos = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        raw = session.declare_publisher(imu_key, **qos)
        raw_gps = session.declare_publisher(keys.sensor("d2s2", "unit1", "gps"), **qos)
        t0 = 1_767_268_800_000_000_000
        hour = 3600 * 10**9

        def counters():
            return codec.decode(Health, health[-1]).counters if health else {}

        def gps(t, **kw):
            return dict(dict(t_ns=t, t_rx_ns=t + 500_000_000, t_utc_ns=None, fix=1, lat_deg=52.0, lon_deg=5.0,
                             alt_msl_m=0.0, geoid_sep_m=0.0, num_sats=8, hdop=1.0, speed_mps=None,
                             course_deg=None, pos_std_m=None, sentences=[]), **kw)

        def compass(t, **kw):
            return dict(dict(t_ns=t, t_rx_ns=t + 40_000_000, heading_deg=10.0, true_north=True, pitch_deg=0.0,
                             roll_deg=0.0, temp_c=None, mag_ut=None, accel_mps2=None), **kw)

        undecodable = refused = 0
        for k in range(600):
            fields = dict(t_ns=t0 + k * 10_000_000, t_rx_ns=t0 + k * 10_000_000, count=k, accel_mps2=[0.0, 0.0, -g],
                          gyro_radps=[0.0, 0.0, 0.0], mag_ut=None, raw=None, temp_c=None)
            pub.put(**fields)
            if k == 0:
                t_first = time.monotonic()
            if k == 100:
                # once the service processes samples as they come (its startup hold is over)
                wait_for(lambda: counters().get("imu", 0) >= 100
                         and time.monotonic() - t_first > LiveConfig.startup_hold_s + 0.5,
                         20, what=f"100 IMU samples: {counters()}")
            if k >= 100 and k % 50 == 7:
                t = fields["t_ns"]
                for data in (b"\x93garbage", b"\x80", b"", b"\x91" * 100_000,   # not a message, nested 100k deep
                             codec.encode(GpsFix(v=1, unit="unit1", src="test", seq=0, **gps(t)))):  # wrong type
                    raw.put(data)
                    undecodable += 1
                raw_gps.put(b"\xc1")
                undecodable += 1
                pub.put(**dict(fields, t_ns=t - 400_000_000))                        # far out of order
                pub.put(**dict(fields, t_ns=t + 5_000_000, accel_mps2=[1e9, 0.0, 0.0]))   # absurd, in order
                pub.put(**dict(fields, t_ns=t + hour, t_rx_ns=t + hour))             # an hour ahead of its stream
                pub.put(**dict(fields, t_ns=t + hour))                               # ... of its receipt
                gps_pub.put(**gps(t - 3_000_000_000))                                # older than the horizon
                gps_pub.put(**gps(t, alt_msl_m=1e7))                                 # absurd
                compass_pub.put(**compass(t - 3_000_000_000))
                compass_pub.put(**compass(t, heading_deg=1e5))
                refused += 8
        _settled(col, quiet_s=1.5)
        assert fusion.popen.poll() is None, fusion.output
        # every good sample is still processed, and the counters add up to what was sent
        wait_for(lambda: counters().get("imu", 0) >= 600, 10, what=f"600 IMU samples processed: {counters()}")
        wait_for(lambda: sum(counters().get(n, 0) for n in REFUSED) + counters().get("bad_messages", 0)
                 >= refused + undecodable, 10, what=f"every bad message counted: {counters()}")
        c = counters()
        assert c.get("bad_messages", 0) == undecodable, c
        assert sum(c.get(n, 0) for n in REFUSED) == refused, c
        assert c["imu"] == 600 and c.get("imu_absurd") == 10 and c.get("imu_future") == 20, c
        assert col.items[-1].mode in ("stationary", "dead_reckoning")
        hsub.undeclare()
    assert fusion.stop(timeout=10) == 0


def test_ins_instance_runs_beside_fused(procs, router):
    """--aiding ins is service fusion-ins on nav/ins, so both instances run at once."""
    fused = procs.start([PYTHON, "-m", "services.fusion", "--connect", router, "--initial-position", "52,5,0"])
    ins = procs.start([PYTHON, "-m", "services.fusion", "--connect", router, "--aiding", "ins",
                       "--initial-position", "52,5,0"])
    fused.wait_line("fusion: running on", timeout=30)
    ins.wait_line("fusion-ins: running on", timeout=30)
    with open_session(BusConfig(connect=(router,))) as session:
        health = []
        sub = session.declare_subscriber(keys.health("d2s2", "unit1", "fusion-ins"),
                                         lambda s: health.append(s.payload.to_bytes()))
        wait_for(lambda: health, 10, what="fusion-ins health")
        sub.undeclare()
    assert fused.popen.poll() is None and ins.popen.poll() is None
    assert ins.stop(timeout=10) == 0 and fused.stop(timeout=10) == 0


def test_nav_history_answers_at_one_a_second_unless_asked_and_refuses_a_bad_period(procs, router, tmp_path):
    """A query without period_s must not send 15 minutes at 10 Hz down a 1 kB/s radio; a period
    that is not a number >= 0 is refused and counted, and fusion goes on answering."""
    from simulator.batch import write_batch

    rec = write_batch("demo", 1, tmp_path, duration_s=20.0)
    procs.module("services.fusion", "--connect", router)
    with open_session(BusConfig(connect=(router,))) as session:
        _wait_fusion_ready(session)
        replay = procs.module("services.recorder", "replay", str(rec), "--speed", "max", "--connect", router,
                              "--topics", "d2s2/unit1/sensor/**")
        assert replay.wait(timeout=120) == 0, replay.output
        health = []
        session.declare_subscriber(keys.health("d2s2", "unit1", "fusion"),
                                   lambda s: health.append(codec.decode(Health, s.payload.to_bytes())))

        def ask(params: str) -> list:
            key = keys.nav_history("d2s2", "unit1")
            return [codec.decode(NavState, r.ok.payload.to_bytes())
                    for r in session.get(f"{key}?{params}" if params else key, timeout=10.0,
                                         consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None]

        # the whole history: fusion publishes the outputs still held on its horizon when its input has
        # been idle for idle_flush_s (1.5 s), so the count must have stood still for longer than that
        seen: dict = {}

        def settled() -> bool:
            n = len(ask("period_s=0"))
            if n != seen.get("n"):
                seen.update(n=n, since=time.monotonic())
                return False
            return n > 150 and time.monotonic() - seen["since"] > 2.5

        wait_for(settled, 40, interval=0.2, what="the whole history")
        every = ask("period_s=0")
        default = ask("")
        assert 10 <= len(default) <= len(every) / 5, (len(default), len(every))
        spacing = sorted(b.t_ns - a.t_ns for a, b in zip(default, default[1:]))
        assert spacing[len(spacing) // 2] >= 0.9e9
        for bad in ("period_s=nan", "period_s=inf", "period_s=-1", "period_s=x"):
            assert ask(bad) == [], bad
        assert len(ask("period_s=1e-12")) == len(every)
        wait_for(lambda: health and health[-1].counters.get("history_bad_queries") == 4, 15,
                 what=f"history_bad_queries in fusion's health: {health[-1:]}")
