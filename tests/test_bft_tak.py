"""TAK out: the CoT events, the non-blocking sender, and bft against a real TAK server (taky).

The end-to-end test runs a real router, ``bft --cot tcp://… --cot udp://…``,
a publisher of two units (this file run as a script) and ``taky``; a second
TAK client, a plain socket, reads what the server relays. The TAK server is
first "away" as a host that does not answer (a listening socket whose
backlog is full drops the SYNs, so a connect hangs as it does over a dead
radio link, where the old sender blocked the loop 2 s per try), then comes up.

    python tests/test_bft_tak.py --connect EP --units alpha,bravo --rate-hz 2   # the publisher
    python tests/test_bft_tak.py bft HANG_S [bft's options]       # bft, its TAK connects hanging HANG_S
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import socket
import ssl
import subprocess
import sys
import threading
import time
import urllib.request
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus_schema import Alert, NavState, keys  # noqa: E402

import pytest  # noqa: E402
from hypothesis import example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from services.bft import cot  # noqa: E402
from services.common.bus import BusConfig, open_session  # noqa: E402
from support import free_port, NO_ROUTER, PYTHON, ROOT, wait_for, wait_subscribed  # noqa: E402
from tools.tak import TakClient, write_taky_config  # noqa: E402

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")

LAT0_DEG, LON0_DEG = 52.0, 4.0


def _nav(unit="unit1", *, t_ns=1_000, mode="gps", lat=52.0, lon=4.0, h_m=1.0, vel=(1.0, 1.0, 0.0), yaw=-90.0,
         std=(3.0, 4.0, 2.0)):
    return NavState(v=1, unit=unit, src="fusion-x", seq=0, t_ns=t_ns, source="fused", mode=mode, aiding=[],
                    lat_deg=lat, lon_deg=lon, h_m=h_m, vel_ned_mps=list(vel), roll_deg=0.0, pitch_deg=0.0,
                    yaw_deg=yaw, pos_std_ned_m=list(std), vel_std_ned_mps=[0.1] * 3, att_std_deg=[1.0] * 3,
                    gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=12.0)


def _alert(kind, unit="unit1", lat=52.5, lon=4.5, h_m=3.0, reason="no motion for 30 s"):
    return Alert(v=1, unit=unit, src="pass-monitor-x", seq=0, t_ns=1_000, kind=kind, reason=reason,
                 lat_deg=lat, lon_deg=lon, h_m=h_m)


def _iso_ns(text: str) -> int:
    """A CoT time, exactly, in ns since the epoch."""
    from datetime import datetime, timedelta, timezone
    t = datetime.fromisoformat(text.replace("Z", "+00:00"))
    return (t - datetime(1970, 1, 1, tzinfo=timezone.utc)) // timedelta(microseconds=1) * 1000


NOW_NS = 1_800_000_000_000_000_000


# --------------------------------------------------------------------------- events (pure)


def test_position_event_has_what_atak_shows():
    event = ET.fromstring(cot.position_event(_nav(), now_ns=NOW_NS, age_s=2.0,
                                             options=cot.CotOptions(callsign_prefix="E1-", group="Red",
                                                                    role="Team Lead", stale_s=10.0)))
    assert (event.get("uid"), event.get("type"), event.get("how")) == ("d2s2-unit1", "a-f-G-U-C", "m-g")
    assert _iso_ns(event.get("time")) == _iso_ns(event.get("start")) == NOW_NS
    assert _iso_ns(event.get("stale")) - NOW_NS == 8_000_000_000        # 10 s after the fix heard 2 s ago
    point = event.find("point")
    assert float(point.get("lat")) == 52.0 and float(point.get("lon")) == 4.0 and float(point.get("hae")) == 1.0
    assert float(point.get("ce")) == 5.0 and float(point.get("le")) == 2.0  # hypot(3, 4) and sigma_d, one sigma
    assert event.find("detail/contact").get("callsign") == "E1-unit1"
    assert event.find("detail/__group").attrib == {"name": "Red", "role": "Team Lead"}
    track = event.find("detail/track")
    assert float(track.get("course")) == 45.0 and float(track.get("speed")) == pytest.approx(math.sqrt(2), abs=0.01)
    assert event.find("detail/precisionlocation").attrib == {"geopointsrc": "GPS", "altsrc": "GPS"}
    assert "GPS" in event.find("detail/remarks").text


def test_dead_reckoning_and_unknown_height_say_so():
    raw = cot.position_event(_nav(mode="dead_reckoning", h_m=None, vel=(0.0, 0.0, 0.0), yaw=-90.0),
                             now_ns=NOW_NS, note="PASS pre-alarm")
    assert raw.startswith(b'<?xml version="1.0" encoding="UTF-8"')
    event = ET.fromstring(raw)
    assert event.get("how") == "h-e"
    point = event.find("point")
    assert point.get("hae") == point.get("le") == "9999999.0" and float(point.get("ce")) == 5.0
    assert event.find("detail/precisionlocation").attrib == {"geopointsrc": "ESTIMATED", "altsrc": "???"}
    assert float(event.find("detail/track").get("course")) == 270.0   # standing still: the heading
    assert event.find("detail/remarks").text.startswith("PASS pre-alarm; d2s2 dead reckoning")
    with pytest.raises(ValueError):
        cot.position_event(_nav(lat=None, lon=None), now_ns=NOW_NS)


@settings(max_examples=200, deadline=None)
@example(lat=0.0, lon=0.0, std=(0.0, 1.75, 0.0), h=None, yaw=0.0, vel=(0.0, 0.0, 0.0), mode="gps")  # an exact half
@given(lat=st.floats(-90, 90), lon=st.floats(-180, 180), std=st.tuples(*[st.floats(0, 1e4)] * 3),
       h=st.one_of(st.none(), st.floats(-500, 9000)), yaw=st.floats(-720, 720),
       vel=st.tuples(*[st.floats(-20, 20)] * 3), mode=st.sampled_from(["gps", "dead_reckoning", "stationary",
                                                                         "initializing"]))
def test_any_navstate_gives_an_event_that_round_trips(lat, lon, std, h, yaw, vel, mode):
    nav = _nav(lat=lat, lon=lon, std=std, h_m=h, yaw=yaw, vel=vel, mode=mode)
    event = ET.fromstring(cot.position_event(nav, now_ns=NOW_NS))
    point = event.find("point")
    assert float(point.get("lat")) == pytest.approx(lat, abs=1e-7)
    assert float(point.get("lon")) == pytest.approx(lon, abs=1e-7)
    # one decimal: within half a step (plus the float error of an exact half, 1.75 -> "1.8")
    assert float(point.get("ce")) == pytest.approx(math.hypot(std[0], std[1]), abs=0.05 + 1e-9)
    assert 0.0 <= float(event.find("detail/track").get("course")) < 360.0
    assert (event.get("how") == "m-g") == (mode == "gps")


def test_alarm_and_manual_are_atak_911_alerts_linked_to_the_unit():
    nav = _nav()
    for kind in ("alarm", "manual"):
        event = ET.fromstring(cot.alert_event(_alert(kind), nav, now_ns=NOW_NS))
        assert (event.get("uid"), event.get("type")) == ("d2s2-unit1-9-1-1", "b-a-o-tbl")
        assert event.find("detail/link").attrib == {"uid": "d2s2-unit1", "type": "a-f-G-U-C", "relation": "p-p"}
        emergency = event.find("detail/emergency")
        assert emergency.get("type") == "911 Alert" and emergency.text == "unit1"
        assert event.find("detail/contact").get("callsign") == "unit1-Alert"
        point = event.find("point")   # the alert's own position, the nav's errors
        assert (float(point.get("lat")), float(point.get("lon")), float(point.get("ce"))) == (52.5, 4.5, 5.0)
        assert "no motion for 30 s" in event.find("detail/remarks").text
        assert _iso_ns(event.get("stale")) - NOW_NS == int(cot.CotOptions().alert_stale_s * 1e9)


def test_cleared_cancels_and_a_pre_alarm_is_no_emergency():
    event = ET.fromstring(cot.alert_event(_alert("cleared"), None, now_ns=NOW_NS))
    assert (event.get("uid"), event.get("type")) == ("d2s2-unit1-9-1-1", "b-a-o-can")
    assert event.find("detail/emergency").attrib == {"cancel": "true"}
    assert event.find("detail/emergency").text == "unit1"
    assert cot.alert_event(_alert("pre_alarm"), _nav()) is None


def test_an_alarm_without_any_position_still_goes_out():
    event = ET.fromstring(cot.alert_event(_alert("alarm", lat=None, lon=None, h_m=None), None, now_ns=NOW_NS))
    point = event.find("point")
    assert point.get("ce") == point.get("le") == point.get("hae") == "9999999.0"
    assert "position unknown" in event.find("detail/remarks").text
    # with no position in the alert, the unit's newest fix is where it is
    event = ET.fromstring(cot.alert_event(_alert("alarm", lat=None, lon=None), _nav(lat=51.0), now_ns=NOW_NS))
    assert float(event.find("point").get("lat")) == 51.0


def test_position_feed_counts_stale_on_the_stations_clock():
    feed = cot.PositionFeed(cot.CotOptions(stale_s=3.0))
    nav = _nav(t_ns=5)  # a CIM clock far in the past does not matter
    stale = lambda raw: (_iso_ns(ET.fromstring(raw).get("stale")) - NOW_NS) / 1e9  # noqa: E731
    assert [stale(e) for e in feed.events([nav], NOW_NS)] == [3.0]
    # the same fix 2 s later: still stale 3 s after it was first heard
    assert [stale(e) for e in feed.events([nav], NOW_NS + 2_000_000_000)] == [3.0]
    assert feed.events([nav], NOW_NS + 3_000_000_000) == []          # stale on every TAK screen: not sent again
    assert [stale(e) for e in feed.events([_nav(t_ns=6)], NOW_NS + 4_000_000_000)] == [7.0]  # a new fix
    # the team picture's receipt age wins (a nav/last reply is as old as its sample)
    assert [stale(e) for e in feed.events([_nav(t_ns=7)], NOW_NS, ages_s={"unit1": 2.5})] == [0.5]
    assert feed.events([_nav(t_ns=8)], NOW_NS, ages_s={"unit1": 60.0}) == []


def test_targets_and_options_are_checked(tmp_path):
    assert cot.parse_target("udp://239.2.3.1:6969") == cot.CotTarget("udp", "239.2.3.1", 6969)
    assert cot.parse_target("tcp://tak.local:8087").url == "tcp://tak.local:8087"
    for bad in ("ftp://x:1", "tcp://host", "tcp://:8087", "tcp://h:99999", "udp://h:1/path"):
        with pytest.raises(ValueError, match="--cot must be"):
            cot.parse_target(bad)
    with pytest.raises(ValueError, match="no such file"):
        cot.parse_target("tls://h:8089", cert=str(tmp_path / "missing.pem"))
    (tmp_path / "junk.pem").write_text("not a certificate")
    with pytest.raises(ValueError, match="cannot load the TLS files"):
        cot.parse_target("tls://h:8089", ca=str(tmp_path / "junk.pem"))
    with pytest.raises(ValueError, match="team colour"):
        cot.CotOptions(group="Pink")
    with pytest.raises(ValueError, match="role"):
        cot.CotOptions(role="Chief")


# --------------------------------------------------------------------------- the sender


class BlackHole:
    """A TCP port whose connects hang: the listener's backlog is full, so the kernel drops the SYNs."""

    def __init__(self, port: int = 0):
        self.listener = socket.socket()
        self.listener.bind(("127.0.0.1", port))
        self.listener.listen(0)
        self.port = self.listener.getsockname()[1]
        self.filler = socket.create_connection(("127.0.0.1", self.port), timeout=2)

    def close(self):
        self.filler.close()
        self.listener.close()


