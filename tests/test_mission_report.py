"""The mission report of a three-unit recording, opened in a real headless Chromium (selenium)."""

import subprocess
from pathlib import Path

import pytest

from support import PYTHON, headless_chromium, team_recording

pytestmark = pytest.mark.timeout(300)

UNITS = ("alpha", "bravo", "charlie")
SHOTS = Path(__file__).resolve().parent.parent / "bench" / "out" / "screenshots"


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    d = tmp_path_factory.mktemp("team")
    path = team_recording(d / "team.mcap", UNITS, first_seed=11, duration_s=90.0)
    smoothed = d / "smoothed.mcap"
    subprocess.run([PYTHON, "-m", "services.fusion", "smooth", str(path), "-o", str(smoothed)],
                   capture_output=True, text=True, timeout=240, check=True)
    return path, smoothed, _alerts(d / "alerts.mcap", path)


def _alerts(out: Path, recording: Path) -> Path:
    """bravo goes down 40 s in (pre-alarm, the alarm repeated, then cleared): pass-monitor's messages."""
    from bus_schema import Alert, keys
    from bus_schema.mcap import BusMcapWriter, iter_records

    t0 = next(iter_records(recording)).log_time_ns
    seq = 0
    with BusMcapWriter(out) as writer:
        for s, kind in [(40, "pre_alarm"), (45, "pre_alarm"), (50, "alarm"), (55, "alarm"), (60, "alarm"),
                        (70, "cleared")]:
            writer.write(keys.alert("d2s2", "bravo"), Alert(v=1, unit="bravo", src="pass-monitor-1", seq=seq,
                                                            t_ns=t0 + s * 10**9, kind=kind, reason=f"{kind} at {s} s",
                                                            lat_deg=52.3, lon_deg=5.243, h_m=48.0))
            seq += 1
    return out


