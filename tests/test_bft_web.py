"""The station's live page: TeamPicture's states and alerts (pure), the push feed, and the page itself in a
real headless Chromium fed by a real router, a real ``bft --web`` and three simulated units."""

from __future__ import annotations

import json
import math
import time
import urllib.request

import pytest

from bus_schema import Alert, NavState, keys
from services.bft.team import LOST_S, STALE_S, TRACK_MAX_POINTS, TeamPicture
from services.bft.web import KEEPALIVE, QUEUE_MAX, Broadcaster, serve
from services.common.bus import BusConfig, open_session
from support import PYTHON, ROOT, free_port, headless_chromium, wait_for, wait_subscribed

S = 1_000_000_000
T0 = 1_800_000_000 * S
SHOTS = ROOT / "bench" / "out" / "screenshots"


def _seq(t_ns: int) -> int:
    """One publisher numbers its messages in sample-time order (a millisecond each here)."""
    return max(0, (t_ns - T0) // 1_000_000)


def _nav(unit="unit1", t_ns=T0, lat=52.0, lon=4.0, mode="gps", std=(3.0, 4.0, 2.0)):
    return NavState(v=1, unit=unit, src="fusion-x", seq=_seq(t_ns), t_ns=t_ns, source="fused", mode=mode, aiding=[],
                    lat_deg=lat, lon_deg=lon, h_m=None if lat is None else 1.0, vel_ned_mps=[1.0, 0.0, 0.0],
                    roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, pos_std_ned_m=list(std), vel_std_ned_mps=[0.1] * 3,
                    att_std_deg=[1.0] * 3, gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=0.0)


def _alert(unit, kind, t_ns, reason="no motion", lat=52.001, lon=4.002):
    return Alert(v=1, unit=unit, src="pass-monitor-x", seq=_seq(t_ns), t_ns=t_ns, kind=kind, reason=reason,
                 lat_deg=lat, lon_deg=lon, h_m=1.0)


def _by_unit(team, now_ns):
    return {r["unit"]: r for r in team.rows(now_ns)}


# ---- TeamPicture: pure ----

def test_state_is_the_age_of_the_last_position():
    team = TeamPicture()
    team.on_nav(_nav(), T0)
    team.on_alive("unit9", "fusion", True)
    states = {age_s: _by_unit(team, T0 + int(age_s * S))["unit1"]["state"]
              for age_s in (0.0, STALE_S, STALE_S + 0.1, LOST_S, LOST_S + 0.1)}
    assert states == {0.0: "ok", STALE_S: "ok", STALE_S + 0.1: "stale", LOST_S: "stale", LOST_S + 0.1: "lost"}
    assert _by_unit(team, T0)["unit9"]["state"] == "no_fix"
    # a NavState without a position (fusion re-initializing) does not make the old position young again
    team.on_nav(_nav(t_ns=T0 + 61 * S, lat=None, lon=None, mode="initializing"), T0 + 61 * S)
    row = _by_unit(team, T0 + 61 * S)["unit1"]
    assert row["state"] == "lost" and row["lat_deg"] == 52.0 and row["mode"] == "gps"
    table = team.table(T0 + 61 * S)
    assert "lost" in table and "no fix" in table
    assert "stale" in team.table(T0 + 10 * S)


def test_the_newest_alert_is_the_units_alert_and_cleared_ends_it():
    team = TeamPicture()
    team.on_nav(_nav("unit2"), T0)
    team.on_alert(_alert("unit2", "pre_alarm", T0 + 1 * S), T0 + 1 * S)
    assert _by_unit(team, T0 + 2 * S)["unit2"]["alert"]["kind"] == "pre_alarm"
    team.on_alert(_alert("unit2", "alarm", T0 + 2 * S, reason="no motion for 30 s"), T0 + 2 * S)
    team.on_alert(_alert("unit2", "pre_alarm", T0 + 1500 * S // 1000), T0 + 3 * S)  # late: older than the alarm
    team.on_alert(_alert("unit2", "alarm", T0 + 3 * S, reason="no motion for 31 s"), T0 + 3 * S)  # repeated
    alert = _by_unit(team, T0 + 10 * S)["unit2"]["alert"]   # the newest message, since the first alarm
    assert alert == {"kind": "alarm", "reason": "no motion for 31 s", "t_ns": T0 + 2 * S, "lat_deg": 52.001,
                     "lon_deg": 4.002, "age_s": 8.0}
    team.on_alert(_alert("unit2", "cleared", T0 + 4 * S), T0 + 4 * S)
    assert _by_unit(team, T0 + 5 * S)["unit2"]["alert"] is None
    assert team.alerts()["unit2"].kind == "cleared"
    # an alert alone (no position yet) is a row too
    team.on_alert(_alert("unit5", "manual", T0), T0)
    assert _by_unit(team, T0)["unit5"]["alert"]["kind"] == "manual"


def test_rows_put_alarms_first_then_pre_alarms_then_by_unit():
    team = TeamPicture()
    for unit in ("a", "b", "c", "d", "e", "f"):
        team.on_nav(_nav(unit), T0)
    team.on_alert(_alert("b", "pre_alarm", T0), T0)
    team.on_alert(_alert("e", "alarm", T0), T0)
    team.on_alert(_alert("d", "manual", T0), T0)
    team.on_alert(_alert("c", "alarm", T0), T0)
    team.on_alert(_alert("c", "cleared", T0 + S), T0 + S)
    assert [r["unit"] for r in team.rows(T0)] == ["d", "e", "b", "a", "c", "f"]
    lines = team.table(T0).splitlines()
    assert lines[0].startswith("ALERT") and lines[1].startswith("MANUAL") and lines[2].startswith("ALARM")
    assert lines[3].startswith("PRE-ALARM") and lines[4].startswith(" ")


def test_track_keeps_one_point_a_second_numbered_and_capped():
    team = TeamPicture()
    for i in range(50):  # 5 Hz for 10 s
        team.on_nav(_nav(t_ns=T0 + i * S // 5, lat=52.0 + i * 1e-6), T0 + i * S // 5)
    whole = team.feed(T0)["units"][0]
    assert whole["track_from"] == 0 and whole["track_n"] == 10 and len(whole["track"]) == 10
    assert whole["track"][1] == [52.0 + 5e-6, 4.0]
    for i in range(TRACK_MAX_POINTS):
        team.on_nav(_nav(t_ns=T0 + (10 + i) * S), T0)
    unit = team.units["unit1"]
    assert len(unit.track) == TRACK_MAX_POINTS and unit.track_n == TRACK_MAX_POINTS + 10
    assert unit.track_points(unit.track_n - 3) == (unit.track_n - 3, [[52.0, 4.0]] * 3)
    assert unit.track_points(0)[0] == 10  # the oldest points are gone: it starts at the oldest kept


def test_grid_origin_is_the_first_position_ever_heard():
    team = TeamPicture()
    team.on_alive("unit1", "fusion", True)
    team.on_nav(_nav("unit2", lat=None, lon=None, mode="initializing"), T0)
    team.on_nav(_nav("unit2", t_ns=T0 + S, lat=52.5, lon=4.5), T0)
    team.on_nav(_nav("unit1", lat=51.0, lon=3.0), T0)
    team.on_nav(_nav("unit2", t_ns=T0 + 2 * S, lat=52.6, lon=4.6), T0)
    assert team.feed(T0)["origin"] == [52.5, 4.5]


def test_feed_sends_what_changed_and_the_new_track_points():
    team = TeamPicture()
    team.on_nav(_nav("unit1"), T0)
    team.on_nav(_nav("unit2"), T0)
    first = team.feed(T0)
    assert first["order"] == ["unit1", "unit2"] and len(first["units"]) == 2
    team.on_nav(_nav("unit2", t_ns=T0 + S, lat=52.1), T0 + S)
    update = team.feed(T0 + S, first["version"], {u["unit"]: u["track_n"] for u in first["units"]})
    assert [u["unit"] for u in update["units"]] == ["unit2"] and update["order"] == ["unit1", "unit2"]
    assert update["units"][0]["track_from"] == 1 and update["units"][0]["track"] == [[52.1, 4.0]]
    assert team.feed(T0 + S, update["version"])["units"] == []


def test_a_browser_that_falls_behind_is_resynchronized_not_waited_for():
    team = TeamPicture()
    feed = Broadcaster(team)
    reader, sleeper = feed.join(), feed.join()
    got = []
    for i in range(QUEUE_MAX + 5):     # a broadcaster that waited for the sleeper would hang here
        team.on_nav(_nav(t_ns=T0 + i * S), T0 + i * S)
        feed.tick()
        got.append(reader.take(timeout=0))
    assert all(chunk.startswith(b"event: update\n") for chunk in got) and not reader.behind.is_set()
    assert [json.loads(c.split(b"data: ", 1)[1])["units"][0]["track_from"] for c in got] == list(range(QUEUE_MAX + 5))
    assert sleeper.behind.is_set()          # its handler sends a fresh snapshot instead of the backlog
    sleeper.restart()
    assert sleeper.take(timeout=0) is None and not sleeper.behind.is_set()
    feed.tick()                              # nothing changed: nothing sent ...
    assert reader.take(timeout=0) is None
    feed._last_push -= 60.0                  # ... until it is time for a keep-alive
    feed.tick()
    assert reader.take(timeout=0) == KEEPALIVE
    feed.leave(reader)
    feed.leave(sleeper)
    assert feed.clients == 0


@pytest.mark.timeout(30)
def test_events_stream_opens_with_a_snapshot_and_pushes_updates():
    team = TeamPicture()
    team.on_nav(_nav("unit1"), time.time_ns())
    web = serve("127.0.0.1", free_port(), team)
    try:
        base = f"http://127.0.0.1:{web.server_address[1]}"
        stream = urllib.request.urlopen(f"{base}/events", timeout=5)
        assert stream.headers["Content-Type"] == "text/event-stream"

        def next_event():
            """The next ``event:`` block of the stream (``retry:`` and comment blocks skipped)."""
            fields = {}
            while "event" not in fields:
                fields = {}
                for line in iter(stream.readline, b"\n"):
                    name, _, value = line.decode().rstrip("\n").partition(": ")
                    fields[name] = value
            return fields["event"], json.loads(fields["data"])

        kind, snapshot = next_event()
        assert kind == "snapshot" and snapshot["units"][0]["unit"] == "unit1"
        assert snapshot["stale_s"] == STALE_S and snapshot["lost_s"] == LOST_S
        team.on_alert(_alert("unit1", "alarm", time.time_ns()), time.time_ns())
        kind, update = next_event()       # the next event is the alarm (how soon: bench/station.py)
        assert kind == "update" and update["units"][0]["alert"]["kind"] == "alarm"
        stream.close()
        rows = json.loads(urllib.request.urlopen(f"{base}/units.json", timeout=5).read())
        assert rows[0]["alert"]["kind"] == "alarm"
        wait_for(lambda: web.broadcaster.clients == 0, 5, what="the closed stream to leave")
    finally:
        web.shutdown()


# ---- the page in a real browser ----

@pytest.fixture(scope="module")
def browser():
    """A headless Chromium through selenium; skipped where Debian's chromium and chromium-driver are absent."""
    driver = headless_chromium(1500, 980)
    try:
        yield driver
    finally:
        driver.quit()


def _dom(browser, script: str):
    return browser.execute_script(script)


UNITS_JS = """
return Array.from(document.querySelectorAll('#team tbody tr')).map(tr => {
  const g = document.querySelector(`#map g[data-unit="${tr.dataset.unit}"]`);
  const dot = g && g.querySelector('.dot'), sigma = g && g.querySelector('.sigma');
  return {unit: tr.dataset.unit, state: tr.dataset.state, alert: tr.dataset.alert, text: tr.innerText,
          map: g && {state: g.dataset.state, alert: g.dataset.alert, points: +g.dataset.points, e: +g.dataset.e,
                     n: +g.dataset.n, label: g.querySelector('.label').textContent,
                     pulse: !!g.querySelector('.pulse'), sigma_px: +sigma.getAttribute('r'),
                     colour: getComputedStyle(dot).fill,
                     dash: getComputedStyle(g.querySelector('.track')).strokeDasharray}};
});"""


def _units(browser) -> dict[str, dict]:
    """Each table row, in order, with its unit's map group: ``{unit: {state, alert, text, map: {...}}}``."""
    return {u["unit"]: u for u in _dom(browser, UNITS_JS)}


def _on_map(browser, *expected: str) -> dict[str, dict] | None:
    """The page's units once they are exactly ``expected``, each drawn on the map."""
    units = _units(browser)
    return units if sorted(units) == sorted(expected) and all(u["map"] for u in units.values()) else None


@pytest.mark.timeout(120)
def test_live_page_shows_the_team_moving_going_stale_and_the_alarm(procs, router, browser, tmp_path):
    port = free_port()
    bft = procs.module("services.bft", "--connect", router, "--unit", "station", "--web", f"127.0.0.1:{port}",
                       "--table-period", "1")
    # bft's subscriptions reach the router before the team starts (unit3 publishes only its first 4 s)
    with open_session(BusConfig(connect=(router,))) as session:
        wait_subscribed(session, [keys.nav("d2s2", "unit3", "fused"), keys.alert("d2s2", "unit2")], 20,
                        "bft's nav and alert subscribers")
    peer = procs.start([PYTHON, str(ROOT / "tests" / "team_peer.py"), "--connect", router, "--rate-hz", "4",
                        "--stop", "unit3@4", "--alarm", "unit2@8", "--duration", "45"])
    peer.wait_line("ready", timeout=15)
    browser.get(f"http://127.0.0.1:{port}/")
    assert browser.title == "d2s2 team"
    wait_for(lambda: _on_map(browser, "unit1", "unit2", "unit3"), 10, what="three units on the map")
    _dom(browser, "window.sameDocument = true;")

    # pushed, not polled: positions and tracks change while the page stays open
    before = _units(browser)["unit1"]["map"]

    def moved():
        now = _units(browser)["unit1"]["map"]
        return now if (now["e"], now["n"]) != (before["e"], before["n"]) else None

    assert wait_for(moved, 5, what="unit1 to move on the page")["points"] >= before["points"]
    assert _dom(browser, "return window.sameDocument === true")
    fetched = _dom(browser, "return performance.getEntriesByType('resource').map(e => e.name)")
    assert not [url for url in fetched if "units.json" in url], fetched
    assert _dom(browser, "return document.getElementById('conn').textContent") == "live"

    # unit3 goes stale 5 s after its last position; unit2 lies still and raises the alarm
    peer.wait_line("stopped unit3", timeout=15)
    wait_for(lambda: _units(browser)["unit3"]["state"] == "stale", 15, what="unit3 stale on the page")
    # a late joiner (a second station) sees unit3 at once although unit3 publishes no more: nav/last
    late = tmp_path / "late.json"
    procs.module("services.bft", "--connect", router, "--unit", "station", "--snapshot", str(late),
                 "--table-period", "0.5")
    peer.wait_line("alarm unit2", timeout=15)
    wait_for(lambda: _units(browser)["unit2"]["alert"] == "alarm", 10, what="unit2's alarm on the page")
    units = _units(browser)
    assert list(units)[0] == "unit2"                                   # the alarm is the first row
    assert units["unit2"]["text"].startswith("ALARM")
    assert units["unit2"]["map"]["alert"] == "alarm" and units["unit2"]["map"]["pulse"]
    assert units["unit2"]["map"]["label"].startswith("ALARM · unit2")
    assert units["unit2"]["map"]["colour"] == "rgb(220, 38, 38)"        # red
    assert units["unit3"]["map"]["state"] == "stale" and "stale" in units["unit3"]["map"]["label"]
    assert "stale" in units["unit3"]["text"]
    assert units["unit3"]["map"]["colour"] == "rgb(156, 163, 175)"      # greyed
    assert units["unit1"]["state"] == "ok" and units["unit1"]["map"]["colour"] == "rgb(21, 128, 61)"  # GPS green
    assert units["unit1"]["map"]["points"] >= 5 and units["unit2"]["map"]["points"] >= 5
    assert units["unit3"]["map"]["points"] >= 3
    assert units["unit2"]["map"]["sigma_px"] > units["unit1"]["map"]["sigma_px"]  # dead reckoning: wider circle
    rows = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/units.json", timeout=5).read())
    alarm = rows[0]["alert"]
    assert rows[0]["unit"] == "unit2" and alarm["kind"] == "alarm"
    banner = _dom(browser, "const b = document.getElementById('alarm-banner');"
                           "return {shown: getComputedStyle(b).display !== 'none', text: b.innerText};")
    assert banner["shown"] and banner["text"].startswith("ALARM unit2: no motion for 30 s")
    assert f"{alarm['lat_deg']:.6f}, {alarm['lon_deg']:.6f}" in banner["text"]
    SHOTS.mkdir(parents=True, exist_ok=True)
    assert browser.save_screenshot(str(SHOTS / "bft-live.png"))

    late_unit3 = wait_for(lambda: late.exists() and next((r for r in json.loads(late.read_text())
                                                         if r["unit"] == "unit3"), None), 10,
                          what="unit3 in the late station's snapshot")
    assert late_unit3["lat_deg"] == next(r["lat_deg"] for r in rows if r["unit"] == "unit3")
    # stale from its first snapshot on: the reply is as old as its sample, not as new as its arrival
    assert late_unit3["state"] == "stale" and late_unit3["age_s"] > STALE_S
    assert bft.stop() == 0 and "Traceback" not in bft.output
    assert "ALARM     unit2" in bft.output


@pytest.mark.timeout(30)
def test_a_lost_unit_is_greyed_dashed_and_says_lost(browser):
    now = time.time_ns()
    team = TeamPicture()
    team.on_nav(_nav("far", t_ns=now - 70 * S), now - 70 * S)
    team.on_nav(_nav("near", t_ns=now, lat=52.0002, mode="dead_reckoning"), now)
    web = serve("127.0.0.1", free_port(), team)
    try:
        browser.get(f"http://127.0.0.1:{web.server_address[1]}/")
        units = wait_for(lambda: _on_map(browser, "far", "near"), 10, what="both units on the page")
        far = units["far"]
        assert far["state"] == "lost" and "lost" in far["text"] and far["map"]["label"].endswith("lost")
        assert far["map"]["colour"] == "rgb(156, 163, 175)" and far["map"]["dash"] not in ("", "none")
        assert units["near"]["map"]["colour"] == "rgb(217, 119, 6)"  # dead reckoning: orange
        assert units["near"]["map"]["dash"] == "none"
        # the grid: metre labels and a scale bar, origin at the first position heard ("far", at 0 m)
        grid = _dom(browser, "return Array.from(document.querySelectorAll('#map .grid text')).map(t => t.textContent)")
        assert any(t.endswith(" m E") for t in grid) and any(t.endswith(" m N") for t in grid)
        assert _dom(browser, "return document.querySelector('#map .scale text').textContent").endswith(" m")
        assert far["map"]["e"] == 0.0 and far["map"]["n"] == 0.0
        assert units["near"]["map"]["n"] == pytest.approx(0.0002 * math.pi / 180 * 6378137, abs=0.01)
    finally:
        web.shutdown()


def test_a_units_clock_step_or_restart_neither_freezes_it_nor_hides_its_alarm():
    """Newest is the publisher's order (src, seq), not t_ns: a CIM clock stepped back, one message stamped
    an hour ahead, or a restarted service whose clock is behind the last one's, all go on being shown."""
    import msgspec

    def nav(seq, t_ns, lat, src="fusion-a"):
        return msgspec.structs.replace(_nav(t_ns=t_ns, lat=lat), seq=seq, src=src)

    def alert(seq, t_ns, kind, src="pass-monitor-a"):
        return msgspec.structs.replace(_alert("unit1", kind, t_ns), seq=seq, src=src)

    team = TeamPicture()
    team.on_nav(nav(0, T0, 52.0), T0)
    team.on_nav(nav(1, T0 + 3600 * S, 52.5), T0)                  # one message an hour ahead
    team.on_nav(nav(2, T0 + 2 * S, 52.2), T0 + 2 * S)
    assert _by_unit(team, T0 + 2 * S)["unit1"]["lat_deg"] == 52.2
    team.on_nav(nav(1, T0 + 3600 * S, 52.5), T0 + 3 * S)          # ... arriving again late: not news
    assert _by_unit(team, T0 + 3 * S)["unit1"]["lat_deg"] == 52.2
    team.on_nav(nav(3, T0 - 600 * S, 52.3), T0 + 4 * S)           # the clock stepped back 10 min
    team.on_nav(nav(4, T0 - 598 * S, 52.4), T0 + 6 * S)
    row = _by_unit(team, T0 + 6 * S)["unit1"]
    assert row["lat_deg"] == 52.4 and row["state"] == "ok" and row["messages"] == 5
    assert [p[1] for p in team.units["unit1"].track][-2:] == [52.3, 52.4]   # the track goes on too
    team.on_nav(nav(0, T0 - 1200 * S, 52.6, src="fusion-b"), T0 + 7 * S)   # fusion restarted, clock further back
    assert _by_unit(team, T0 + 7 * S)["unit1"]["lat_deg"] == 52.6

    team.on_alert(alert(0, T0 + 3600 * S, "cleared"), T0)          # a clear stamped an hour ahead ...
    team.on_alert(alert(1, T0 + S, "alarm"), T0 + S)               # ... does not hide the alarm after it
    assert _by_unit(team, T0 + S)["unit1"]["alert"]["kind"] == "alarm"
    team.on_alert(alert(0, T0 + 3600 * S, "cleared"), T0 + 2 * S)  # the old clear again, late: not news
    assert _by_unit(team, T0 + 2 * S)["unit1"]["alert"]["kind"] == "alarm"
    team.on_alert(alert(2, T0 + 2 * S, "cleared"), T0 + 3 * S)
    team.on_alert(alert(0, 0, "manual", src="pass-monitor-b"), T0 + 4 * S)   # restarted, no clock at all
    assert _by_unit(team, T0 + 4 * S)["unit1"]["alert"]["kind"] == "manual"


@pytest.mark.timeout(60)
def test_one_bad_row_does_not_stop_the_page(browser):
    """An alert with a latitude but no longitude (each is nil-able on its own in the schema) is shown at the
    unit's last fix, and a row that cannot be drawn leaves the banner, the other rows and the map going."""
    now = time.time_ns()
    team = TeamPicture()
    team.on_nav(_nav("u1", t_ns=T0), now)
    team.on_nav(_nav("u2", t_ns=T0, lat=52.001), now)
    web = serve("127.0.0.1", free_port(), team)
    try:
        browser.get(f"http://127.0.0.1:{web.server_address[1]}/")
        wait_for(lambda: _on_map(browser, "u1", "u2"), 10, what="both units on the page")
        team.on_alert(_alert("u2", "alarm", T0, lat=52.0015, lon=None), time.time_ns())
        team.on_nav(_nav("u1", t_ns=T0 + S, lat=52.0005), time.time_ns())           # u1 moves after it

        def banner():
            text = _dom(browser, "return document.getElementById('alarm-banner').innerText")
            return text if text.startswith("ALARM u2") else None

        assert "52.001000, 4.000000 (last fix)" in wait_for(banner, 10, what="u2's alarm in the banner")
        wait_for(lambda: _units(browser)["u1"]["map"]["n"] > 50, 10, what="u1 moved on the map")
        # a row the page cannot draw (here made so by hand): the rest is still drawn, and updated
        _dom(browser, "team.units.get('u1').row.sigma_h_m = 'not a number'; render();")
        units = _units(browser)
        assert list(units) == ["u2"] and units["u2"]["alert"] == "alarm" and banner()
        team.on_nav(_nav("u2", t_ns=T0 + 2 * S, lat=52.002), time.time_ns())
        wait_for(lambda: _units(browser)["u2"]["map"]["n"] > 200, 10, what="u2 moved on the map")
    finally:
        web.shutdown()
