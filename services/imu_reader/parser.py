"""Incremental parsers of SparkFun IMU 6DOF v4 frames (pure: bytes in, frames out, no I/O).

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
decimals or not the expected number) and skipped; the parsers never raise.
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass

ADC_MAX = 1023
COUNT_MOD = 65536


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


class BinaryParser(_Base):
    """Binary 6DOF v4 frames with ``n_channels`` active channels."""

    @property
    def frame_len(self) -> int:
        return 3 + 2 * self.n_channels + 1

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
    """ASCII 6DOF v4 frames: ``A`` counter and ``n_channels`` decimals, ``Z``, CR LF."""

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
            z = b.find(b"Z", p + 1, p + ASCII_MAX_LEN)
            nxt_a = b.find(b"A", p + 1, z if z >= 0 else p + ASCII_MAX_LEN)
            if nxt_a >= 0:  # a new frame starts before this one ended: this one was cut
                self._bad_frame("framing")
                p = nxt_a
                continue
            if z < 0:
                if len(b) - p < ASCII_MAX_LEN and not final:
                    break  # the trailer may still come
                self._garbage()
                p += 1
                continue
            match = _ASCII_BODY.match(bytes(b[p + 1:z]))
            fields = match.group(1).split() if match else []
            if not match or len(fields) != 1 + self.n_channels:
                self._bad_frame("parse")
                p = z + 1
                continue
            count, *values = (int(f) for f in fields)
            if count >= COUNT_MOD or any(v > ADC_MAX for v in values):
                self._bad_frame("range")
                p = z + 1
                continue
            end = z + 1
            # The CR LF belongs to the frame; the frame is complete at the LF if it is here.
            for terminator in (b"\r\n", b"\n", b"\r"):
                if b.startswith(terminator, end):
                    end += len(terminator)
                    break
            self._emit(out, count, tuple(values), end, end - p, t_rx_ns)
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


def encode_ascii(count: int, values, sep: str = " ", z_space: bool = False) -> bytes:
    body = sep.join(str(int(v)) for v in (count % COUNT_MOD, *values))
    return f"A{sep}{body}{' ' if z_space else ''}Z\r\n".encode()