def _sink_server(port: int):
    """A plain TCP server on ``port`` that keeps every byte received, per connection."""
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", port))
    listener.listen(4)
    listener.settimeout(10)
    return listener


def _read_until(conn: socket.socket, needle: bytes, timeout: float = 10.0) -> bytes:
    conn.settimeout(timeout)
    data = b""
    deadline = time.monotonic() + timeout
    while needle not in data and time.monotonic() < deadline:
        chunk = conn.recv(65536)
        if not chunk:
            break
        data += chunk
    return data


@pytest.mark.timeout(60)
def test_send_never_blocks_while_the_server_is_away(caplog):
    """With one TAK server's connect hanging (for longer than this test: nothing ends it but the
    test) and another refusing, send() returns, the queues keep the newest, and close() ends the
    sender without waiting for the hanging connect. No stopwatch: a send() or a close() that waited
    for that connect would wait until the test gave up on it."""
    hole = BlackHole()
    refused = free_port()
    payload = cot.position_event(_nav(), now_ns=time.time_ns())
    out = cot.CotOut([cot.CotTarget("tcp", "127.0.0.1", hole.port), cot.CotTarget("tcp", "127.0.0.1", refused),
                      cot.CotTarget("udp", "127.0.0.1", refused)], queue_len=64, connect_timeout_s=3600.0)
    hanging = out.links[0]
    try:
        # the refused port fails twice (its first try, then one after the backoff): every link's first
        # connect has started by then, and the black hole's is still under way
        wait_for(lambda: out.counters()["errors"] >= 2, 20, what="the refused port's connects failing")
        times_ns = []

        def sends():
            for _ in range(5000):
                t0 = time.perf_counter_ns()
                out.send(payload)
                times_ns.append(time.perf_counter_ns() - t0)

        sender = threading.Thread(target=sends, name="sends", daemon=True)
        sender.start()
        sender.join(30)
        assert not sender.is_alive(), f"send() waits for the hanging connect: {len(times_ns)} of 5000 calls returned"
        assert not hanging.connected and hanging.counts["errors"] == 0   # all 5000 returned while it hung
        times_ns.sort()
        print(f"send() with the TAK server away: median {times_ns[len(times_ns) // 2] / 1e3:.1f} us, "
              f"max {times_ns[-1] / 1e3:.0f} us over {len(times_ns)} calls")   # a report, not a bound (bench/)
        counts = wait_for(lambda: (c := out.counters())["sent"] > 0 and c, 20, what="udp sending")
        assert counts["connected"] == 1                               # udp is "up"; the two tcp ones are not
        assert counts["dropped"] >= 2 * (5000 - 64)                   # the two tcp queues kept the newest 64
        # one warning per outage, however many connects the refused port has failed since
        refusals = [r for r in caplog.records
                    if r.name == "bft.cot" and f":{refused}: cannot connect" in r.getMessage()]
        assert len(refusals) == 1 and out.links[1].counts["errors"] >= 2, (refusals, out.links[1].counts)
        out.close()
        out._thread.join(20)
        assert not out._thread.is_alive(), "close() waits for the hanging connect"
        assert hanging.counts["errors"] == 0   # it ended still hanging: given up, not waited for
    finally:
        out.close()
        hole.close()


