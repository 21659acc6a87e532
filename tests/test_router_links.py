"""The shipped router configs on two hosts (network namespaces joined by a veth "radio")."""

from __future__ import annotations

import json
import time

from support import PYTHON, ROOT

PEER = str(ROOT / "tests" / "sensor_peer.py")
SECONDS = 5.0


def test_cim_router_feeds_local_services_everything_and_throttles_only_the_link(procs, hosts, tmp_path):
    cim, station = hosts.host("cim"), hosts.host("station")
    cim_if, _, _, station_addr = hosts.link(cim, station)
    procs.start(hosts.run_in(station, [PYTHON, "-m", "services.router", "--config",
                                       str(ROOT / "config" / "router-station.json5")])).wait_line("listening")
    cim_router = procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.router", "--config",
                                                str(ROOT / "config" / "router-cim.json5"),
                                                "--connect", f"tcp/{station_addr}:7447"]))
    limited = cim_router.wait_line("QoS rules apply")
    assert cim_if in limited and " lo" not in limited.split("(")[0]
    cim_router.wait_line("listening")

    local_out, remote_out = tmp_path / "local.json", tmp_path / "remote.json"
    subs = [procs.start(hosts.run_in(ns, [PYTHON, PEER, "sub", "--seconds", str(SECONDS + 8), "--out", str(out)]))
            for ns, out in ((cim, local_out), (station, remote_out))]
    for sub in subs:
        sub.wait_line("ready")
    pub = procs.start(hosts.run_in(cim, [PYTHON, PEER, "pub", "--seconds", str(SECONDS)]))
    sent = json.loads(pub.wait_line('"sensor/imu"', timeout=40))
    for sub in subs:
        sub.wait_line("done", timeout=30)
    local, remote = json.loads(local_out.read_text()), json.loads(remote_out.read_text())

    # The CIM's own fusion gets every IMU sample and every fix, at the sensors' rates.
    assert local["got"] == sent and sent["sensor/imu"] >= 90 * SECONDS and sent["sensor/gps"] >= 3 * SECONDS
    # Across the radio: nav/fused at its 1 Hz allowance, and no sensor stream at all.
    assert set(remote["got"]) == {"nav/fused"}, remote
    assert SECONDS - 2 <= remote["got"]["nav/fused"] <= SECONDS + 2, remote


def test_a_dead_radio_never_blocks_the_cims_own_services(procs, hosts, tmp_path):
    """The link is cut for 10 s while 50 kB/s head for it: the CIM's local subscriber misses nothing
    and waits for nothing (the CIM router drops what does not fit the dead link, it never blocks)."""
    cim, station = hosts.host("cim"), hosts.host("station")
    cim_if, _, _, station_addr = hosts.link(cim, station)
    procs.start(hosts.run_in(station, [PYTHON, "-m", "services.router", "--config",
                                       str(ROOT / "config" / "router-station.json5")])).wait_line("listening")
    procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.router", "--config", str(ROOT / "config" / "router-cim.json5"),
                                   "--connect", f"tcp/{station_addr}:7447"])).wait_line("listening")
    seconds = 18.0
    local_out, remote_out = tmp_path / "local.json", tmp_path / "remote.json"
    subs = [procs.start(hosts.run_in(ns, [PYTHON, PEER, "sub", "--seconds", str(seconds + 10), "--out", str(out)]))
            for ns, out in ((cim, local_out), (station, remote_out))]
    for sub in subs:
        sub.wait_line("ready")
    pub = procs.start(hosts.run_in(cim, [PYTHON, PEER, "pub", "--seconds", str(seconds), "--bulk"]))
    pub.wait_line("ready")
    time.sleep(4.0)
    hosts.set_link(cim, cim_if, False)          # the radio dies
    time.sleep(10.0)
    hosts.set_link(cim, cim_if, True)
    sent = json.loads(pub.wait_line('"sensor/imu"', timeout=60))
    for sub in subs:
        sub.wait_line("done", timeout=40)
    local, remote = json.loads(local_out.read_text()), json.loads(remote_out.read_text())
    assert local["got"] == sent                                  # nothing lost on the CIM
    assert max(local["max_gap_s"].get(k, 0.0) for k in ("sensor/imu", "truth")) < 1.0, local["max_gap_s"]
    assert remote["got"].get("truth", 0) > 0                 # the bulk really went for the link
