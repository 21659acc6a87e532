"""``pass-monitor``: the man-down (PASS) alarm on the CIM, from the chest IMU, independent of fusion.

Watches ``{prefix}/{unit}/sensor/imu`` and publishes ``{prefix}/{unit}/alert``
(Alert: pre-alarm after 20 s without motion, alarm after 30 s, manual,
cleared) with the unit's last fused position from ``nav/fused`` (nil when
fusion has given none: the alarm does not wait for it). Answers a query on
that key with the newest alert (a station that starts late sees an alarm at
once). Takes ``clear`` and ``manual`` commands on ``{prefix}/{unit}/alert/cmd``,
ignoring (counting as ``cmd_stale``) a clear stamped more than 10 s ago; a manual alarm
is raised however old its stamp.

    pass-monitor [--pre-alarm-s 20] [--alarm-s 30] ...        the monitor
    pass-monitor --clear [--reason TEXT]                       send a clear, print the answer
    pass-monitor --manual [--reason TEXT]                      raise a manual alarm
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from dataclasses import dataclass

import zenoh

from bus_schema import Alert, AlertCommand, codec, keys
from services.common import (ArgumentParser, BusConfig, ConfigError, Service, add_bus_arguments,
                             bus_config_from_args, cli, open_session_within)
from services.common.service import Counters, Publisher, Subscriber

from .detector import PassConfig, PassMonitor

IMU_SILENT_S = 3.0      # no IMU sample for this long: the monitor cannot judge motion (health error)
CMD_MAX_AGE_S = 10.0    # a clear stamped longer ago is not obeyed (a replayed recording's clear)


@dataclass(frozen=True)
class MonitorArgs:
    bus: BusConfig
    pass_cfg: PassConfig
    command: str | None      # "clear" | "manual" | None (run the monitor)
    reason: str
    wait_s: float


def parse_args(argv) -> MonitorArgs:
    parser = ArgumentParser(prog="pass-monitor", description=__doc__.splitlines()[0])
    d = PassConfig()
    parser.add_argument("--pre-alarm-s", type=float, default=d.pre_alarm_s, metavar="S",
                        help=f"seconds without motion before the pre-alarm (default {d.pre_alarm_s:g})")
    parser.add_argument("--alarm-s", type=float, default=d.alarm_s, metavar="S",
                        help=f"seconds without motion before the alarm (default {d.alarm_s:g})")
    parser.add_argument("--motion-accel", type=float, default=d.accel_std_mps2, metavar="M/S2",
                        help=f"motion: std of the specific force's magnitude over 1 s above this (default {d.accel_std_mps2:g})")
    parser.add_argument("--motion-gyro", type=float, default=d.gyro_std_radps, metavar="RAD/S",
                        help=f"motion: angular rate about its 1 s mean above this (default {d.gyro_std_radps:g})")
    parser.add_argument("--motion-tilt", type=float, default=d.tilt_deg, metavar="DEG",
                        help=f"motion: gravity turned in the body by more than this since the last stop (default {d.tilt_deg:g})")
    parser.add_argument("--repeat-s", type=float, default=d.repeat_s, metavar="S",
                        help=f"repeat an active alert this often, IMU samples or not (default {d.repeat_s:g})")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--clear", action="store_true", help="send a clear to the unit's monitor and print its answer")
    mode.add_argument("--manual", action="store_true", help="raise a manual alarm on the unit's monitor")
    parser.add_argument("--reason", default="", help="with --clear/--manual: words kept in the alert")
    parser.add_argument("--wait", type=float, default=5.0, metavar="S",
                        help="with --clear/--manual: wait this long for the monitor's answer (default 5)")
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    try:
        pass_cfg = PassConfig(pre_alarm_s=args.pre_alarm_s, alarm_s=args.alarm_s, accel_std_mps2=args.motion_accel,
                              gyro_std_radps=args.motion_gyro, tilt_deg=args.motion_tilt, repeat_s=args.repeat_s)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not (math.isfinite(args.wait) and args.wait > 0):
        raise ConfigError(f"--wait must be a finite number of seconds above zero, got {args.wait}")
    return MonitorArgs(bus=bus_config_from_args(args), pass_cfg=pass_cfg,
                       command="clear" if args.clear else "manual" if args.manual else None,
                       reason=args.reason, wait_s=args.wait)


class _LastFix:
    """The unit's last fused position (from fusion's delivery thread, read by the loop)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.value: tuple[float | None, float | None, float | None] = (None, None, None)

    def on_nav(self, item) -> None:
        nav = item.msg
        if nav.lat_deg is not None and nav.lon_deg is not None:
            with self._lock:
                self.value = (nav.lat_deg, nav.lon_deg, nav.h_m)

    def get(self):
        with self._lock:
            return self.value