@pytest.mark.timeout(30)
def test_full_queue_drops_oldest_positions_never_emergencies_and_sends_them_first():
    port = free_port()
    out = cot.CotOut([cot.CotTarget("tcp", "127.0.0.1", port)], queue_len=5, backoff_s=(0.05, 0.2))
    listener = None
    try:
        for i in range(20):
            out.send(b"<p%d/>" % i)
            if i % 7 == 0:
                out.send(b"<alarm%d/>" % i, urgent=True)
        assert out.counters()["dropped"] == 15
        wait_for(lambda: out.counters()["errors"] >= 2, 5, what="connects refused and retried")
        listener = _sink_server(port)   # the server comes up: the sender's backoff finds it
        conn, _ = listener.accept()
        data = _read_until(conn, b"<p19/>")
        assert data == b"<alarm0/><alarm7/><alarm14/><p15/><p16/><p17/><p18/><p19/>"
        counts = wait_for(lambda: (c := out.counters())["sent"] == 8 and c, 5, what="8 sent")
        assert counts["reconnects"] == 0 and counts["dropped"] == 15
        conn.close()
    finally:
        out.close()
        if listener:
            listener.close()


@pytest.mark.timeout(30)
def test_reconnects_when_the_server_drops_the_connection_and_udp_goes_on():
    port = free_port()
    listener = _sink_server(port)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(5)
    out = cot.CotOut([cot.CotTarget("tcp", "127.0.0.1", port), cot.CotTarget("udp", *udp.getsockname())],
                     backoff_s=(0.05, 0.2))
    try:
        out.send(b"<one/>")
        conn, _ = listener.accept()
        assert _read_until(conn, b"<one/>") == b"<one/>"
        assert udp.recvfrom(65536)[0] == b"<one/>"
        conn.close()   # the server goes away mid-stream
        # The listener still accepts, so the link is down only for its first backoff (50 ms):
        # wait for the loss to be counted and the link to be back, not for the short gap between.
        wait_for(lambda: (c := out.counters())["errors"] >= 1 and c["reconnects"] == 1 and c["connected"] == 2, 5,
                 what="the lost connection noticed and the link back")
        out.send(b"<two/>")
        conn, _ = listener.accept()
        assert _read_until(conn, b"<two/>") == b"<two/>"
        assert udp.recvfrom(65536)[0] == b"<two/>"
        assert out.counters()["reconnects"] == 1
        conn.close()
    finally:
        out.close()
        listener.close()
        udp.close()


