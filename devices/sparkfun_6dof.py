"""SparkFun IMU 6DOF v4: frames (parsers, encoders) and the counts <-> SI transfer function (pure but for a file read).

The board sends one frame per sample: a 16-bit counter and the active
channels' 10-bit ADC counts. :class:`BinaryParser` / :class:`AsciiParser`
(bytes -> :class:`ImuFrame`), :func:`encode_binary`, :func:`encode_binary_frames`
(vectorised), :func:`encode_ascii` (counts -> bytes), and
:class:`Calibration` (counts <-> SI in the body frame, the second half of
this module).

Binary frame (all channels active, 22 bytes)::

    'A'  count:u16 BE  mag x y z, accel x y z, gyro x y z: 9 x u16 BE  'Z'

with only the active channels present when some are disabled
(``3 + 2 * n_active + 1`` bytes). ASCII frame::

    'A' <count> <ch1> ... <chN> 'Z' CR LF

decimal fields separated by whitespace, ``Z`` possibly right after the last
digit.

Data bytes of a binary frame can equal ``A`` or ``Z``, so a frame is only
accepted when it validates: the length is right, the trailer is ``Z``, every
channel value is in the 10-bit ADC range 0..1023 and, when the parser is in
step with the stream, the counter continues the previous one (a frame whose
counter jumps while the next frame continues the stream had its counter
corrupted: it is dropped as ``counter``, so a flipped bit never looks like a
device restart to the clock model). After garbage
the parser resynchronises on the next ``A`` that starts a valid frame; when
two valid candidates overlap, the one whose counter continues the stream (or
that is itself followed by a continuing frame) wins.

``feed(data, t_rx_ns)`` returns the frames completed by ``data``. A frame's
``t_rx_ns`` is the chunk's receive time minus the transmission time of the
bytes that followed the frame in the chunk (``byte_ns`` per byte), i.e. the
best estimate of when the frame's own last byte arrived.

Bad input is counted in ``bad`` by reason (``framing``: bytes that belong to
no valid frame, one count per run of garbage; ``range``: a frame-shaped run
with a channel above 1023; ``parse``: an ASCII frame whose fields are not
decimals or not the expected number; ``counter``: a corrupted counter, in
both formats) and skipped; the parsers never raise.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .constants import STANDARD_GRAVITY_MPS2

ADC_MAX = 1023
COUNT_MOD = 65536
BAD_REASONS = ("framing", "range", "parse", "counter")   # what the parsers count in ``bad``
RATE_HZ_MIN, RATE_HZ_MAX = 1.0, 300.0  # the board's configurable sampling rates


@dataclass(frozen=True)
class ImuFrame:
    """One frame as received: the counter and the active channels' ADC counts, in frame order."""

    count: int
    values: tuple[int, ...]
    t_rx_ns: int
    size: int  # bytes on the wire, for the transmission-time correction


class _Base:
    def __init__(self, n_channels: int, byte_ns: int = 0, max_buffer: int = 4096):
        if not 1 <= n_channels <= 9:
            raise ValueError(f"n_channels must be 1..9, got {n_channels}")
        self.n_channels = n_channels
        self.byte_ns = byte_ns
        self.max_buffer = max_buffer
        self.buf = bytearray()
        self.bad: Counter[str] = Counter()
        self.ok = 0
        self.last_count: int | None = None
        self._in_garbage = False

    def _garbage(self, reason: str = "framing") -> None:
        # One count per run of garbage, not per byte: "frames_bad" stays a count of frames.
        if not self._in_garbage:
            self.bad[reason] += 1
            self._in_garbage = True

    def reset(self) -> None:
        """A new connection (the port was reopened): the bytes of an unfinished frame belong to
        no frame (one ``framing``), and the next frame need not continue the last one."""
        if self.buf.strip(b"\r\n \t"):
            self.bad["framing"] += 1
        self.buf.clear()
        self.last_count = None
        self._in_garbage = False

    def _continues(self, count: int) -> bool:
        return self.last_count is not None and count == (self.last_count + 1) % COUNT_MOD

    def _emit(self, out: list, count: int, values: tuple[int, ...], end: int, size: int, t_rx_ns: int) -> None:
        # ``end`` is the index just past the frame in ``self.buf``; the bytes after it
        # arrived later, so the frame's last byte came in that much earlier.
        after = len(self.buf) - end
        out.append(ImuFrame(count, values, t_rx_ns - after * self.byte_ns, size))
        self.last_count = count
        self.ok += 1
        self._in_garbage = False

    def _trim(self) -> None:
        if len(self.buf) > self.max_buffer:
            del self.buf[: len(self.buf) - self.max_buffer]
            self._garbage()


