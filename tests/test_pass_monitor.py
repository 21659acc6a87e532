"""pass-monitor: the man-down timers on a wearer's IMU (pure), on a real walk, and as a real process."""

from __future__ import annotations

import threading
import time

import pytest

from bus_schema import Alert, codec, keys
from services.common.bus import BusConfig, open_session
from services.pass_monitor.detector import NS, PassConfig, PassMonitor
from support import PYTHON, wait_for, wait_subscribed
from simulator.wearer import script_samples

pytestmark = pytest.mark.timeout(90)


def _run(script: str, monitor: PassMonitor | None = None, actions=None):
    """Feed a wearer script; ``actions`` maps a second of the script to a call on the monitor."""
    monitor = monitor or PassMonitor()
    actions = dict(actions or {})
    t0 = None
    for t, f, w in script_samples(script):
        t0 = t0 or t
        while actions and min(actions) <= (t - t0) / 1e9:
            actions.pop(min(actions))(monitor)
        monitor.on_imu(t, f, w)
        monitor.tick(t)                 # the service loop's clock, here the samples' own
    return [((e.t_ns - t0) / 1e9, e.kind, e.reason) for e in monitor.take()]


def test_standing_still_breathing_for_15_s_raises_nothing():
    assert _run("walk:5,stand:15,walk:5") == []


def test_lying_still_raises_the_pre_alarm_at_20_s_and_the_alarm_at_30_s():
    events = _run("walk:3,lie:32")
    kinds = [(round(t), k) for t, k, _ in events]
    assert kinds[0] == (23, "pre_alarm") and (33, "alarm") in kinds, events
    assert {k for _, k, _ in events} == {"pre_alarm", "alarm"}
    assert all(k == "pre_alarm" for t, k, _ in events if t < 33)       # repeated while active, nothing else


def test_walking_never_alarms():
    assert _run("walk:120") == []


def test_motion_ends_a_pre_alarm_by_itself():
    events = _run("walk:2,lie:25,walk:3,stand:10")
    assert [k for _, k, _ in events if k != "pre_alarm"] == ["cleared"]
    assert events[-1][1] == "cleared" and events[-1][2] == "motion" and 27 <= events[-1][0] <= 28.5


def test_an_alarm_stays_until_motion_and_a_clear_in_either_order():
    # a clear while the wearer is still motionless is held until motion
    events = _run("walk:2,lie:40,walk:5", actions={36: lambda m: m.clear("bft")})
    held = [e for e in events if "held" in e[2]]
    assert held and held[0][1] == "alarm" and 35.9 <= held[0][0] < 37
    cleared = [e for e in events if e[1] == "cleared"]
    assert len(cleared) == 1 and 42 <= cleared[0][0] <= 43.5 and "then motion" in cleared[0][2]
    # motion alone does not clear an alarm; the clear after it does
    events = _run("walk:2,lie:35,walk:10", actions={45: lambda m: m.clear("unit1")})
    assert [e[1] for e in events if e[1] == "cleared"] == ["cleared"]
    assert next(e for e in events if e[1] == "cleared")[0] >= 44.9
    assert [e[1] for e in events if 37 < e[0] < 44.9] and all(e[1] == "alarm" for e in events if 37 < e[0] < 44.9)


def test_manual_alarm_until_cleared_and_a_still_one_becomes_the_alarm():
    events = _run("walk:20", actions={5: lambda m: m.manual("trapped"), 12: lambda m: m.clear("unit1")})
    assert [(round(t), k) for t, k, _ in events] == [(5, "manual"), (10, "manual"), (12, "cleared")]
    assert events[0][2] == "trapped"
    events = _run("walk:5,lie:31", actions={4: lambda m: m.manual("")})
    assert events[0][1] == "manual" and events[-1][1] == "alarm" and round(events[-1][0]) == 35


def test_a_clear_with_nothing_to_clear_is_answered():
    events = _run("walk:5", actions={3: lambda m: m.clear("unit1")})
    assert [(k, r) for _, k, r in events] == [("cleared", "nothing to clear by unit1")]


def test_thresholds_are_options_and_checked():
    events = _run("walk:1,lie:5", PassMonitor(PassConfig(pre_alarm_s=2, alarm_s=4, repeat_s=10)))
    assert [(round(t), k) for t, k, _ in events] == [(3, "pre_alarm"), (5, "alarm")]
    with pytest.raises(ValueError, match="before the alarm"):
        PassConfig(pre_alarm_s=30, alarm_s=20)


