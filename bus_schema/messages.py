"""Message types of the d2s2 bus, schema v1.

Each type is declared once, as a ``msgspec.Struct``. That one declaration gives:

- encoding to msgpack (a map with string keys, no extension types);
- decoding with validation: a wrong type, a missing field or a vector of the
  wrong length raises :class:`bus_schema.codec.MessageError` naming the field;
- the JSON Schema stored by the recorder (:func:`bus_schema.codec.json_schema`).

Conventions (the public contract, see docs/bus.md):

- SI units; every field name carries its unit suffix (``_m``, ``_mps``,
  ``_mps2``, ``_radps``, ``_ut``, ``_c``, ``_ns``); angles on the bus are
  degrees and carry ``_deg``.
- Body frame x forward, y right, z down; navigation frame NED.
- A value the device did not send is ``nil`` (None), never 0.
- NaN and infinity are never valid: a value that is unknown is nil.
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal, Optional

import msgspec

SCHEMA_VERSION = 1
# the src of everything `fusion smooth` writes, its forward run's nav/fused and AidReports too: a
# file's, not a live publisher's (no per-start suffix), so readers can tell a re-run from the unit's fusion
SMOOTHER_SRC = "fusion-smooth"
# the src of `fusion offline`'s outputs, of the full filter and of the INS-only track
OFFLINE_SRC, OFFLINE_INS_SRC = "fusion-offline", "fusion-ins-offline"
# a re-run of a recording: read beside that recording, its nav is a second track of the same unit
RERUN_SRCS = frozenset({SMOOTHER_SRC, OFFLINE_SRC, OFFLINE_INS_SRC})

Vec3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
NonNegInt = Annotated[int, msgspec.Meta(ge=0)]


def _float_fields(cls: type) -> tuple[str, ...]:
    """Names of the fields of ``cls`` whose values are floats or float lists."""
    names = []
    for field in msgspec.structs.fields(cls):
        text = repr(field.type)
        if "float" in text:
            names.append(field.name)
    return tuple(names)


def _finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list):
        try:        # a flat list of numbers, the common case, in one C loop
            return all(map(math.isfinite, value))
        except TypeError:
            return all(_finite(item) for item in value)
    if isinstance(value, dict):
        return all(_finite(item) for item in value.values())
    return True


_FLOATS: dict[type, tuple[str, ...]] = {}


class Message(msgspec.Struct, kw_only=True):
    """Fields every message has.

    Attributes
    ----------
    v : int
        Schema version (1).
    unit : str
        Unit (wearer) id.
    src : str
        Publisher instance id: service name plus a random suffix per start.
    seq : int
        Per-publisher sequence 0, 1, 2, ...; a gap is a lost message.
    t_ns : int
        Time of the sample, ns since the Unix epoch, on the CIM's clock.
    """

    TYPE_NAME: ClassVar[str] = "Message"

    v: int
    unit: str
    src: str
    seq: NonNegInt
    t_ns: int

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls.TYPE_NAME = cls.__name__

    def __post_init__(self):
        # msgspec runs this on decode too, so a ValueError here becomes a
        # ValidationError that names the field.
        if self.v != SCHEMA_VERSION:
            raise ValueError(f"unknown schema version {self.v!r} in field `v`")
        floats = _FLOATS.get(type(self))
        if floats is None:
            floats = _FLOATS[type(self)] = _float_fields(type(self))
        for name in floats:
            if not _finite(getattr(self, name)):
                raise ValueError(f"non-finite value (NaN or infinity) in field `{name}`")


class ImuSample(Message, kw_only=True):
    """One IMU frame, converted to SI in the body frame.

    ``accel_mps2`` is specific force: at rest and level it is [0, 0, -9.8].
    ``raw`` holds the ADC counts exactly as received, in frame order
    (mag x y z, accel x y z, gyro x y z), active channels only.
    """

    t_rx_ns: int
    count: Annotated[int, msgspec.Meta(ge=0, le=65535)]
    accel_mps2: Vec3
    gyro_radps: Vec3
    mag_ut: Optional[Vec3]
    raw: Optional[list[int]]
    temp_c: Optional[float]


class CompassSample(Message, kw_only=True):
    """One tilt-compensated compass sentence. ``heading_deg`` is magnetic unless ``true_north``."""

    t_rx_ns: int
    heading_deg: Optional[float]
    true_north: bool
    pitch_deg: Optional[float]
    roll_deg: Optional[float]
    temp_c: Optional[float]
    mag_ut: Optional[Vec3]
    accel_mps2: Optional[Vec3]


class GpsFix(Message, kw_only=True):
    """One GPS fix assembled from the NMEA sentences of one epoch.

    ``fix`` is the GGA quality (0 none, 1 GPS, 2 DGPS, 4 RTK, 5 float RTK,
    6 estimated). ``pos_std_m`` is [north, east, down] from GST when present.
    """

    t_rx_ns: int
    t_utc_ns: Optional[int]
    fix: Annotated[int, msgspec.Meta(ge=0, le=9)]
    lat_deg: Optional[Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]]
    lon_deg: Optional[Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]]
    alt_msl_m: Optional[float]
    geoid_sep_m: Optional[float]
    num_sats: Optional[NonNegInt]
    hdop: Optional[float]
    speed_mps: Optional[float]
    course_deg: Optional[float]
    pos_std_m: Optional[Vec3]
    sentences: list[str]


class RawChunk(Message, kw_only=True):
    """Bytes exactly as read from a device port."""

    t_rx_ns: int
    device: Literal["imu", "compass", "gps"]
    data: bytes


class NavState(Message, kw_only=True):
    """Navigation solution of one fusion instance.

    Position on WGS-84 (``h_m`` ellipsoidal), velocity NED, attitude as
    roll/pitch/yaw of the body with yaw from true north. Standard deviations
    are the filter's own one-sigma estimates.
    """

    source: Literal["fused", "ins", "smoothed"]
    mode: Literal["initializing", "gps", "dead_reckoning", "stationary"]
    aiding: list[str]
    lat_deg: Optional[Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]]
    lon_deg: Optional[Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]]
    h_m: Optional[float]
    vel_ned_mps: Vec3
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    pos_std_ned_m: Vec3
    vel_std_ned_mps: Vec3
    att_std_deg: Vec3
    gyro_bias_radps: Vec3
    accel_bias_mps2: Vec3
    dist_m: float


class AidReport(Message, kw_only=True):
    """What one aiding source did at one update (PX4 EKF2's aid-source report).

    ``reason`` says why a refused sample was refused: ``gate`` (the innovation
    test), ``field`` (a compass sample whose field strength or dip departs from
    the reference: a disturbed field), ``disturbed`` (compass innovations that
    jump around), ``heading_unknown`` (a heading aid before the yaw is known);
    nil when the sample was fused. Added to v1 as an optional field: older
    messages without it decode with nil, older readers ignore it.
    """

    aid: str
    observation: list[float]
    innovation: list[float]
    innovation_var: list[float]
    test_ratio: float
    rejected: bool
    fused: bool
    reason: Optional[Literal["gate", "field", "disturbed", "heading_unknown"]] = None


class Health(Message, kw_only=True):
    """1 Hz health of one service."""

    service: str
    status: Literal["ok", "degraded", "error"]
    detail: str
    counters: dict[str, int]
    rates_hz: dict[str, float]


class DeviceInfo(Message, kw_only=True):
    """What a reader knows of its device: the model and how it is connected and configured.

    Published by the reader on ``device/{device}`` when it starts and then
    repeated (every 10 s once running), so a subscriber that joins late, like
    a recorder started after the readers, learns it; the facts do not change
    while the reader runs. A field that does not apply to the device or the
    mode is nil.

    Attributes
    ----------
    device : str
        ``imu`` | ``compass`` | ``gps``.
    model : str
        ``sparkfun-imu-6dof-v4``, ``oceanserver-os5000``, ``nmea-0183`` or
        ``gpsd`` (a gps-reader taking gpsd's reports).
    port : str or None
        The serial port as configured (anything ``serial_for_url`` accepts);
        nil in gpsd mode.
    baud : int or None
        Line rate of ``port``, bit/s; nil in gpsd mode.
    gpsd : str or None
        ``HOST:PORT`` of the gpsd, in gpsd mode.
    format : str or None
        IMU frames: ``binary`` | ``ascii``.
    calibration : str or None
        IMU: the calibration file, or ``default`` (the thesis's values).
    channels : list of str or None
        IMU: the active channel groups in frame order (``mag``, ``accel``, ``gyro``).
    accel_range_g : float or None
        IMU: the accelerometer's range, g (1.5, 2, 4, 6).
    mag_units : str or None
        Compass: what its Mx/My/Mz are, ``mG`` or ``none`` (unknown: mag_ut nil).
    true_north : bool or None
        Compass: its heading is true (declination entered in the compass).
    """

    device: Literal["imu", "compass", "gps"]
    model: str
    port: Optional[str]
    baud: Optional[Annotated[int, msgspec.Meta(gt=0)]]
    gpsd: Optional[str]
    format: Optional[Literal["binary", "ascii"]]
    calibration: Optional[str]
    channels: Optional[list[Literal["mag", "accel", "gyro"]]]
    accel_range_g: Optional[float]
    mag_units: Optional[Literal["mG", "none"]]
    true_north: Optional[bool]


class Alert(Message, kw_only=True):
    """A man-down (PASS) alert of one unit, from ``pass-monitor`` on its CIM.

    ``kind``: ``pre_alarm`` (no motion for the pre-alarm time), ``alarm`` (no
    motion for the alarm time; stays until motion and an explicit clear),
    ``manual`` (raised by hand), ``cleared`` (the alert is over). ``reason``
    says why in words. The position is the unit's last fused position (nil
    when it has none yet), so the station knows where the wearer is down.
    """

    kind: Literal["pre_alarm", "alarm", "manual", "cleared"]
    reason: str
    lat_deg: Optional[Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]]
    lon_deg: Optional[Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]]
    h_m: Optional[float]


class AlertCommand(Message, kw_only=True):
    """A command to a unit's ``pass-monitor`` on ``{prefix}/{unit}/alert/cmd``: ``clear`` an alarm
    (honoured once the wearer moves) or raise a ``manual`` one; ``reason`` is kept in the alert."""

    command: Literal["clear", "manual"]
    reason: str = ""


class Truth(Message, kw_only=True):
    """Simulator ground truth (never on a live bus, never read by fusion).

    ``gps`` is the scenario's GPS condition at this time
    ("good" | "degraded" | "absent"); ``blunder`` is true while a multipath
    blunder is injected; ``mag_disturbed`` while indoor magnetic
    disturbance is injected.
    """

    lat_deg: float
    lon_deg: float
    h_m: float
    vel_ned_mps: Vec3
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    dist_m: float
    gps: Literal["good", "degraded", "absent"]
    blunder: bool
    mag_disturbed: bool


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE_NAME: cls
    for cls in (ImuSample, CompassSample, GpsFix, RawChunk, NavState, AidReport, Health, DeviceInfo, Alert,
                AlertCommand, Truth)
}