def frame_bytes_max(fmt: str, n_channels: int) -> int:
    """Bytes of one frame with ``n_channels`` active channels: exact for ``binary`` (``A``, the
    16-bit counter, 16 bits a channel, ``Z``), the longest for ``ascii`` (up to five digits each
    for the counter and every channel, a separator, ``A`` ... ``Z`` and CR LF)."""
    if fmt == "binary":
        return 4 + 2 * n_channels
    return 6 + 6 * (n_channels + 1)


class BinaryParser(_Base):
    """Binary 6DOF v4 frames with ``n_channels`` active channels."""

    @property
    def frame_len(self) -> int:
        return frame_bytes_max("binary", self.n_channels)

    def _candidate(self, p: int) -> tuple[int, tuple[int, ...]] | str | None:
        """Frame at ``p``: (count, values), a reason it is not one, or None if more bytes are needed."""
        n = self.frame_len
        b = self.buf
        if len(b) < p + n:
            return None
        if b[p] != 0x41 or b[p + n - 1] != 0x5A:
            return "framing"
        count = (b[p + 1] << 8) | b[p + 2]
        values = tuple((b[i] << 8) | b[i + 1] for i in range(p + 3, p + n - 1, 2))
        if any(v > ADC_MAX for v in values):
            return "range"
        return count, values

    def _followed(self, p: int, count: int) -> bool | None:
        """Is the frame at ``p`` followed by a valid frame with the next count? None: not enough bytes."""
        nxt = self._candidate(p + self.frame_len)
        if nxt is None:
            return None
        return isinstance(nxt, tuple) and nxt[0] == (count + 1) % COUNT_MOD

    def _wins(self, p: int, count: int, final: bool) -> bool | None:
        """Decide a valid but non-continuing candidate at ``p`` against overlapping ones.

        True: accept ``p``; False: skip it; None: wait for more bytes.
        """
        n = self.frame_len
        rivals = [q for q in range(p + 1, min(p + n, len(self.buf))) if self.buf[q] == 0x41]
        if not rivals:
            return True
        if not final and len(self.buf) < p + 3 * n:
            return None
        p_next = self._followed(p, count)
        for q in rivals:
            cand = self._candidate(q)
            if not isinstance(cand, tuple):
                continue
            if self._continues(cand[0]):
                return False
            if not p_next and self._followed(q, cand[0]):
                return False
        return True

    def feed(self, data: bytes, t_rx_ns: int = 0, final: bool = False) -> list[ImuFrame]:
        """Add ``data``; return the frames it completes. ``final``: no more bytes will come."""
        self.buf += data
        out: list[ImuFrame] = []
        n = self.frame_len
        p = 0
        b = self.buf
        while True:
            a = b.find(b"A", p)
            if a < 0:
                if p < len(b):
                    self._garbage()
                p = len(b)
                break
            if a > p:
                self._garbage()
            p = a
            cand = self._candidate(p)
            if cand is None:
                break
            if isinstance(cand, str):
                if cand == "range" and b[p + n - 1] == 0x5A and not self._in_garbage:
                    self.bad["range"] += 1
                    self._in_garbage = True
                else:
                    self._garbage()
                p += 1
                continue
            count, values = cand
            if not self._continues(count):
                if self.last_count is not None:
                    # In step, but the counter jumps: if the next frame continues the
                    # stream as if this one had the right count, its counter was corrupted.
                    after = self._candidate(p + n)
                    if after is None and not final:
                        break
                    if isinstance(after, tuple) and after[0] == (self.last_count + 2) % COUNT_MOD:
                        self.bad["counter"] += 1
                        self.last_count = (self.last_count + 1) % COUNT_MOD
                        self._in_garbage = True
                        p += n
                        continue
                verdict = self._wins(p, count, final)
                if verdict is None:
                    break
                if not verdict:
                    self._garbage()
                    p += 1
                    continue
            self._emit(out, count, values, p + n, n, t_rx_ns)
            p += n
        del b[:p]
        self._trim()
        return out