def test_a_real_walk_raises_nothing():
    """The real walk (consumer MEMS IMU at 83 Hz, handheld, 134 s) never stops for 20 s."""
    import numpy as np

    from bench.realwalk import DATA, load_walk
    if not DATA.is_dir():
        pytest.skip(f"{DATA} not present")
    walk = load_walk()
    monitor = PassMonitor()
    for row in walk.imu:
        monitor.on_imu(int(row[0] * 1e9), row[1:4].tolist(), row[4:7].tolist())
    assert monitor.take() == []
    assert monitor.blocks > 120 and 0.5 < monitor.motion_blocks / monitor.blocks < 1.0
    assert np.isfinite(walk.imu).all()


class _Alerts:
    def __init__(self, session, unit="unit1"):
        self.items: list[Alert] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.alert("d2s2", unit), self._on)

    def _on(self, sample):
        with self.lock:
            self.items.append(codec.decode(Alert, sample.payload.to_bytes()))

    def kinds(self):
        with self.lock:
            return [a.kind for a in self.items]

    def first(self, kind):
        with self.lock:
            return next((a for a in self.items if a.kind == kind), None)


@pytest.mark.timeout(180)
def test_pass_monitor_process_alarm_clear_and_manual(procs, router):
    """Real router, real pass-monitor, a wearer publishing its IMU at 100 Hz: pre-alarm and alarm with the
    fused position, a clear from the command line held until the wearer moves, then a manual alarm."""
    monitor = procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router,
                           "--pre-alarm-s", "2", "--alarm-s", "4", "--repeat-s", "1"])
    with open_session(BusConfig(connect=(router,))) as session:
        alerts = _Alerts(session)
        wait_subscribed(session, [keys.sensor("d2s2", "unit1", "imu")], 20, "pass-monitor's IMU subscriber")
        wearer = procs.start([PYTHON, "-m", "simulator.wearer", "--connect", router, "--nav",
                              "--script", "walk:2,lie:25,walk:3,walk:30"])
        wearer.wait_line("ready", timeout=20)
        wait_for(lambda: alerts.first("alarm"), 15, what=f"an alarm: {alerts.kinds()} {monitor.output}")
        kinds = alerts.kinds()
        assert kinds.index("pre_alarm") < kinds.index("alarm")
        alarm = alerts.first("alarm")
        assert alarm.reason == "no motion for 4 s" and alarm.lat_deg is not None and alarm.unit == "unit1"
        # a station that asks gets the newest alert at once
        asked = [codec.decode(Alert, r.ok.payload.to_bytes()) for r in
                 session.get(keys.alert("d2s2", "unit1"), timeout=3.0) if r.ok is not None]
        assert [a.kind for a in asked] == ["alarm"]
        # the wearer is still lying (about 19 s after the alarm, room for a slow start of the command):
        # the clear is held, and the command line says so
        clear = procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router, "--clear", "--wait", "5"])
        assert clear.wait(timeout=15) == 0, clear.output
        assert "alarm" in clear.output and "held until the wearer moves" in clear.output
        wait_for(lambda: alerts.first("cleared"), 30, what=f"cleared after motion: {alerts.kinds()}")
        assert "then motion" in alerts.first("cleared").reason
        manual = procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router, "--manual",
                              "--reason", "trapped under debris"])
        assert manual.wait(timeout=15) == 0, manual.output
        assert "manual (trapped under debris)" in manual.output
    assert monitor.stop(timeout=10) == 0
    assert "pass-monitor unit1: alarm (no motion for 4 s)" in monitor.output


def test_a_manual_alarm_while_the_imu_is_silent_is_stamped_and_repeated():
    """No IMU sample at all (the reader is dead, the monitor restarted): the panic button must still go out
    with a time, and be repeated from the service's loop while it lasts."""
    monitor = PassMonitor(PassConfig(repeat_s=5))
    before = time.time_ns()
    monitor.manual("panic button")
    [event] = monitor.take()
    assert event.kind == "manual" and before <= event.t_ns <= time.time_ns()   # the host clock, not 0
    t0 = 1_800_000_000 * NS
    for t_s in range(0, 16):
        monitor.tick(t0 + t_s * NS)
    assert [((e.t_ns - t0) / NS, e.kind) for e in monitor.take()] == [(5.0, "manual"), (10.0, "manual"),
                                                                      (15.0, "manual")]
    monitor.clear("bft", t_ns=t0 + 16 * NS)
    assert [(e.t_ns, e.kind) for e in monitor.take()] == [(t0 + 16 * NS, "cleared")]
    for t_s in range(17, 40):
        monitor.tick(t0 + t_s * NS)
    assert monitor.take() == []                                                # nothing active: no repeat
    # a clock that goes back does not stop the repeats
    monitor.manual("again", t_ns=t0 + 40 * NS)
    monitor.tick(t0 + 40 * NS)
    monitor.tick(t0 - 600 * NS)
    assert [e.t_ns for e in monitor.take()][1:] == [t0 - 600 * NS]


