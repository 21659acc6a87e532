"""``$<body>*hh`` CR LF sentences, the framing NMEA-0183 and the OS5000 share (pure).

- :func:`xor_checksum`, :func:`checksum_hex`: the NMEA-0183 checksum, also
  used by the OS5000 ``$C`` sentences: the XOR of the characters between
  ``$`` and ``*``, written as two upper-case hex digits;
- :func:`frame`: a body -> the complete sentence (the encoders' last step);
- :func:`checked_body`: a line -> its body, or why its checksum is bad (the
  parsers' first step);
- :class:`LineSplitter`: splits a byte stream into ``$...`` CR LF lines and
  counts what lies outside any line.
"""

from __future__ import annotations

from collections import Counter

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


def frame(body: bytes | str) -> bytes:
    """The sentence of ``body`` (the characters between ``$`` and ``*``): ``$body*hh`` CR LF."""
    text = body.decode("ascii") if isinstance(body, bytes) else body
    return f"${text}*{checksum_hex(text)}\r\n".encode("ascii")


def checked_body(line: bytes, *, strip_checksum: bool = False) -> bytes | str:
    """The body of a ``$body*hh`` line (CR LF already removed), or the reason it is bad.

    Reasons: ``no_checksum`` (no ``*``), ``checksum`` (``hh`` is not two hex
    digits, or not the XOR of the body). ``strip_checksum``: blanks around
    ``hh`` are tolerated (NMEA receivers send them; the OS5000 does not).
    """
    star = line.rfind(b"*")
    if star < 0:
        return "no_checksum"
    body, cc = line[1:star], line[star + 1:]
    if strip_checksum:
        cc = cc.strip()
    try:
        good = len(cc) == 2 and int(cc, 16) == xor_checksum(body)
    except ValueError:
        good = False
    return body if good else "checksum"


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

    def reset(self) -> None:
        """A new connection: the bytes of an unfinished line belong to no line (one ``framing``)."""
        if self.buf.strip(_BLANK):
            self.bad["framing"] += 1
        self.buf.clear()
        self._in_garbage = False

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
