"""`make demo` (tools/demo.py), the README's first command, on the first 35 s of its walk."""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET

import pytest
from mcap.reader import make_reader

from support import PYTHON, ROOT
from test_gpx_exporter import gpx_valid, tracks_of


@pytest.mark.timeout(300)
def test_the_demo_ends_by_itself_and_writes_its_files(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([PYTHON, "-m", "tools.demo", "--duration", "35", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    text = proc.stdout
    for line in ("Files written:", "Demo finished in", "Station view at the end (bft):", "Radio between the CIM"):
        assert line in text, (line, text[-2000:])
    assert "warning:" not in text and "demo failed" not in text, text[-2000:]
    with open(out / "demo.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert {"d2s2/unit1/sensor/imu", "d2s2/unit1/nav/fused", "d2s2/unit1/nav/ins"} <= topics
    ok, err = gpx_valid(out / "demo.gpx")
    assert ok, err
    assert {"gps", "ins", "fused", "smoothed"} <= set(tracks_of(out / "demo.gpx"))
    assert "(after the mission: fusion smooth)" in text
    report = (out / "report.html").read_text()
    assert "unit1" in report and ("<img" in report or "<svg" in report)
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert ET.parse(out / "demo.gpx").getroot() is not None
