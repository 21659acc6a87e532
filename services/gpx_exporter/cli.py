"""``gpx-exporter``: GPX 1.1 (tracks gps, ins, fused, smoothed) from a recording or live from the bus.

::

    gpx-exporter IN.mcap -o OUT.gpx [--plot OUT.png] [--unit U] [--gap-s S]    (--unit: which unit of the file)
    gpx-exporter IN.mcap [SMOOTHED.mcap ...] --report OUT.html                  (the whole team: mission report)
    gpx-exporter --live -o OUT.gpx [--follow U ...] [--interval-s S] [bus options]

Live mode follows ``sensor/gps``, ``nav/fused`` and ``nav/ins`` of every unit
of the team (or of the ``--follow`` units) and keeps one valid GPX on disk,
each unit's tracks named ``"{unit} {track}"``: it is rewritten atomically
(temporary file, then ``os.replace``) every ``--interval-s`` while something
new arrived, and once more on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import math
import os
import queue
import time
from pathlib import Path

from bus_schema import codec, keys
from bus_schema.messages import Truth
from services.common import ArgumentParser, ConfigError, add_bus_arguments, bus_config_from_args, cli

from .build import DEFAULT_GAP_S, TrackSet, build_gpx, to_xml, warn_damaged

SERVICE = "gpx-exporter"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(
        prog="gpx-exporter", description="GPX 1.1 (tracks gps, ins, fused, smoothed) from a recording or live from the bus.",
        epilog="In file mode --unit picks the unit when the recording holds several; in live mode the whole team "
               "is followed (--follow to choose units; --unit is the exporter's own id on the bus). Errors are one "
               "line, exit status 2.")
    parser.add_argument("input", nargs="*", metavar="IN.mcap",
                        help="recording(s) to export, merged in t_ns order (not with --live)")
    parser.add_argument("-o", "--output", metavar="OUT.gpx", help="the GPX file (one unit)")
    parser.add_argument("--report", metavar="OUT.html",
                        help="a mission report for the whole team: one self-contained HTML page (file mode)")
    parser.add_argument("--plot", metavar="OUT.png", help="also draw the tracks (file mode)")
    parser.add_argument("--live", action="store_true", help="follow the bus instead of reading a file")
    parser.add_argument("--follow", action="append", default=[], metavar="U",
                        help="live: follow only this unit (repeatable; default every unit of the team)")
    parser.add_argument("--interval-s", type=float, default=2.0, metavar="S",
                        help="live: rewrite the GPX at most this often (default 2)")
    parser.add_argument("--gap-s", type=float, default=DEFAULT_GAP_S, metavar="S",
                        help=f"break a track segment at a gap longer than this (default {DEFAULT_GAP_S})")
    add_bus_arguments(parser)
    return parser.parse_args(argv)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` so a reader of ``path`` sees the old or the new file, never half of one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as out:
            out.write(text)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {path}: {exc.strerror or exc}") from None


# -- file mode --------------------------------------------------------------------------------------------------

class InputError(ConfigError):
    """Input the exporter cannot use; one line, exit 2."""


def _wanted(topic: str) -> tuple[str, str] | None:
    """(unit, what) for the topics the exporter reads, else None."""
    try:
        parsed = keys.parse(topic)
    except ValueError:
        return None
    if parsed.kind == "sensor" and parsed.name == "gps":
        return parsed.unit, "gps"
    if parsed.kind == "nav" and parsed.name in ("fused", "ins", "smoothed"):
        return parsed.unit, parsed.name
    if parsed.kind == "truth":
        return parsed.unit, "truth"
    return None


def _channels(path: Path) -> list[str]:
    """Topics of a recording (missing, empty, damaged, unfinished: a one-line RecordingError)."""
    from bus_schema.mcap import open_recording

    return [channel.topic for channel in open_recording(path).channels.values()]


def load(paths: list[Path], *, unit: str | None, gap_s: float):
    """Read one or more recordings (e.g. device-sim's and fusion offline's outputs) as one, in t_ns order,
    each message once (:func:`bus_schema.mcap.iter_merged`).

    Returns (TrackSet, truth points, unit, count of undecodable messages skipped).
    """
    from bus_schema.mcap import read_recording

    from .plot import TruthPoint

    by_unit: dict[str, dict[str, list[tuple[Path, str]]]] = {}
    for path in paths:
        for topic in _channels(path):
            what = _wanted(topic)
            if what is not None:
                by_unit.setdefault(what[0], {}).setdefault(what[1], []).append((path, topic))
    names = ", ".join(str(p) for p in paths)
    units = sorted(u for u, kinds in by_unit.items() if set(kinds) & {"gps", "fused", "ins", "smoothed"})
    if unit is None:
        if not units:
            raise InputError(f"{names}: no sensor/gps, nav/fused or nav/ins channel in the recording")
        if len(units) > 1:
            raise InputError(f"{names}: several units ({', '.join(units)}); choose one with --unit")
        unit = units[0]
    elif unit not in by_unit:
        raise InputError(f"{names}: no channel of unit {unit!r} (units: {', '.join(units) or 'none'})")
    files = list(dict.fromkeys(path for items in by_unit[unit].values() for path, _ in items))
    wanted = {topic for items in by_unit[unit].values() for _, topic in items}
    tracks = TrackSet(gap_s=gap_s)
    truth: list[TruthPoint] = []
    bad = 0
    damaged: dict = {}
    # across a step back of the CIM's clock the nav and the fixes repeat a stretch of time: read as
    # recorded, each stretch is a segment of its own (a track breaks where time goes back)
    stepped, records = read_recording(files, wanted, clock_topics=sorted(wanted), damaged=damaged)
    if stepped:
        print(f"gpx-exporter: the CIM's clock stepped back in {', '.join(map(str, stepped))}: read in the "
              f"order recorded, a new segment where time goes back")
    try:
        for record in records:
            try:
                msg = record.decode()
            except codec.MessageError:
                bad += 1
                continue
            if isinstance(msg, Truth):
                truth.append(TruthPoint(msg.t_ns, msg.lat_deg, msg.lon_deg, msg.gps))
            else:
                tracks.add(msg)
    except Exception as exc:
        raise InputError(f"{names}: damaged MCAP data ({type(exc).__name__}: {exc})") from None
    for path, skipped in damaged.items():
        warn_damaged(path, skipped)
    for name in tracks.settle():
        print(f"gpx-exporter: {names}: the re-run's {name} track is left out beside the unit's own "
              f"(export its file alone for the re-run)")
    return tracks, truth, unit, bad


def export_file(args: argparse.Namespace) -> int:
    paths = [Path(p) for p in args.input]
    names = ", ".join(str(p) for p in paths)
    out = Path(args.output)
    _check_output(out, paths, "-o")
    if args.plot:
        _check_output(Path(args.plot), [*paths, out], "--plot")
    tracks, truth, unit, bad = load(paths, unit=args.unit, gap_s=args.gap_s)
    if tracks.points == 0:
        raise InputError(f"{names}: no positions to export for unit {unit} "
                         f"({tracks.gps_messages} GPS messages, none with a fix)")
    gpx = build_gpx(tracks, unit=unit, source=" + ".join(p.name for p in paths))
    write_atomic(out, to_xml(gpx))
    parts = []
    for name, track in tracks.tracks.items():
        segs = track.nonempty_segments
        if segs:
            parts.append(f"{name}: {track.points} points in {len(segs)} segments")
    print(f"gpx-exporter: wrote {out} for {unit}: " + "; ".join(parts))
    if not tracks.nav_seen:
        print(f"gpx-exporter: {names} has no nav/fused or nav/ins channel: gps track only")
    if bad:
        print(f"gpx-exporter: skipped {bad} undecodable messages")
    if args.plot:
        from .plot import plot

        try:
            info = plot(tracks, Path(args.plot), truth=truth, unit=unit)
        except OSError as exc:
            raise ConfigError(f"cannot write {args.plot}: {exc.strerror or exc}") from None
        print(f"gpx-exporter: wrote {args.plot}: {info['outages']} GPS outages ({info['outage_source']}) "
              f"{info['outage_s']} s")
    return 0


def _check_output(out: Path, inputs: list[Path] = (), option: str = "-o") -> None:
    if not out.parent.exists():
        raise ConfigError(f"{out}: directory {out.parent} does not exist")
    if out.is_dir():
        raise ConfigError(f"{out}: is a directory")
    for path in inputs:
        try:
            same = out.resolve() == path.resolve() or (out.exists() and path.exists() and out.samefile(path))
        except OSError:
            same = False
        if same:
            raise ConfigError(f"{option} {out} is the input {path}; it would be overwritten")


def _check_seconds(option: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{option} must be a finite number above zero, got {value}")


# -- live mode --------------------------------------------------------------------------------------------------

def run_live(args: argparse.Namespace) -> int:
    from services.common import Service

    from .build import build_team_gpx

    bus = bus_config_from_args(args)
    out = Path(args.output)
    _check_output(out)
    for unit in args.follow:
        try:
            keys.nav(bus.prefix, unit, "fused")
        except ValueError as exc:
            raise ConfigError(f"--follow: {exc}") from None
    follow = set(args.follow)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    team: dict[str, TrackSet] = {}

    def add(msg) -> bool:
        if follow and msg.unit not in follow:
            return False
        tracks = team.get(msg.unit)
        if tracks is None:
            tracks = team[msg.unit] = TrackSet(gap_s=args.gap_s)
        return tracks.add(msg)

    def write() -> None:
        write_atomic(out, to_xml(build_team_gpx(team, source="live")))

    with Service(SERVICE, bus, rates=("messages_in",)) as svc:
        if follow:
            wanted = [key for unit in sorted(follow) for key in (
                keys.sensor(svc.prefix, unit, "gps"), keys.nav(svc.prefix, unit, "fused"), keys.nav(svc.prefix, unit, "ins"))]
        else:
            wanted = [keys.team(svc.prefix, what) for what in ("sensor/gps", "nav/fused", "nav/ins")]
        for key in wanted:
            # tracks are filed by unit: one whose body names another unit than its key is dropped (bad_unit)
            svc.subscriber(key, callback=inbox.put, check_unit=True)
        write()
        svc.counters.set("writes", 1)
        whom = ", ".join(sorted(follow)) if follow else "the team"
        print(f"gpx-exporter: following {whom} ({keys.team(svc.prefix, '{sensor/gps,nav/fused,nav/ins}')}) "
              f"into {out}", flush=True)
        last_write = time.monotonic()
        changed = False
        while not svc.stopping:
            try:
                item = inbox.get(timeout=0.2)
                changed |= add(item.msg)
                while True:
                    changed |= add(inbox.get_nowait().msg)
            except queue.Empty:
                pass
            if changed and time.monotonic() - last_write >= args.interval_s:
                write()
                svc.counters.inc("writes")
                svc.counters.set("points", sum(t.points for t in team.values()))
                svc.counters.set("units", len(team))
                last_write = time.monotonic()
                changed = False
        while True:
            try:
                add(inbox.get_nowait().msg)
            except queue.Empty:
                break
        write()
    print(f"gpx-exporter: wrote {out}: {len(team)} units, {sum(t.points for t in team.values())} points", flush=True)
    return 0


@cli
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    _check_seconds("--gap-s", args.gap_s)
    _check_seconds("--interval-s", args.interval_s)
    if args.live:
        if args.input:
            raise ConfigError("--live takes no input file")
        if args.plot or args.report:
            raise ConfigError("--plot and --report are for file mode (draw them from the recording afterwards)")
        return run_live(args)
    if not args.input:
        raise ConfigError("an input IN.mcap is needed (or --live)")
    if args.report:
        return report_file(args)
    if not args.output:
        raise ConfigError("-o OUT.gpx is needed (or --report OUT.html)")
    return export_file(args)


def report_file(args: argparse.Namespace) -> int:
    from .report import write_report

    paths = [Path(p) for p in args.input]
    out = Path(args.report)
    _check_output(out, paths, "--report")
    for path in paths:
        _channels(path)            # missing, empty, damaged: one line
    try:
        info = write_report(paths, out)
    except ValueError as exc:
        raise InputError(f"{', '.join(map(str, paths))}: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(f"gpx-exporter: wrote {out}: mission report of {len(info['units'])} units "
          f"({', '.join(info['units'])}), {info['bytes'] / 1e3:.0f} kB")
    if args.output:
        return export_file(args)
    return 0


