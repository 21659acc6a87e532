"""`fusion offline` on recordings that follow the contract but are not the simulator's."""

import subprocess

import pytest

from bus_schema import codec, keys
from bus_schema.mcap import BusMcapWriter, iter_records, topics
from bus_schema.messages import AidReport, NavState
from simulator.synth import SynthSpec, generate
from support import PYTHON, ROOT


def _write(path, prefix, unit, *, compass=True, gps=True, foreign_schema=False, extra=True):
    spec = SynthSpec(v_ned_mps=(0.0, 0.0, 0.0), duration_s=20.0, accel_sigma=0.02, gyro_sigma=0.002,
                     gps_sigma_m=2.0 if gps else None, compass_sigma_deg=1.0 if compass else None, seed=5)
    with BusMcapWriter(path) as w:
        if foreign_schema:
            w.schema_id("acme.Imu", data=b"{}")
        for kind, msg in generate(spec):
            if kind == "truth":
                continue
            topic = keys.sensor(prefix, unit, kind)
            if kind == "imu" and foreign_schema:
                w.channel_id(topic, "acme.Imu")
                w.write_bytes(topic, codec.encode(msg), log_time_ns=msg.t_ns, type_name="acme.Imu")
            else:
                w.write(topic, msg)
        if extra:   # a channel fusion has nothing to do with
            w.write_bytes(f"{prefix}/{unit}/health/other", b"\x80", log_time_ns=spec_t0(), type_name="Health")
    return path


def spec_t0():
    return next(generate(SynthSpec()))[1].t_ns


