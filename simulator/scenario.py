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
import re
import sys
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal, Union

import msgspec
from msgspec import UNSET, UnsetType

GPS_CONDITIONS = ("good", "degraded", "absent")
SEGMENT_TYPES = ("walk", "stop", "stairs", "turn")
IMU_FORMATS = ("binary", "ascii")
DEFAULT_UTC = "2026-01-01T12:00:00Z"
MAX_DURATION_S = 6 * 3600.0
MIN_SEGMENT_S = 0.1
SEGMENT_SPEED_MPS = {"walk": 1.3, "stairs": 0.5}      # a segment's speed when the file gives none (others: 0)
ACCEL_RANGES_G = (1.5, 2.0, 4.0, 6.0)
GPS_RATES_HZ = (1.0, 2.0, 4.0, 5.0, 10.0)
GPS_EPOCH_BYTES = 360       # GGA, RMC, GSA, VTG and GST of one epoch, at most
GpsBaud = Literal[4800, 9600, 19200, 38400, 57600, 115200]
GPS_BAUDS = typing.get_args(GpsBaud)
_BIG = sys.float_info.max


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line."""


def _num(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    """A finite number in [lo, hi] ((lo, hi] with ``lo_open``); an open end is bounded by the largest float,
    which keeps NaN and the infinities out (JSON as Python reads it may hold them)."""
    low = {"gt": lo} if lo_open else {"ge": -_BIG if lo is None else lo}
    return Annotated[float, msgspec.Meta(**low, le=_BIG if hi is None else hi)]


class _Unset:
    """``_Unset[T]``: a field that may be left out of the file (then UNSET) but, when given, is a ``T``
    (null is not a value for it)."""

    def __class_getitem__(cls, tp):
        return Union[tp, UnsetType]


def _int(lo: int, hi: int):
    return Annotated[int, msgspec.Meta(ge=lo, le=hi)]


def _pair(lo: float, hi: float, kind=float):
    """[low, high], each in [lo, hi]; low <= high is checked by the section (:func:`_ordered`)."""
    item = _num(lo, hi) if kind is float else _int(lo, hi)
    return tuple[item, item]


def _ordered(name: str, pair: tuple) -> None:
    if pair[0] > pair[1]:
        raise ValueError(f"{name}: must be [low, high] numbers with low <= high, got {list(pair)}")


class _Section(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One object of a scenario file: its fields, their types, ranges and defaults, each stated once.

    ``__post_init__`` checks what one field's type cannot say; a ``ValueError("field: ...")``
    it raises is reported at that field's path.
    """


class Segment(_Section):
    """One piece of the walk. ``turn_deg`` is spread smoothly over the segment."""

    kind: Literal["walk", "stop", "stairs", "turn"] = msgspec.field(name="type")
    # a segment shorter than a few IMU samples has no meaning, and a vanishing one divides by ~0
    duration_s: _num(MIN_SEGMENT_S, MAX_DURATION_S)
    speed_mps: _Unset[_num(0.0, 3.0)] = UNSET       # not in the file: SEGMENT_SPEED_MPS
    turn_deg: _num(-720.0, 720.0) = 0.0
    rise_m: _Unset[_num(-30.0, 30.0)] = UNSET       # stairs only; 0 when not given

    def __post_init__(self):
        if self.speed_mps is UNSET:
            msgspec.structs.force_setattr(self, "speed_mps", SEGMENT_SPEED_MPS.get(self.kind, 0.0))
        elif self.kind in ("stop", "turn") and self.speed_mps != 0.0:
            raise ValueError(f"speed_mps: a {self.kind} segment does not move")
        if self.rise_m is UNSET:
            msgspec.structs.force_setattr(self, "rise_m", 0.0)
        elif self.kind != "stairs":
            raise ValueError("unknown key(s) ['rise_m']")


class Gait(_Section):
    """Chest-worn unit motion per step, at ``reference_speed_mps`` (scaled with speed)."""

    step_hz: _num(1.0, 3.0) = 1.9
    bob_m: _num(0.0) = 0.022
    sway_m: _num(0.0) = 0.02
    surge_m: _num(0.0) = 0.01
    pitch_deg: _num(0.0) = 1.0
    roll_deg: _num(0.0) = 1.5
    yaw_deg: _num(0.0) = 2.0
    mount_pitch_deg: _num(0.0) = 3.0
    mount_yaw_deg: _num(-45.0, 45.0) = 0.0          # the box's x axis off the walking direction (+ to the right)
    reference_speed_mps: _num(0.0, lo_open=True) = 1.4


