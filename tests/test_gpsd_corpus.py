"""gpsd's regression captures (../shared/data/gpsd): our fixes agree with gpsd's own TPV output.

All 28 captures go through the pure decoder (fast); a few of them also go
through a pseudo-terminal into a real gps-reader process, whose published
fixes and Health counters must match.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bus_schema.messages import GpsFix
from services.gps_reader import corpus
from support import SHARED, wait_for
from test_readers import Bus, Pty

GPSD_DIR = SHARED / "data" / "gpsd"
LOGS = sorted(GPSD_DIR.glob("*.log"))


def test_corpus_is_there():
    assert len(LOGS) >= 25


@pytest.mark.parametrize("log", LOGS, ids=[p.name for p in LOGS])
def test_capture_agrees_with_gpsd(log):
    r = corpus.check(log)
    assert r.fixes > 0
    # every gpsd TPV with a fix agrees to 1e-6 deg, except where the receiver itself flagged the
    # position invalid (GGA quality 0 / RMC status V) and gpsd still reported it: we publish nil there
    assert r.agree + r.receiver_invalid == r.tpv_fix, r.disagreements[:5]
    assert r.receiver_invalid <= 1
    assert r.max_err_deg <= corpus.TOLERANCE_DEG


def test_bad_and_missing_checksums_are_counted():
    results = {r.name: r for r in corpus.run(GPSD_DIR)}
    assert results["venus634lp.log"].bad.get("no_checksum") == 3
    assert results["com-1289.log"].bad.get("checksum") == 1
    assert results["garmin-geko201.log"].bad.get("checksum") == 1
    table = corpus.table(list(results.values()))
    assert "total: 28 files" in table


def test_corpus_script_prints_the_table(procs):
    proc = procs.module("services.gps_reader.corpus", str(GPSD_DIR))
    assert proc.wait(60) == 0
    assert any(line.startswith("total:") for line in proc.stdout_lines)


@pytest.mark.parametrize("name", ["haicom-305N.log", "venus634lp.log", "com-1289.log"])
def test_capture_through_a_real_gps_reader(procs, router, name):
    log = GPSD_DIR / name
    expected = corpus.check(log)
    bus = Bus(router)
    pty = Pty()
    try:
        reader = procs.module("services.gps_reader", "--port", pty.path, "--connect", router)
        bus.wait_health("gps-reader", lambda h: h.status == "ok")
        pty.write(b"".join(corpus.receiver_lines(log)))
        wait_for(lambda: len(bus.of(GpsFix)) >= expected.fixes, 15, what=f"{expected.fixes} fixes")
        fixes = bus.of(GpsFix)
        assert len(fixes) == expected.fixes
        reports = [json.loads(l) for l in Path(str(log) + ".chk").read_text().splitlines() if l.startswith("{")]
        with_fix = [r for r in reports if r.get("class") == "TPV" and r.get("mode", 0) >= 2 and "lat" in r]
        positions = [(f.lat_deg, f.lon_deg) for f in fixes if f.lat_deg is not None]
        for r in with_fix:
            assert any(abs(lat - r["lat"]) <= 1e-6 and abs(lon - r["lon"]) <= 1e-6 for lat, lon in positions)
        health = bus.wait_health("gps-reader", lambda h: h.counters.get("fixes", 0) >= expected.fixes)
        for reason, n in expected.bad.items():
            assert health.counters[f"frames_bad_{reason}"] == n
        assert health.counters["frames_ok"] == expected.sentences_ok
        reader.stop()
        assert reader.popen.returncode == 0
    finally:
        pty.close()
        bus.close()
