"""bft at the station: real router, a real publisher process, the web feed and CoT out."""

from __future__ import annotations

import json
import socket
import urllib.request
import xml.etree.ElementTree as ET

from bus_schema import NavState
from services.bft.team import TeamPicture
from support import free_port, NO_ROUTER, PYTHON, ROOT, wait_for


def _nav(unit="unit1", t_ns=1_000, mode="gps", lat=52.0):
    return NavState(v=1, unit=unit, src="fusion-x", seq=t_ns, t_ns=t_ns, source="fused", mode=mode, aiding=[],
                    lat_deg=lat, lon_deg=4.0, h_m=1.0, vel_ned_mps=[1.0, 1.0, 0.0], roll_deg=0.0, pitch_deg=0.0,
                    yaw_deg=-90.0, pos_std_ned_m=[3.0, 4.0, 2.0], vel_std_ned_mps=[0.1] * 3,
                    att_std_deg=[1.0] * 3, gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=12.0)


def test_team_picture_keeps_newest_and_marks_stale():
    team = TeamPicture()
    team.on_nav(_nav(t_ns=2_000, lat=52.1), t_recv_ns=0)
    team.on_nav(_nav(t_ns=1_000, lat=52.0), t_recv_ns=0)  # late duplicate
    team.on_nav(_nav(unit="unit2", mode="dead_reckoning"), t_recv_ns=9_000_000_000)
    rows = {r["unit"]: r for r in team.rows(now_ns=10_000_000_000)}
    assert rows["unit1"]["lat_deg"] == 52.1 and rows["unit1"]["state"] == "stale"
    assert rows["unit2"]["state"] == "ok" and rows["unit2"]["mode"] == "dead_reckoning"
    assert rows["unit2"]["source"] == "dead reckoning"
    assert rows["unit1"]["sigma_h_m"] == 5.0
    assert "unit2" in team.table(now_ns=10_000_000_000)


def test_bft_process_sees_a_unit(procs, router, tmp_path):
    web_port = free_port()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(10)
    snapshot = tmp_path / "team.json"
    bft = procs.module("services.bft", "--connect", router, "--web", f"127.0.0.1:{web_port}",
                       "--cot", f"udp://127.0.0.1:{udp.getsockname()[1]}", "--snapshot", str(snapshot),
                       "--table-period", "0.5")
    pub = procs.start([PYTHON, str(ROOT / "tests" / "bus_peer.py"), "pub", "--connect", router, "--count", "50",
                       "--wait-subscriber", "15", "--unit", "alpha", "--linger", "60"])
    pub.wait_line('"sent"', timeout=30)
    # all 50 messages and the publisher's liveliness token in the team picture (it lingers until stopped)
    rows = wait_for(lambda: snapshot.exists() and [r for r in json.loads(snapshot.read_text())
                                                   if r["unit"] == "alpha" and r["messages"] == 50
                                                   and "bus-peer" in r["services"]],
                    30, what="alpha's 50 messages and the publisher's liveliness in the snapshot")
    assert rows[0]["lat_deg"] is not None
    web = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{web_port}/units.json", timeout=5).read())
    assert [r["unit"] for r in web] == ["alpha"]
    assert b"d2s2 team" in urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5).read()
    datagram, _ = udp.recvfrom(65536)
    assert ET.fromstring(datagram).get("uid") == "d2s2-alpha"
    udp.close()
    # the token goes when the publisher ends
    assert pub.stop(timeout=20) == 0
    wait_for(lambda: [r for r in json.loads(snapshot.read_text()) if r["unit"] == "alpha"][0]["services"] == [],
             20, what="the publisher's token gone from the snapshot")
    assert bft.stop() == 0
    assert "alpha" in bft.output and "Traceback" not in bft.output


def test_bft_bad_options_are_one_line(procs, tmp_path):


    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    for args, reason in ((["--web", f"127.0.0.1:{busy.getsockname()[1]}"], "--web"),
                         (["--web", "nohost.invalid:8080"], "--web"),
                         (["--snapshot", str(tmp_path / "missing" / "team.json")], "folder does not exist"),
                         (["--cot", "ftp://x:1"], "--cot must be"),
                         (["--table-period", "nan"], "--table-period must be a finite number"),  # never printed
                         (["--table-period", "inf"], "--table-period must be a finite number"),
                         (["--cot", "udp://127.0.0.1:9", "--cot-stale", "inf"], "stale times must be finite")):
        proc = procs.module("services.bft", *args, "--connect", NO_ROUTER)
        assert proc.wait(timeout=20) == 2, args
        assert len(proc.stderr_lines) == 1 and reason in proc.stderr_lines[0], proc.stderr_lines
    busy.close()