# --------------------------------------------------------------------------- a real TAK server


def start_taky(procs, tmp_path: Path, port: int, pki: Path | None = None):
    """taky on 127.0.0.1:port (cleartext, or TLS with client certificates from ``pki``)."""
    pytest.importorskip("taky", reason="taky (the test extra) is not installed")
    root = tmp_path / f"taky-{port}"
    conf = write_taky_config(root, port, pki)
    proc = procs.start([PYTHON, "-m", "taky.cot", "-c", str(conf), "-l", "info"], cwd=root)
    proc.wait_line("Listening for", timeout=20, stream="stderr")
    return proc


def _make_pki(tmp_path: Path) -> Path:
    pki = tmp_path / "pki"
    subprocess.run(["bash", str(ROOT / "config" / "tls" / "make-certs.sh"), str(pki), "bft", "viewer"], check=True,
                   capture_output=True, timeout=60)
    return pki


def _uid_type(uid, kind):
    return lambda e: e.get("uid") == uid and e.get("type") == kind


@pytest.mark.timeout(40)
@pytest.mark.parametrize("scheme", ["tcp", pytest.param("tls", marks=needs_openssl)])
def test_a_tak_client_gets_positions_and_the_emergency_through_taky(procs, tmp_path, scheme):
    pki = _make_pki(tmp_path) if scheme == "tls" else None
    port = free_port()
    start_taky(procs, tmp_path, port, pki)
    viewer_ctx = target = None
    if scheme == "tls":
        viewer_ctx = ssl.create_default_context(cafile=str(pki / "ca.pem"))
        viewer_ctx.load_cert_chain(str(pki / "viewer.pem"), str(pki / "viewer.key"))
        target = cot.parse_target(f"tls://127.0.0.1:{port}", cert=str(pki / "bft.pem"), key=str(pki / "bft.key"),
                                  ca=str(pki / "ca.pem"))
    else:
        target = cot.parse_target(f"tcp://127.0.0.1:{port}")
    viewer = TakClient(port, viewer_ctx)
    out = cot.CotOut([target])
    try:
        nav = _nav(lat=52.1234567, lon=4.7654321)
        out.send(cot.position_event(nav, now_ns=time.time_ns()))
        got = viewer.wait(_uid_type("d2s2-unit1", "a-f-G-U-C"), 15, "the position at the viewer")
        point = got.find("point")
        assert float(point.get("lat")) == pytest.approx(52.1234567, abs=1e-6)   # taky writes 6 decimals
        assert float(point.get("lon")) == pytest.approx(4.7654321, abs=1e-6)
        assert float(point.get("ce")) == 5.0 and got.find("detail/__group").get("name") == "Cyan"
        out.send(cot.alert_event(_alert("alarm"), nav), urgent=True)
        alarm = viewer.wait(_uid_type("d2s2-unit1-9-1-1", "b-a-o-tbl"), 10, "the 911 alert at the viewer")
        assert alarm.find("detail/link").get("uid") == "d2s2-unit1"
        assert alarm.find("detail/emergency").get("type") == "911 Alert"
        out.send(cot.alert_event(_alert("cleared"), nav), urgent=True)
        viewer.wait(_uid_type("d2s2-unit1-9-1-1", "b-a-o-can"), 10, "the cancel at the viewer")
        kinds = [e.get("type") for e in viewer.events]
        assert kinds.index("b-a-o-tbl") < kinds.index("b-a-o-can")
        assert out.counters() | {"queued": 0} == {"sent": 3, "dropped": 0, "errors": 0, "reconnects": 0,
                                                  "queued": 0, "connected": 1}
    finally:
        out.close()
        viewer.close()