@pytest.mark.timeout(120)
def test_pass_monitor_without_imu_repeats_a_manual_alarm(procs, router):
    """A real pass-monitor that never had an IMU sample: ``--manual`` is answered, stamped on the host
    clock, and repeated every --repeat-s (from the service loop, not from samples)."""
    procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router, "--repeat-s", "1"])
    with open_session(BusConfig(connect=(router,))) as session:
        alerts = _Alerts(session)
        wait_subscribed(session, [keys.alert_cmd("d2s2", "unit1")], 20, "pass-monitor's command subscriber")
        before = time.time_ns()
        manual = procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router, "--manual",
                              "--reason", "panic button"])
        assert manual.wait(timeout=15) == 0, manual.output
        wait_for(lambda: alerts.kinds().count("manual") >= 3, 20, what=f"three manual alerts: {alerts.kinds()}")
        with alerts.lock:
            manuals = [a for a in alerts.items if a.kind == "manual"]
        assert all(a.t_ns >= before and a.reason == "panic button" for a in manuals), manuals
        assert [a.seq for a in manuals] == sorted({a.seq for a in manuals})


@pytest.mark.timeout(120)
def test_pass_monitor_ignores_a_command_from_long_ago(procs, router):
    """A recording replayed onto the live bus carries its commands' old t_ns: an hour-old clear is
    ignored (counted, cmd_stale); a fresh one is obeyed as ever. A manual alarm is raised however
    old its stamp (its sender's clock may be behind)."""
    from bus_schema import AlertCommand, Health

    monitor = procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router])
    with open_session(BusConfig(connect=(router,))) as session:
        alerts = _Alerts(session)
        health = []
        session.declare_subscriber(keys.health("d2s2", "unit1", "pass-monitor"),
                                   lambda s: health.append(codec.decode(Health, s.payload.to_bytes())))
        wait_subscribed(session, [keys.alert_cmd("d2s2", "unit1")], 20, "pass-monitor's command subscriber")

        def command(seq, t_ns, what):
            return codec.encode(AlertCommand(v=1, unit="unit1", src="bft-replayed", seq=seq, t_ns=t_ns, command=what))

        session.put(keys.alert_cmd("d2s2", "unit1"), command(0, time.time_ns() - 3600 * NS, "clear"))
        wait_for(lambda: health and health[-1].counters.get("cmd_stale") == 1, 10,
                 what=f"cmd_stale in pass-monitor's health: {health[-1:]}")
        session.put(keys.alert_cmd("d2s2", "unit1"), command(1, time.time_ns(), "clear"))
        answer = wait_for(lambda: alerts.first("cleared"), 15, what=f"the answer to the clear: {alerts.kinds()}")
        assert answer.reason == "nothing to clear by bft" and alerts.kinds() == ["cleared"]
        session.put(keys.alert_cmd("d2s2", "unit1"), command(2, time.time_ns() - 3600 * NS, "manual"))
        wait_for(lambda: alerts.first("manual"), 15, what=f"the hour-old manual alarm: {alerts.kinds()}")
    assert monitor.stop(timeout=10) == 0
    assert monitor.stdout_lines[0] == ("pass-monitor: watching d2s2/unit1/sensor/imu for motion (pre-alarm 20 s, "
                                       "alarm 30 s) -> d2s2/unit1/alert")
    assert "ignored a clear command 3600 s old" in monitor.output
    assert "obeyed a manual command 3600 s old" in monitor.output


def test_pass_monitor_command_without_a_monitor_says_so(procs, router):
    cmd = procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router, "--clear", "--wait", "1"])
    assert cmd.wait(timeout=15) == 3
    assert "no monitor of unit 'unit1' answered" in cmd.output


def test_pass_monitor_bad_options_one_line():
    import subprocess
    for args, reason in ((["--pre-alarm-s", "40"], "before the alarm"),
                         (["--alarm-s", "inf"], "alarm_s must be a finite number"),   # would never raise the alarm
                         (["--repeat-s", "inf"], "repeat_s must be a finite number"),
                         (["--pre-alarm-s", "nan"], "pre_alarm_s must be a finite number"),
                         (["--clear", "--wait", "nan"], "--wait must be a finite number"),
                         (["--manual", "--wait", "inf"], "--wait must be a finite number")):
        r = subprocess.run([PYTHON, "-m", "services.pass_monitor", *args, "--connect", "tcp/127.0.0.1:1"],
                           capture_output=True, text=True, timeout=20)
        assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and reason in r.stderr, (args, r.stderr)


