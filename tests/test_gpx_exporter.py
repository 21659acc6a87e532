"""gpx-exporter: pure track building, files from a simulated run (validated against the GPX 1.1 XSD with xmlschema), errors, live mode."""

from __future__ import annotations

import functools
import signal
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import xmlschema

from bus_schema.mcap import BusMcapWriter
from bus_schema.messages import GpsFix, NavState
from services.gpx_exporter.build import TPX_NS, TrackSet, build_gpx, nav_speed_course, to_xml
from simulator import loadgen
from support import SHARED, wait_for

XSD = SHARED / "schemas" / "gpx-1.1.xsd"
GPX_NS = "{http://www.topografix.com/GPX/1/1}"
T0 = 1_797_000_000_000_000_000


@functools.cache
def gpx_schema() -> xmlschema.XMLSchema:
    return xmlschema.XMLSchema(str(XSD))


def gpx_valid(path: Path) -> tuple[bool, str]:
    """Whether the file validates against shared's GPX 1.1 XSD, and the first errors if not."""
    try:
        errors = [str(e).splitlines()[0] for e in gpx_schema().iter_errors(str(path))][:5]
    except ET.ParseError as exc:  # not even well-formed XML
        errors = [f"not well-formed: {exc}"]
    return not errors, "; ".join(errors)


def tracks_of(path: Path) -> dict[str, list[int]]:
    """Track name -> points per segment."""
    root = ET.parse(path).getroot()
    return {trk.find(f"{GPX_NS}name").text: [len(seg.findall(f"{GPX_NS}trkpt")) for seg in trk.findall(f"{GPX_NS}trkseg")]
            for trk in root.findall(f"{GPX_NS}trk")}


def _gps(seq: int, t_s: float, fix: int = 1) -> GpsFix:
    return GpsFix(v=1, unit="unit1", src="gps-reader-1", seq=seq, t_ns=T0 + int(t_s * 1e9), t_rx_ns=T0, t_utc_ns=None,
                  fix=fix, lat_deg=52.0 + seq * 1e-5 if fix else None, lon_deg=5.0 if fix else None, alt_msl_m=3.0,
                  geoid_sep_m=44.0, num_sats=7, hdop=1.0, speed_mps=1.3, course_deg=10.0, pos_std_m=None,
                  sentences=["GGA"])


def _nav(seq: int, t_s: float, mode: str, source: str = "fused", src: str = "fusion-1") -> NavState:
    init = mode == "initializing"
    return NavState(v=1, unit="unit1", src=src, seq=seq, t_ns=T0 + int(t_s * 1e9), source=source, mode=mode,
                    aiding=[], lat_deg=None if init else 52.0, lon_deg=None if init else 5.0, h_m=50.0,
                    vel_ned_mps=[0.0, 1.0, 0.0], roll_deg=0.0, pitch_deg=0.0, yaw_deg=90.0,
                    pos_std_ned_m=[1.0, 1.0, 1.0], vel_std_ned_mps=[0.1] * 3, att_std_deg=[1.0] * 3,
                    gyro_bias_radps=[0.0] * 3, accel_bias_mps2=[0.0] * 3, dist_m=0.0)


def test_segments_break_at_gaps_and_at_reinitialisation(tmp_path):
    tracks = TrackSet(gap_s=5.0)
    for i, t in enumerate([0, 1, 2, 3, 10, 11, 12]):  # 7 s gap after t=3
        tracks.add(_gps(i, t))
    tracks.add(_gps(7, 13, fix=0))  # no fix: not a point
    modes = ["initializing", "gps", "gps", "gps", "initializing", "initializing", "dead_reckoning", "gps"]
    for i, mode in enumerate(modes):
        tracks.add(_nav(i, i * 0.1, mode))
    segs = {name: [len(s) for s in t.nonempty_segments] for name, t in tracks.tracks.items()}
    assert segs == {"gps": [4, 3], "ins": [], "fused": [3, 2], "smoothed": []}
    assert nav_speed_course([0.0, 1.0, 0.0]) == pytest.approx((1.0, 90.0))
    assert nav_speed_course([-1.0, -1.0e-9, 0.0])[1] == pytest.approx(180.0)
    out = tmp_path / "t.gpx"
    out.write_text(to_xml(build_gpx(tracks, unit="unit1")))
    ok, err = gpx_valid(out)
    assert ok, err
    root = ET.parse(out).getroot()
    assert tracks_of(out) == {"gps": [4, 3], "fused": [3, 2]}
    assert "unit1" in root.find(f"{GPX_NS}metadata/{GPX_NS}name").text
    points = root.findall(f".//{GPX_NS}trkpt")
    assert all(p.find(f"{GPX_NS}time") is not None and p.find(f"{GPX_NS}ele") is not None for p in points)
    ext = points[-1].find(f"{GPX_NS}extensions/{{{TPX_NS}}}TrackPointExtension")
    assert float(ext.find(f"{{{TPX_NS}}}speed").text) == pytest.approx(1.0)
    assert float(ext.find(f"{{{TPX_NS}}}course").text) == pytest.approx(90.0)
    # nav elevation is brought to the GPS's mean-sea-level datum: h 50 - geoid separation 44
    assert float(points[-1].find(f"{GPX_NS}ele").text) == pytest.approx(6.0)