def test_report_opens_in_a_browser_with_every_unit_and_section(team, tmp_path):
    path, smoothed, alerts = team
    out = tmp_path / "report.html"
    run = subprocess.run([PYTHON, "-m", "services.gpx_exporter", str(path), str(smoothed), str(alerts),
                          "--report", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "3 units" in run.stdout
    browser = headless_chromium()
    try:
        browser.get(out.as_uri())
        from selenium.webdriver.common.by import By
        assert browser.title == "d2s2 mission report"
        units = [el.get_attribute("data-unit") for el in browser.find_elements(By.CSS_SELECTOR, "section.unit")]
        assert units == list(UNITS)
        for unit in UNITS:
            sec = browser.find_element(By.ID, f"unit-{unit}")
            for part in ("distance", "indoors", "sigma", "modes", "aids", "alarms", "gaps"):
                assert sec.find_elements(By.CLASS_NAME, part), (unit, part)
            walked = float(sec.find_element(By.CSS_SELECTOR, ".distance b").text.split()[0])
            assert 60 < walked < 120, walked
            assert "gps_pos" in sec.find_element(By.CLASS_NAME, "aids").text
            assert "dead_reckoning" in sec.find_element(By.CLASS_NAME, "modes").text
            alarms = sec.find_element(By.CLASS_NAME, "alarms").text
            if unit == "bravo":       # each change once, with its position: pre-alarm, alarm, cleared
                assert [k for k in ("pre_alarm", "alarm", "cleared") if k in alarms] == ["pre_alarm", "alarm", "cleared"]
                assert "alarm at 50 s" in alarms and "alarm at 55 s" not in alarms      # not its repeats
                assert "52.300000, 5.243000" in alarms
            else:
                assert "none recorded" in alarms
        assert browser.find_element(By.ID, "team-map") and browser.find_element(By.ID, "recorder")
        # the machine-readable block parses in the browser as the JSON it is
        data = browser.execute_script("return JSON.parse(document.getElementById('report-data').textContent)")
        assert data == {"units": units}
        # every picture decoded by the browser (embedded, nothing fetched)
        widths = browser.execute_script("return Array.from(document.images).map(i => i.naturalWidth)")
        assert len(widths) == 1 + len(UNITS) and min(widths) > 300, widths
        SHOTS.mkdir(parents=True, exist_ok=True)
        assert browser.save_screenshot(str(SHOTS / "mission-report.png"))
    finally:
        browser.quit()


def test_report_of_a_recording_without_nav_is_one_line(tmp_path):
    from simulator.batch import write_batch
    rec = write_batch("demo", 3, tmp_path, duration_s=5.0)
    run = subprocess.run([PYTHON, "-m", "services.gpx_exporter", str(rec), "--report", str(tmp_path / "r.html")],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert "no unit with nav" in run.stderr


def test_the_report_counts_the_units_own_fusion_not_the_smoothers_rerun_nor_the_ins_reference(tmp_path):
    """A smoothed file holds its forward run's nav/fused and aid reports (src fusion-smooth), and the
    INS-only reference reports its zero-velocity updates on the fusion's keys: beside the recording,
    the report's fused track and aid counts are the unit's fusion's alone; from the smoothed file
    alone, the forward run's stand in."""
    from bus_schema import AidReport, NavState, keys
    from bus_schema.mcap import BusMcapWriter
    from services.gpx_exporter.report import read

    t0 = 1_797_000_000_000_000_000

    def nav(i, src, source="fused"):
        return NavState(v=1, unit="alpha", src=src, seq=i, t_ns=t0 + i * 10**8, source=source, mode="gps",
                        aiding=[], lat_deg=52.0 + i * 1e-6, lon_deg=5.0, h_m=50.0, vel_ned_mps=[1.0, 0.0, 0.0],
                        roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, pos_std_ned_m=[1.0] * 3, vel_std_ned_mps=[0.1] * 3,
                        att_std_deg=[1.0] * 3, gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=i * 0.1)

    def aid(i, src, name, fused):
        return AidReport(v=1, unit="alpha", src=src, seq=i, t_ns=t0 + i * 10**8, aid=name, observation=[0.0],
                         innovation=[0.0], innovation_var=[1.0], test_ratio=0.1, rejected=not fused, fused=fused,
                         reason=None if fused else "gate")

    rec, smoothed = tmp_path / "cim.mcap", tmp_path / "smoothed.mcap"
    with BusMcapWriter(rec) as w:
        for i in range(50):
            w.write(keys.nav("d2s2", "alpha", "fused"), nav(i, "fusion-1a2b"))
            w.write(keys.aid("d2s2", "alpha", "zupt"), aid(i, "fusion-1a2b", "zupt", True))
            w.write(keys.aid("d2s2", "alpha", "zupt"), aid(i, "fusion-ins-3c4d", "zupt", i % 2 == 0))
    with BusMcapWriter(smoothed) as w:
        for i in range(50):
            w.write(keys.nav("d2s2", "alpha", "fused"), nav(i, "fusion-smooth"))
            w.write(keys.nav("d2s2", "alpha", "smoothed"), nav(i, "fusion-smooth", "smoothed"))
            w.write(keys.aid("d2s2", "alpha", "zupt"), aid(i, "fusion-smooth", "zupt", True))
    units, _ = read([rec, smoothed])
    log = units["alpha"]
    assert len(log.fused) == 50 and len(log.smoothed) == 50
    assert dict(log.aids) == {("zupt", "fused"): 50}
    units, _ = read([smoothed])
    assert len(units["alpha"].fused) == 50 and dict(units["alpha"].aids) == {("zupt", "fused"): 50}


def test_the_report_names_each_recording_sessions_start_and_units(tmp_path):
    """A file the recorder wrote: its session record (written as the file opens, before any unit is
    heard) gives the start in UTC and the software; the units come from the file's summary."""
    import time

    from bus_schema import codec
    from services.gpx_exporter.report import read, render
    from services.recorder.sink import RecordingSink, SinkConfig
    from simulator import loadgen

    sink = RecordingSink(SinkConfig(path=tmp_path / "team.mcap", fsync=False))
    for unit in ("alpha", "bravo"):
        walk = loadgen.walk(unit, 1_797_000_000_000_000_000, loadgen.WalkConfig(duration_s=3, raw=False))
        for key, msg in loadgen.build_messages(walk, unit, "fusion-1a2b"):
            sink.add(key, codec.encode(msg), time.time_ns())
    sink.close()
    units, meta = read(sink.files)
    assert sorted(units) == ["alpha", "bravo"]
    page = render(units, meta, [p.name for p in sink.files])
    sessions = page.split('<div class="sessions">', 1)[1].split("</div>", 1)[0]
    start = meta["session"][0]["start_time_utc"]
    assert start.endswith("Z") and start in sessions, sessions
    assert "alpha,bravo" in sessions and meta["session"][0]["software_version"] in sessions
