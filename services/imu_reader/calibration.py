"""SparkFun IMU 6DOF v4 device model: ADC counts <-> SI, calibration file, axis mapping.

The board samples a 10-bit ADC at 3.3 V. A channel's voltage is
``counts * 3.3 / 1023``. The conversions (datasheet figures, DESIGN.md sec. 7):

- accelerometer MMA7260Q: ``a_g = (V - zero_V) / sens_V_per_g``, with
  sensitivity 0.800 / 0.600 / 0.300 / 0.200 V/g at the 1.5 / 2 / 4 / 6 g ranges;
- gyroscope IDG300: ``w_dps = (V - zero_V) / 0.002`` (about 1.6 deg/s per count);
- magnetometer: ``B_ut = (V - zero_V) * mag_ut_per_v``.

Sensor axes are mapped to body axes (x forward, y right, z down) by
``axes`` (accelerometer and magnetometer) and ``gyro_axes``: entry ``i`` is
``"+x"`` / ``"-z"`` etc., the sensor axis (with sign) that becomes body axis
``i``. The MMA7260Q and IDG300 triads are right-handed; mounted with sensor x
forward, y left, z up (FLU) the mapping to body FRD is ``("+x", "-y", "-z")``,
the default. A mapping must be a rotation (determinant +1): one with
determinant -1 is a reflection, which would turn a right-handed sensor triad
into a left-handed body frame and flip the sign of every rotation; it is
almost always a wiring or configuration mistake, so it is refused unless
``allow_reflection`` is set (a board whose triad really is left-handed).

The accelerometer measures specific force; a board at rest and level reads
+1 g on its upward sensor axis, so with the default mapping (sensor z up ->
body z down, ``"-z"``) body ``f_b = [0, 0, -g]``.

This module is pure (no I/O besides ``load``) and is shared with the simulator,
which inverts exactly these conversions.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from services.common.framing import STANDARD_GRAVITY_MPS2

VREF_V = 3.3
ADC_MAX = 1023
COUNTS_PER_V = ADC_MAX / VREF_V
ACCEL_SENS_V_PER_G = {1.5: 0.800, 2.0: 0.600, 4.0: 0.300, 6.0: 0.200}
GYRO_SENS_V_PER_DPS = 0.002
CHANNELS = ("mag_x", "mag_y", "mag_z", "accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z")


class CalibrationError(ValueError):
    pass


def _axis_matrix(name: str, axes, allow_reflection: bool) -> np.ndarray:
    """Matrix M with ``v_body = M @ v_sensor`` for an axis mapping like ("+x", "-y", "-z")."""
    form = "three entries of +x/-x/+y/-y/+z/-z, each sensor axis once"
    if isinstance(axes, (str, bytes)) or not hasattr(axes, "__len__") or len(axes) != 3:
        raise CalibrationError(f"{name} must be {form}, got {axes!r}")
    m = np.zeros((3, 3))
    used = set()
    for i, spec in enumerate(axes):
        if (not isinstance(spec, str) or len(spec) != 2 or spec[0] not in "+-" or spec[1] not in "xyz"
                or spec[1] in used):
            raise CalibrationError(f"{name} must be {form}, got {list(axes)!r}")
        used.add(spec[1])
        m[i, "xyz".index(spec[1])] = 1.0 if spec[0] == "+" else -1.0
    if np.linalg.det(m) < 0 and not allow_reflection:
        raise CalibrationError(
            f"{name} {list(axes)!r} is a reflection (determinant -1): it makes the body frame left-handed and "
            f"flips the sign of rotations; a right-handed sensor mounted x forward, y left, z up maps as "
            f'["+x", "-y", "-z"]; set "allow_reflection": true only if the triad really is left-handed')
    return m


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


@dataclass(frozen=True)
class Calibration:
    """Conversion of 6DOF v4 ADC counts to SI in the body frame.

    Defaults are the thesis's calibration file (zero levels in volts).
    """

    accel_zero_v: tuple[float, float, float] = (1.6, 1.55, 1.64)
    gyro_zero_v: tuple[float, float, float] = (1.73, 1.485, 1.7)
    mag_zero_v: tuple[float, float, float] = (1.6, 1.6, 1.6)
    accel_range_g: float = 1.5
    gyro_v_per_dps: float = GYRO_SENS_V_PER_DPS
    mag_ut_per_v: float = 100.0
    axes: tuple[str, str, str] = ("+x", "-y", "-z")
    gyro_axes: tuple[str, str, str] = ("+x", "-y", "-z")
    active: tuple[str, ...] = CHANNELS
    allow_reflection: bool = False
    _m_accel: np.ndarray = field(init=False, repr=False, compare=False)
    _m_gyro: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if not _is_number(self.accel_range_g) or self.accel_range_g not in ACCEL_SENS_V_PER_G:
            raise CalibrationError(f"accel_range_g must be one of {sorted(ACCEL_SENS_V_PER_G)}, "
                                   f"got {self.accel_range_g!r}")
        object.__setattr__(self, "accel_range_g", float(self.accel_range_g))
        for name in ("accel_zero_v", "gyro_zero_v", "mag_zero_v"):
            value = getattr(self, name)
            if (isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3
                    or not all(_is_number(v) and 0.0 <= float(v) <= VREF_V for v in value)):
                raise CalibrationError(f"{name} must be three voltages in 0..{VREF_V} V, got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in value))
        for name in ("gyro_v_per_dps", "mag_ut_per_v"):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value) or not value > 0:
                raise CalibrationError(f"{name} must be a finite sensitivity > 0, got {value!r}")
        if not isinstance(self.allow_reflection, bool):
            raise CalibrationError(f"allow_reflection must be true or false, got {self.allow_reflection!r}")
        if isinstance(self.active, (str, bytes)) or not all(isinstance(c, str) for c in self.active):
            raise CalibrationError(f"active must be a list of channel names from {list(CHANNELS)}, "
                                   f"got {self.active!r}")
        unknown = [c for c in self.active if c not in CHANNELS]
        if unknown or not self.active:
            raise CalibrationError(f"active channels must be a non-empty subset of {list(CHANNELS)}, got {list(self.active)}")
        for need in ("accel", "gyro"):
            if any(c.startswith(need) for c in self.active) and not all(f"{need}_{a}" in self.active for a in "xyz"):
                raise CalibrationError(f"{need} channels must be all active or all inactive")
        object.__setattr__(self, "active", tuple(c for c in CHANNELS if c in self.active))
        object.__setattr__(self, "_m_accel", _axis_matrix("axes", self.axes, self.allow_reflection))
        object.__setattr__(self, "_m_gyro", _axis_matrix("gyro_axes", self.gyro_axes, self.allow_reflection))
        object.__setattr__(self, "axes", tuple(self.axes))
        object.__setattr__(self, "gyro_axes", tuple(self.gyro_axes))

    @property
    def accel_v_per_g(self) -> float:
        return ACCEL_SENS_V_PER_G[self.accel_range_g]

    def has(self, group: str) -> bool:
        return f"{group}_x" in self.active

    # counts -> SI ---------------------------------------------------------
    @staticmethod
    def volts(counts) -> np.ndarray:
        return np.asarray(counts, float) * (VREF_V / ADC_MAX)

    @staticmethod
    def counts_of(volts) -> np.ndarray:
        """Voltages -> the 10-bit ADC's counts (rounded, clipped to 0..1023), any shape."""
        return np.clip(np.rint(np.asarray(volts, float) * COUNTS_PER_V), 0, ADC_MAX).astype(np.int64)

    def accel_mps2(self, counts_xyz) -> np.ndarray:
        """Sensor-axis accel counts (3,) -> body specific force, m/s^2."""
        g = (self.volts(counts_xyz) - np.asarray(self.accel_zero_v)) / self.accel_v_per_g
        return self._m_accel @ (g * STANDARD_GRAVITY_MPS2)

    def gyro_radps(self, counts_xyz) -> np.ndarray:
        dps = (self.volts(counts_xyz) - np.asarray(self.gyro_zero_v)) / self.gyro_v_per_dps
        return self._m_gyro @ np.radians(dps)

    def mag_ut(self, counts_xyz) -> np.ndarray:
        return self._m_accel @ ((self.volts(counts_xyz) - np.asarray(self.mag_zero_v)) * self.mag_ut_per_v)

    # SI -> counts (the simulator's emitter) ------------------------------
    def accel_counts(self, f_b_mps2) -> np.ndarray:
        g_sensor = self._m_accel.T @ (np.asarray(f_b_mps2, float) / STANDARD_GRAVITY_MPS2)
        return self.counts_of(np.asarray(self.accel_zero_v) + g_sensor * self.accel_v_per_g)

    def gyro_counts(self, omega_b_radps) -> np.ndarray:
        dps_sensor = self._m_gyro.T @ np.degrees(np.asarray(omega_b_radps, float))
        return self.counts_of(np.asarray(self.gyro_zero_v) + dps_sensor * self.gyro_v_per_dps)

    def mag_counts(self, mag_b_ut) -> np.ndarray:
        v_sensor = self._m_accel.T @ (np.asarray(mag_b_ut, float) / self.mag_ut_per_v)
        return self.counts_of(np.asarray(self.mag_zero_v) + v_sensor)

    # files ----------------------------------------------------------------
    def to_dict(self) -> dict:
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple) else getattr(self, f.name))
                for f in fields(self) if f.init}

    @classmethod
    def from_dict(cls, data: dict) -> "Calibration":
        """A calibration from a file's JSON object; missing keys keep the thesis defaults.

        Raises
        ------
        CalibrationError
            One line naming the key and what is wrong with it, for any bad value.
        """
        if not isinstance(data, dict):
            raise CalibrationError(f"calibration must be a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls) if f.init}
        unknown = sorted(set(map(str, data)) - known)
        if unknown:
            raise CalibrationError(f"unknown calibration keys {unknown} (known: {sorted(known)})")
        cal = cls()
        # one key at a time, so that the error names it; allow_reflection first, the axes depend on it
        for key, value in sorted(data.items(), key=lambda item: item[0] != "allow_reflection"):
            if isinstance(value, list):
                value = tuple(value)
            try:
                cal = replace(cal, **{key: value})
            except CalibrationError:
                raise
            except (TypeError, ValueError, ArithmeticError) as exc:
                raise CalibrationError(f"calibration key {key!r}: bad value {value!r} ({exc})") from None
        return cal

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        """Read a JSON calibration file; missing keys keep the thesis defaults."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"calibration {path}: {exc}") from None
        if not isinstance(data, dict):
            raise CalibrationError(f"calibration {path}: expected a JSON object")
        return cls.from_dict(data)