def _recording_and_smoothed(tmp_path) -> tuple[Path, Path]:
    """A unit's recording (its fusion's nav/fused, 20 s at 10 Hz) and what `fusion smooth` writes of
    it: the forward run's nav/fused again (src fusion-smooth) and nav/smoothed."""
    from bus_schema import keys

    rec, smoothed = tmp_path / "cim.mcap", tmp_path / "smoothed.mcap"
    with BusMcapWriter(rec) as w:
        for i in range(200):
            w.write(keys.nav("d2s2", "unit1", "fused"), _nav(i, i * 0.1, "gps"))
    with BusMcapWriter(smoothed) as w:
        for i in range(200):
            w.write(keys.nav("d2s2", "unit1", "fused"), _nav(i, i * 0.1, "gps", src="fusion-smooth"))
            w.write(keys.nav("d2s2", "unit1", "smoothed"), _nav(i, i * 0.1, "gps", "smoothed", src="fusion-smooth"))
    return rec, smoothed


def test_a_smoothed_file_beside_its_recording_adds_the_smoothed_track_not_a_second_fused_one(procs, tmp_path):
    """The smoothed file holds its forward run's nav/fused too: read with the recording, the fused
    track is still the unit's own (one segment of 200 points, not 400 interleaved); read alone, the
    forward run's stands in for it."""
    rec, smoothed = _recording_and_smoothed(tmp_path)
    out = tmp_path / "both.gpx"
    code, proc = _export(procs, str(rec), str(smoothed), "-o", str(out))
    assert code == 0, proc.output
    assert tracks_of(out) == {"fused": [200], "smoothed": [200]}
    ok, err = gpx_valid(out)
    assert ok, err
    alone = tmp_path / "alone.gpx"
    code, proc = _export(procs, str(smoothed), "-o", str(alone))
    assert code == 0, proc.output
    assert tracks_of(alone) == {"fused": [200], "smoothed": [200]}


@pytest.fixture(scope="module")
def simulated_run(tmp_path_factory):
    """A simulated walk with its fused and INS-only nav from ``fusion offline`` (real processes)."""
    from simulator.batch import write_batch
    from support import PYTHON

    out = tmp_path_factory.mktemp("gpxsim")
    sim = write_batch("demo", 2, out, duration_s=75)
    files = [sim]
    for aiding in ("full", "ins"):
        nav = out / f"{aiding}.mcap"
        subprocess.run([PYTHON, "-m", "services.fusion", "offline", str(sim), "-o", str(nav), "--aiding", aiding],
                       check=True, capture_output=True, timeout=120)
        files.append(nav)
    return files


def _export(procs, *args: str):
    proc = procs.module("services.gpx_exporter", *args)
    code = proc.wait(timeout=60)
    return code, proc


def test_gpx_of_a_simulated_run_validates_and_has_three_tracks(procs, simulated_run, tmp_path):
    gpx, png = tmp_path / "run.gpx", tmp_path / "run.png"
    code, proc = _export(procs, *map(str, simulated_run), "-o", str(gpx), "--plot", str(png))
    assert code == 0, proc.output
    ok, err = gpx_valid(gpx)
    assert ok, err
    tracks = tracks_of(gpx)
    assert list(tracks) == ["gps", "ins", "fused"]
    assert all(sum(n) > 10 for n in tracks.values())
    assert png.stat().st_size > 20_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any("GPS outages (truth" in line for line in proc.stdout_lines), proc.output


