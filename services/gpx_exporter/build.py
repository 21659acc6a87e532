"""GPX 1.1 from bus messages: pure logic, no I/O, no Zenoh.

Tracks, one per source:

- ``gps``: ``sensor/gps`` fixes with ``fix > 0`` and a position;
- ``ins``: ``nav/ins`` (fusion with ``--aiding ins``, the thesis's INS track);
- ``fused``: ``nav/fused``;
- ``smoothed``: ``nav/smoothed`` (``fusion smooth``: the after-action track).

A track's segment is broken at a gap longer than ``gap_s`` between points
and, for nav tracks, when the filter goes back to ``initializing`` (its
points while initializing carry no meaningful position and are left out).
Every point has a time (the message's ``t_ns``) and an elevation when the
source gives one (never a made-up 0); speed
(m/s) and course (degrees from true north) go in a Garmin
TrackPointExtension v2 (namespace prefix ``gpxtpx``), which GPX 1.1 allows
under ``<extensions>`` (processContents="lax").

Elevations: GPS points use ``alt_msl_m``; nav points use ``h_m``
(ellipsoidal) minus the latest geoid separation the GPS reported, so the
three tracks share the same vertical datum (mean sea level) when the
receiver gives ``geoid_sep_m``; otherwise ellipsoidal height is written and
the metadata says so.
"""

from __future__ import annotations

import datetime as dt
import math
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import gpxpy
import gpxpy.gpx

from bus_schema.messages import RERUN_SRCS, GpsFix, Message, NavState

TPX_NS = "http://www.garmin.com/xmlschemas/TrackPointExtension/v2"
TPX_XSD = "https://www8.garmin.com/xmlschemas/TrackPointExtensionv2.xsd"
TRACK_NAMES = ("gps", "ins", "fused", "smoothed")
DEFAULT_GAP_S = 5.0


@dataclass(frozen=True)
class Point:
    t_ns: int
    lat_deg: float
    lon_deg: float
    ele_m: float | None
    speed_mps: float | None
    course_deg: float | None


@dataclass
class Track:
    """Points of one source, split into segments."""

    name: str
    gap_s: float = DEFAULT_GAP_S
    segments: list[list[Point]] = field(default_factory=list)
    _break: bool = True

    def add(self, point: Point) -> None:
        last = self.segments[-1][-1] if self.segments and self.segments[-1] else None
        if self._break or last is None or (point.t_ns - last.t_ns) / 1e9 > self.gap_s or point.t_ns < last.t_ns:
            if not self.segments or self.segments[-1]:
                self.segments.append([])
            self._break = False
        self.segments[-1].append(point)

    def break_segment(self) -> None:
        self._break = True

    @property
    def points(self) -> int:
        return sum(len(s) for s in self.segments)

    @property
    def nonempty_segments(self) -> list[list[Point]]:
        return [s for s in self.segments if s]


def nav_speed_course(vel_ned_mps) -> tuple[float, float]:
    """Horizontal speed (m/s) and course over ground (deg, [0, 360)) of a NED velocity."""
    v_n, v_e = vel_ned_mps[0], vel_ned_mps[1]
    return math.hypot(v_n, v_e), math.degrees(math.atan2(v_e, v_n)) % 360.0


