"""The shipped router configs on two hosts (network namespaces joined by a veth "radio")."""

from __future__ import annotations

import json
import shutil
import signal
import time
from pathlib import Path

import pytest

from support import PYTHON, ROOT, wait_for

PEER = str(ROOT / "tests" / "sensor_peer.py")
SECONDS = 5.0
#: how long a subscriber waits for the publisher's end marker: only against a hang
END_WAIT_S = "60"
#: config/router-cim.json5's rule for nav/fused across the radio
NAV_LINK_HZ = 1.1
#: the router's clock (monotonic) against the hosts' wall clock (t_ns, receive times), and the two
#: readings of it around a message: a few ms (a wrong rate is hundreds of ms off)
CLOCK_SLACK_NS = 10_000_000


def assert_nav_downsampled(published_t_ns: list[int], crossed: list[list[int]], what: str) -> None:
    """nav/fused crossed the link at the rule's rate: checked on the router's own terms, not counted in
    a window. The router passes a message when at least 1/1.1 s has gone by on its clock since the last
    it passed, and it decides on a message after its publication (``t_ns``) and before it arrives
    (``t_recv_ns``): so two passed in a row are 1/1.1 s apart within those bounds whatever the machine's
    load did to either, and one published that long after the last passed one arrived cannot have been
    dropped. (``crossed``: (t_ns, t_recv_ns) of all that arrived, up to the publisher's end marker.)"""
    period = 1e9 / NAV_LINK_HZ
    assert crossed, f"{what}: no nav/fused crossed"
    t_crossed = [t for t, _ in crossed]
    assert t_crossed == sorted(t_crossed) and set(t_crossed) <= set(published_t_ns), what
    for (t_a, _), (t_b, recv_b) in zip(crossed, crossed[1:]):
        assert recv_b - t_a >= period - CLOCK_SLACK_NS, \
            f"{what}: nav/fused of t_ns {t_b} passed {(recv_b - t_a) / 1e9:.3f} s at most after the one before"
    received = dict(crossed)
    last_recv = None
    for t in published_t_ns:
        if t in received:
            last_recv = received[t]
        elif last_recv is not None:   # (before the first to cross, the route itself may not be up yet)
            assert t < last_recv + period + CLOCK_SLACK_NS, \
                f"{what}: nav/fused of t_ns {t}, published {(t - last_recv) / 1e9:.3f} s after the last one across " \
                f"had arrived, was dropped"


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
    subs = [procs.start(hosts.run_in(ns, [PYTHON, PEER, "sub", "--until-end", "--seconds", END_WAIT_S,
                                          "--out", str(out)]))
            for ns, out in ((cim, local_out), (station, remote_out))]
    for sub in subs:
        sub.wait_line("ready")
    pub = procs.start(hosts.run_in(cim, [PYTHON, PEER, "pub", "--seconds", str(SECONDS)]))
    sent = json.loads(pub.wait_line('"sensor/imu"', timeout=40))
    nav_t_ns = json.loads(pub.wait_line('"nav_t_ns"', timeout=10))["nav_t_ns"]
    for sub in subs:
        sub.wait_line("done", timeout=90)
    local, remote = json.loads(local_out.read_text()), json.loads(remote_out.read_text())
    assert local["ended"] and remote["ended"], "the publisher's end marker did not arrive"

    # The CIM's own fusion gets every IMU sample, every fix and every NavState, whatever their rates.
    assert local["got"] == sent and all(sent.get(k) for k in ("sensor/imu", "sensor/gps", "nav/fused")), sent
    # Across the radio: nav/fused at its 1 Hz allowance, and no sensor stream at all.
    assert set(remote["got"]) == {"nav/fused"}, remote
    assert_nav_downsampled(nav_t_ns, remote["nav_fused"], "across the radio")


#: messages the CIM's own subscriber must get while the radio is down: more than the router's queue
#: toward the link and the TCP buffers under it hold, so a router that waited for the link would stop
#: its local deliveries long before that many (at 200 messages a second, about 10 s of the bulk)
WHILE_CUT = 2000


def _holding_on(config: Path, out: Path) -> Path:
    """``config`` with a link lease and a wait before closing a blocked link longer than any test: a dead
    radio is then never given up on while a test runs, so a router that blocked on it would stay blocked
    until the test brings the link back (its own 10 s and 5 s would end a block by themselves)."""
    text = config.read_text().rstrip()
    assert text.endswith("}") and "transport:" not in text, config
    out.write_text(text[:-1] + "  transport: { link: { tx: { lease: 3600000, queue: { congestion_control: "
                   "{ block: { wait_before_close: 3600000000 } } } } } },\n}\n")
    return out


