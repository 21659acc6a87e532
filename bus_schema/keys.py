"""Key expressions of the d2s2 bus: the one place that builds and parses them.

::

    {prefix}/{unit}/sensor/{imu|compass|gps}   ImuSample / CompassSample / GpsFix
    {prefix}/{unit}/raw/{imu|compass|gps}      RawChunk
    {prefix}/{unit}/nav/{fused|ins|smoothed}   NavState (smoothed: fusion smooth, after the fact)
    {prefix}/{unit}/nav/aid/{aid}              AidReport
    {prefix}/{unit}/nav/last                   queryable -> NavState
    {prefix}/{unit}/health/{service}           Health
    {prefix}/{unit}/device/{imu|compass|gps}   DeviceInfo (the readers, at start and every 10 s)
    {prefix}/{unit}/alive/{service}            liveliness token
    {prefix}/{unit}/alert                      Alert (pass-monitor: man-down)
    {prefix}/{unit}/alert/cmd                  AlertCommand (clear, manual alarm)
    {prefix}/{unit}/truth                      Truth (simulator recordings only)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .messages import (
    AidReport,
    Alert,
    AlertCommand,
    CompassSample,
    DeviceInfo,
    GpsFix,
    Health,
    ImuSample,
    Message,
    NavState,
    RawChunk,
    Truth,
)

DEVICES = ("imu", "compass", "gps")
NAV_SOURCES = ("fused", "ins", "smoothed")
SENSOR_TYPES: dict[str, type[Message]] = {"imu": ImuSample, "compass": CompassSample, "gps": GpsFix}

_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def _check(name: str, value: str) -> str:
    if not value or not _CHUNK.match(value):
        raise ValueError(f"{name} must be a non-empty word of letters, digits, '_', '-' or '.', got {value!r}")
    return value


def _check_prefix(prefix: str) -> str:
    for chunk in prefix.split("/"):
        _check("prefix", chunk)
    return prefix


def sensor(prefix: str, unit: str, device: str) -> str:
    if device not in DEVICES:
        raise ValueError(f"unknown device {device!r}")
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/sensor/{device}"


def raw(prefix: str, unit: str, device: str) -> str:
    if device not in DEVICES:
        raise ValueError(f"unknown device {device!r}")
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/raw/{device}"


def device(prefix: str, unit: str, device: str) -> str:
    """Where a reader describes its device (DeviceInfo)."""
    if device not in DEVICES:
        raise ValueError(f"unknown device {device!r}")
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/device/{device}"


def nav(prefix: str, unit: str, source: str) -> str:
    if source not in NAV_SOURCES:
        raise ValueError(f"unknown nav source {source!r}")
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/nav/{source}"


def nav_last(prefix: str, unit: str) -> str:
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/nav/last"


def nav_history(prefix: str, unit: str) -> str:
    """Queryable of fusion's recent nav/fused: ``?since=T_NS;until=T_NS;period_s=S`` (station recovery)."""
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/nav/history"


def aid(prefix: str, unit: str, name: str) -> str:
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/nav/aid/{_check('aid', name)}"


def health(prefix: str, unit: str, service: str) -> str:
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/health/{_check('service', service)}"


def alive(prefix: str, unit: str, service: str) -> str:
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/alive/{_check('service', service)}"


def alert(prefix: str, unit: str) -> str:
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/alert"


def alert_cmd(prefix: str, unit: str) -> str:
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/alert/cmd"


def truth(prefix: str, unit: str) -> str:
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/truth"


def unit_all(prefix: str, unit: str) -> str:
    """Everything one unit publishes."""
    return f"{_check_prefix(prefix)}/{_check('unit', unit)}/**"


def team(prefix: str, what: str) -> str:
    """One kind of key for every unit, e.g. ``team(p, 'nav/fused')`` -> ``p/*/nav/fused``."""
    return f"{_check_prefix(prefix)}/*/{what}"


def everything(prefix: str) -> str:
    return f"{_check_prefix(prefix)}/**"


