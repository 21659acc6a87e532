"""Scenario files: the walk, the GPS and magnetic conditions, and the device settings.

A scenario is a JSON file (see docs/simulator.md for the full format). The
shipped ones live in ``simulator/scenarios/NAME.json``; :func:`load` accepts a
shipped name or a path to any file. Loading validates everything and raises
:class:`ScenarioError` with a one-line reason naming the offending field
(``test9.json: walk[2].speed_mps: must be >= 0, got -1``).

All times in a scenario are seconds from the scenario start (``t_s``); the
absolute time of ``t_s = 0`` is ``start.utc``.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

GPS_CONDITIONS = ("good", "degraded", "absent")
SEGMENT_TYPES = ("walk", "stop", "stairs", "turn")
IMU_FORMATS = ("binary", "ascii")
DEFAULT_UTC = "2026-01-01T12:00:00Z"
MAX_DURATION_S = 6 * 3600.0
MIN_SEGMENT_S = 0.1


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line."""


@dataclass(frozen=True)
class Segment:
    """One piece of the walk. ``turn_deg`` is spread smoothly over the segment."""

    kind: str
    duration_s: float
    speed_mps: float = 0.0
    turn_deg: float = 0.0
    rise_m: float = 0.0


@dataclass(frozen=True)
class Gait:
    """Chest-worn unit motion per step, at ``reference_speed_mps`` (scaled with speed)."""

    step_hz: float = 1.9
    bob_m: float = 0.022
    sway_m: float = 0.02
    surge_m: float = 0.01
    pitch_deg: float = 1.0
    roll_deg: float = 1.5
    yaw_deg: float = 2.0
    mount_pitch_deg: float = 3.0
    mount_yaw_deg: float = 0.0          # the box's x axis off the walking direction (+ to the right)
    reference_speed_mps: float = 1.4


@dataclass(frozen=True)
class Window:
    start_s: float
    end_s: float
    kind: str = ""
    strength_ut: float = 0.0
    wavelength_m: float = 6.0


@dataclass(frozen=True)
class GpsErrorModel:
    """First-order Gauss-Markov position error per axis, plus the reported quality."""

    sigma_h_m: float
    sigma_v_m: float
    tau_s: float
    speed_sigma_mps: float
    hdop: tuple[float, float]
    num_sats: tuple[int, int]


@dataclass(frozen=True)
class GpsSettings:
    windows: tuple[Window, ...]
    good: GpsErrorModel
    degraded: GpsErrorModel
    blunder_rate_per_min: float = 4.0
    blunder_duration_s: tuple[float, float] = (3.0, 10.0)
    blunder_magnitude_m: tuple[float, float] = (25.0, 55.0)
    gst: bool = True
    talker: str = "GP"
    baud: int = 4800
    rate_hz: float = 1.0
    geoid_sep_m: float = 47.0
    latency_s: float = 0.08


@dataclass(frozen=True)
class Magnetic:
    declination_deg: float = 2.0
    inclination_deg: float = 67.0
    field_ut: float = 49.0
    disturbances: tuple[Window, ...] = ()


@dataclass(frozen=True)
class ImuSettings:
    rate_hz: float = 100.0
    format: str = "binary"
    accel_range_g: float = 1.5
    baud: int = 115200
    clock_ppm: float = 0.0
    drop_rate: float = 0.0
    counter_start: int = 0
    active: tuple[str, ...] = ("mag_x", "mag_y", "mag_z", "accel_x", "accel_y", "accel_z",
                               "gyro_x", "gyro_y", "gyro_z")
    errors: bool = True


@dataclass(frozen=True)
class CompassSettings:
    rate_hz: float = 10.0
    baud: int = 19200
    heading_sigma_deg: float = 0.4   # plus tilt noise through the dip: ~0.5 deg total at rest
    tilt_sigma_deg: float = 0.1


@dataclass(frozen=True)
class Temperature:
    start_c: float = 18.0
    end_c: float = 28.0
    tau_s: float = 300.0


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``duration_s`` is the walk's total unless the file shortens it."""

    name: str
    description: str
    lat_deg: float
    lon_deg: float
    h_m: float
    heading_deg: float
    utc: str
    start_ns: int
    segments: tuple[Segment, ...]
    duration_s: float
    gait: Gait
    gps: GpsSettings
    magnetic: Magnetic
    imu: ImuSettings
    compass: CompassSettings
    temperature: Temperature
    source: str = ""
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    def gps_condition(self, t_s: float) -> str:
        """GPS condition at scenario time ``t_s``; times outside every window are "absent"."""
        for w in self.gps.windows:
            if w.start_s <= t_s < w.end_s:
                return w.kind
        return "absent"


