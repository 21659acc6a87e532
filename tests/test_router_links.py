"""The shipped router configs on two hosts (network namespaces joined by a veth "radio")."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest

from support import PYTHON, ROOT, wait_for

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
    assert max(local["max_gap_s"].get(k, 0.0) for k in ("sensor/imu", "nav/smoothed")) < 2.0, local["max_gap_s"]
    assert remote["got"].get("nav/smoothed", 0) > 0          # the bulk really went for the link


@pytest.mark.timeout(300)
def test_station_recovers_what_radio_cuts_lost(procs, hosts, tmp_path):
    """A real CIM (fusion on a replayed walk) and a station recorder on two hosts; the radio is cut for
    10 s and then for 60 s. The station's recording of nav/fused has no hole afterwards: on the first
    message after each cut the recorder asks the unit's fusion (nav/history) for what it missed."""
    from bus_schema.mcap import iter_records
    from simulator.batch import write_batch

    cim, station = hosts.host("cim"), hosts.host("station")
    cim_if, _, _, station_addr = hosts.link(cim, station)
    rec = write_batch("test2", 7, tmp_path / "walk", duration_s=94.0)
    procs.start(hosts.run_in(station, [PYTHON, "-m", "services.router", "--config",
                                       str(ROOT / "config" / "router-station.json5")])).wait_line("listening")
    procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.router", "--config", str(ROOT / "config" / "router-cim.json5"),
                                   "--connect", f"tcp/{station_addr}:7447"])).wait_line("listening")
    out = tmp_path / "station.mcap"
    recorder = procs.start(hosts.run_in(station, [PYTHON, "-m", "services.recorder", "-o", str(out), "--unit", "station",
                                                  "--keys", "d2s2/*/nav/fused"]))
    recorder.wait_line("recording")
    fusion = procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.fusion"]))
    fusion.wait_line("running on")
    replay = procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.recorder", "replay", str(rec), "--speed", "1",
                                            "--no-progress", *[a for dev in ("imu", "compass", "gps")
                                                               for a in ("--topics", f"d2s2/unit1/sensor/{dev}")]]))
    cuts = []
    time.sleep(9.0)
    for seconds in (10.0, 60.0):
        hosts.set_link(cim, cim_if, False)
        down = time.time_ns()
        time.sleep(seconds)
        hosts.set_link(cim, cim_if, True)
        cuts.append((down, time.time_ns()))
        wait_for(lambda: sum("recorder: recovered" in line for line in recorder.stdout_lines) >= len(cuts), 40,
                 what=f"recovery after cut {len(cuts)}")
        time.sleep(3.0)
    assert replay.wait(timeout=60) == 0
    time.sleep(2.0)
    assert recorder.stop(timeout=20) == 0, recorder.output
    assert fusion.popen.poll() is None, fusion.output         # fusion never stopped for the radio
    rows = sorted((r.log_time_ns, r.publish_time_ns) for r in iter_records(out, ["d2s2/unit1/nav/fused"]))
    t = [a for a, _ in rows]
    first, last = t[0], t[-1]
    gaps = [(b - a) / 1e9 for a, b in zip(t, t[1:])]
    report = {"messages": len(t), "span_s": (last - first) / 1e9, "max_gap_s": max(gaps)}
    # the replay keeps the walk's own times: a message's receipt minus its t_ns is constant while live
    offset = min(recv - t_ns for t_ns, recv in rows)
    for down, up in cuts:
        # live again: the first message received after the link came back that is not a recovered one
        live = [recv for t_ns, recv in rows if recv > up and recv - t_ns < offset + 1_000_000_000]
        report[f"seen_again_after_{(up - down) / 1e9:.0f}s_cut_s"] = (min(live) - up) / 1e9 if live else None
    report["recovered"] = [line.split("recovered ", 1)[1].split(" ")[0]
                           for line in recorder.output.splitlines() if "recorder: recovered" in line]
    print(json.dumps(report))
    # nav crosses at 1 Hz (the radio budget's rate): no hole longer than a second (and the few ms
    # by which a NavState's time follows its IMU sample, and a loaded machine's scheduling)
    assert max(gaps) < 1.25, report
    assert report["span_s"] > 85, report
    got = [int(n) for n in report["recovered"]]
    assert len(got) == 2 and got[0] >= 9 and got[1] >= 58, report            # one a second of each cut
    assert all(report[k] is not None and report[k] < 5.0 for k in report if k.startswith("seen_again")), report


