"""Byte-exact device output for the simulator: 6DOF v4 frames, OS5000 ``$C`` sentences, NMEA-0183.

The formats are :mod:`devices`' (one declaration shared with the readers'
parsers); this module names them as the simulator's device models use them:

- 6DOF v4 binary: ``A``, counter uint16 big-endian, the active channels as
  uint16 big-endian in the order mag x y z, accel x y z, gyro x y z, ``Z``
  (22 bytes with all nine channels): :func:`devices.sparkfun_6dof.encode_binary_frames`.
- 6DOF v4 ASCII: ``A``, then the counter and the active channels as decimals
  separated by one space, a space, ``Z``, CR LF.
- OS5000 ``$C`` format: ``$C<hdg>P<pitch>R<roll>T<temp>Mx..My..Mz..Ax..Ay..Az..*cc`` CR LF,
  fields that are None left out: :func:`devices.os5000.encode`.
- NMEA: GGA, RMC, GSA, VTG, GST built with pynmeagps: :func:`devices.nmea.encode_epoch`.
"""

from __future__ import annotations

import numpy as np

from devices import os5000, sparkfun_6dof
from devices.nmea import KNOT_MPS as MPS_PER_KNOT
from devices.nmea import encode_epoch as nmea_epoch
from devices.sparkfun_6dof import encode_binary_frames as imu_binary_frames

__all__ = ["MPS_PER_KNOT", "imu_ascii_frame", "imu_ascii_frames", "imu_binary_frame", "imu_binary_frames",
           "nmea_epoch", "os5000_fields", "os5000_sentence"]


# --------------------------------------------------------------------------- 6DOF v4
def imu_binary_frame(count: int, counts) -> bytes:
    """One binary frame (see :func:`imu_binary_frames`)."""
    return imu_binary_frames(np.array([count]), np.array([counts])).tobytes()


def imu_ascii_frame(count: int, counts) -> bytes:
    """One ASCII frame: ``A <count> <ch>... Z\\r\\n``."""
    return sparkfun_6dof.encode_ascii(int(count), counts, sep=" ", z_space=True)


def imu_ascii_frames(count: np.ndarray, counts: np.ndarray) -> list[bytes]:
    return [imu_ascii_frame(c, row) for c, row in zip(np.asarray(count).tolist(), np.asarray(counts).tolist())]


# --------------------------------------------------------------------------- OS5000
def _os5000_values(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg, accel_g) -> dict:
    values = dict(heading=heading_deg, pitch=pitch_deg, roll=roll_deg, temp=temp_c)
    if mag_mg is not None:
        values.update(zip(("mx", "my", "mz"), mag_mg))
    if accel_g is not None:
        values.update(zip(("ax", "ay", "az"), accel_g))
    return values


def os5000_fields(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg=None, accel_g=None) -> str:
    """The text between ``$`` and ``*`` of a ``$C`` sentence (values as formatted by the compass)."""
    return os5000.body(_os5000_values(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg, accel_g))


def os5000_sentence(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg=None, accel_g=None) -> bytes:
    """A complete OS5000 ``$C`` sentence with checksum and CR LF."""
    return os5000.encode(_os5000_values(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg, accel_g))
