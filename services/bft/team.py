"""Team picture for blue-force tracking: pure logic, no I/O.

Keeps, per unit, the newest fused position and a downsampled track of the
positions before it, the unit's man-down alert, whether its services are
alive, and when the station heard it; renders it as table rows and a feed
for the web map (Cursor-on-Target events: cot.py).

A unit's *state* is the age of its last position at the station (receipt
time): ``ok`` up to ``STALE_S``, ``stale`` after, ``lost`` after ``LOST_S``;
``no_fix`` while it has never had one. Its *alert* is its newest ``Alert``
message until a ``cleared`` one ends it.

*Newest* is the publisher's own order, never ``t_ns``: a message replaces
the one before when it has a later ``seq`` from the same ``src``, or comes
from another ``src`` (a restarted fusion or pass-monitor). A CIM's clock can
step (set from GPS at boot, or a glitch stamping one message an hour ahead);
comparing sample times across such a step froze the unit's position and
hid its alarms until the clock caught up.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from copy import copy
from dataclasses import dataclass, field
from typing import Mapping

from bus_schema import Alert, NavState

STALE_S = 5.0                   # no position for this long: greyed, "stale"
LOST_S = 60.0                   # ... and for this long: "lost"
TRACK_PERIOD_NS = 1_000_000_000  # at most one track point per second of sample time
TRACK_MAX_POINTS = 1800         # 30 min at one point per second
ACTIVE_ALERTS = ("alarm", "manual", "pre_alarm")
_ALERT_RANK = {"alarm": 0, "manual": 0, "pre_alarm": 1}  # rows: alarms first, then pre-alarms, then the rest
ALERT_WORDS = {"alarm": "ALARM", "manual": "MANUAL", "pre_alarm": "PRE-ALARM"}


@dataclass
class UnitView:
    """What the station knows of one unit.

    ``fix`` is the newest NavState with a position, ``nav`` the newest of all
    (it may be an ``initializing`` one without a position). ``track`` holds
    ``(t_ns, lat_deg, lon_deg)`` of earlier fixes, one per ``TRACK_PERIOD_NS``;
    ``track_n`` counts every point ever added, so that a point's number stays
    the same after older ones fall off. ``alert_since`` is the first message of
    the current alert kind (a repeated alarm keeps its start).
    """

    unit: str
    nav: NavState | None = None
    fix: NavState | None = None
    fix_t_recv_ns: int = 0
    track: deque = field(default_factory=lambda: deque(maxlen=TRACK_MAX_POINTS))
    track_n: int = 0
    alert: Alert | None = None
    alert_since: Alert | None = None
    alert_since_recv_ns: int = 0
    alive: frozenset[str] = frozenset()
    count: int = 0
    version: int = 0

    def age_s(self, now_ns: int) -> float | None:
        """Seconds since the station received the unit's last position (None: never had one)."""
        return None if self.fix is None else max(0.0, (now_ns - self.fix_t_recv_ns) / 1e9)

    def state(self, now_ns: int) -> str:
        age = self.age_s(now_ns)
        if age is None:
            return "no_fix"
        return "lost" if age > LOST_S else "stale" if age > STALE_S else "ok"

    def active_alert(self) -> Alert | None:
        return self.alert if self.alert is not None and self.alert.kind in ACTIVE_ALERTS else None

    def horizontal_sigma_m(self) -> float | None:
        if self.fix is None:
            return None
        n, e, _ = self.fix.pos_std_ned_m
        return math.hypot(n, e)

    def track_points(self, first: int = 0) -> tuple[int, list[list[float]]]:
        """Track points numbered ``first`` and on, as ``(number of the first one sent, [[lat_deg, lon_deg], ...])``."""
        oldest = self.track_n - len(self.track)
        start = max(first, oldest)
        points = [[lat, lon] for _, lat, lon in list(self.track)[start - oldest:]]
        return start, points