def test_recording_without_nav_gives_the_gps_track_and_says_so(procs, simulated_run, tmp_path):
    gpx = tmp_path / "gps.gpx"
    code, proc = _export(procs, str(simulated_run[0]), "-o", str(gpx), "--plot", str(tmp_path / "gps.png"))
    assert code == 0, proc.output
    assert gpx_valid(gpx)[0]
    assert list(tracks_of(gpx)) == ["gps"]
    assert any("gps track only" in line for line in proc.stdout_lines)


def test_outages_from_gps_gaps_without_truth(procs, tmp_path):
    path = tmp_path / "walk.mcap"
    loadgen.write_walk(path, config=loadgen.WalkConfig(duration_s=50, truth=False, raw=False))
    gpx = tmp_path / "walk.gpx"
    code, proc = _export(procs, str(path), "-o", str(gpx), "--plot", str(tmp_path / "walk.png"))
    assert code == 0, proc.output
    assert tracks_of(gpx)["gps"] == [20, 15]  # the 15 s outage splits the GPS track
    assert any("1 GPS outages (gap in GPS fixes)" in line for line in proc.stdout_lines), proc.output


def test_malformed_or_empty_input_gives_one_line_errors(procs, simulated_run, tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "junk.mcap").write_bytes(b"GPX? no." * 100)
    data = simulated_run[0].read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    with BusMcapWriter(tmp_path / "nothing.mcap"):
        pass
    cases = ["empty.mcap", "junk.mcap", "cut.mcap", "nothing.mcap", "missing.mcap"]
    for name in cases:
        code, proc = _export(procs, str(tmp_path / name), "-o", str(tmp_path / "x.gpx"))
        err = [line for line in proc.stderr_lines if line.strip()]
        assert code == 2 and len(err) == 1 and err[0].startswith("gpx-exporter: error:"), (name, proc.output)
        assert "Traceback" not in proc.output
    assert not (tmp_path / "x.gpx").exists()


def test_live_mode_keeps_a_valid_gpx_of_the_team_on_disk(procs, router, tmp_path):
    gpx = tmp_path / "live.gpx"
    one = tmp_path / "unit2.gpx"
    live = procs.module("services.gpx_exporter", "--live", "-o", str(gpx), "--interval-s", "0.5",
                        "--connect", router, "--unit", "station")
    only = procs.module("services.gpx_exporter", "--live", "-o", str(one), "--follow", "unit2",
                        "--connect", router, "--unit", "station2")
    live.wait_line("following the team", timeout=20)
    only.wait_line("following unit2", timeout=20)
    assert gpx_valid(gpx)[0]  # valid from the start, before any point
    gens = [procs.module("simulator.loadgen", "--connect", router, "--mode", "walk", "--duration-s", "40",
                         "--speedup", "20", "--no-raw", "--wait-for", "gpx-exporter", "--unit", unit)
            for unit in ("unit1", "unit2")]
    checks = 0
    deadline = time.monotonic() + 30
    # looking while the team walks, and at least three times however slowly the looks go on this machine
    while (checks < 3 or any(g.popen.poll() is None for g in gens)) and time.monotonic() < deadline:
        ok, err = gpx_valid(gpx)  # whenever we look, the file is whole and valid
        assert ok, err
        checks += 1
        time.sleep(0.2)
    for gen in gens:
        assert gen.wait(timeout=20) == 0, gen.output
    wait_for(lambda: sum(sum(n) for n in tracks_of(gpx).values()) > 0, 10, what="points in the live GPX")
    for proc in (live, only):
        proc.signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, proc.output
    assert gpx_valid(gpx)[0] and gpx_valid(one)[0]
    tracks = tracks_of(gpx)
    assert set(tracks) == {f"{u} {t}" for u in ("unit1", "unit2") for t in ("gps", "ins", "fused")}
    assert tracks["unit1 gps"] == tracks["unit2 gps"] == [20, 5]  # 40 fixes, 15 s outage from t=20
    assert set(tracks_of(one)) == {"unit2 gps", "unit2 ins", "unit2 fused"}
    assert checks >= 3