# --------------------------------------------------------------------------- validation helpers
_MISSING = object()


class _Obj:
    """Reads one JSON object, remembering the path for error messages and unknown keys."""

    def __init__(self, data, path: str):
        if not isinstance(data, dict):
            raise ScenarioError(f"{path or 'scenario'}: must be a JSON object")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def _where(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def get(self, key: str, kind, default=_MISSING, *, lo=None, hi=None, choices=None, lo_open=False):
        self.used.add(key)
        if key not in self.data:
            if default is _MISSING:
                raise ScenarioError(f"{self._where(key)}: missing")
            return default
        value = self.data[key]
        where = self._where(key)
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ScenarioError(f"{where}: must be a finite number, got {value!r}")
            value = float(value)
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ScenarioError(f"{where}: must be an integer, got {value!r}")
        elif kind is bool:
            if not isinstance(value, bool):
                raise ScenarioError(f"{where}: must be true or false, got {value!r}")
        elif kind == "names":
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ScenarioError(f"{where}: must be a list of names, got {value!r}")
            value = tuple(value)
        elif kind is str:
            if not isinstance(value, str):
                raise ScenarioError(f"{where}: must be a string, got {value!r}")
        elif kind == "pair":
            if (not isinstance(value, list) or len(value) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in value)
                    or value[0] > value[1]):
                raise ScenarioError(f"{where}: must be [low, high] numbers with low <= high, got {value!r}")
            value = (float(value[0]), float(value[1]))
            for v in value:
                self._range(where, v, lo, hi, lo_open)
            return value
        if choices is not None and value not in choices:
            raise ScenarioError(f"{where}: must be one of {list(choices)}, got {value!r}")
        if kind in (int, float):
            self._range(where, value, lo, hi, lo_open)
        return value

    @staticmethod
    def _range(where, value, lo, hi, lo_open):
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise ScenarioError(f"{where}: must be {'>' if lo_open else '>='} {lo}, got {value}")
        if hi is not None and value > hi:
            raise ScenarioError(f"{where}: must be <= {hi}, got {value}")

    def sub(self, key: str) -> "_Obj":
        self.used.add(key)
        return _Obj(self.data.get(key, {}), self._where(key))

    def items(self, key: str, required: bool = False) -> list["_Obj"]:
        self.used.add(key)
        value = self.data.get(key, _MISSING)
        if value is _MISSING:
            if required:
                raise ScenarioError(f"{self._where(key)}: missing")
            return []
        if not isinstance(value, list):
            raise ScenarioError(f"{self._where(key)}: must be a list")
        return [_Obj(item, f"{self._where(key)}[{i}]") for i, item in enumerate(value)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ScenarioError(f"{self.path or 'scenario'}: unknown key(s) {unknown}")


def _parse_utc(text: str) -> int:
    try:
        when = _dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ScenarioError(f"start.utc: not an ISO 8601 time: {text!r}") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=_dt.timezone.utc)
    epoch = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
    return ((when - epoch) // _dt.timedelta(microseconds=1)) * 1000


def _window(obj: _Obj, kinds=None) -> Window:
    start = obj.get("start_s", float, lo=0.0)
    end = obj.get("end_s", float, lo=0.0)
    if end <= start:
        raise ScenarioError(f"{obj.path}: end_s ({end}) must be after start_s ({start})")
    kind = obj.get("condition", str, choices=kinds) if kinds else ""
    strength = obj.get("strength_ut", float, 0.0, lo=0.0) if not kinds else 0.0
    wavelength = obj.get("wavelength_m", float, 6.0, lo=0.5) if not kinds else 6.0
    obj.done()
    return Window(start, end, kind, strength, wavelength)


def _gps_model(obj: _Obj, defaults: GpsErrorModel) -> GpsErrorModel:
    model = GpsErrorModel(
        sigma_h_m=obj.get("sigma_h_m", float, defaults.sigma_h_m, lo=0.0),
        sigma_v_m=obj.get("sigma_v_m", float, defaults.sigma_v_m, lo=0.0),
        tau_s=obj.get("tau_s", float, defaults.tau_s, lo=0.0, lo_open=True),
        speed_sigma_mps=obj.get("speed_sigma_mps", float, defaults.speed_sigma_mps, lo=0.0),
        hdop=obj.get("hdop", "pair", defaults.hdop, lo=0.5, hi=99.0),
        num_sats=tuple(int(v) for v in obj.get("num_sats", "pair", defaults.num_sats, lo=4, hi=24)),
    )
    obj.done()
    return model


GOOD_DEFAULT = GpsErrorModel(3.0, 5.0, 60.0, 0.08, (0.8, 1.4), (8, 11))
DEGRADED_DEFAULT = GpsErrorModel(6.0, 10.0, 30.0, 0.3, (2.0, 4.5), (4, 7))


def parse(data: dict, source: str = "") -> Scenario:
    """Validate a scenario given as parsed JSON; raises :class:`ScenarioError`."""
    top = _Obj(data, "")
    name = top.get("name", str)
    description = top.get("description", str, "")
    start = top.sub("start")
    lat = start.get("lat_deg", float, lo=-85.0, hi=85.0)
    lon = start.get("lon_deg", float, lo=-180.0, hi=180.0)
    h = start.get("h_m", float, 0.0, lo=-500.0, hi=9000.0)
    heading = start.get("heading_deg", float, 0.0, lo=-360.0, hi=360.0)
    utc = start.get("utc", str, DEFAULT_UTC)
    start.done()
    start_ns = _parse_utc(utc)

    segments = []
    for seg in top.items("walk", required=True):
        kind = seg.get("type", str, choices=SEGMENT_TYPES)
        # a segment shorter than a few IMU samples has no meaning, and a vanishing one divides by ~0
        duration = seg.get("duration_s", float, lo=MIN_SEGMENT_S, hi=MAX_DURATION_S)
        speed = seg.get("speed_mps", float, 1.3 if kind in ("walk",) else (0.5 if kind == "stairs" else 0.0),
                        lo=0.0, hi=3.0)
        if kind in ("stop", "turn") and speed != 0.0:
            raise ScenarioError(f"{seg.path}.speed_mps: a {kind} segment does not move")
        turn = seg.get("turn_deg", float, 0.0, lo=-720.0, hi=720.0)
        rise = seg.get("rise_m", float, 0.0, lo=-30.0, hi=30.0) if kind == "stairs" else 0.0
        seg.done()
        segments.append(Segment(kind, duration, speed, turn, rise))
    if not segments:
        raise ScenarioError("walk: needs at least one segment")
    walk_s = sum(s.duration_s for s in segments)
    if walk_s > MAX_DURATION_S:
        raise ScenarioError(f"walk: {walk_s:g} s in all, more than {MAX_DURATION_S:g} s")
    duration = top.get("duration_s", float, walk_s, lo=0.0, lo_open=True)
    duration = min(duration, walk_s)

    g = top.sub("gait")
    d = Gait()
    signed = {"mount_yaw_deg": 45.0}     # may be either side of zero, within this
    gait = Gait(**{f: g.get(f, float, getattr(d, f), lo=-signed.get(f, 0.0), hi=signed.get(f))
                   if f in signed else g.get(f, float, getattr(d, f), lo=0.0) for f in d.__dataclass_fields__})
    g.done()
    if not 1.0 <= gait.step_hz <= 3.0:
        raise ScenarioError(f"gait.step_hz: must be in 1..3 Hz, got {gait.step_hz}")
    if gait.reference_speed_mps <= 0:
        raise ScenarioError("gait.reference_speed_mps: must be > 0")

    gp = top.sub("gps")
    windows = tuple(_window(w, GPS_CONDITIONS) for w in gp.items("windows"))
    ordered = sorted(windows, key=lambda w: w.start_s)
    for a, b in zip(ordered, ordered[1:]):
        if b.start_s < a.end_s:
            raise ScenarioError(f"gps.windows: windows overlap at t = {b.start_s} s")
    bl = gp.sub("blunders")
    gps = GpsSettings(
        windows=tuple(ordered),
        good=_gps_model(gp.sub("good"), GOOD_DEFAULT),
        degraded=_gps_model(gp.sub("degraded"), DEGRADED_DEFAULT),
        blunder_rate_per_min=bl.get("rate_per_min", float, 4.0, lo=0.0, hi=60.0),
        blunder_duration_s=bl.get("duration_s", "pair", (3.0, 10.0), lo=1.0, hi=120.0),
        blunder_magnitude_m=bl.get("magnitude_m", "pair", (25.0, 55.0), lo=0.0, hi=1000.0),
        gst=gp.get("gst", bool, True),
        talker=gp.get("talker", str, "GP", choices=("GP", "GN", "GL", "GA", "BD", "GB")),
        baud=gp.get("baud", int, 4800, choices=(4800, 9600, 19200, 38400, 57600, 115200)),
        rate_hz=gp.get("rate_hz", float, 1.0, choices=(1.0,)),
        geoid_sep_m=gp.get("geoid_sep_m", float, 47.0, lo=-120.0, hi=120.0),
        latency_s=gp.get("latency_s", float, 0.08, lo=0.0, hi=0.5),
    )
    bl.done()
    gp.done()

    mg = top.sub("magnetic")
    magnetic = Magnetic(
        declination_deg=mg.get("declination_deg", float, 2.0, lo=-60.0, hi=60.0),
        inclination_deg=mg.get("inclination_deg", float, 67.0, lo=-89.0, hi=89.0),
        field_ut=mg.get("field_ut", float, 49.0, lo=20.0, hi=70.0),
        disturbances=tuple(_window(w) for w in mg.items("disturbances")),
    )
    mg.done()

    im = top.sub("imu")
    di = ImuSettings()
    imu = ImuSettings(
        rate_hz=im.get("rate_hz", float, di.rate_hz, lo=1.0, hi=300.0),
        format=im.get("format", str, di.format, choices=IMU_FORMATS),
        accel_range_g=im.get("accel_range_g", float, di.accel_range_g, choices=(1.5, 2.0, 4.0, 6.0)),
        baud=im.get("baud", int, di.baud, choices=(9600, 19200, 38400, 57600, 115200, 230400)),
        clock_ppm=im.get("clock_ppm", float, di.clock_ppm, lo=-5000.0, hi=5000.0),
        drop_rate=im.get("drop_rate", float, di.drop_rate, lo=0.0, hi=0.5),
        counter_start=im.get("counter_start", int, di.counter_start, lo=0, hi=65535),
        active=im.get("active", "names", di.active),
        errors=im.get("errors", bool, True),
    )
    im.done()
    from devices.sparkfun_6dof import Calibration, CalibrationError
    try:
        Calibration(accel_range_g=imu.accel_range_g, active=imu.active)
    except CalibrationError as exc:
        raise ScenarioError(f"imu.active: {exc}") from None
    if not all(c in imu.active for c in ("accel_x", "gyro_x")):
        raise ScenarioError("imu.active: the accelerometer and gyro channels must be active")
    bits_per_s = imu.baud / 10.0
    frame_bytes = 4 + 2 * len(imu.active) if imu.format == "binary" else 6 + 6 * (len(imu.active) + 1)
    if frame_bytes * imu.rate_hz > bits_per_s:
        raise ScenarioError(f"imu: {imu.rate_hz:g} Hz {imu.format} frames do not fit in {imu.baud} baud")

    cp = top.sub("compass")
    compass = CompassSettings(
        rate_hz=cp.get("rate_hz", float, 10.0, lo=0.1, hi=40.0),
        baud=cp.get("baud", int, 19200, choices=(4800, 9600, 19200, 38400, 57600, 115200)),
        heading_sigma_deg=cp.get("heading_sigma_deg", float, 0.4, lo=0.0, hi=10.0),
        tilt_sigma_deg=cp.get("tilt_sigma_deg", float, 0.1, lo=0.0, hi=10.0),
    )
    cp.done()
    if 80 * compass.rate_hz > compass.baud / 10.0:
        raise ScenarioError(f"compass: {compass.rate_hz:g} Hz sentences do not fit in {compass.baud} baud")

    tp = top.sub("temperature")
    temperature = Temperature(
        start_c=tp.get("start_c", float, 18.0, lo=-40.0, hi=85.0),
        end_c=tp.get("end_c", float, 28.0, lo=-40.0, hi=85.0),
        tau_s=tp.get("tau_s", float, 300.0, lo=0.0, lo_open=True),
    )
    tp.done()
    top.done()
    return Scenario(name=name, description=description, lat_deg=lat, lon_deg=lon, h_m=h, heading_deg=heading,
                    utc=utc, start_ns=start_ns, segments=tuple(segments), duration_s=duration, gait=gait,
                    gps=gps, magnetic=magnetic, imu=imu, compass=compass, temperature=temperature,
                    source=source, raw=data)


def names() -> list[str]:
    """Names of the shipped scenarios."""
    folder = resources.files("simulator") / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


def load(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name, or any scenario file by path."""
    text_name = str(name_or_path)
    if text_name.endswith(".json") or "/" in text_name:
        path = Path(text_name)
        label = path.name
        try:
            text = path.read_text()
        except OSError as exc:
            raise ScenarioError(f"scenario {text_name}: {exc.strerror or exc}") from None
    else:
        resource = resources.files("simulator") / "scenarios" / f"{text_name}.json"
        label = f"{text_name}.json"
        if not resource.is_file():
            raise ScenarioError(f"unknown scenario {text_name!r} (shipped: {', '.join(names())})")
        text = resource.read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{label}: bad JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    try:
        return parse(data, source=label)
    except ScenarioError as exc:
        raise ScenarioError(f"{label}: {exc}") from None