def is_newer(msg: NavState | Alert, last: NavState | Alert | None) -> bool:
    """Whether ``msg`` comes after ``last`` (the unit's newest of its kind so far).

    The same publisher's later ``seq`` (no clock step reorders it), or any
    message of another publisher: a restarted service starts again at 0 and
    its clock may be behind or ahead of the one before. A late duplicate or a
    nav/last reply older than what the station has is not newer.
    """
    return last is None or msg.src != last.src or msg.seq > last.seq


def _rank(view: UnitView) -> tuple[int, str]:
    alert = view.active_alert()
    return (_ALERT_RANK[alert.kind] if alert else 2, view.unit)


def _row(view: UnitView, now_ns: int) -> dict:
    fix, nav, alert = view.fix, view.nav, view.active_alert()
    return {
        "unit": view.unit,
        "alert": None if alert is None else {
            "kind": alert.kind, "reason": alert.reason, "t_ns": view.alert_since.t_ns,
            "lat_deg": alert.lat_deg, "lon_deg": alert.lon_deg,
            "age_s": max(0.0, (now_ns - view.alert_since_recv_ns) / 1e9),
        },
        "state": view.state(now_ns),
        "lat_deg": None if fix is None else fix.lat_deg,
        "lon_deg": None if fix is None else fix.lon_deg,
        "h_m": None if fix is None else fix.h_m,
        "t_ns": None if fix is None else fix.t_ns,
        "sigma_h_m": view.horizontal_sigma_m(),
        "mode": (fix or nav).mode if (fix or nav) else None,
        "source": "gps" if fix is not None and fix.mode == "gps" else "dead reckoning",
        "speed_mps": None if fix is None else math.hypot(*fix.vel_ned_mps[:2]),
        "yaw_deg": None if fix is None else fix.yaw_deg,
        "dist_m": None if fix is None else fix.dist_m,
        "age_s": view.age_s(now_ns),
        "services": sorted(view.alive),
        "messages": view.count,
    }