def test_team_picture_is_safe_across_threads():
    """Liveliness callbacks add units while the loop and the web server read them."""
    import threading

    team = TeamPicture()
    stop = threading.Event()
    errors = []

    def reader():
        while not stop.is_set():
            try:
                team.rows(0)
                team.latest()
            except RuntimeError as exc:  # "dictionary changed size during iteration"
                errors.append(exc)

    import sys

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible
    try:
        thread = threading.Thread(target=reader)
        thread.start()
        for i in range(20000):
            team.on_alive(f"u{i}", "fusion", True)
        stop.set()
        thread.join()
    finally:
        sys.setswitchinterval(interval)
    assert not errors and len(team.units) == 20000


def test_the_stations_own_id_is_not_a_row_of_the_team():
    team = TeamPicture(own_unit="station")
    team.on_alive("station", "recorder", True)
    team.on_alive("alpha", "fusion", True)
    assert [r["unit"] for r in team.rows(0)] == ["alpha"]
    # a wearer that happens to share the id still shows once it navigates
    plain = TeamPicture(own_unit="unit1")
    plain.on_alive("unit1", "fusion", True)
    assert [r["unit"] for r in plain.rows(0)] == []


def test_the_station_files_a_message_under_its_keys_unit(procs, router, tmp_path):
    """Access control lets a unit publish only under its own key; the body's ``unit`` is not checked by it.
    A clear of unit2's alarm published by unit1 (its own key, unit2 in the body) must not end it, and a
    control character in a body must not make a ghost unit: both are counted (bad_unit) and dropped."""
    import msgspec

    from bus_schema import Alert, Health, codec, keys
    from services.common.bus import BusConfig, open_session
    from support import wait_subscribed

    snapshot = tmp_path / "team.json"
    procs.module("services.bft", "--connect", router, "--unit", "station", "--snapshot", str(snapshot),
                 "--table-period", "0.2")

    def rows():
        try:
            return {r["unit"]: r for r in json.loads(snapshot.read_text())}
        except (OSError, ValueError):
            return {}

    def alert(unit, kind, seq):
        return codec.encode(Alert(v=1, unit=unit, src="pass-monitor-x", seq=seq, t_ns=1_000 + seq, kind=kind,
                                  reason=kind, lat_deg=None, lon_deg=None, h_m=None))

    with open_session(BusConfig(connect=(router,))) as session:
        health = []
        session.declare_subscriber(keys.health("d2s2", "station", "bft"),
                                   lambda s: health.append(codec.decode(Health, s.payload.to_bytes())))
        wait_subscribed(session, [keys.nav("d2s2", "unit1", "fused"), keys.alert("d2s2", "unit1")], 20,
                        "bft's nav and alert subscribers")
        session.put(keys.alert("d2s2", "unit2"), alert("unit2", "alarm", 0))
        wait_for(lambda: (rows().get("unit2") or {}).get("alert"), 10, what="unit2's alarm at the station")
        session.put(keys.alert("d2s2", "unit1"), alert("unit2", "cleared", 1))          # unit1 speaks for unit2
        bad = msgspec.structs.replace(_nav(), unit="bad\x01unit")
        session.put(keys.nav("d2s2", "unit1", "fused"), codec.encode(bad))              # a control character
        session.put(keys.nav("d2s2", "unit3", "fused"), codec.encode(_nav(unit="unit3")))  # then a good one
        team = wait_for(lambda: "unit3" in rows() and rows(), 10, what="unit3 at the station")
        assert sorted(team) == ["unit2", "unit3"]
        assert team["unit2"]["alert"]["kind"] == "alarm"
        wait_for(lambda: health and health[-1].counters.get("bad_unit") == 2, 10,
                 what=f"two bad_unit in bft's health: {health[-1:]}")