class _Interval(_Section):
    start_s: _num(0.0)
    end_s: _num(0.0)

    def __post_init__(self):
        if self.end_s <= self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")


class GpsWindow(_Interval):
    """A time when the GPS condition is ``kind``."""

    kind: Literal["good", "degraded", "absent"] = msgspec.field(name="condition")


class Disturbance(_Interval):
    """A magnetic disturbance: a field of ``strength_ut`` varying over ``wavelength_m`` of walk."""

    strength_ut: _num(0.0) = 0.0
    wavelength_m: _num(0.5) = 6.0


class GpsErrorModel(_Section):
    """First-order Gauss-Markov position error per axis, plus the reported quality."""

    sigma_h_m: _num(0.0)
    sigma_v_m: _num(0.0)
    tau_s: _num(0.0, lo_open=True)
    speed_sigma_mps: _num(0.0)
    hdop: _pair(0.5, 99.0)
    num_sats: _pair(4, 24, int)

    def __post_init__(self):
        _ordered("hdop", self.hdop)
        _ordered("num_sats", self.num_sats)


def _with_defaults(cls: type[_Section], name: str, **defaults) -> type[_Section]:
    """``cls`` with these defaults: the fields and their checks are ``cls``'s, declared once."""
    fields = [(f.name, f.type, defaults[f.name]) for f in msgspec.structs.fields(cls)]
    return msgspec.defstruct(name, fields, bases=(cls,), module=__name__, frozen=True, kw_only=True)


GoodGps = _with_defaults(GpsErrorModel, "GoodGps", sigma_h_m=3.0, sigma_v_m=5.0, tau_s=60.0, speed_sigma_mps=0.08,
                         hdop=(0.8, 1.4), num_sats=(8, 11))
DegradedGps = _with_defaults(GpsErrorModel, "DegradedGps", sigma_h_m=6.0, sigma_v_m=10.0, tau_s=30.0,
                             speed_sigma_mps=0.3, hdop=(2.0, 4.5), num_sats=(4, 7))
GOOD_DEFAULT, DEGRADED_DEFAULT = GoodGps(), DegradedGps()


class Blunders(_Section):
    """GPS blunders inside degraded windows: how often, how long, how far."""

    rate_per_min: _num(0.0, 60.0) = 4.0
    duration_s: _pair(1.0, 120.0) = (3.0, 10.0)
    magnitude_m: _pair(0.0, 1000.0) = (25.0, 55.0)

    def __post_init__(self):
        _ordered("duration_s", self.duration_s)
        _ordered("magnitude_m", self.magnitude_m)


class GpsSettings(_Section):
    windows: tuple[GpsWindow, ...] = ()             # in time order once parsed
    good: GoodGps = GOOD_DEFAULT
    degraded: DegradedGps = DEGRADED_DEFAULT
    blunders: Blunders = Blunders()
    gst: bool = True
    talker: Literal["GP", "GN", "GL", "GA", "BD", "GB"] = "GP"
    baud: GpsBaud = 4800
    rate_hz: _num() = 1.0
    geoid_sep_m: _num(-120.0, 120.0) = 47.0
    latency_s: _num(0.0, 0.5) = 0.08
    # the receiver's velocity noise: white per fix (0), or correlated over this long (a navigation
    # filter smooths it; at 5-10 Hz consecutive fixes share most of it)
    speed_tau_s: _num(0.0, 10.0) = 0.0

    def __post_init__(self):
        if self.rate_hz not in GPS_RATES_HZ:
            raise ValueError(f"rate_hz: must be one of {list(GPS_RATES_HZ)}, got {self.rate_hz!r}")
        if GPS_EPOCH_BYTES * self.rate_hz > self.baud / 10.0:
            raise ValueError(f"{self.rate_hz:g} Hz epochs do not fit in {self.baud} baud")
        ordered = tuple(sorted(self.windows, key=lambda w: w.start_s))
        for a, b in zip(ordered, ordered[1:]):
            if b.start_s < a.end_s:
                raise ValueError(f"windows: windows overlap at t = {b.start_s} s")
        msgspec.structs.force_setattr(self, "windows", ordered)


class Magnetic(_Section):
    declination_deg: _num(-60.0, 60.0) = 2.0
    inclination_deg: _num(-89.0, 89.0) = 67.0
    field_ut: _num(20.0, 70.0) = 49.0
    disturbances: tuple[Disturbance, ...] = ()