class TrackSet:
    """Builds the tracks from messages fed in ``t_ns`` order (file or live bus)."""

    def __init__(self, gap_s: float = DEFAULT_GAP_S):
        self.tracks = {name: Track(name, gap_s) for name in TRACK_NAMES}
        self._rerun = {name: Track(name, gap_s) for name in ("fused", "ins")}   # a re-run's (see settle)
        self.units: set[str] = set()
        self.geoid_sep_m: float | None = None
        self.nav_seen = False
        self.gps_messages = 0
        self.first_t_ns: int | None = None
        self.last_t_ns: int | None = None
        self._mode: dict[str, str] = {}

    def add(self, msg: Message) -> bool:
        """Add one message; returns True if it made a point."""
        if isinstance(msg, GpsFix):
            self.gps_messages += 1
            return self._add_gps(msg)
        if isinstance(msg, NavState):
            self.nav_seen = True
            return self._add_nav(msg)
        return False

    def _stamp(self, msg: Message) -> None:
        self.units.add(msg.unit)
        self.first_t_ns = msg.t_ns if self.first_t_ns is None else min(self.first_t_ns, msg.t_ns)
        self.last_t_ns = msg.t_ns if self.last_t_ns is None else max(self.last_t_ns, msg.t_ns)

    def _add_gps(self, fix: GpsFix) -> bool:
        if fix.geoid_sep_m is not None:
            self.geoid_sep_m = fix.geoid_sep_m
        if fix.fix <= 0 or fix.lat_deg is None or fix.lon_deg is None:
            return False
        self._stamp(fix)
        self.tracks["gps"].add(Point(fix.t_ns, fix.lat_deg, fix.lon_deg, fix.alt_msl_m, fix.speed_mps,
                                     fix.course_deg))
        return True

    def settle(self) -> list[str]:
        """After the last message: the fused and ins tracks are the unit's own fusion's.

        A re-run of the recording (``fusion offline``'s output, or a smoothed file's forward
        run: ``RERUN_SRCS``) read beside it would interleave a second track with the first,
        so it stands in only where the recordings have no such track of their own. Returns
        the names of the re-run tracks left out for that.
        """
        left_out = []
        for name, rerun in self._rerun.items():
            if not rerun.points:
                continue
            if self.tracks[name].points:
                left_out.append(name)
            else:
                self.tracks[name] = rerun
        return left_out

    def _add_nav(self, nav: NavState) -> bool:
        rerun = nav.source in self._rerun and nav.src in RERUN_SRCS
        track = self._rerun[nav.source] if rerun else self.tracks[nav.source]
        mode_key = f"rerun-{nav.source}" if rerun else nav.source
        previous = self._mode.get(mode_key)
        self._mode[mode_key] = nav.mode
        if nav.mode == "initializing":
            if previous != "initializing":
                track.break_segment()
            return False
        if nav.lat_deg is None or nav.lon_deg is None:
            return False
        self._stamp(nav)
        ele = None
        if nav.h_m is not None:
            ele = nav.h_m - self.geoid_sep_m if self.geoid_sep_m is not None else nav.h_m
        speed, course = nav_speed_course(nav.vel_ned_mps)
        track.add(Point(nav.t_ns, nav.lat_deg, nav.lon_deg, ele, speed, course))
        return True

    @property
    def points(self) -> int:
        return sum(t.points for t in self.tracks.values())