_ASCII_BODY = re.compile(rb"^[ \t]*(\d{1,5}(?:[ \t]+\d{1,5})*)[ \t]*$")
ASCII_MAX_LEN = 2 + 10 * 6 + 8


class AsciiParser(_Base):
    """ASCII 6DOF v4 frames: ``A`` counter and ``n_channels`` decimals, ``Z``, CR LF.

    ASCII frames have no checksum, so the counter gets the binary parser's
    continuity rule: in step, a frame whose counter jumps while the next frame
    continues the stream as if it had not is dropped as ``counter``.
    """

    def _candidate(self, p: int, final: bool) -> tuple[int, tuple[int, ...], int] | tuple[str, int] | None:
        """The frame whose ``A`` is at ``p``: (count, values, end), (reason, where to go on), or
        None when more bytes are needed. ``end`` is just past the frame's CR LF."""
        b = self.buf
        z = b.find(b"Z", p + 1, p + ASCII_MAX_LEN)
        nxt_a = b.find(b"A", p + 1, z if z >= 0 else p + ASCII_MAX_LEN)
        if nxt_a >= 0:  # a new frame starts before this one ended: this one was cut
            return "framing", nxt_a
        if z < 0:
            if len(b) - p < ASCII_MAX_LEN and not final:
                return None  # the trailer may still come
            return "garbage", p + 1
        match = _ASCII_BODY.match(bytes(b[p + 1:z]))
        fields = match.group(1).split() if match else []
        if not match or len(fields) != 1 + self.n_channels:
            return "parse", z + 1
        count, *values = (int(f) for f in fields)
        if count >= COUNT_MOD or any(v > ADC_MAX for v in values):
            return "range", z + 1
        end = z + 1
        # The CR LF belongs to the frame; the frame is complete at the LF if it is here.
        for terminator in (b"\r\n", b"\n", b"\r"):
            if b.startswith(terminator, end):
                end += len(terminator)
                break
        return count, tuple(values), end

    def _next_count(self, end: int, final: bool) -> int | str | None:
        """The counter of the frame right after ``end``; "none" if no valid frame follows, None if
        more bytes are needed to tell."""
        b = self.buf
        a = b.find(b"A", end)
        if a < 0:
            return "none" if final or b[end:].strip(b"\r\n \t") else None
        if b[end:a].strip(b"\r\n \t"):
            return "none"
        after = self._candidate(a, final)
        if after is None:
            return None
        return after[0] if len(after) == 3 else "none"

    def feed(self, data: bytes, t_rx_ns: int = 0, final: bool = False) -> list[ImuFrame]:
        self.buf += data
        out: list[ImuFrame] = []
        b = self.buf
        p = 0
        while True:
            a = b.find(b"A", p)
            if a < 0:
                if b[p:].strip(b"\r\n \t"):
                    self._garbage()
                p = len(b)
                break
            if b[p:a].strip(b"\r\n \t"):
                self._garbage()
            p = a
            cand = self._candidate(p, final)
            if cand is None:
                break
            if len(cand) == 2:
                reason, p = cand
                if reason == "garbage":
                    self._garbage()
                else:
                    self._bad_frame(reason)
                continue
            count, values, end = cand
            if self.last_count is not None and not self._continues(count):
                following = self._next_count(end, final)
                if following is None:
                    break  # the next frame decides
                if following == (self.last_count + 2) % COUNT_MOD:
                    self._bad_frame("counter")
                    self.last_count = (self.last_count + 1) % COUNT_MOD
                    p = end
                    continue
            self._emit(out, count, values, end, end - p, t_rx_ns)
            p = end
        del b[:p]
        self._trim()
        return out

    def _bad_frame(self, reason: str) -> None:
        self.bad[reason] += 1
        self._in_garbage = True


