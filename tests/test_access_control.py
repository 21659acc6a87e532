"""Station router with user/password authentication and access control (config/acl/)."""

from __future__ import annotations

import json
import re
import time

from support import PYTHON, ROOT

PEER = str(ROOT / "tests" / "bus_peer.py")


def _station_config(tmp_path):
    text = (ROOT / "config" / "acl" / "router-station-acl.json5").read_text()
    text = text.replace('"config/acl/users.txt"', json.dumps(str(ROOT / "config" / "acl" / "users.txt")))
    text = re.sub(r'listen: \{ endpoints: \[[^\]]*\] \},', "", text)
    path = tmp_path / "station.json5"
    path.write_text(text)
    return path


def test_unit_publishes_own_keys_only_and_station_reads(procs, tmp_path):
    _, station = procs.router("--config", str(_station_config(tmp_path)))
    unit1 = str(ROOT / "config" / "acl" / "client-unit1.json5")
    station_creds = str(ROOT / "config" / "acl" / "client-station.json5")

    own = tmp_path / "own.json"
    sink = procs.start([PYTHON, PEER, "sub", "--connect", station, "--zenoh-config", station_creds,
                        "--count", "20", "--out", str(own), "--unit", "unit1", "--name", "sink"])
    sink.wait_line("ready")
    pub = procs.start([PYTHON, PEER, "pub", "--connect", station, "--zenoh-config", unit1, "--count", "20",
                       "--wait-subscriber", "15", "--unit", "unit1", "--name", "src"])
    sink.wait_line("done", timeout=30)
    assert json.loads(own.read_text())["seqs"] == list(range(20))
    pub.wait(timeout=20)

    # unit1's credentials publishing as unit2: the router drops it. Then the station
    # itself publishes on unit2: the same sink receives exactly those, so the sink
    # could have seen the spoofed ones.
    other = tmp_path / "other.json"
    spoof_sink = procs.start([PYTHON, PEER, "sub", "--connect", station, "--zenoh-config", station_creds,
                              "--count", "20", "--out", str(other), "--unit", "unit2", "--name", "sink2"])
    spoof_sink.wait_line("ready")
    spoof = procs.start([PYTHON, PEER, "pub", "--connect", station, "--zenoh-config", unit1, "--count", "20",
                         "--wait-subscriber", "3", "--unit", "unit2", "--name", "spoof"])
    spoof.wait_line('"sent"', timeout=30)
    assert spoof.wait(timeout=20) == 0
    legit = procs.start([PYTHON, PEER, "pub", "--connect", station, "--zenoh-config", station_creds, "--count", "20",
                         "--wait-subscriber", "15", "--unit", "unit2", "--name", "legit"])
    spoof_sink.wait_line("done", timeout=30)
    result = json.loads(other.read_text())
    assert result["srcs"] == ["legit"] and result["seqs"] == list(range(20))
    legit.wait(timeout=20)


def test_wrong_password_cannot_connect(procs, tmp_path):
    _, station = procs.router("--config", str(_station_config(tmp_path)))
    bad = tmp_path / "bad.json5"
    bad.write_text('{ transport: { auth: { usrpwd: { user: "unit1", password: "wrong" } } } }')
    good = str(ROOT / "config" / "acl" / "client-unit1.json5")
    intruder = procs.start([PYTHON, PEER, "idle", "--connect", station, "--zenoh-config", str(bad),
                            "--name", "intruder"])
    control = procs.start([PYTHON, PEER, "idle", "--connect", station, "--zenoh-config", good, "--name", "control"])
    control.wait_line("ready", timeout=30)  # the right password gets a session ...
    time.sleep(3.0)  # ... and the wrong one, started first, still has none well after that
    assert "ready" not in intruder.output
    assert intruder.popen.poll() is None  # it keeps retrying, as a service does, without a session