def test_a_station_that_starts_after_the_alarm_shows_it_at_once(procs, router, tmp_path):
    """The alarm is repeated only every 60 s here: bft, started after it, learns it by asking pass-monitor."""
    import json

    procs.start([PYTHON, "-m", "services.pass_monitor", "--connect", router, "--pre-alarm-s", "2", "--alarm-s", "3",
                 "--repeat-s", "60"])
    with open_session(BusConfig(connect=(router,))) as session:
        alerts = _Alerts(session)
        wait_subscribed(session, [keys.sensor("d2s2", "unit1", "imu")], 20, "pass-monitor's IMU subscriber")
        procs.start([PYTHON, "-m", "simulator.wearer", "--connect", router, "--nav", "--script", "walk:1,lie:40"])
        wait_for(lambda: alerts.first("alarm"), 20, what=f"the alarm: {alerts.kinds()}")
    snapshot = tmp_path / "team.json"
    procs.start([PYTHON, "-m", "services.bft", "--connect", router, "--unit", "station", "--snapshot", str(snapshot),
                 "--table-period", "0.3"])

    def alarm_shown():
        try:
            rows = json.loads(snapshot.read_text())
        except (OSError, ValueError):
            return None
        return next((r for r in rows if r["unit"] == "unit1" and r["alert"] and r["alert"]["kind"] == "alarm"), None)

    row = wait_for(alarm_shown, 15, what="the alarm in bft's table")
    assert row["alert"]["reason"] == "no motion for 3 s"


STILL = ([0.0, 0.0, -9.81], [0.0, 0.0, 0.0])


def _still_with_a_step(step_s: float, at_s: float, total_s: float, mono=True, rate_hz=100):
    """A motionless wearer whose CIM clock steps by ``step_s`` after ``at_s`` of real time: events as
    (real seconds, kind); the monitor is given the monotonic clock unless ``mono`` is False."""
    monitor, t0, events = PassMonitor(), 1_700_000_000 * NS, []
    for i in range(int(total_s * rate_hz)):
        real_ns = i * NS // rate_hz
        t_ns = t0 + real_ns + (int(step_s * NS) if real_ns >= at_s * NS else 0)
        monitor.on_imu(t_ns, *STILL, mono_ns=real_ns if mono else None)
        events += [(round(real_ns / NS, 2), e.kind) for e in monitor.take()]
    return events, monitor


def test_the_timers_survive_a_step_of_the_cims_clock():
    events, _ = _still_with_a_step(0, 10, 40)
    changes = [e for i, e in enumerate(events) if i == 0 or e[1] != events[i - 1][1]]
    assert changes == [(20.0, "pre_alarm"), (30.0, "alarm")]
    for step_s in (-600, -5, +3, +60, +3600):
        stepped, monitor = _still_with_a_step(step_s, 10, 40)
        assert stepped == events, step_s             # neither silenced for the step nor raised by it
        assert monitor.clock_steps == 1
    # without a monotonic clock a step is taken as no time at all: a few samples' time lost, no more
    stepped, _ = _still_with_a_step(-600, 10, 40, mono=False)
    alarm_s = next(t for t, k in stepped if k == "alarm")
    assert {k for _, k in stepped} == {"pre_alarm", "alarm"} and 30.0 <= alarm_s <= 30.1


def test_a_pause_of_the_imu_counts_as_time_still_when_the_real_time_is_known():
    monitor, t0 = PassMonitor(), 1_700_000_000 * NS
    for i in range(500):                                   # 5 s still
        monitor.on_imu(t0 + i * NS // 100, *STILL, mono_ns=i * NS // 100)
    monitor.on_imu(t0 + 40 * NS, *STILL, mono_ns=40 * NS)  # the IMU was silent 35 s: the wearer did not move
    monitor.on_imu(t0 + 40 * NS + NS // 100, *STILL, mono_ns=40 * NS + NS // 100)
    assert [e.kind for e in monitor.take()] == ["alarm"]


def test_pass_monitor_command_without_a_router_gives_up_after_its_wait():
    import subprocess

    r = subprocess.run([PYTHON, "-m", "services.pass_monitor", "--clear", "--connect", "tcp/127.0.0.1:1",
                        "--wait", "2"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and "no router answered at tcp/127.0.0.1:1 within 2 s" in r.stdout, (r.stdout, r.stderr)