def _get_json(url: str):
    return json.loads(urllib.request.urlopen(url, timeout=5).read())


def test_emergencies_raise_once_repeat_and_cancel_once():
    from services.bft.cli import Emergencies

    em = Emergencies(cot.CotOptions())
    nav = _nav("unit1")
    assert em.changed({"unit1": _alert("pre_alarm")}, [nav]) == []
    assert em.notes({"unit1": _alert("pre_alarm")}) == {"unit1": "PASS pre-alarm: no motion for 30 s"}
    raised = em.changed({"unit1": _alert("alarm")}, [nav])
    assert [ET.fromstring(e).get("type") for e in raised] == ["b-a-o-tbl"]
    assert em.changed({"unit1": _alert("alarm")}, [nav]) == []                     # told once ...
    assert [ET.fromstring(e).get("type") for e in em.repeat({"unit1": _alert("alarm")}, [nav])] == ["b-a-o-tbl"]
    cancel = em.changed({"unit1": _alert("cleared")}, [nav])                        # ... and repeated each period
    assert [ET.fromstring(e).get("type") for e in cancel] == ["b-a-o-can"]
    assert em.repeat({"unit1": _alert("cleared")}, [nav]) == []
    assert em.changed({"unit2": _alert("cleared", unit="unit2")}, []) == []         # a cleared pre-alarm: no cancel