@dataclass(frozen=True)
class Key:
    """A parsed bus key.

    ``kind`` is sensor|raw|device|nav|aid|nav_last|nav_history|health|alive|alert|alert_cmd|truth.
    """

    prefix: str
    unit: str
    kind: str
    name: str | None

    @property
    def message_type(self) -> type[Message] | None:
        return _TYPE_OF_KIND.get(self.kind) or (SENSOR_TYPES.get(self.name) if self.kind == "sensor" else None)

    def with_unit(self, unit: str) -> str:
        return build(Key(self.prefix, _check("unit", unit), self.kind, self.name))


_TYPE_OF_KIND: dict[str, type[Message] | None] = {
    "raw": RawChunk,
    "device": DeviceInfo,
    "nav": NavState,
    "aid": AidReport,
    "health": Health,
    "truth": Truth,
    "alert": Alert,
    "alert_cmd": AlertCommand,
}

_PATTERN = re.compile(
    r"^(?P<prefix>.+)/(?P<unit>[^/]+)/(?:"
    r"sensor/(?P<sensor>imu|compass|gps)"
    r"|raw/(?P<raw>imu|compass|gps)"
    r"|device/(?P<device>imu|compass|gps)"
    r"|nav/aid/(?P<aid>[^/]+)"
    r"|nav/(?P<nav>fused|ins|smoothed|last|history)"
    r"|health/(?P<health>[^/]+)"
    r"|alive/(?P<alive>[^/]+)"
    r"|(?P<alert>alert)(?P<cmd>/cmd)?"
    r"|(?P<truth>truth))$"
)


def parse(key: str) -> Key:
    """Parse a concrete bus key; raises ValueError for a key outside the contract."""
    match = _PATTERN.match(str(key))
    if not match:
        raise ValueError(f"not a d2s2 bus key: {key!r}")
    prefix, unit = match["prefix"], match["unit"]
    if match["sensor"]:
        return Key(prefix, unit, "sensor", match["sensor"])
    if match["raw"]:
        return Key(prefix, unit, "raw", match["raw"])
    if match["device"]:
        return Key(prefix, unit, "device", match["device"])
    if match["aid"]:
        return Key(prefix, unit, "aid", match["aid"])
    if match["nav"]:
        if match["nav"] in ("last", "history"):
            return Key(prefix, unit, f"nav_{match['nav']}", None)
        return Key(prefix, unit, "nav", match["nav"])
    if match["health"]:
        return Key(prefix, unit, "health", match["health"])
    if match["alive"]:
        return Key(prefix, unit, "alive", match["alive"])
    if match["alert"]:
        return Key(prefix, unit, "alert_cmd" if match["cmd"] else "alert", None)
    return Key(prefix, unit, "truth", None)


def same_unit(key: str, msg: Message) -> bool:
    """Whether ``msg`` names the unit its key names.

    Access control lets a unit publish only under its own ``{prefix}/{unit}/**``;
    it does not read the body. A subscriber that files messages by unit takes
    the unit from the key and drops a message whose body says another one.
    """
    try:
        return parse(key).unit == msg.unit
    except ValueError:
        return False


def build(key: Key) -> str:
    """Inverse of :func:`parse`."""
    if key.kind == "sensor":
        return sensor(key.prefix, key.unit, key.name)
    if key.kind == "raw":
        return raw(key.prefix, key.unit, key.name)
    if key.kind == "device":
        return device(key.prefix, key.unit, key.name)
    if key.kind == "nav":
        return nav(key.prefix, key.unit, key.name)
    if key.kind == "nav_last":
        return nav_last(key.prefix, key.unit)
    if key.kind == "nav_history":
        return nav_history(key.prefix, key.unit)
    if key.kind == "aid":
        return aid(key.prefix, key.unit, key.name)
    if key.kind == "health":
        return health(key.prefix, key.unit, key.name)
    if key.kind == "alive":
        return alive(key.prefix, key.unit, key.name)
    if key.kind == "truth":
        return truth(key.prefix, key.unit)
    if key.kind == "alert":
        return alert(key.prefix, key.unit)
    if key.kind == "alert_cmd":
        return alert_cmd(key.prefix, key.unit)
    raise ValueError(f"unknown key kind {key.kind!r}")


def message_type(key: str) -> type[Message] | None:
    """The message type carried on ``key`` (None for liveliness and queryable keys)."""
    return parse(key).message_type