@pytest.mark.timeout(240)
def test_a_dead_radio_never_blocks_the_cims_own_services(procs, hosts, tmp_path):
    """The link is cut while 50 kB/s head for it, and it stays cut until the CIM's local subscriber has
    had WHILE_CUT more messages: the CIM router drops what does not fit the dead link and never blocks,
    so they come, however slowly the machine runs; a router that waited for the link would hold them
    until the link came back, which only the test does, after them. The local subscriber misses nothing."""
    cim, station = hosts.host("cim"), hosts.host("station")
    cim_if, _, _, station_addr = hosts.link(cim, station)
    station_conf = _holding_on(ROOT / "config" / "router-station.json5", tmp_path / "station.json5")
    cim_conf = _holding_on(ROOT / "config" / "router-cim.json5", tmp_path / "cim.json5")
    procs.start(hosts.run_in(station, [PYTHON, "-m", "services.router", "--config", str(station_conf)])).wait_line(
        "listening")
    procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.router", "--config", str(cim_conf),
                                   "--connect", f"tcp/{station_addr}:7447"])).wait_line("listening")
    local_out, remote_out = tmp_path / "local.json", tmp_path / "remote.json"
    local_sub, remote_sub = subs = [
        procs.start(hosts.run_in(ns, [PYTHON, PEER, "sub", "--until-end", "--seconds", "180", "--progress", "100",
                                      "--out", str(out)]))
        for ns, out in ((cim, local_out), (station, remote_out))]
    for sub in subs:
        sub.wait_line("ready")
    pub = procs.start(hosts.run_in(cim, [PYTHON, PEER, "pub", "--seconds", "600", "--bulk"]))   # until stopped
    pub.wait_line("ready")

    def progress(sub):
        return max((json.loads(line)["progress"] for line in list(sub.stdout_lines) if '"progress"' in line),
                   default=0)

    wait_for(lambda: progress(local_sub) >= 500 and progress(remote_sub) >= 100, 60,
             what="the bulk flowing at the CIM and across the radio")
    hosts.set_link(cim, cim_if, False)          # the radio dies
    at_cut = progress(local_sub)
    try:
        wait_for(lambda: progress(local_sub) >= at_cut + WHILE_CUT, 120,
                 what=f"{WHILE_CUT} messages at the CIM's own subscriber with the radio down: "
                      f"{progress(local_sub) - at_cut} came (its router waits for the dead link)")
    finally:
        hosts.set_link(cim, cim_if, True)
    pub.signal(signal.SIGTERM)
    sent = json.loads(pub.wait_line('"sensor/imu"', timeout=30))
    assert pub.wait(timeout=30) == 0, pub.output
    local_sub.wait_line("done", timeout=60)
    local = json.loads(local_out.read_text())
    assert local["ended"] and local["got"] == sent                # nothing lost on the CIM
    remote_sub.signal(signal.SIGTERM)                            # (the radio's TCP may take its time to resume)
    remote_sub.wait_line("done", timeout=30)
    assert json.loads(remote_out.read_text())["got"].get("nav/smoothed", 0) > 0   # the bulk really went for the link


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
    recoveries = lambda: sum("recorder: recovered" in line for line in recorder.stdout_lines)  # noqa: E731
    for seconds in (10.0, 60.0):
        hosts.set_link(cim, cim_if, False)
        down = time.time_ns()
        time.sleep(seconds)
        before = recoveries()   # (a live silence over 2 s that a loaded machine made is recovered too)
        hosts.set_link(cim, cim_if, True)
        cuts.append((down, time.time_ns()))
        wait_for(lambda: recoveries() > before, 40, what=f"recovery after cut {len(cuts)}")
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
    live = [(t_ns, recv) for t_ns, recv in rows if recv - t_ns < offset + 1_000_000_000]
    holes = []
    for down, up in cuts:
        # live again: the first message received after the link came back that is not a recovered one
        before = [t_ns for t_ns, recv in live if recv < down]
        after = [(t_ns, recv) for t_ns, recv in live if recv > up]
        report[f"seen_again_after_{(up - down) / 1e9:.0f}s_cut_s"] = (after[0][1] - up) / 1e9 if after else None
        holes.append((before[-1] if before else None, after[0][0] if after else None))
    report["recovered"] = [line.split("recovered ", 1)[1].split(" ")[0]
                           for line in recorder.output.splitlines() if "recorder: recovered" in line]
    print(json.dumps(report))
    # By the messages' own times, not by when they came: the walk's NavStates on either side of each cut
    # were live, and in between the recorder holds what it recovered, one a second (nav/history's grid
    # from the last one it had, each point the first 10 Hz output at it); elsewhere no silence is left
    # that it would have asked about (longer than its --recover-gap-s, 2 s), however the machine's load
    # spread the live ones.
    got = [int(n) for n in report["recovered"]]
    assert len(got) >= 2 and all(n > 0 for n in got), report
    for since, until in holes:
        assert since is not None and until is not None, (report, "no live nav/fused on a side of a cut")
        inside = [b - a for a, b in zip(t, t[1:]) if since <= a and b <= until]
        assert inside and max(inside) <= 1.15e9, (report, f"a hole of {max(inside, default=0) / 1e9:.3f} s in a cut")
    assert max(gaps) <= 2.0 + 1e-3, report
    assert report["span_s"] > 85, report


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
    subs = [procs.start(hosts.run_in(station, [PYTHON, PEER, "sub", "--until-end", "--seconds", END_WAIT_S,
                                              "--unit", unit, "--out", str(outs[unit])])) for unit in units]
    for sub in subs:
        sub.wait_line("ready")
    pubs = [procs.start(hosts.run_in(ns, [PYTHON, PEER, "pub", "--seconds", str(SECONDS), "--unit", unit]))
            for unit, ns, _ in cims]
    nav_t_ns = [json.loads(pub.wait_line('"nav_t_ns"', timeout=60))["nav_t_ns"] for pub in pubs]
    for sub in subs:
        sub.wait_line("done", timeout=90)
    # each unit at the full allowance of its own rule: three sharing one 1.1 Hz would each be dropped
    # messages published long after the last of theirs that passed
    for unit, published in zip(units, nav_t_ns):
        out = json.loads(outs[unit].read_text())
        assert out["ended"], f"{unit}: the publisher's end marker did not arrive"
        assert set(out["got"]) == {"nav/fused"}, (unit, out["got"])
        assert_nav_downsampled(published, out["nav_fused"], unit)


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
    # until the station has what is asserted below (the 60 s are only against a hang), not for a window
    sub = procs.start(hosts.run_in(station, [PYTHON, PEER, "sub", "--seconds", "60", "--out", str(out),
                                             "--until", "sensor/imu=1201,sensor/gps=13,nav/fused=81"]))
    sub.wait_line("ready")
    replay = procs.start(hosts.run_in(cim, [PYTHON, "-m", "services.recorder", "replay", str(rec), "--speed", "1",
                                            "--no-progress", *[a for dev in ("imu", "compass", "gps")
                                                               for a in ("--topics", f"d2s2/unit1/sensor/{dev}")]]))
    assert replay.wait(timeout=80) == 0
    sub.wait_line("done", timeout=90)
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
        subs = [procs.start([PYTHON, PEER, "sub", "--until-end", "--seconds", END_WAIT_S, "--out", str(outs[name]),
                             "--connect", ep]) for name, ep in (("local", cim_ep), ("station", station_ep))]
        for sub in subs:
            sub.wait_line("ready")
        pub = procs.start([PYTHON, PEER, "pub", "--seconds", str(SECONDS), "--connect", cim_ep])
        sent = json.loads(pub.wait_line('"sensor/imu"', timeout=40))
        nav_t_ns = json.loads(pub.wait_line('"nav_t_ns"', timeout=10))["nav_t_ns"]
        for sub in subs:
            sub.wait_line("done", timeout=90)
        local, station = (json.loads(outs[k].read_text()) for k in ("local", "station"))
        assert local["ended"] and station["ended"], "the publisher's end marker did not arrive"
        assert local["got"] == sent
        assert set(station["got"]) == {"nav/fused"}, station["got"]
        assert_nav_downsampled(nav_t_ns, station["nav_fused"], "across the relay")
        up, _ = relay.counts()
        assert 0 < up < 40_000, up            # the relay carried the link, and not the sensor streams
    finally:
        if relay is not None:
            relay.close()
        shutil.rmtree(sockets, ignore_errors=True)