class TeamPicture:
    """The station's view of every unit it hears.

    Fed from Zenoh's delivery threads (liveliness, alerts, nav/last replies)
    and the service loop (nav), read by the web server's threads: every access
    holds one lock. ``version`` grows with every change, so that a reader can
    ask for what changed since it last looked (:meth:`feed`).
    """

    def __init__(self, own_unit: str | None = None):
        self.units: dict[str, UnitView] = {}
        self.own_unit = own_unit          # the station's own id (--unit station): not a member of the team
        self.origin: tuple[float, float] | None = None  # (lat_deg, lon_deg) of the first position ever heard
        self.version = 0
        self._lock = threading.Lock()

    def _changed(self, view: UnitView) -> None:
        self.version += 1
        view.version = self.version

    def _unit(self, unit: str) -> UnitView:
        return self.units.setdefault(unit, UnitView(unit))

    def on_nav(self, nav: NavState, t_recv_ns: int) -> None:
        with self._lock:
            view = self._unit(nav.unit)
            if not is_newer(nav, view.nav):
                return  # late or repeated (reconnect, a nav/last reply): keep the newest
            view.nav = nav
            view.count += 1
            if nav.lat_deg is not None and nav.lon_deg is not None:
                if self.origin is None:
                    self.origin = (nav.lat_deg, nav.lon_deg)
                # abs: after the unit's clock stepped back the track goes on, not after it caught up
                if not view.track or abs(nav.t_ns - view.track[-1][0]) >= TRACK_PERIOD_NS:
                    view.track.append((nav.t_ns, nav.lat_deg, nav.lon_deg))
                    view.track_n += 1
                view.fix, view.fix_t_recv_ns = nav, t_recv_ns
            self._changed(view)

    def on_alert(self, alert: Alert, t_recv_ns: int) -> None:
        """The unit's alert becomes ``alert`` unless it is older than the one in (:func:`is_newer`).

        Never judged by ``t_ns``: an alarm from a monitor whose clock is behind,
        or stamped before a message from a clock that ran ahead, is shown.
        """
        with self._lock:
            view = self._unit(alert.unit)
            if not is_newer(alert, view.alert):
                return  # an older message arriving late must not revive or end an alert
            if view.alert is None or view.alert.kind != alert.kind:
                view.alert_since, view.alert_since_recv_ns = alert, t_recv_ns
            view.alert = alert
            self._changed(view)

    def on_alive(self, unit: str, service: str, present: bool) -> None:
        with self._lock:
            view = self._unit(unit)
            alive = view.alive | {service} if present else view.alive - {service}
            if alive != view.alive:
                view.alive = alive
                self._changed(view)

    def latest(self) -> list[NavState]:
        """The newest NavState of every unit that has a position."""
        with self._lock:
            return [v.fix for v in self.units.values() if v.fix is not None]

    def alerts(self) -> dict[str, Alert]:
        """The newest Alert message of every unit that sent one (``cleared`` included)."""
        with self._lock:
            return {unit: v.alert for unit, v in self.units.items() if v.alert is not None}

    def _members(self) -> list[UnitView]:
        """The team's units, alarms first; called with the lock held."""
        views = [v for v in self.units.values()
                 if not (v.unit == self.own_unit and v.fix is None and v.alert is None)]
        return sorted(views, key=_rank)

    def rows(self, now_ns: int) -> list[dict]:
        """One row per unit: units with an alarm (or manual alarm) first, then pre-alarms, then by unit id."""
        with self._lock:
            views = [copy(v) for v in self._members()]  # fields are replaced, never mutated: a shallow copy holds
        return [_row(view, now_ns) for view in views]

    def feed(self, now_ns: int, since_version: int = 0, track_from: Mapping[str, int] | None = None) -> dict:
        """What changed after ``since_version``, for the web map.

        Returns ``{"version", "origin": [lat_deg, lon_deg] or None, "order": [unit, ...], "units": [...]}``,
        ``units`` holding the row of every unit changed since then plus
        ``track_from`` (number of its first point sent), ``track``
        (``[[lat_deg, lon_deg], ...]`` from point ``track_from[unit]`` on, all
        of it when absent) and ``track_n`` (the number of points ever added).
        ``feed(now)`` is the whole picture.
        """
        track_from = track_from or {}
        with self._lock:
            members = self._members()
            units = []
            for view in members:
                if view.version <= since_version:
                    continue
                first, points = view.track_points(track_from.get(view.unit, 0))
                units.append({**_row(view, now_ns), "track_from": first, "track": points, "track_n": view.track_n})
            return {"version": self.version, "origin": list(self.origin) if self.origin else None,
                    "order": [v.unit for v in members], "units": units}

    def table(self, now_ns: int) -> str:
        """The team as text, one line per unit, its alert in the first column."""
        def f(value, fmt):
            return format(value, fmt) if value is not None else "-"

        head = (f"{'ALERT':9s} {'unit':10s} {'state':6s} {'mode':14s} {'lat':>11s} {'lon':>11s} {'±m':>6s} "
                f"{'km/h':>5s} {'hdg':>4s} {'walked':>7s} {'age':>5s} services")
        lines = [head]
        for r in self.rows(now_ns):
            alert = ALERT_WORDS[r["alert"]["kind"]] if r["alert"] else ""
            state = r["state"].replace("_", " ")
            mode = (r["mode"] or "-").replace("_", " ")
            lines.append(f"{alert:9s} {r['unit']:10s} {state:6s} {mode:14s} {f(r['lat_deg'], '11.6f'):>11s} "
                         f"{f(r['lon_deg'], '11.6f'):>11s} {f(r['sigma_h_m'], '6.1f'):>6s} "
                         f"{f(None if r['speed_mps'] is None else r['speed_mps'] * 3.6, '5.1f'):>5s} "
                         f"{f(r['yaw_deg'] % 360 if r['yaw_deg'] is not None else None, '4.0f'):>4s} "
                         f"{f(r['dist_m'], '6.0f'):>6s}m {f(r['age_s'], '5.1f'):>5s} {','.join(r['services'])}")
        return "\n".join(lines)
