"""Byte-exact device output: 6DOF v4 frames, OS5000 ``$C`` sentences, NMEA-0183 (pure functions).

- 6DOF v4 binary: ``A``, counter uint16 big-endian, the active channels as
  uint16 big-endian in the order mag x y z, accel x y z, gyro x y z, ``Z``
  (22 bytes with all nine channels).
- 6DOF v4 ASCII: ``A``, then the counter and the active channels as decimals
  separated by one space, a space, ``Z``, CR LF.
- OS5000 ``$C`` format: ``$C<hdg>P<pitch>R<roll>T<temp>Mx..My..Mz..Ax..Ay..Az..*cc`` CR LF,
  ``cc`` the upper-case hex XOR of the characters between ``$`` and ``*``;
  fields that are None are left out.
- NMEA: GGA, RMC, GSA, VTG, GST built with pynmeagps (``NMEAMessage(...).serialize()``).
"""

from __future__ import annotations

import datetime as _dt

import numpy as np
from pynmeagps import GET, NMEAMessage

from services.common.framing import checksum_hex

MPS_PER_KNOT = 1852.0 / 3600.0


# --------------------------------------------------------------------------- 6DOF v4
def imu_binary_frames(count: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Binary frames, one row each.

    Parameters
    ----------
    count : ndarray, shape (N,)
        Device sample counter (taken modulo 65536).
    counts : ndarray, shape (N, C)
        ADC counts (0..1023) of the C active channels in frame order.

    Returns
    -------
    ndarray of uint8, shape (N, 4 + 2 C)
    """
    count = np.asarray(count, np.int64) & 0xFFFF
    counts = np.asarray(counts, np.int64)
    n, c = counts.shape
    words = np.empty((n, 1 + c), dtype=">u2")
    words[:, 0] = count
    words[:, 1:] = counts
    out = np.empty((n, 4 + 2 * c), np.uint8)
    out[:, 0] = ord("A")
    out[:, 1:-1] = words.view(np.uint8).reshape(n, 2 + 2 * c)
    out[:, -1] = ord("Z")
    return out


def imu_binary_frame(count: int, counts) -> bytes:
    """One binary frame (see :func:`imu_binary_frames`)."""
    return imu_binary_frames(np.array([count]), np.array([counts])).tobytes()


def imu_ascii_frame(count: int, counts) -> bytes:
    """One ASCII frame: ``A <count> <ch>... Z\\r\\n``."""
    fields = " ".join(str(int(v)) for v in (int(count) & 0xFFFF, *counts))
    return f"A {fields} Z\r\n".encode("ascii")


def imu_ascii_frames(count: np.ndarray, counts: np.ndarray) -> list[bytes]:
    return [imu_ascii_frame(c, row) for c, row in zip(np.asarray(count).tolist(), np.asarray(counts).tolist())]


# --------------------------------------------------------------------------- OS5000
def os5000_fields(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg=None, accel_g=None) -> str:
    """The text between ``$`` and ``*`` of a ``$C`` sentence (values as formatted by the compass)."""
    parts = ["C"]
    if heading_deg is not None:
        parts.append(f"{heading_deg:.1f}")
    if pitch_deg is not None:
        parts.append(f"P{pitch_deg:.1f}")
    if roll_deg is not None:
        parts.append(f"R{roll_deg:.1f}")
    if temp_c is not None:
        parts.append(f"T{temp_c:.1f}")
    if mag_mg is not None:
        parts.append("Mx{:.2f}My{:.2f}Mz{:.2f}".format(*mag_mg))
    if accel_g is not None:
        parts.append("Ax{:.3f}Ay{:.3f}Az{:.3f}".format(*accel_g))
    return "".join(parts)


def os5000_sentence(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg=None, accel_g=None) -> bytes:
    """A complete OS5000 ``$C`` sentence with checksum and CR LF."""
    body = os5000_fields(heading_deg, pitch_deg, roll_deg, temp_c, mag_mg, accel_g)
    return f"${body}*{checksum_hex(body)}\r\n".encode("ascii")


# --------------------------------------------------------------------------- NMEA
def _utc(t_utc_ns: int) -> _dt.datetime:
    return _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc) + _dt.timedelta(microseconds=t_utc_ns // 1000)


def _svids(prns) -> dict:
    # unused slots must be empty fields, not 0 (pynmeagps fills missing ones with 0)
    return {f"svid_{i + 1:02d}": (int(prns[i]) if i < len(prns) else "") for i in range(12)}


def nmea_epoch(talker: str, t_utc_ns: int, fix: dict | None, *, gst: bool) -> list[bytes]:
    """The sentences a receiver sends for one epoch.

    Parameters
    ----------
    fix : dict or None
        None for no fix. Otherwise ``lat_deg``, ``lon_deg``, ``alt_msl_m``,
        ``geoid_sep_m``, ``num_sats``, ``hdop``, ``pdop``, ``vdop``, ``speed_mps``,
        ``course_deg``, ``svs`` (list of PRNs) and, for GST, ``std_lat_m``,
        ``std_lon_m``, ``std_alt_m``, ``range_rms_m``.
    """
    when = _utc(t_utc_ns)
    tm, date = when.time().replace(tzinfo=None), when.date()
    out = []
    if fix is None:
        out.append(NMEAMessage(talker, "GGA", GET, time=tm, lat="", NS="", lon="", EW="", quality=0, numSV=0,
                               HDOP="", alt="", altUnit="M", sep="", sepUnit="M", diffAge="", diffStation=""))
        out.append(NMEAMessage(talker, "RMC", GET, time=tm, status="V", lat="", NS="", lon="", EW="", spd="",
                               cog="", date=date, mv="", mvEW="", posMode="N"))
        out.append(NMEAMessage(talker, "GSA", GET, opMode="A", navMode=1, **_svids([]), PDOP="", HDOP="", VDOP="",
                               systemId=""))
        out.append(NMEAMessage(talker, "VTG", GET, cogt="", cogtUnit="T", cogm="", cogmUnit="M", sogn="",
                               sognUnit="N", sogk="", sogkUnit="K", posMode="N"))
        return [m.serialize() for m in out]
    lat, lon = fix["lat_deg"], fix["lon_deg"]
    knots = round(fix["speed_mps"] / MPS_PER_KNOT, 3)
    kmh = round(fix["speed_mps"] * 3.6, 3)
    cog = round(fix["course_deg"], 1) % 360.0
    out.append(NMEAMessage(talker, "GGA", GET, time=tm, lat=lat, NS="N" if lat >= 0 else "S", lon=lon,
                           EW="E" if lon >= 0 else "W", quality=1, numSV=int(fix["num_sats"]),
                           HDOP=round(fix["hdop"], 1), alt=round(fix["alt_msl_m"], 1), altUnit="M",
                           sep=round(fix["geoid_sep_m"], 1), sepUnit="M", diffAge="", diffStation=""))
    out.append(NMEAMessage(talker, "RMC", GET, time=tm, status="A", lat=lat, NS="N" if lat >= 0 else "S", lon=lon,
                           EW="E" if lon >= 0 else "W", spd=knots, cog=cog, date=date, mv="", mvEW="",
                           posMode="A"))
    out.append(NMEAMessage(talker, "GSA", GET, opMode="A", navMode=3, **_svids(fix["svs"]),
                           PDOP=round(fix["pdop"], 1), HDOP=round(fix["hdop"], 1), VDOP=round(fix["vdop"], 1),
                           systemId=""))
    out.append(NMEAMessage(talker, "VTG", GET, cogt=cog, cogtUnit="T", cogm="", cogmUnit="M", sogn=knots,
                           sognUnit="N", sogk=kmh, sogkUnit="K", posMode="A"))
    if gst:
        out.append(NMEAMessage(talker, "GST", GET, time=tm, rangeRms=round(fix["range_rms_m"], 1),
                               stdMajor=round(max(fix["std_lat_m"], fix["std_lon_m"]), 1),
                               stdMinor=round(min(fix["std_lat_m"], fix["std_lon_m"]), 1), orient=0.0,
                               stdLat=round(fix["std_lat_m"], 1), stdLong=round(fix["std_lon_m"], 1),
                               stdAlt=round(fix["std_alt_m"], 1)))
    return [m.serialize() for m in out]