def _offline(tmp_path, src, *extra):
    out = tmp_path / "out.mcap"
    proc = subprocess.run([PYTHON, "-m", "services.fusion", "offline", str(src), "-o", str(out), *extra],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return out, proc


def test_other_prefix_unit_foreign_schema_no_compass(tmp_path):
    src = _write(tmp_path / "in.mcap", "acme/site", "u7", compass=False, foreign_schema=True)
    out, proc = _offline(tmp_path, src)
    assert "acme/site/u7" in proc.stdout
    chans = topics(out)
    assert "acme/site/u7/nav/fused" in chans and chans["acme/site/u7/nav/fused"] == "NavState"
    assert any(t.startswith("acme/site/u7/nav/aid/") for t in chans)
    navs = [codec.decode(NavState, r.data) for r in iter_records(out) if r.topic.endswith("/nav/fused")]
    assert navs[-1].mode in ("stationary", "gps") and navs[-1].lat_deg is not None


def test_no_gps_needs_initial_position_and_ins_key(tmp_path):
    src = _write(tmp_path / "in.mcap", "d2s2", "unit9", gps=False)
    out, _ = _offline(tmp_path, src)
    navs = [codec.decode(NavState, r.data) for r in iter_records(out) if r.topic == "d2s2/unit9/nav/fused"]
    assert navs and all(n.mode == "initializing" and n.lat_deg is None for n in navs)   # no invented position
    out, _ = _offline(tmp_path, src, "--initial-position", "52,5,10", "--aiding", "ins")
    navs = [codec.decode(NavState, r.data) for r in iter_records(out) if r.topic == "d2s2/unit9/nav/ins"]
    assert navs[-1].source == "ins" and abs(navs[-1].lat_deg - 52.0) < 1e-4


def test_bad_arguments_exit_2_with_one_line(tmp_path):
    proc = subprocess.run([PYTHON, "-m", "services.fusion", "offline", str(tmp_path / "missing.mcap"), "-o",
                           str(tmp_path / "o.mcap")], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "no such file" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    proc = subprocess.run([PYTHON, "-m", "services.fusion", "--initial-position", "95,0,0"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "out of range" in proc.stderr


def _offline_error(*args):
    proc = subprocess.run([PYTHON, "-m", "services.fusion", "offline", *map(str, args)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, (proc.returncode, proc.stderr)
    return lines[0]


@pytest.fixture(scope="module")
def good_recording(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("good") / "in.mcap", "d2s2", "unit1")


def test_output_same_as_input_is_refused_and_input_kept(tmp_path, good_recording):
    src = tmp_path / "in.mcap"
    src.write_bytes(good_recording.read_bytes())
    before = src.read_bytes()
    assert "input" in _offline_error(src, "-o", src)
    assert "input" in _offline_error(src, "-o", tmp_path / "." / "in.mcap")
    (tmp_path / "link.mcap").hardlink_to(src)
    assert "input" in _offline_error(src, "-o", tmp_path / "link.mcap")
    assert src.read_bytes() == before


@pytest.mark.parametrize("case", ["empty", "not_mcap", "truncated"])
def test_unreadable_input_is_one_line(tmp_path, good_recording, case):
    src = tmp_path / "in.mcap"
    data = good_recording.read_bytes()
    src.write_bytes({"empty": b"", "not_mcap": b"hello, this is not an MCAP file\n" * 10,
                     "truncated": data[: len(data) // 2]}[case])
    assert str(src) in _offline_error(src, "-o", tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize("out", ["/proc/x.mcap", "/nonexist/x.mcap"])
def test_unwritable_output_is_one_line(good_recording, out):
    assert out in _offline_error(good_recording, "-o", out)


def test_the_ins_only_run_keeps_only_the_zero_velocity_update(tmp_path):
    """DESIGN §8: the thesis's INS-only track fuses zero-velocity updates and nothing else, even
    with GPS and a compass in the recording; the full run on the same input fuses them."""
    import numpy as np

    from bench.evaluate import load, ned_errors
    from simulator.batch import write_batch

    src = write_batch("demo", 2, tmp_path, duration_s=75.0)
    runs = {}
    for aiding in ("ins", "full"):
        out = tmp_path / f"{aiding}.mcap"
        proc = subprocess.run([PYTHON, "-m", "services.fusion", "offline", str(src), "-o", str(out),
                               "--aiding", aiding], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr
        runs[aiding] = out
    ins_topics = topics(runs["ins"])
    aids = {t.rsplit("/", 1)[1] for t in ins_topics if "/nav/aid/" in t}
    assert aids == {"zupt"}, aids
    assert not any(t.endswith("/nav/fused") for t in ins_topics)
    navs = [codec.decode(NavState, r.data) for r in iter_records(runs["ins"]) if r.topic.endswith("/nav/ins")]
    assert len(navs) > 500 and all(set(n.aiding) <= {"zupt"} for n in navs)
    assert any("zupt" in n.aiding for n in navs)
    full_aids = {t.rsplit("/", 1)[1] for t in topics(runs["full"]) if "/nav/aid/" in t}
    assert {"gps_pos", "gps_vel", "heading", "zupt"} <= full_aids, full_aids
    # 50 s of good GPS: the fused track holds to it, the INS-only one drifts away
    truth = load(src).truth
    err = {}
    for aiding, name in (("ins", "ins"), ("full", "fused")):
        nav = load(runs[aiding]).nav[name]
        nav = nav[(nav[:, 0] > truth[0, 0] + 40e9) & (nav[:, 0] < truth[0, 0] + 50e9)]
        en, ee, _ = ned_errors(nav, truth)
        err[aiding] = float(np.sqrt(np.mean(en ** 2 + ee ** 2)))
    assert err["full"] < 6.0 and err["ins"] > 3.0 * err["full"], err


@pytest.mark.parametrize("which", ["two", "all"])
def test_compass_samples_with_no_magnetic_field_are_refused_not_fatal(tmp_path, which):
    """A compass that reports a zero field (a broken magnetometer, a bad frame that passed its
    checksum) is refused for its field; navigation goes on to the end of the walk as without it."""
    import msgspec

    from bus_schema.mcap import read_metadata
    from simulator.batch import write_batch

    src = write_batch("demo", 1, tmp_path, duration_s=30.0)
    bad = tmp_path / "nofield.mcap"
    n = 0
    with BusMcapWriter(bad) as w:
        for name, recs in read_metadata(src).items():
            for r in recs:
                w.add_metadata(name, r)
        for rec in iter_records(src):
            msg = rec.decode()
            if rec.topic.endswith("/sensor/compass"):
                n += 1
                if which == "all" or n in (200, 201):
                    msg = msgspec.structs.replace(msg, mag_ut=[0.0, 0.0, 0.0])
            w.write(rec.topic, msg)
    navs = {}
    for name, path in (("clean", src), ("bad", bad)):
        out = tmp_path / f"{name}-out.mcap"
        proc = subprocess.run([PYTHON, "-m", "services.fusion", "offline", str(path), "-o", str(out)],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr[-2000:]
        navs[name] = [codec.decode(NavState, r.data) for r in iter_records(out) if r.topic.endswith("/nav/fused")]
        if name == "bad":
            reports = [codec.decode(AidReport, r.data) for r in iter_records(out) if r.topic.endswith("/nav/aid/heading")]
            refused = [a for a in reports if a.rejected and a.reason == "field"]
            # the compass is fused at most every compass_min_interval_s: one of the two may be skipped
            assert len(refused) >= (1 if which == "two" else 50), len(refused)
    assert len(navs["bad"]) == len(navs["clean"]) > 250
    assert navs["bad"][-1].lat_deg is not None
