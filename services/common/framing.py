"""What the device readers (and the simulator that imitates the devices) share about device bytes (pure).

- :data:`BITS_PER_BYTE`: a byte on an 8N1 line is 10 bits (start, 8 data, stop);
- :func:`xor_checksum`: the NMEA-0183 checksum, also used by the OS5000 ``$C``
  sentences: the XOR of the characters between ``$`` and ``*``;
- :class:`LineSplitter`: splits a byte stream into ``$...`` CR LF lines, the
  framing of both NMEA and OS5000, and counts what lies outside any line;
- :data:`STANDARD_GRAVITY_MPS2`: the devices report acceleration in g
  (the OS5000's ``A`` fields, the 6DOF v4's sensitivity in V/g).
"""

from __future__ import annotations

from collections import Counter

BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit
STANDARD_GRAVITY_MPS2 = 9.80665  # 1 g (CGPM 1901), the unit of the devices' accelerations
_BLANK = b"\r\n \t\x00"


def xor_checksum(body: bytes | str) -> int:
    """XOR of the bytes of ``body`` (the characters between ``$`` and ``*``), 0..255."""
    data = body.encode("ascii") if isinstance(body, str) else body
    value = 0
    for byte in data:
        value ^= byte
    return value


def checksum_hex(body: bytes | str) -> str:
    """:func:`xor_checksum` as it is written after the ``*``: two upper-case hex digits."""
    return f"{xor_checksum(body):02X}"


class LineSplitter:
    """Byte stream -> ``$``-started, LF-ended lines, with their receive times.

    Bytes outside any line (other than blanks between lines), a line cut by
    the next ``$``, and a line longer than ``max_len`` are counted as one
    ``framing`` error per run in ``bad`` (the owning parser's counter), up to
    the next good line. A line's receive time is the chunk's ``t_rx_ns`` minus
    the transmission time of the bytes that followed its LF in the chunk.

    Parameters
    ----------
    bad : Counter
        Where ``framing`` errors are counted.
    max_len : int
        Longest acceptable line, bytes from ``$`` to before CR LF.
    byte_ns : int
        Transmission time of one byte, ns.
    partial_is_line : bool
        At the end of the stream (``final``), an unterminated last line is
        still a line (NMEA logs often end without CR LF); otherwise it is a
        framing error.
    """

    def __init__(self, bad: Counter, max_len: int, byte_ns: int = 0, *, partial_is_line: bool = False):
        self.bad = bad
        self.max_len = max_len
        self.byte_ns = byte_ns
        self.partial_is_line = partial_is_line
        self.buf = bytearray()
        self._in_garbage = False

    def _garbage(self) -> None:
        if not self._in_garbage:
            self.bad["framing"] += 1
            self._in_garbage = True

    def feed(self, data: bytes, t_rx_ns: int = 0, final: bool = False) -> list[tuple[bytes, int, int]]:
        """Complete lines of the stream so far: ``(line, t_rx_ns, size)``.

        ``line`` runs from ``$`` to before CR LF; ``size`` is its length on the
        wire, ``$`` to LF.
        """
        self.buf += data
        b = self.buf
        out: list[tuple[bytes, int, int]] = []
        p = 0
        while True:
            start = b.find(b"$", p)
            if start < 0:
                if b[p:].strip(_BLANK):
                    self._garbage()
                p = len(b)
                break
            if b[p:start].strip(_BLANK):
                self._garbage()
            p = start
            end = b.find(b"\n", p)
            nxt = b.find(b"$", p + 1, end if end >= 0 else len(b))
            if nxt >= 0:  # cut by the next line
                self._garbage()
                p = nxt
                continue
            if end < 0:
                if len(b) - p > self.max_len:
                    self._garbage()
                    p += 1
                    continue
                if final:
                    if self.partial_is_line:
                        line = bytes(b[p:]).rstrip(b"\r\n")
                        self._in_garbage = False
                        out.append((line, t_rx_ns, len(line)))
                    else:
                        self._garbage()
                    p = len(b)
                break
            line = bytes(b[p:end]).rstrip(b"\r")
            if len(line) > self.max_len:
                self._garbage()
            else:
                self._in_garbage = False
                out.append((line, t_rx_ns - (len(b) - end - 1) * self.byte_ns, end + 1 - p))
            p = end + 1
        del b[:p]
        return out
