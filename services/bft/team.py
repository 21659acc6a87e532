"""Team picture for blue-force tracking: pure logic, no I/O.

Keeps, per unit, the latest fused NavState, whether its services are alive,
and how old the position is, and renders it as table rows, JSON for the web
map, and Cursor-on-Target events for TAK clients.
"""

from __future__ import annotations

import math
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone

from bus_schema import NavState

STALE_S = 5.0
UNKNOWN_COT = "9999999.0"  # CoT's value for an unknown height or error


@dataclass
class UnitView:
    unit: str
    nav: NavState | None = None
    t_recv_ns: int = 0
    alive: set[str] = field(default_factory=set)
    count: int = 0

    def age_s(self, now_ns: int) -> float | None:
        return None if self.nav is None else max(0.0, (now_ns - self.t_recv_ns) / 1e9)

    def horizontal_sigma_m(self) -> float | None:
        if self.nav is None:
            return None
        n, e, _ = self.nav.pos_std_ned_m
        return math.hypot(n, e)


class TeamPicture:
    """The station's view of every unit it hears.

    Fed from Zenoh's delivery threads (liveliness) and the service loop (nav),
    read by the web server's threads: every access holds one lock.
    """

    def __init__(self, own_unit: str | None = None):
        self.units: dict[str, UnitView] = {}
        self.own_unit = own_unit          # the station's own id (--unit station): not a member of the team
        self._lock = threading.Lock()

    def _unit(self, unit: str) -> UnitView:
        return self.units.setdefault(unit, UnitView(unit))

    def on_nav(self, nav: NavState, t_recv_ns: int) -> None:
        with self._lock:
            view = self._unit(nav.unit)
            if view.nav is not None and nav.t_ns < view.nav.t_ns:
                return  # late duplicate from a replay or a reconnect: keep the newest
            view.nav, view.t_recv_ns = nav, t_recv_ns
            view.count += 1

    def on_alive(self, unit: str, service: str, present: bool) -> None:
        with self._lock:
            view = self._unit(unit)
            (view.alive.add if present else view.alive.discard)(service)

    def latest(self) -> list[NavState]:
        """The newest NavState of every unit that has a position."""
        with self._lock:
            return [v.nav for v in self.units.values() if v.nav is not None and v.nav.lat_deg is not None]

    def rows(self, now_ns: int) -> list[dict]:
        with self._lock:
            views = [(unit, self.units[unit], sorted(self.units[unit].alive)) for unit in sorted(self.units)
                     if not (unit == self.own_unit and self.units[unit].nav is None)]
        out = []
        for unit, view, alive in views:
            nav = view.nav
            age = view.age_s(now_ns)
            status = "no fix" if nav is None or nav.lat_deg is None else (
                "STALE" if age is not None and age > STALE_S else nav.mode)
            out.append({
                "unit": unit,
                "status": status,
                "lat_deg": None if nav is None else nav.lat_deg,
                "lon_deg": None if nav is None else nav.lon_deg,
                "h_m": None if nav is None else nav.h_m,
                "sigma_h_m": view.horizontal_sigma_m(),
                "mode": None if nav is None else nav.mode,
                "source": "gps" if nav is not None and nav.mode == "gps" else "dead reckoning",
                "speed_mps": None if nav is None else math.hypot(*nav.vel_ned_mps[:2]),
                "yaw_deg": None if nav is None else nav.yaw_deg,
                "dist_m": None if nav is None else nav.dist_m,
                "age_s": age,
                "services": alive,
                "messages": view.count,
            })
        return out

    def table(self, now_ns: int) -> str:
        head = f"{'unit':10s} {'status':15s} {'lat':>11s} {'lon':>11s} {'±m':>6s} {'km/h':>5s} {'hdg':>4s} {'walked':>7s} {'age':>5s} services"
        lines = [head]
        for r in self.rows(now_ns):
            def f(value, fmt):
                return format(value, fmt) if value is not None else "-"
            lines.append(f"{r['unit']:10s} {r['status']:15s} {f(r['lat_deg'], '11.6f'):>11s} {f(r['lon_deg'], '11.6f'):>11s} "
                         f"{f(r['sigma_h_m'], '6.1f'):>6s} {f(None if r['speed_mps'] is None else r['speed_mps'] * 3.6, '5.1f'):>5s} "
                         f"{f(r['yaw_deg'] % 360 if r['yaw_deg'] is not None else None, '4.0f'):>4s} "
                         f"{f(r['dist_m'], '6.0f'):>6s}m {f(r['age_s'], '5.1f'):>5s} {','.join(r['services'])}")
        return "\n".join(lines)


def cot_event(nav: NavState, *, stale_s: float = 30.0, callsign: str | None = None) -> bytes:
    """A Cursor-on-Target event (MIL-STD-2525 friendly ground unit) for one NavState.

    ``ce`` and ``le`` are the circular and linear error at one sigma in metres,
    as CoT defines them; the how attribute says whether the position is GPS
    derived (``m-g``) or dead reckoned (``h-e``, estimated).
    """
    t = datetime.fromtimestamp(nav.t_ns / 1e9, tz=timezone.utc)
    iso = lambda d: d.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"  # noqa: E731
    n, e, d = nav.pos_std_ned_m
    event = ET.Element("event", {
        "version": "2.0", "uid": f"d2s2-{nav.unit}", "type": "a-f-G-U-C",
        "how": "m-g" if nav.mode == "gps" else "h-e",
        "time": iso(t), "start": iso(t), "stale": iso(t + timedelta(seconds=stale_s)),
    })
    ET.SubElement(event, "point", {
        "lat": f"{nav.lat_deg:.7f}", "lon": f"{nav.lon_deg:.7f}", "hae": f"{nav.h_m:.1f}" if nav.h_m is not None else UNKNOWN_COT,
        "ce": f"{math.hypot(n, e):.1f}", "le": f"{d:.1f}" if nav.h_m is not None else UNKNOWN_COT,
    })
    detail = ET.SubElement(event, "detail")
    ET.SubElement(detail, "contact", {"callsign": callsign or nav.unit})
    ET.SubElement(detail, "track", {"course": f"{nav.yaw_deg % 360:.1f}",
                                    "speed": f"{math.hypot(*nav.vel_ned_mps[:2]):.2f}"})
    ET.SubElement(detail, "remarks").text = f"d2s2 {nav.mode}; walked {nav.dist_m:.0f} m"
    return ET.tostring(event, encoding="utf-8", xml_declaration=True)