def _time(t_ns: int) -> dt.datetime:
    return dt.datetime.fromtimestamp(t_ns // 1_000_000_000, tz=dt.timezone.utc).replace(
        microsecond=(t_ns % 1_000_000_000) // 1000)


def warn_damaged(path: Path, damaged: list) -> None:
    """One line on stderr for the damaged chunks of ``path`` that were skipped (the rest was read)."""
    if damaged:
        print(f"gpx-exporter: warning: {path}: skipped {len(damaged)} damaged chunks (the first at byte "
              f"{damaged[0][0]}: {damaged[0][1]}); `recorder recover` salvages what is left of them",
              file=sys.stderr)


def gpx_longitude(lon_deg: float) -> float:
    """``lon_deg`` in GPX's range, [-180, 180): the bus allows 180 itself (the antimeridian), GPX 1.1's
    ``longitudeType`` does not, and writes it as -180."""
    return lon_deg - 360.0 if lon_deg >= 180.0 else lon_deg


def _tpx(point: Point) -> ET.Element | None:
    if point.speed_mps is None and point.course_deg is None:
        return None
    ext = ET.Element(f"{{{TPX_NS}}}TrackPointExtension")
    # Order is fixed by the TrackPointExtension v2 schema: ... speed, course, bearing.
    if point.speed_mps is not None:
        ET.SubElement(ext, f"{{{TPX_NS}}}speed").text = f"{max(point.speed_mps, 0.0):.3f}"
    if point.course_deg is not None:
        # rounded first, then wrapped: 359.999 is 0.00, never 360.00 (the extension's range is [0, 360))
        ET.SubElement(ext, f"{{{TPX_NS}}}course").text = f"{round(point.course_deg % 360.0, 2) % 360.0:.2f}"
    return ext


def _new_gpx(name: str, description: str, keywords: str, first_t_ns: int | None) -> gpxpy.gpx.GPX:
    gpx = gpxpy.gpx.GPX()
    gpx.creator = "d2s2-nav gpx-exporter"
    gpx.nsmap["gpxtpx"] = TPX_NS
    gpx.schema_locations = ["http://www.topografix.com/GPX/1/1", "http://www.topografix.com/GPX/1/1/gpx.xsd",
                            TPX_NS, TPX_XSD]
    gpx.name, gpx.description, gpx.keywords = name, description, keywords
    if first_t_ns is not None:
        gpx.time = _time(first_t_ns)
    return gpx


def _add_tracks(gpx: gpxpy.gpx.GPX, tracks: TrackSet, unit: str, *, named_by_unit: bool) -> None:
    for name in TRACK_NAMES:
        track = tracks.tracks[name]
        segments = track.nonempty_segments
        if not segments:
            continue
        trk = gpxpy.gpx.GPXTrack(name=f"{unit} {name}" if named_by_unit else name)
        trk.type = name
        trk.description = f"{name} track of {unit}, {track.points} points in {len(segments)} segments"
        for segment in segments:
            seg = gpxpy.gpx.GPXTrackSegment()
            for p in segment:
                pt = gpxpy.gpx.GPXTrackPoint(latitude=p.lat_deg, longitude=gpx_longitude(p.lon_deg),
                                             elevation=p.ele_m, time=_time(p.t_ns))
                ext = _tpx(p)
                if ext is not None:
                    pt.extensions.append(ext)
                seg.points.append(pt)
            trk.segments.append(seg)
        gpx.tracks.append(trk)


def _datum(geoid_known: bool) -> str:
    return "mean sea level" if geoid_known else "ellipsoidal height for nav tracks"


TRACKS_TEXT = ("tracks gps (fixes with fix>0), ins (nav/ins), fused (nav/fused), smoothed (nav/smoothed); "
               "speed m/s and course deg (true) in gpxtpx:TrackPointExtension")


def build_gpx(tracks: TrackSet, *, unit: str | None = None, source: str = "") -> gpxpy.gpx.GPX:
    """The GPX document of one unit: metadata (unit, source, time span), then the non-empty tracks
    gps, ins, fused, smoothed."""
    unit = unit or ",".join(sorted(tracks.units)) or "unknown"
    gpx = _new_gpx(f"d2s2 {unit}", f"unit {unit}; {TRACKS_TEXT}; elevation {_datum(tracks.geoid_sep_m is not None)}"
                   + (f"; source {source}" if source else ""), f"d2s2, unit={unit}", tracks.first_t_ns)
    _add_tracks(gpx, tracks, unit, named_by_unit=False)
    return gpx


def build_team_gpx(team: dict[str, TrackSet], *, source: str = "") -> gpxpy.gpx.GPX:
    """The GPX document of a team: per unit (in unit order) its non-empty tracks, named
    ``"{unit} {track}"`` with the track (gps, ins, fused, smoothed) as the GPX ``type``."""
    units = sorted(team)
    firsts = [t.first_t_ns for t in team.values() if t.first_t_ns is not None]
    geoid = all(t.geoid_sep_m is not None for t in team.values() if t.points)
    gpx = _new_gpx("d2s2 team", f"units {', '.join(units) or 'none yet'}; per unit the {TRACKS_TEXT}; "
                   f"elevation {_datum(geoid and bool(firsts))}" + (f"; source {source}" if source else ""),
                   "d2s2, team, " + ", ".join(f"unit={u}" for u in units), min(firsts) if firsts else None)
    for unit in units:
        _add_tracks(gpx, team[unit], unit, named_by_unit=True)
    return gpx


def to_xml(gpx: gpxpy.gpx.GPX) -> str:
    return gpx.to_xml(version="1.1")