def run_monitor(a: MonitorArgs) -> int:
    monitor = PassMonitor(a.pass_cfg)
    last_fix = _LastFix()
    with Service("pass-monitor", a.bus) as svc:
        imu = svc.subscriber(keys.sensor(svc.prefix, svc.unit, "imu"), maxsize=10_000)
        cmds = svc.subscriber(keys.alert_cmd(svc.prefix, svc.unit))
        svc.subscriber(keys.nav(svc.prefix, svc.unit, "fused"), callback=last_fix.on_nav)
        # alerts go first: real-time priority, express (not batched); the CIM router keeps that priority
        # across the radio (config/router-cim.json5)
        out = svc.publisher(keys.alert(svc.prefix, svc.unit), Alert, priority=zenoh.Priority.REAL_TIME,
                            express=True)
        last_imu = [time.monotonic()]
        newest: dict = {"data": None}          # the newest alert as sent, for a station that asks

        def on_query(query: zenoh.Query) -> None:
            data = newest["data"]
            if data is not None:
                query.reply(keys.alert(svc.prefix, svc.unit), data)

        queryable = svc.session.declare_queryable(keys.alert(svc.prefix, svc.unit), on_query)

        def status():
            silent = time.monotonic() - last_imu[0]
            if silent > IMU_SILENT_S:
                return "error", f"no IMU sample for {silent:.0f} s: motion cannot be judged"
            if monitor.state != "ok":
                return "degraded", f"{monitor.state}: {monitor.reason}"
            return "ok", "watching for motion"

        svc.status_fn = status
        print(f"pass-monitor: watching {imu.keyexpr} for motion (pre-alarm {a.pass_cfg.pre_alarm_s:g} s, "
              f"alarm {a.pass_cfg.alarm_s:g} s) -> {out.key}", flush=True)
        while not svc.stopping:
            first = imu.get(timeout=0.2)
            if first is not None:
                for item in itertools.chain((first,), imu.drain()):
                    msg = item.msg
                    # the monotonic clock tells a step of the CIM's clock from a pause of the IMU
                    monitor.on_imu(msg.t_ns, msg.accel_mps2, msg.gyro_radps, mono_ns=time.monotonic_ns())
                    svc.counters.inc("imu_in")
                last_imu[0] = time.monotonic()
                svc.counters.set("clock_steps", monitor.clock_steps)
            for cmd in cmds.drain():
                c = cmd.msg
                age_s = (time.time_ns() - c.t_ns) / 1e9
                if age_s > CMD_MAX_AGE_S and c.command == "clear":
                    # a recording replayed onto the live bus must not end a real alarm
                    svc.counters.inc("cmd_stale")
                    print(f"pass-monitor {svc.unit}: ignored a clear command {age_s:.0f} s old", flush=True)
                    continue
                if age_s > CMD_MAX_AGE_S:
                    # an alarm is raised however old its command looks: a sender whose clock is behind
                    # the CIM's must not have its alarm lost (a false alarm is the lesser harm)
                    print(f"pass-monitor {svc.unit}: obeyed a manual command {age_s:.0f} s old "
                          "(its sender's clock and this one disagree)", flush=True)
                svc.counters.inc(f"cmd_{c.command}")
                who = c.src.rsplit("-", 1)[0] if c.src else ""
                # stamped now on the host clock: the newest sample may be long ago, or none may have come
                if c.command == "clear":
                    monitor.clear(who, t_ns=time.time_ns())
                else:
                    monitor.manual(c.reason or f"manual alarm from {who}", t_ns=time.time_ns())
            monitor.tick(time.time_ns())    # repeats go on while the IMU is silent (a panic button then)
            for ev in monitor.take():
                lat, lon, h = last_fix.get()
                msg = out.put(t_ns=ev.t_ns, kind=ev.kind, reason=ev.reason, lat_deg=lat, lon_deg=lon, h_m=h)
                newest["data"] = codec.encode(msg)
                svc.counters.inc(f"alert_{ev.kind}")
                print(f"pass-monitor {svc.unit}: {ev.kind} ({ev.reason})", flush=True)
        queryable.undeclare()
    return 0


def send_command(a: MonitorArgs) -> int:
    """Publish one AlertCommand and print the monitor's answer (the Alert it publishes after it).

    Exit status 0 with the answer, 3 when no router (within ``--wait``) or no monitor answered."""
    session = open_session_within(a.bus, a.wait_s)
    if session is None:
        print(f"pass-monitor: no router answered at {', '.join(a.bus.connect)} within {a.wait_s:g} s")
        return 3
    try:
        answers = Subscriber(session, keys.alert(a.bus.prefix, a.bus.unit), Counters())
        pub = Publisher(session, keys.alert_cmd(a.bus.prefix, a.bus.unit), AlertCommand, unit=a.bus.unit,
                        src=f"pass-monitor-cli-{int(time.time()) % 100000}", priority=zenoh.Priority.REAL_TIME)
        time.sleep(0.3)        # let the subscription reach the router before the command can be answered
        sent = time.time_ns()
        pub.put(t_ns=sent, command=a.command, reason=a.reason)
        deadline = time.monotonic() + a.wait_s
        while time.monotonic() < deadline:
            item = answers.get(timeout=0.1)
            if item is None or item.msg is None:
                continue
            alert = item.msg
            # the answer, not a repeat of the alert that was already on
            if a.command == "manual" and alert.kind not in ("manual", "alarm"):
                continue
            if a.command == "clear" and alert.kind != "cleared" and "held until" not in alert.reason:
                continue
            print(f"{a.bus.unit}: {alert.kind} ({alert.reason})")
            return 0
        print(f"pass-monitor: no monitor of unit {a.bus.unit!r} answered within {a.wait_s:g} s")
        return 3
    finally:
        session.close()


@cli
def main(argv=None) -> int:
    a = parse_args(argv)
    return send_command(a) if a.command else run_monitor(a)