def make_parser(fmt: str, n_channels: int, byte_ns: int = 0) -> BinaryParser | AsciiParser:
    if fmt == "binary":
        return BinaryParser(n_channels, byte_ns)
    if fmt == "ascii":
        return AsciiParser(n_channels, byte_ns)
    raise ValueError(f"unknown IMU format {fmt!r} (binary | ascii)")


def encode_binary(count: int, values) -> bytes:
    """One binary frame (the inverse of :class:`BinaryParser`; tests and tools)."""
    out = bytearray(b"A")
    out += int(count % COUNT_MOD).to_bytes(2, "big")
    for v in values:
        out += int(v).to_bytes(2, "big")
    out += b"Z"
    return bytes(out)


def encode_binary_frames(count: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Binary frames, one row each (vectorised :func:`encode_binary`).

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


def encode_ascii(count: int, values, sep: str = " ", z_space: bool = False) -> bytes:
    """One ASCII frame; the board itself sends ``sep=" "``, ``z_space=True``: ``A <count> <ch>... Z`` CR LF."""
    body = sep.join(str(int(v)) for v in (count % COUNT_MOD, *values))
    return f"A{sep}{body}{' ' if z_space else ''}Z\r\n".encode()


# --------------------------------------------------------------------------- counts <-> SI
# SparkFun IMU 6DOF v4 device model: ADC counts <-> SI, calibration file, axis mapping.
#
# The board samples a 10-bit ADC at 3.3 V. A channel's voltage is
# ``counts * 3.3 / 1023``. The conversions (datasheet figures, DESIGN.md sec. 7):
#
# - accelerometer MMA7260Q: ``a_g = (V - zero_V) / sens_V_per_g``, with
#   sensitivity 0.800 / 0.600 / 0.300 / 0.200 V/g at the 1.5 / 2 / 4 / 6 g ranges;
# - gyroscope IDG300: ``w_dps = (V - zero_V) / 0.002`` (about 1.6 deg/s per count);
# - magnetometer: ``B_ut = (V - zero_V) * mag_ut_per_v``.
#
# Sensor axes are mapped to body axes (x forward, y right, z down) by
# ``axes`` (accelerometer and magnetometer) and ``gyro_axes``: entry ``i`` is
# ``"+x"`` / ``"-z"`` etc., the sensor axis (with sign) that becomes body axis
# ``i``. The MMA7260Q and IDG300 triads are right-handed; mounted with sensor x
# forward, y left, z up (FLU) the mapping to body FRD is ``("+x", "-y", "-z")``,
# the default. A mapping must be a rotation (determinant +1): one with
# determinant -1 is a reflection, which would turn a right-handed sensor triad
# into a left-handed body frame and flip the sign of every rotation; it is
# almost always a wiring or configuration mistake, so it is refused unless
# ``allow_reflection`` is set (a board whose triad really is left-handed).
#
# The accelerometer measures specific force; a board at rest and level reads
# +1 g on its upward sensor axis, so with the default mapping (sensor z up ->
# body z down, ``"-z"``) body ``f_b = [0, 0, -g]``.
#
# Pure but for :meth:`Calibration.load`; the simulator inverts exactly these
# conversions.

VREF_V = 3.3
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
    ``mat_bs_accel`` and ``mat_bs_gyro`` (3, 3) are derived from ``axes`` and
    ``gyro_axes``: body from sensor, ``f_b = mat_bs_accel @ f_s`` (signed
    permutations).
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
    mat_bs_accel: np.ndarray = field(init=False, repr=False, compare=False)
    mat_bs_gyro: np.ndarray = field(init=False, repr=False, compare=False)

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
        object.__setattr__(self, "mat_bs_accel", _axis_matrix("axes", self.axes, self.allow_reflection))
        object.__setattr__(self, "mat_bs_gyro", _axis_matrix("gyro_axes", self.gyro_axes, self.allow_reflection))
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
        return self.mat_bs_accel @ (g * STANDARD_GRAVITY_MPS2)

    def gyro_radps(self, counts_xyz) -> np.ndarray:
        dps = (self.volts(counts_xyz) - np.asarray(self.gyro_zero_v)) / self.gyro_v_per_dps
        return self.mat_bs_gyro @ np.radians(dps)

    def mag_ut(self, counts_xyz) -> np.ndarray:
        return self.mat_bs_accel @ ((self.volts(counts_xyz) - np.asarray(self.mag_zero_v)) * self.mag_ut_per_v)

    # SI -> counts (the simulator's emitter) ------------------------------
    def accel_counts(self, f_b_mps2) -> np.ndarray:
        g_sensor = self.mat_bs_accel.T @ (np.asarray(f_b_mps2, float) / STANDARD_GRAVITY_MPS2)
        return self.counts_of(np.asarray(self.accel_zero_v) + g_sensor * self.accel_v_per_g)

    def gyro_counts(self, omega_b_radps) -> np.ndarray:
        dps_sensor = self.mat_bs_gyro.T @ np.degrees(np.asarray(omega_b_radps, float))
        return self.counts_of(np.asarray(self.gyro_zero_v) + dps_sensor * self.gyro_v_per_dps)

    def mag_counts(self, mag_b_ut) -> np.ndarray:
        v_sensor = self.mat_bs_accel.T @ (np.asarray(mag_b_ut, float) / self.mag_ut_per_v)
        return self.counts_of(np.asarray(self.mag_zero_v) + v_sensor)

    def counts_from_si(self, f_b_mps2, omega_b_radps, mag_b_ut) -> np.ndarray:
        """Vectorised :meth:`accel_counts` / :meth:`gyro_counts` / :meth:`mag_counts`.

        Parameters
        ----------
        f_b_mps2, omega_b_radps, mag_b_ut : ndarray, shape (N, 3)
            Body specific force, angular rate and field.

        Returns
        -------
        ndarray of int64, shape (N, 9)
            All nine channels in frame order (mag, accel, gyro).
        """
        acc = self.counts_of(np.asarray(self.accel_zero_v)
                             + (f_b_mps2 / STANDARD_GRAVITY_MPS2) @ self.mat_bs_accel * self.accel_v_per_g)
        gyr = self.counts_of(np.asarray(self.gyro_zero_v)
                             + np.degrees(omega_b_radps) @ self.mat_bs_gyro * self.gyro_v_per_dps)
        mag = self.counts_of(np.asarray(self.mag_zero_v) + (mag_b_ut / self.mag_ut_per_v) @ self.mat_bs_accel)
        return np.concatenate([mag, acc, gyr], axis=1)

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
        """Read a JSON calibration file (UTF-8, a byte-order mark allowed); missing keys keep the thesis defaults."""
        try:
            text = Path(path).read_bytes().decode("utf-8-sig")
            data = json.loads(text)
        except OSError as exc:
            raise CalibrationError(f"calibration {path}: {exc}") from None
        except UnicodeDecodeError as exc:  # UTF-16 from a Windows editor, or not text at all
            raise CalibrationError(f"calibration {path}: not UTF-8 JSON ({exc.reason} at byte {exc.start})") from None
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"calibration {path}: {exc}") from None
        except RecursionError:
            raise CalibrationError(f"calibration {path}: JSON nested too deeply") from None
        if not isinstance(data, dict):
            raise CalibrationError(f"calibration {path}: expected a JSON object")
        return cls.from_dict(data)