def test_three_units_each_at_its_own_rate(procs, hosts, tmp_path):
    """Three CIMs (three hosts) on one station: each unit's nav reaches the station at its own 1 Hz,
    not a 1 Hz shared by the team (a downsampling rule keeps one timer per rule, and each CIM's
    router has its own), and no sensor stream crosses."""
    station = hosts.host("station")
    units = ("alpha", "bravo", "charlie")
    cims = []
    for unit in units:
        ns = hosts.host(unit)
        _, _, _, station_addr = hosts.link(ns, station)
        cims.append((unit, ns, station_addr))
    procs.start(hosts.run_in(station, [PYTHON, "-m", "services.router", "--config",
                                       str(ROOT / "config" / "router-station.json5")])).wait_line("listening")
    for unit, ns, station_addr in cims:
        procs.start(hosts.run_in(ns, [PYTHON, "-m", "services.router", "--config",
                                      str(ROOT / "config" / "router-cim.json5"),
                                      "--connect", f"tcp/{station_addr}:7447"])).wait_line("listening")
    outs = {unit: tmp_path / f"{unit}.json" for unit in units}
    subs = [procs.start(hosts.run_in(station, [PYTHON, PEER, "sub", "--seconds", str(SECONDS + 12), "--unit", unit,
                                              "--out", str(outs[unit])])) for unit in units]
    for sub in subs:
        sub.wait_line("ready")
    pubs = [procs.start(hosts.run_in(ns, [PYTHON, PEER, "pub", "--seconds", str(SECONDS), "--unit", unit]))
            for unit, ns, _ in cims]
    sent = [json.loads(pub.wait_line('"sensor/imu"', timeout=60)) for pub in pubs]
    for sub in subs:
        sub.wait_line("done", timeout=40)
    for unit, s in zip(units, sent):
        got = json.loads(outs[unit].read_text())["got"]
        assert set(got) == {"nav/fused"}, (unit, got)
        assert SECONDS - 2 <= got["nav/fused"] <= SECONDS + 2, (unit, got, s)


@pytest.mark.timeout(180)
def test_fusion_moves_to_the_station_by_its_connect_alone(procs, hosts, tmp_path):
    """On a link wide enough for the sensors (config/router-cim-wideband.json5) fusion runs at the
    station: the same command, only --connect names the station's router; its nav/fused reaches the
    station's subscribers at the full rate."""
    from simulator.batch import write_batch

    cim, station = hosts.host("cim"), hosts.host("station")
    _, _, _, station_addr = hosts.link(cim, station)
    rec = write_batch("demo", 2, tmp_path / "walk", duration_s=16.0)
    procs.start(hosts.run_in(station, [PYTHON, "-m", "services.router", "--config",
                                       str(ROOT / "config" / "router-station.json5")])).wait_line("listening")
    procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.router", "--config",
                                   str(ROOT / "config" / "router-cim-wideband.json5"),
                                   "--connect", f"tcp/{station_addr}:7447"])).wait_line("listening")
    fusion = procs.start(hosts.run_in(station, [PYTHON, "-m", "services.fusion",
                                                "--connect", "tcp/127.0.0.1:7447"]))
    fusion.wait_line("running on")
    out = tmp_path / "station.json"
    sub = procs.start(hosts.run_in(station, [PYTHON, PEER, "sub", "--seconds", "28", "--out", str(out)]))
    sub.wait_line("ready")
    replay = procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.recorder", "replay", str(rec), "--speed", "1",
                                            "--no-progress", *[a for dev in ("imu", "compass", "gps")
                                                               for a in ("--topics", f"d2s2/unit1/sensor/{dev}")]]))
    assert replay.wait(timeout=80) == 0
    sub.wait_line("done", timeout=60)
    got = json.loads(out.read_text())["got"]
    # the sensors crossed, and fusion at the station made its nav at 10 Hz from them
    assert got.get("sensor/imu", 0) > 1200 and got.get("sensor/gps", 0) > 12, got
    assert got.get("nav/fused", 0) > 80, got


def test_one_host_radio_relay_throttles_only_the_link(procs, tmp_path):
    """`make demo`'s split on one host: the CIM router's radio rules on the relay's link protocol only
    (tools/radio.py). Its local subscriber gets every sample; across the relay only nav at 1 Hz."""
    import tempfile

    from tools.radio import Relay, radio_config, socket_endpoint, station_config
    from tools.stack import free_port

    sockets = Path(tempfile.mkdtemp(prefix="d2s2-t-"))
    relay = None
    try:
        station_ep, cim_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
        procs.module("services.router", "--config", str(station_config(tmp_path / "st.json5")),
                     "--listen", station_ep, "--listen", socket_endpoint(sockets / "st.sock")).wait_line("listening")
        relay = Relay(sockets / "radio.sock", sockets / "st.sock")
        procs.module("services.router", "--config", str(radio_config(tmp_path / "cim.json5")), "--listen", cim_ep,
                     "--connect", relay.endpoint).wait_line("listening")
        outs = {"local": tmp_path / "local.json", "station": tmp_path / "station.json"}
        subs = [procs.start([PYTHON, PEER, "sub", "--seconds", str(SECONDS + 8), "--out", str(outs[name]),
                             "--connect", ep]) for name, ep in (("local", cim_ep), ("station", station_ep))]
        for sub in subs:
            sub.wait_line("ready")
        pub = procs.start([PYTHON, PEER, "pub", "--seconds", str(SECONDS), "--connect", cim_ep])
        sent = json.loads(pub.wait_line('"sensor/imu"', timeout=40))
        for sub in subs:
            sub.wait_line("done", timeout=30)
        local, station = (json.loads(outs[k].read_text())["got"] for k in ("local", "station"))
        assert local == sent
        assert set(station) == {"nav/fused"} and SECONDS - 2 <= station["nav/fused"] <= SECONDS + 2, station
        up, _ = relay.counts()
        assert 0 < up < 40_000, up            # the relay carried the link, and not the sensor streams
    finally:
        if relay is not None:
            relay.close()
        shutil.rmtree(sockets, ignore_errors=True)