class ImuSettings(_Section):
    rate_hz: _num(1.0, 300.0) = 100.0
    format: Literal["binary", "ascii"] = "binary"
    accel_range_g: _num() = 1.5
    baud: Literal[9600, 19200, 38400, 57600, 115200, 230400] = 115200
    clock_ppm: _num(-5000.0, 5000.0) = 0.0
    drop_rate: _num(0.0, 0.5) = 0.0
    counter_start: _int(0, 65535) = 0
    active: tuple[str, ...] = ("mag_x", "mag_y", "mag_z", "accel_x", "accel_y", "accel_z",
                               "gyro_x", "gyro_y", "gyro_z")
    errors: bool = True

    def __post_init__(self):
        if self.accel_range_g not in ACCEL_RANGES_G:
            raise ValueError(f"accel_range_g: must be one of {list(ACCEL_RANGES_G)}, got {self.accel_range_g!r}")


class CompassSettings(_Section):
    rate_hz: _num(0.1, 40.0) = 10.0
    baud: Literal[4800, 9600, 19200, 38400, 57600, 115200] = 19200
    heading_sigma_deg: _num(0.0, 10.0) = 0.4   # plus tilt noise through the dip: ~0.5 deg total at rest
    tilt_sigma_deg: _num(0.0, 10.0) = 0.1

    def __post_init__(self):
        if 80 * self.rate_hz > self.baud / 10.0:
            raise ValueError(f"{self.rate_hz:g} Hz sentences do not fit in {self.baud} baud")


class Temperature(_Section):
    start_c: _num(-40.0, 85.0) = 18.0
    end_c: _num(-40.0, 85.0) = 28.0
    tau_s: _num(0.0, lo_open=True) = 300.0


class Start(_Section):
    lat_deg: _num(-85.0, 85.0)
    lon_deg: _num(-180.0, 180.0)
    h_m: _num(-500.0, 9000.0) = 0.0
    heading_deg: _num(-360.0, 360.0) = 0.0
    utc: str = DEFAULT_UTC

    def __post_init__(self):
        _parse_utc(self.utc)


