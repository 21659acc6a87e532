"""The bus contract with real processes: a real d2s2-router, separate publisher and subscriber processes."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest
import zenoh

from bus_schema import keys
from services.common import BusConfig, Service, open_session
from support import PYTHON, ROOT, free_port, wait_for

PEER = str(ROOT / "tests" / "bus_peer.py")


def peer(procs, mode, endpoint, *args, name="bus-peer"):
    return procs.start([PYTHON, PEER, mode, "--connect", endpoint, "--name", name, *args])


def test_burst_of_10000_arrives_complete_and_in_order(procs, router, tmp_path):
    out = tmp_path / "sub.json"
    sub = peer(procs, "sub", router, "--count", "10000", "--out", str(out), name="sink")
    sub.wait_line("ready")
    pub = peer(procs, "pub", router, "--count", "10000", "--wait-subscriber", "10", name="source")
    pub.wait_line('"sent"', timeout=60)
    sub.wait_line("done", timeout=60)
    result = json.loads(out.read_text())
    assert result["seqs"] == list(range(10000))
    assert result["counters"].get("bad_messages", 0) == 0
    sent = json.loads(pub.wait_line('"sent"'))
    print(f"burst: sent 10000 in {sent['seconds']:.3f} s; received all in {result['seconds']:.3f} s")
    assert pub.wait(timeout=20) == 0


def test_subscriber_fed_garbage_keeps_running_and_counts(procs, router, tmp_path):
    out = tmp_path / "sub.json"
    sub = peer(procs, "sub", router, "--count", "5", "--out", str(out), name="sink")
    sub.wait_line("ready")
    peer(procs, "garbage", router, "--count", "5", "--wait-subscriber", "10", name="source")
    sub.wait_line("done", timeout=30)
    result = json.loads(out.read_text())
    assert result["seqs"] == list(range(5))
    assert result["counters"]["bad_messages"] == 4


def _alive_tokens(session, prefix="d2s2"):
    replies = session.liveliness().get(f"{prefix}/**", timeout=2.0)
    return {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}


def test_liveliness_token_follows_the_process(procs, router, tmp_path):
    """A killed service's token goes with its closed socket: its session's lease is ten minutes,
    so a withdrawal within the wait below is not the lease expiring."""
    long_lease = tmp_path / "lease.json5"
    long_lease.write_text('{transport: {link: {tx: {lease: 600000}}}}')
    with open_session(BusConfig(connect=(router,))) as session:
        events = []
        listener = session.liveliness().declare_subscriber(
            "d2s2/**", lambda s: events.append((str(s.key_expr), s.kind, time.monotonic())))
        svc = peer(procs, "idle", router, "--zenoh-config", str(long_lease), name="probe")
        svc.wait_line("ready")
        key = keys.alive("d2s2", "unit1", "probe")
        wait_for(lambda: key in _alive_tokens(session), 10, what="liveliness token")
        t_kill = time.monotonic()
        svc.signal(signal.SIGKILL)
        wait_for(lambda: any(k == key and kind == zenoh.SampleKind.DELETE for k, kind, _ in events), 60,
                 what="token withdrawal")
        t_gone = next(t for k, kind, t in events if k == key and kind == zenoh.SampleKind.DELETE)
        print(f"liveliness token withdrawn {1000 * (t_gone - t_kill):.0f} ms after SIGKILL")
        assert key not in _alive_tokens(session)
        listener.undeclare()


def test_sigterm_ends_a_service_with_status_0(procs, router):
    svc = peer(procs, "idle", router, name="probe")
    svc.wait_line("ready")
    svc.signal(signal.SIGTERM)
    assert svc.wait(timeout=10) == 0


def test_a_service_whose_queue_is_full_still_ends_on_sigterm(procs, router):
    # Zenoh's delivery thread waits on the full queue; left waiting, it would keep the process alive
    stall = peer(procs, "stall", router, "--count", "2", name="stall")
    stall.wait_line("ready")
    pub = peer(procs, "pub", router, "--count", "50", "--wait-subscriber", "10", name="source")
    pub.wait_line('"sent"', timeout=30)
    stall.wait_line("full", timeout=10)
    stall.signal(signal.SIGTERM)
    assert stall.wait(timeout=15) == 0, stall.output


def test_a_service_closes_its_session_when_a_part_fails_to_close(router):
    class Broken:
        def close(self):
            raise RuntimeError("cannot close")

    with Service("broken-part", BusConfig(connect=(router,))) as svc:
        sub = svc.subscriber("test/**")
        svc._closeables.insert(0, Broken())          # closed last, after the subscriber
    assert svc.session.is_closed() and sub._closed


def test_health_is_published_at_1hz(procs, router):
    svc = peer(procs, "idle", router, name="probe")
    svc.wait_line("ready")
    from bus_schema import Health, decode

    got = []
    with open_session(BusConfig(connect=(router,))) as session:
        sub = session.declare_subscriber(keys.health("d2s2", "unit1", "probe"),
                                         lambda s: got.append(decode(Health, s.payload.to_bytes())))
        wait_for(lambda: len(got) >= 5, 30, what="five health reports")
        sub.undeclare()
    assert got[0].service == "probe" and got[0].status == "ok"
    assert [h.seq for h in got[:5]] == list(range(got[0].seq, got[0].seq + 5))
    # By the service's own stamps: after each report it waits a whole period before the next, so no two
    # are less than 1 s apart (the wall clock may slew a little against the monotonic wait). How much
    # more than 1 s a loaded machine adds is not the service's to answer for, and is not bounded here.
    spacing = [b.t_ns - a.t_ns for a, b in zip(got[:5], got[1:5])]
    assert min(spacing) >= 0.99e9, spacing


def test_two_linked_routers_carry_a_subscription_across(procs, tmp_path):
    """CIM router <-> station router: publisher on one, subscriber on the other."""
    _, station = procs.router()
    _, cim = procs.router("--connect", station)
    out = tmp_path / "sub.json"
    sub = peer(procs, "sub", station, "--count", "100", "--out", str(out), name="station-sink")
    sub.wait_line("ready")
    peer(procs, "pub", cim, "--count", "100", "--wait-subscriber", "15", name="cim-source")
    sub.wait_line("done", timeout=30)
    assert json.loads(out.read_text())["seqs"] == list(range(100))


@pytest.mark.parametrize("args, reason", [
    (["--connect", "nonsense"], "bad --connect endpoint"),
    (["--unit", "a/b"], "unit must be"),
    (["--zenoh-config", "/no/such.json5"], "no such file"),
])
def test_bad_configuration_is_one_line_exit_2(procs, args, reason):
    proc = procs.start([PYTHON, PEER, "idle", *args])
    assert proc.wait(timeout=20) == 2
    assert len(proc.stderr_lines) == 1 and reason in proc.stderr_lines[0]


def test_router_bad_config_file(procs, tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'router', listen: { endpoints: 7 } }")
    proc = procs.module("services.router", "--config", str(bad), "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert proc.wait(timeout=20) == 2
    assert len(proc.stderr_lines) == 1 and "error" in proc.stderr_lines[0]


@pytest.mark.parametrize("args, reason", [
    (["--listen", "foo"], "bad --listen endpoint"),
    (["--connect", "tcp/nohost"], "expected tcp/HOST:PORT"),
    (["--bogus"], "unrecognized arguments"),
])
def test_router_bad_options_are_one_line(procs, args, reason):
    proc = procs.module("services.router", *args)
    assert proc.wait(timeout=20) == 2
    assert len(proc.stderr_lines) == 1 and reason in proc.stderr_lines[0]
    assert proc.stderr_lines[0].startswith("d2s2-router: error:")


def test_a_service_takes_its_router_prefix_and_unit_from_the_environment(procs, router, tmp_path):
    """compose.yaml configures every service through D2S2_CONNECT (DESIGN §3): a publisher given
    only the environment and a subscriber given only the command line (which wins over a
    different environment) meet on acme/x/u9. The publisher's first router does not answer: it
    starts on the second."""
    out = tmp_path / "sub.json"
    sub = procs.start([PYTHON, PEER, "sub", "--count", "20", "--out", str(out), "--name", "sink",
                       "--connect", router, "--prefix", "acme/x", "--unit", "u9"],
                      env={"D2S2_PREFIX": "other", "D2S2_UNIT": "nobody", "D2S2_CONNECT": "tcp/127.0.0.1:1"})
    sub.wait_line("ready")
    pub = procs.start([PYTHON, PEER, "pub", "--count", "20", "--wait-subscriber", "10", "--name", "source"],
                      env={"D2S2_CONNECT": f"tcp/127.0.0.1:1,{router}", "D2S2_PREFIX": "acme/x", "D2S2_UNIT": "u9"})
    sub.wait_line("done", timeout=30)
    assert json.loads(out.read_text())["seqs"] == list(range(20))
    assert pub.wait(timeout=20) == 0


def test_bus_options_command_line_then_environment_then_defaults():
    import argparse

    from services.common import ConfigError, add_bus_arguments, bus_config_from_args

    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    env = {"D2S2_CONNECT": "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447", "D2S2_PREFIX": "acme", "D2S2_UNIT": "u2"}
    bus = bus_config_from_args(parser.parse_args([]), env)
    assert (bus.connect, bus.prefix, bus.unit) == (("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"), "acme", "u2")
    bus = bus_config_from_args(parser.parse_args(["--connect", "tcp/127.0.0.1:9", "--unit", "u3"]), env)
    assert (bus.connect, bus.prefix, bus.unit) == (("tcp/127.0.0.1:9",), "acme", "u3")
    bus = bus_config_from_args(parser.parse_args([]), {})
    assert (bus.connect, bus.prefix, bus.unit) == (("tcp/127.0.0.1:7447",), "d2s2", "unit1")
    with pytest.raises(ConfigError):
        bus_config_from_args(parser.parse_args([]), {"D2S2_UNIT": "a/b"})
    # the credentials file too (a unit file's environment), the command line first
    creds = str(ROOT / "config" / "acl" / "client-unit1.json5")
    assert bus_config_from_args(parser.parse_args([]), {"D2S2_ZENOH_CONFIG": creds}).zenoh_config == creds
    other = str(ROOT / "config" / "acl" / "client-unit2.json5")
    assert bus_config_from_args(parser.parse_args(["--zenoh-config", other]),
                                {"D2S2_ZENOH_CONFIG": creds}).zenoh_config == other
    with pytest.raises(ConfigError, match="D2S2_ZENOH_CONFIG /no/such.json5: no such file"):
        bus_config_from_args(parser.parse_args([]), {"D2S2_ZENOH_CONFIG": "/no/such.json5"})


def test_services_carry_on_across_a_router_restart(procs, tmp_path):
    """DESIGN §11: a router that restarts is reconnected to. A publisher (loadgen, a walk in real
    time, stopped at the end) and the recorder stay up while their router is killed and started again on the same
    port, and what is published after the restart is recorded."""
    from bus_schema.mcap import iter_records
    from support import free_port

    port = free_port()
    router, endpoint = procs.router(port=port)
    out = tmp_path / "across.mcap"
    rec = procs.module("services.recorder", "-o", str(out), "--connect", endpoint)
    rec.wait_line("recorder: recording", timeout=20)
    gen = procs.module("simulator.loadgen", "--connect", endpoint, "--wait-for", "recorder", "--mode", "walk",
                       "--duration-s", "600", "--speedup", "1", "--no-raw")
    with open_session(BusConfig(connect=(endpoint,))) as session:
        seen = []
        sub = session.declare_subscriber(keys.sensor("d2s2", "unit1", "imu"), lambda s: seen.append(time.time_ns()))
        wait_for(lambda: len(seen) > 200, 30, what="samples through the first router")
        sub.undeclare()
    router.signal(signal.SIGKILL)
    router.wait(timeout=10)
    t_down = time.time_ns()
    time.sleep(2.0)
    router2, _ = procs.router(port=port)
    t_up = time.time_ns()
    with open_session(BusConfig(connect=(endpoint,))) as session:
        after = []
        sub = session.declare_subscriber(keys.sensor("d2s2", "unit1", "imu"), lambda s: after.append(1))
        wait_for(lambda: len(after) > 200, 30, what="samples through the restarted router")
        sub.undeclare()
        # and the recorder, back on its own schedule: a report it made a second after the restart, then
        # 400 more messages received, of every key it records (the loadgen goes on until it is stopped;
        # more than five in six of what it publishes are IMU samples)
        from bus_schema import Health, decode
        reports = []
        hsub = session.declare_subscriber(keys.health("d2s2", "unit1", "recorder"),
                                          lambda s: reports.append(decode(Health, s.payload.to_bytes())))
        first = wait_for(lambda: next((h for h in list(reports) if h.t_ns > t_up + 1_000_000_000), None), 60,
                         what="the recorder's health through the restarted router")
        wait_for(lambda: reports[-1].counters.get("received", 0) > first.counters.get("received", 0) + 400, 30,
                 what="400 messages received by the recorder after the restart")
        hsub.undeclare()
    gen.signal(signal.SIGTERM)
    assert gen.wait(timeout=20) == 0, gen.output
    rec.signal(signal.SIGTERM)
    assert rec.wait(timeout=20) == 0, rec.output
    received = [r.publish_time_ns for r in iter_records(out, topics=[keys.sensor("d2s2", "unit1", "imu")])]
    assert sum(t < t_down for t in received) > 200
    assert sum(t > t_up for t in received) > 200, "nothing recorded after the restart"


def test_a_zenoh_config_that_does_not_parse_is_one_line(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{mode: "client", bogus')
    proc = subprocess.run([PYTHON, PEER, "idle", "--zenoh-config", str(bad), "--connect", "tcp/127.0.0.1:1"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert f"config {bad}: line 1, column 8:" in lines[0], lines


def test_a_signal_that_lands_while_the_stop_event_is_locked_still_stops(tmp_path):
    """SIGTERM's handler runs in the main thread, which may hold the lock inside stop.wait() at
    that instant (re-acquired on waking): a handler that set the event itself would wait for that
    lock for ever. The handler is called here with the lock held, as that instant would."""
    script = tmp_path / "locked.py"
    script.write_text(
        "import signal, sys, threading\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from services.common import stop_on_signals\n"
        "stop = threading.Event()\n"
        "stop_on_signals(stop)\n"
        "with stop._cond:\n"                      # the main thread inside wait(), holding its lock
        "    signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)\n"
        "print('stopped' if stop.wait(10) else 'not stopped', flush=True)\n")
    proc = subprocess.run([PYTHON, str(script)], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0 and proc.stdout.strip() == "stopped", (proc.stdout, proc.stderr)


def test_a_router_config_with_a_negative_rate_is_one_line(tmp_path):
    conf = tmp_path / "neg.json5"
    conf.write_text('{downsampling: [{messages: ["put"], flows: ["egress"], '
                    'rules: [{key_expr: "d2s2/*/nav/fused", freq: -1.0}]}]}')
    proc = subprocess.run([PYTHON, "-m", "services.router", "--config", str(conf), "--listen",
                           f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "freq must be a rate >= 0" in lines[0], proc.stderr