@pytest.mark.timeout(90)
def test_a_wearer_down_reaches_the_tak_client_as_911_and_its_cancel(procs, router, tmp_path):
    """pass-monitor on a lying wearer -> its alarm through the router -> bft -> taky -> a TAK client: the
    911 linked to the unit, then (the wearer walks, someone clears) its cancel."""
    tak_port = free_port()
    start_taky(procs, tmp_path, tak_port)
    viewer = TakClient(tak_port)
    try:
        procs.module("services.bft", "--connect", router, "--unit", "station", "--cot", f"tcp://127.0.0.1:{tak_port}",
                     "--table-period", "0")
        monitor = procs.module("services.pass_monitor", "--connect", router, "--pre-alarm-s", "2", "--alarm-s", "4",
                               "--repeat-s", "1")
        # the wearer lies only 8 s: pass-monitor must hear it from the start
        with open_session(BusConfig(connect=(router,))) as session:
            wait_subscribed(session, [keys.sensor("d2s2", "unit1", "imu")], 20, "pass-monitor's IMU subscriber")
        wearer = procs.module("simulator.wearer", "--connect", router, "--nav", "--script", "walk:2,lie:8,walk:20")
        wearer.wait_line("ready", timeout=20)
        alarm = viewer.wait(lambda e: e.get("type") == "b-a-o-tbl", 30, what="the 911 at the TAK client")
        assert alarm.get("uid") == "d2s2-unit1-9-1-1"
        assert alarm.find("detail/link").get("uid") == "d2s2-unit1"
        assert float(alarm.find("point").get("lat")) == pytest.approx(52.2991, abs=1e-5)
        assert viewer.first(lambda e: e.get("uid") == "d2s2-unit1" and e.get("type") == "a-f-G-U-C")
        wearer.wait_line("phase walk:20", timeout=20)
        clear = procs.module("services.pass_monitor", "--connect", router, "--clear", "--unit", "unit1")
        assert clear.wait(timeout=20) == 0, clear.output
        viewer.wait(lambda e: e.get("type") == "b-a-o-can", 20, what="the cancel at the TAK client")
        assert "cleared" in monitor.output
    finally:
        viewer.close()


