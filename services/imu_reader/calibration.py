"""SparkFun IMU 6DOF v4 device model: ADC counts <-> SI, calibration file, axis mapping.

The board samples a 10-bit ADC at 3.3 V. A channel's voltage is
``counts * 3.3 / 1023``. The conversions (datasheet figures, DESIGN.md sec. 7):

- accelerometer MMA7260Q: ``a_g = (V - zero_V) / sens_V_per_g``, with
  sensitivity 0.800 / 0.600 / 0.300 / 0.200 V/g at the 1.5 / 2 / 4 / 6 g ranges;
- gyroscope IDG300: ``w_dps = (V - zero_V) / 0.002`` (about 1.6 deg/s per count);
- magnetometer: ``B_ut = (V - zero_V) * mag_ut_per_v``.

Sensor axes are mapped to body axes (x forward, y right, z down) by
``axes``: entry ``i`` is ``"+x"`` / ``"-z"`` etc., the sensor axis (with sign)
that becomes body axis ``i``.

The accelerometer measures specific force; a board at rest and level reads
+1 g on its upward sensor axis, so with the default mapping (sensor z up ->
body z down, ``"-z"``) body ``f_b = [0, 0, -g]``.

This module is pure (no I/O besides ``load``) and is shared with the simulator,
which inverts exactly these conversions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

VREF_V = 3.3
ADC_MAX = 1023
STANDARD_GRAVITY_MPS2 = 9.80665
ACCEL_SENS_V_PER_G = {1.5: 0.800, 2.0: 0.600, 4.0: 0.300, 6.0: 0.200}
GYRO_SENS_V_PER_DPS = 0.002
CHANNELS = ("mag_x", "mag_y", "mag_z", "accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z")


class CalibrationError(ValueError):
    pass


def _axis_matrix(axes: tuple[str, str, str]) -> np.ndarray:
    """Matrix M with ``v_body = M @ v_sensor`` for an axis mapping like ("+x", "+y", "-z")."""
    m = np.zeros((3, 3))
    used = set()
    for i, spec in enumerate(axes):
        if len(spec) != 2 or spec[0] not in "+-" or spec[1] not in "xyz" or spec[1] in used:
            raise CalibrationError(f"bad axis mapping {list(axes)!r}: each entry is +x/-x/+y/-y/+z/-z, once each")
        used.add(spec[1])
        m[i, "xyz".index(spec[1])] = 1.0 if spec[0] == "+" else -1.0
    return m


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
    axes: tuple[str, str, str] = ("+x", "+y", "-z")
    gyro_axes: tuple[str, str, str] = ("+x", "+y", "-z")
    active: tuple[str, ...] = CHANNELS
    _m_accel: np.ndarray = field(init=False, repr=False, compare=False)
    _m_gyro: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.accel_range_g not in ACCEL_SENS_V_PER_G:
            raise CalibrationError(f"accel_range_g must be one of {sorted(ACCEL_SENS_V_PER_G)}, got {self.accel_range_g}")
        for name in ("accel_zero_v", "gyro_zero_v", "mag_zero_v"):
            value = getattr(self, name)
            if len(value) != 3 or not all(0.0 <= float(v) <= VREF_V for v in value):
                raise CalibrationError(f"{name} must be three voltages in 0..{VREF_V} V, got {value!r}")
        unknown = [c for c in self.active if c not in CHANNELS]
        if unknown or not self.active:
            raise CalibrationError(f"active channels must be a non-empty subset of {list(CHANNELS)}, got {list(self.active)}")
        for need in ("accel", "gyro"):
            if any(c.startswith(need) for c in self.active) and not all(f"{need}_{a}" in self.active for a in "xyz"):
                raise CalibrationError(f"{need} channels must be all active or all inactive")
        object.__setattr__(self, "active", tuple(c for c in CHANNELS if c in self.active))
        object.__setattr__(self, "_m_accel", _axis_matrix(tuple(self.axes)))
        object.__setattr__(self, "_m_gyro", _axis_matrix(tuple(self.gyro_axes)))

    @property
    def accel_v_per_g(self) -> float:
        return ACCEL_SENS_V_PER_G[self.accel_range_g]

    def has(self, group: str) -> bool:
        return f"{group}_x" in self.active

    # counts -> SI ---------------------------------------------------------
    @staticmethod
    def volts(counts) -> np.ndarray:
        return np.asarray(counts, float) * (VREF_V / ADC_MAX)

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
    @staticmethod
    def _counts(volts) -> np.ndarray:
        return np.clip(np.rint(np.asarray(volts, float) * (ADC_MAX / VREF_V)), 0, ADC_MAX).astype(int)

    def accel_counts(self, f_b_mps2) -> np.ndarray:
        g_sensor = self._m_accel.T @ (np.asarray(f_b_mps2, float) / STANDARD_GRAVITY_MPS2)
        return self._counts(np.asarray(self.accel_zero_v) + g_sensor * self.accel_v_per_g)

    def gyro_counts(self, omega_b_radps) -> np.ndarray:
        dps_sensor = self._m_gyro.T @ np.degrees(np.asarray(omega_b_radps, float))
        return self._counts(np.asarray(self.gyro_zero_v) + dps_sensor * self.gyro_v_per_dps)

    def mag_counts(self, mag_b_ut) -> np.ndarray:
        v_sensor = self._m_accel.T @ (np.asarray(mag_b_ut, float) / self.mag_ut_per_v)
        return self._counts(np.asarray(self.mag_zero_v) + v_sensor)

    # files ----------------------------------------------------------------
    def to_dict(self) -> dict:
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple) else getattr(self, f.name))
                for f in fields(self) if f.init}

    @classmethod
    def from_dict(cls, data: dict) -> "Calibration":
        known = {f.name for f in fields(cls) if f.init}
        unknown = sorted(set(data) - known)
        if unknown:
            raise CalibrationError(f"unknown calibration keys {unknown} (known: {sorted(known)})")
        kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        if "accel_range_g" in kwargs:
            kwargs["accel_range_g"] = float(kwargs["accel_range_g"])
        return replace(cls(), **kwargs)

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