def test_bad_outputs_and_options_give_one_line_errors_and_leave_the_input_alone(procs, tmp_path):
    import os

    walk = tmp_path / "walk.mcap"
    loadgen.write_walk(walk, config=loadgen.WalkConfig(duration_s=20, truth=False, raw=False))
    original = walk.read_bytes()
    alias = tmp_path / "alias.mcap"
    os.link(walk, alias)  # another name for the same file
    gpx = str(tmp_path / "x.gpx")
    cases = [
        [str(walk), "-o", str(walk)],                        # would replace the recording with GPX
        [str(walk), "-o", str(alias)],
        [str(walk), "-o", gpx, "--plot", str(walk)],
        [str(walk), "-o", gpx, "--plot", gpx],               # the plot would replace the GPX
        [str(walk), "-o", gpx, "--plot", "/proc/x.png"],     # PIL's FileNotFoundError
        [str(walk), "-o", "/proc/x.gpx"],
        [str(walk), "-o", gpx, "--gap-s", "nan"],
        [str(walk), "-o", gpx, "--gap-s", "-1"],
        [str(walk), "-o", gpx, "--gap-s", "inf"],
        [str(walk), "-o", gpx, "--interval-s", "nan"],
        ["--live", "-o", gpx, "--interval-s", "nan", "--connect", "tcp/127.0.0.1:1"],
        ["--live", "-o", gpx, "--gap-s", "0", "--connect", "tcp/127.0.0.1:1"],
    ]
    running = [(args, procs.module("services.gpx_exporter", *args)) for args in cases]
    for args, proc in running:
        code = proc.wait(timeout=60)
        err = [line for line in proc.stderr_lines if line.strip()]
        assert code == 2 and len(err) == 1 and err[0].startswith("gpx-exporter: error:"), (args, proc.output)
        assert "Traceback" not in proc.output
    assert walk.read_bytes() == original


def test_the_xsd_check_refuses_an_invalid_gpx(tmp_path):
    bad = tmp_path / "bad.gpx"
    bad.write_text('<?xml version="1.0"?><gpx xmlns="http://www.topografix.com/GPX/1/1" version="1.1" '
                   'creator="t"><trk><trkseg><trkpt lon="4.0"><time>yesterday</time></trkpt></trkseg></trk></gpx>')
    ok, err = gpx_valid(bad)
    assert not ok and "lat" in err
    bad.write_text("<gpx>")
    assert not gpx_valid(bad)[0]


def test_a_track_on_the_antimeridian_validates_and_a_course_near_north_is_below_360(tmp_path):
    """The bus allows longitude 180 (the antimeridian), GPX 1.1 only [-180, 180): it is written as
    -180. A course of 359.999 deg rounds to 0.00, never to 360.00."""
    import msgspec

    tracks = TrackSet(gap_s=5.0)
    for i, (lon, course) in enumerate([(179.99995, 90.0), (180.0, 359.999), (180.0, 359.9951)]):
        tracks.add(msgspec.structs.replace(_gps(i, i), lon_deg=lon, course_deg=course))
    out = tmp_path / "am.gpx"
    out.write_text(to_xml(build_gpx(tracks, unit="unit1")))
    ok, err = gpx_valid(out)
    assert ok, err
    pts = ET.parse(out).getroot().findall(f".//{GPX_NS}trkpt")
    assert [float(p.get("lon")) for p in pts] == [179.99995, -180.0, -180.0]
    courses = [float(e.text) for e in ET.parse(out).getroot().iter(f"{{{TPX_NS}}}course")]
    assert courses == [90.0, 0.0, 0.0]