#: how long the bft of the test below lets one TAK connect hang: longer than the test (the kernel gives
#: up on an unanswered SYN first, after about two minutes), so while the server is away its first
#: connect is under way the whole time, and what the loop does meanwhile it does during that connect
HANGING_CONNECT_S = 600.0


@pytest.mark.timeout(180)
def test_bft_feeds_a_tak_server_and_keeps_its_loop_while_the_server_is_away(procs, router, tmp_path):
    tak_port, web_port = free_port(), free_port()
    hole = BlackHole(tak_port)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(10)
    try:
        bft = procs.start([PYTHON, __file__, "bft", str(HANGING_CONNECT_S),
                           "--connect", router, "--web", f"127.0.0.1:{web_port}",
                           "--cot", f"tcp://127.0.0.1:{tak_port}", "--cot", f"udp://127.0.0.1:{udp.getsockname()[1]}",
                           "--callsign-prefix", "E1-", "--table-period", "0.25"])
        procs.start([PYTHON, __file__, "--connect", router, "--units", "alpha,bravo", "--rate-hz", "4"])
        units = f"http://127.0.0.1:{web_port}/units.json"

        def heard():
            try:
                return {r["unit"] for r in _get_json(units)} >= {"alpha", "bravo"}
            except OSError:   # bft's page is not up yet
                return False

        wait_for(heard, 20, what="both units at bft")

        # The server is away (its connect hangs): the loop still turns and the mesh still gets SA. A loop
        # that waited for the connect would print no table, send no datagram, until the connect ended.
        tables = lambda: sum(" alpha " in line for line in list(bft.stdout_lines))  # noqa: E731  (its row)
        tables_before, lat_before = tables(), _get_json(units)
        wait_for(lambda: tables() - tables_before >= 6, 30,
                 what="six more tables while the TAK server's connect hangs (the loop waits for it)")
        datagrams = set()
        deadline = time.monotonic() + 30
        while datagrams != {"d2s2-alpha", "d2s2-bravo"} and time.monotonic() < deadline:
            try:
                datagrams.add(ET.fromstring(udp.recvfrom(65536)[0]).get("uid"))
            except TimeoutError:
                pass
        assert datagrams == {"d2s2-alpha", "d2s2-bravo"}, f"the mesh got CoT of {datagrams} in 30 s"
        alpha = lambda rows: next(r for r in rows if r["unit"] == "alpha")  # noqa: E731
        wait_for(lambda: alpha(_get_json(units))["lat_deg"] > alpha(lat_before)["lat_deg"], 20,
                 what="alpha's position to move on at bft")                 # positions keep flowing
        # and all of that while the first connect was still under way: it has not failed yet
        assert not [line for line in bft.stderr_lines if "cannot connect" in line], bft.stderr_lines
        print(f"{tables() - tables_before} tables with the TAK server away")

        # The server comes up on that port: bft's connect (the kernel's next SYN, or a retry after it was
        # refused) finds it, and a TAK client sees the team.
        hole.close()
        t_up = time.monotonic()
        start_taky(procs, tmp_path, tak_port)
        viewer = TakClient(tak_port)
        try:
            for unit in ("alpha", "bravo"):
                got = viewer.wait(_uid_type(f"d2s2-{unit}", "a-f-G-U-C"), 90, f"{unit} at the TAK client")
                assert got.find("detail/contact").get("callsign") == f"E1-{unit}"
                assert got.get("how") == "m-g"
                point = got.find("point")
                assert abs(float(point.get("lat")) - LAT0_DEG) < 1e-3 and float(point.get("ce")) == pytest.approx(
                    math.hypot(1.5, 1.5), abs=0.05)
            print(f"TAK server started -> both units at its client in {time.monotonic() - t_up:.1f} s")
        finally:
            viewer.close()
        assert bft.stop() == 0
        assert "Traceback" not in bft.output
        # one line per outage at most (none when the hanging connect itself reached the server);
        # test_send_never_blocks_while_the_server_is_away counts it over several refused connects
        assert sum("cannot connect" in line for line in bft.stderr_lines) <= 1, bft.stderr_lines
    finally:
        hole.close()
        udp.close()