class ScenarioFile(_Section, kw_only=True):
    """The whole file, as written (see docs/simulator.md)."""

    name: str
    description: str = ""
    start: Start
    walk: tuple[Segment, ...]
    duration_s: _Unset[_num(0.0, lo_open=True)] = UNSET     # not in the file: the walk's
    gait: Gait = Gait()
    gps: GpsSettings = GpsSettings()
    magnetic: Magnetic = Magnetic()
    imu: ImuSettings = ImuSettings()
    compass: CompassSettings = CompassSettings()
    temperature: Temperature = Temperature()

    def __post_init__(self):
        if not self.walk:
            raise ValueError("walk: needs at least one segment")
        walk_s = sum(s.duration_s for s in self.walk)
        if walk_s > MAX_DURATION_S:
            raise ValueError(f"walk: {walk_s:g} s in all, more than {MAX_DURATION_S:g} s")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: the file's sections, the start flattened, times resolved.

    ``duration_s`` is the walk's total unless the file shortens it; ``start_ns``
    is ``start.utc`` in ns since the Unix epoch (a live run moves it to now).
    """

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


def _parse_utc(text: str) -> int:
    try:
        when = _dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"utc: not an ISO 8601 time: {text!r}") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=_dt.timezone.utc)
    epoch = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
    return ((when - epoch) // _dt.timedelta(microseconds=1)) * 1000


# --------------------------------------------------------------------------- msgspec's errors, said as a path
_AT = re.compile(r"(?P<problem>.*?)(?: - at `\$(?P<path>[^`]*)`)?", re.S)
_TOKEN = re.compile(r"\.?([A-Za-z_]\w*)|\[(\d+)\]")
_OWN = re.compile(r"(?P<field>[a-z_]+): (?P<rest>.*)", re.S)      # a __post_init__ ValueError("field: ...")
_WHAT = {"float": "a finite number", "int": "an integer", "bool": "true or false", "str": "a string"}


def _tokens(path: str) -> list[str | int]:
    return [name if name else int(index) for name, index in _TOKEN.findall(path)]


def _unwrap(tp):
    """The type under Annotated[...] and _Unset[...]."""
    while True:
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin is Annotated:
            tp = args[0]
        elif origin is Union and UnsetType in args:
            tp = next(a for a in args if a is not UnsetType)
        else:
            return tp


def _type_at(tokens: list[str | int]):
    """The declared type at a path of the file (ScenarioFile's fields down), or None."""
    tp = ScenarioFile
    for token in tokens:
        tp = _unwrap(tp)
        if isinstance(token, int):
            args = typing.get_args(tp)
            if typing.get_origin(tp) is not tuple or not args:
                return None
            tp = args[0] if args[-1] is Ellipsis else args[min(token, len(args) - 1)]
        else:
            fields = {f.encode_name: f.type for f in msgspec.structs.fields(tp)} if isinstance(tp, type) and \
                issubclass(tp, msgspec.Struct) else {}
            if token not in fields:
                return None
            tp = fields[token]
    return _unwrap(tp)


def _value_at(data, tokens: list[str | int]):
    for token in tokens:
        try:
            data = data[token]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def _explain(exc: msgspec.ValidationError, data) -> str:
    """msgspec's ValidationError as ``path: what is wrong, got value``."""
    match = _AT.fullmatch(str(exc))
    problem, path = match["problem"], (match["path"] or "").lstrip(".")
    tokens = _tokens(path)
    where = path or "scenario"
    missing = re.fullmatch(r"Object missing required field `(.*)`", problem, re.S)
    if missing:
        return f"{_join(path, missing[1])}: missing"
    if re.fullmatch(r"Object contains unknown field `.*`", problem, re.S):
        known = {f.encode_name for f in msgspec.structs.fields(_type_at(tokens))}
        return f"{where}: unknown key(s) {sorted(set(_value_at(data, tokens)) - known)}"
    own = _OWN.fullmatch(problem)
    if own:
        return f"{_join(path, own['field'])}: {own['rest']}"
    if not problem.startswith(("Expected", "Invalid")):
        return f"{where}: {problem}"                 # a section's own check about the whole section
    value, tp = _value_at(data, tokens), _type_at(tokens)
    bound = re.fullmatch(r"Expected `(?:float|int)` (>=|<=|>|<) (\S+)", problem)
    if bound and (abs(float(bound[2])) == _BIG or (isinstance(value, float) and not math.isfinite(value))):
        return f"{where}: must be a finite number, got {value!r}"
    if bound:
        return f"{where}: must be {bound[1]} {bound[2]}, got {value!r}"
    if problem.startswith("Invalid enum value"):
        return f"{where}: must be one of {list(typing.get_args(tp))}, got {value!r}"
    if typing.get_origin(tp) is tuple and typing.get_args(tp)[-1] is not Ellipsis:
        return f"{where}: must be [low, high] numbers with low <= high, got {value!r}"
    if problem.startswith("Expected `object"):
        return f"{where}: must be a JSON object"
    if problem.startswith("Expected `array"):
        return f"{where}: must be a list of names, got {value!r}" if tp == tuple[str, ...] else f"{where}: must be a list"
    expected = re.match(r"Expected `(\w+)", problem)
    return f"{where}: must be {_WHAT.get(expected[1], expected[1])}, got {value!r}"


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def parse(data: dict, source: str = "") -> Scenario:
    """Validate a scenario given as parsed JSON; raises :class:`ScenarioError`."""
    try:
        f = msgspec.convert(data, ScenarioFile)
    except msgspec.ValidationError as exc:
        raise ScenarioError(_explain(exc, data)) from None
    imu = f.imu
    from devices.sparkfun_6dof import Calibration, CalibrationError, frame_bytes_max
    try:
        Calibration(accel_range_g=imu.accel_range_g, active=imu.active)
    except CalibrationError as exc:
        raise ScenarioError(f"imu.active: {exc}") from None
    if not all(c in imu.active for c in ("accel_x", "gyro_x")):
        raise ScenarioError("imu.active: the accelerometer and gyro channels must be active")
    bits_per_s = imu.baud / 10.0
    frame_bytes = frame_bytes_max(imu.format, len(imu.active))
    if frame_bytes * imu.rate_hz > bits_per_s:
        raise ScenarioError(f"imu: {imu.rate_hz:g} Hz {imu.format} frames do not fit in {imu.baud} baud")

    walk_s = sum(s.duration_s for s in f.walk)
    return Scenario(name=f.name, description=f.description, lat_deg=f.start.lat_deg, lon_deg=f.start.lon_deg,
                    h_m=f.start.h_m, heading_deg=f.start.heading_deg, utc=f.start.utc,
                    start_ns=_parse_utc(f.start.utc), segments=f.walk,
                    duration_s=min(walk_s if f.duration_s is UNSET else f.duration_s, walk_s), gait=f.gait,
                    gps=f.gps, magnetic=f.magnetic, imu=imu, compass=f.compass, temperature=f.temperature,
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