def test_a_damaged_chunk_is_skipped_with_one_warning_and_the_rest_exported(procs, simulated_run, tmp_path):
    """A chunk whose bytes no longer match its CRC (a bad sector) is skipped: the GPX and the
    mission report come from the rest of the file, with one warning line each; a reader not
    prepared for damage gets the one-line RecordingError."""
    import shutil

    from bus_schema.mcap import RecordingError, iter_records
    from mcap.reader import make_reader

    fused = simulated_run[1]
    damaged = tmp_path / "damaged.mcap"
    shutil.copy(fused, damaged)
    with open(damaged, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    middle = chunks[len(chunks) // 2]
    with open(damaged, "r+b") as f:       # flip bytes well inside the chunk's compressed records
        at = middle.chunk_start_offset + middle.chunk_length // 2
        f.seek(at)
        byte = f.read(64)
        f.seek(at)
        f.write(bytes(b ^ 0x5A for b in byte))
    with pytest.raises(RecordingError, match="damaged chunk"):
        sum(1 for _ in iter_records(damaged))
    skipped: list = []
    kept = sum(1 for _ in iter_records(damaged, damaged=skipped))
    assert [offset for offset, _ in skipped] == [middle.chunk_start_offset]
    assert 0 < kept < sum(1 for _ in iter_records(fused))
    gpx = tmp_path / "d.gpx"
    code, proc = _export(procs, str(simulated_run[0]), str(damaged), "-o", str(gpx))
    assert code == 0, proc.output
    warnings = [line for line in proc.stderr_lines if "warning" in line]
    assert len(warnings) == 1 and "skipped 1 damaged chunks" in warnings[0], proc.output
    ok, err = gpx_valid(gpx)
    assert ok, err
    assert "fused" in tracks_of(gpx)
    report = tmp_path / "d.html"
    code, proc = _export(procs, str(damaged), "--report", str(report))
    assert code == 0 and "Traceback" not in proc.output, proc.output
    assert any("skipped 1 damaged chunks" in line for line in proc.stderr_lines)
    assert "unit1" in report.read_text()


def test_live_mode_files_a_track_under_its_keys_unit_not_the_body_one(procs, router, tmp_path):
    """A unit may publish only under its own key (access control); the body's ``unit`` is not trusted: a
    control character there would make the team's GPX not well-formed, another unit's id a false track."""
    import msgspec

    from bus_schema import codec, keys
    from services.common.bus import BusConfig, open_session
    from support import wait_subscribed

    gpx = tmp_path / "live.gpx"
    live = procs.module("services.gpx_exporter", "--live", "-o", str(gpx), "--interval-s", "0.3",
                        "--connect", router, "--unit", "station")
    live.wait_line("following the team", timeout=20)
    with open_session(BusConfig(connect=(router,))) as session:
        wait_subscribed(session, [keys.nav("d2s2", "unit1", "fused")], 20, "gpx-exporter's nav subscriber")
        for seq in range(3):
            nav = _nav(seq, seq, "gps")
            session.put(keys.nav("d2s2", "unit1", "fused"), codec.encode(msgspec.structs.replace(nav, unit="bad\x01unit")))
            session.put(keys.nav("d2s2", "unit1", "fused"), codec.encode(msgspec.structs.replace(nav, unit="unit2")))
            session.put(keys.nav("d2s2", "unit3", "fused"), codec.encode(msgspec.structs.replace(nav, unit="unit3")))
        wait_for(lambda: gpx_valid(gpx)[0] and tracks_of(gpx).get("unit3 fused") == [3], 10,
                 what=f"unit3's three points in the live GPX: {gpx_valid(gpx)}")
    live.signal(signal.SIGTERM)
    assert live.wait(timeout=20) == 0, live.output
    ok, err = gpx_valid(gpx)
    assert ok, err
    assert {name.split()[0] for name in tracks_of(gpx)} == {"unit3"}


def test_a_rerun_beside_the_recording_it_was_run_on_does_not_double_a_track(procs, simulated_run, tmp_path):
    """A CIM's recording holds its own fusion's nav; ``fusion offline``'s output read beside it is a second
    run of the same unit. Its tracks stand in only where the recording has none, and the exporter says so."""
    from bus_schema import codec
    from bus_schema.mcap import BusMcapWriter, iter_records

    sim, full, ins = simulated_run
    cim = tmp_path / "cim.mcap"
    with BusMcapWriter(cim) as writer:          # the sensors and the unit's own fusion, as recorded live
        for path, live_src in ((sim, None), (full, "fusion-3f2a")):
            for r in iter_records(path):
                data = r.data
                if live_src and "/nav/" in r.topic:
                    msg = r.decode()
                    msg.src = live_src
                    data = codec.encode(msg)
                writer.write_bytes(r.topic, data, log_time_ns=r.log_time_ns, publish_time_ns=r.publish_time_ns,
                                   sequence=r.sequence, type_name=r.type_name)
    alone, both = tmp_path / "alone.gpx", tmp_path / "both.gpx"
    code, proc = _export(procs, str(cim), "-o", str(alone))
    assert code == 0, proc.output
    code, proc = _export(procs, str(cim), str(full), str(ins), "-o", str(both))
    assert code == 0, proc.output
    assert "the re-run's fused track is left out" in proc.output
    assert "ins track" not in proc.output           # the recording has no INS-only track of its own
    t_alone, t_both = tracks_of(alone), tracks_of(both)
    assert sum(t_both["fused"]) == sum(t_alone["fused"]) > 500
    assert sum(t_both["ins"]) > 500 and "ins" not in t_alone
    from services.gpx_exporter import report
    units_alone, _ = report.read([cim])
    units_both, _ = report.read([cim, full])
    assert len(units_both["unit1"].fused) == len(units_alone["unit1"].fused) > 500