def test_bft_bad_cot_options_are_one_line(procs, tmp_path):
    (tmp_path / "junk.pem").write_text("not a certificate")
    for args, reason in ((["--cot", "tcp://host"], "--cot must be"),
                         (["--cot", "tls://127.0.0.1:8089", "--cot-cert", str(tmp_path / "none.pem")], "no such file"),
                         (["--cot", "tls://127.0.0.1:8089", "--cot-ca", str(tmp_path / "junk.pem")],
                          "cannot load the TLS files"),
                         (["--cot", "udp://127.0.0.1:6969", "--cot-group", "Pink"], "team colour")):
        proc = procs.module("services.bft", *args, "--connect", NO_ROUTER)
        assert proc.wait(timeout=20) == 2, args
        assert len(proc.stderr_lines) == 1 and reason in proc.stderr_lines[0], proc.stderr_lines


# --------------------------------------------------------------------------- the publisher (run as a script)


def publish(argv=None) -> int:
    """Publish a fused NavState for each of ``--units`` at ``--rate-hz``, walking north, until stopped."""
    from services.common import Publisher, Service, add_bus_arguments, bus_config_from_args

    parser = argparse.ArgumentParser()
    parser.add_argument("--units", default="alpha")
    parser.add_argument("--rate-hz", type=float, default=2.0)
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    bus = bus_config_from_args(args)
    with Service("tak-test-peer", bus) as svc:
        pubs = {unit: Publisher(svc.session, keys.nav(svc.prefix, unit, "fused"), NavState, unit=unit, src=svc.src)
                for unit in args.units.split(",")}
        t0 = time.time()
        while not svc.sleep(1.0 / args.rate_hz):
            t_s = time.time() - t0
            for i, (unit, pub) in enumerate(pubs.items()):
                pub.put(t_ns=time.time_ns(), source="fused", mode="gps", aiding=["gps_pos"],
                        lat_deg=LAT0_DEG + 1e-5 * t_s, lon_deg=LON0_DEG + 1e-4 * i, h_m=10.0,
                        vel_ned_mps=[1.1, 0.0, 0.0], roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0,
                        pos_std_ned_m=[1.5, 1.5, 3.0], vel_std_ned_mps=[0.1] * 3, att_std_deg=[1.0] * 3,
                        gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=1.1 * t_s)
        for pub in pubs.values():
            pub.close()
    return 0


def bft_with_hanging_connects(argv) -> None:
    """``bft`` whose TAK connects may hang for ``argv[0]`` s instead of the sender's default (5 s): what
    its loop does while one connect is under way can then be told apart from what it does between
    connects without a stopwatch. The rest of ``argv`` is bft's own."""
    from services.bft import cli as bft_cli

    hang_s = float(argv[0])

    class HangingConnects(cot.CotOut):
        def __init__(self, targets, **kwargs):
            super().__init__(targets, **dict(kwargs, connect_timeout_s=hang_s))

    bft_cli.CotOut = HangingConnects
    bft_cli.main(argv[1:])


if __name__ == "__main__":
    if sys.argv[1:2] == ["bft"]:
        bft_with_hanging_connects(sys.argv[2:])
    sys.exit(publish())
