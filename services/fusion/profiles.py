"""Device profiles: what the filter assumes about each device, from a file, not from constants.

A profile is a JSON file of one device kind (``imu``, ``gnss``, ``compass``)
whose keys are :class:`~.engine.FusionConfig` fields of that kind, in the
filter's units (the field names carry them). The shipped profiles are in
``services/fusion/profiles/`` (``imu-6dof-v4``, ``imu-consumer-mems``,
``gnss-nmea-generic``, ``gnss-ublox-rtk``, ``compass-os5000``); ``--imu-profile`` and friends take
one of those names or a path. docs/devices.md documents every key.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"

#: the FusionConfig fields each kind of profile may set
FIELDS: dict[str, frozenset[str]] = {
    "imu": frozenset({"accel_psd_m2ps3", "gyro_psd_rad2ps", "ba_psd_m2ps5", "bg_psd_rad2ps3", "tau_ba_s", "tau_bg_s", "sigma_ba0_mps2",
                      "sigma_bg0_radps", "sigma_bg_motion_radps", "gyro_lsb_radps", "mount_sigma0_deg", "mount_psd_rad2ps"}),
    "gnss": frozenset({"gps_uere_m", "gps_speed_uere_mps", "gps_lever_m", "gps_speed_tau_s", "tau_gps_s", "gps_gate_floor_m", "gps_max_delay_s"}),
    "compass": frozenset({"compass_sigma_deg", "mag_norm_tol", "mag_dip_tol_deg"}),
}
DEFAULTS = {"imu": "imu-6dof-v4", "gnss": "gnss-nmea-generic", "compass": "compass-os5000"}


class ProfileError(ValueError):
    """A profile that cannot be used; the message is one line naming the file and the key."""


def resolve(kind: str, name: str) -> Path:
    """A shipped profile's name (``imu-consumer-mems``, or without the kind: ``consumer-mems``) or a path."""
    path = Path(name)
    if path.suffix == ".json" or path.parent != Path("."):
        return path
    for candidate in (name, f"{kind}-{name}"):
        shipped = PROFILE_DIR / f"{candidate}.json"
        if shipped.is_file():
            return shipped
    known = ", ".join(sorted(p.stem for p in PROFILE_DIR.glob(f"{kind}-*.json")))
    raise ProfileError(f"no {kind} profile {name!r} (shipped: {known}; or give a .json path)")


#: bounds beyond ">= 0" (and "> 0" for every ``tau_``): the filter's delayed horizon is at most 10 s
LIMITS = {"gps_max_delay_s": (0.0, 10.0)}


def load(kind: str, name: str) -> dict[str, float]:
    """The FusionConfig fields of one profile, checked."""
    if kind not in FIELDS:
        raise ProfileError(f"unknown profile kind {kind!r}")
    path = resolve(kind, name)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ProfileError(f"{kind} profile {path}: cannot read ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise ProfileError(f"{kind} profile {path}: bad JSON at line {exc.lineno}: {exc.msg}") from None
    except UnicodeDecodeError:
        raise ProfileError(f"{kind} profile {path}: not UTF-8 text") from None
    except RecursionError:
        raise ProfileError(f"{kind} profile {path}: nested too deep to be a profile") from None
    if not isinstance(data, dict):
        raise ProfileError(f"{kind} profile {path}: must be a JSON object")
    if data.get("kind") != kind:
        raise ProfileError(f"{kind} profile {path}: \"kind\" is {data.get('kind')!r}, not {kind!r}")
    out: dict[str, float] = {}
    for key, value in data.items():
        if key in ("kind", "name", "description", "source"):
            continue
        if key not in FIELDS[kind]:
            raise ProfileError(f"{kind} profile {path}: unknown key {key!r} (allowed: {', '.join(sorted(FIELDS[kind]))})")
        try:
            number = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan
        except OverflowError:       # an integer beyond any float
            number = math.nan
        if not math.isfinite(number) or number < 0:
            raise ProfileError(f"{kind} profile {path}: {key} must be a finite number >= 0, not {value!r}"[:300])
        low, high = LIMITS.get(key, (0.0, math.inf))
        if key.startswith("tau_") and number <= 0:
            raise ProfileError(f"{kind} profile {path}: {key} is a time constant and must be above 0, not {value!r}")
        if not low <= number <= high:
            raise ProfileError(f"{kind} profile {path}: {key} must be within {low:g}..{high:g}, not {value!r}")
        out[key] = number
    missing = FIELDS[kind] - out.keys()
    if missing:
        raise ProfileError(f"{kind} profile {path}: missing {', '.join(sorted(missing))}")
    return out
