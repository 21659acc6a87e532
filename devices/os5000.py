"""OceanServer OS5000 ``$C`` sentences: parser, encoder, device units and axes <-> the bus's (pure, no I/O).

Format (OS5000 manual, "Format Type 0x01: $C format")::

    $C<hdg>P<pitch>R<roll>T<temp>Mx<mx>My<my>Mz<mz>Ax<ax>Ay<ay>Az<az>*cc CR LF

Every value has its tag in front of it, so any subset may be present; an
absent value is None. ``cc`` is the hex XOR of the characters between ``$``
and ``*``. Tags the reader does not use (``D`` depth, vector lengths, ...)
are accepted and ignored.

Units and axes (the device's, converted by :func:`to_fields`):

- ``C`` heading, degrees, magnetic (corrected for declination only if one was
  entered into the compass: then the reader is run with ``--true-north``);
  ``P``, ``R`` pitch and roll in degrees; ``T`` board temperature, deg C.
- ``A`` acceleration in g, as specific force in the compass's x forward,
  y left, z up axes: the manual's example (``P2.5 R-14.0 Ax0.045 Ay-0.245
  Az0.977``) reads +1 g on z when level, ``Ax = +sin(pitch)`` and
  ``Ay = sin(roll)``, which only that convention satisfies. The bus wants
  specific force in x forward, y right, z down, so
  ``accel_mps2 = [Ax, -Ay, -Az] * 9.80665``.
- ``M`` field strength "calibrated to milligauss by the user setting the
  local horizontal field strength before a full calibration" (manual).
  1 mG = 0.1 uT, so ``mag_ut = [Mx, -My, -Mz] * 0.1`` (same axes as A). An
  uncalibrated compass reports other numbers (the manual's own example,
  Mx107977.90 My-79422.00, would be 13 mT): the reader cannot tell, so a unit
  known to be uncalibrated is run with ``--mag-units none`` and publishes nil.

Bad input is counted in ``bad`` by reason (``checksum``, ``no_checksum``,
``parse``: not ``$C`` tag/number pairs, ``framing``: bytes outside any
sentence or a sentence cut by the next ``$``, ``range``: a heading outside
0..360 or pitch/roll outside +-180) and skipped; the parser never raises.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass

from .constants import STANDARD_GRAVITY_MPS2
from .sentences import LineSplitter, checked_body, frame

UT_PER_MILLIGAUSS = 0.1
TO_BODY = (1.0, -1.0, -1.0)     # the OS5000's axes are forward, left, up; the bus body frame forward, right, down
MAX_SENTENCE = 200
BAD_REASONS = ("checksum", "no_checksum", "parse", "framing", "range")   # what the parser counts in ``bad``

_TOKEN = re.compile(rb"([A-Za-z]{1,2})([-+]?(?:\d+\.?\d*|\.\d+))")
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)")
_KNOWN = {b"P": "pitch", b"R": "roll", b"T": "temp", b"Mx": "mx", b"My": "my", b"Mz": "mz",
          b"Ax": "ax", b"Ay": "ay", b"Az": "az"}


@dataclass(frozen=True)
class CompassSentence:
    """One valid sentence: the device's values as sent (None where absent)."""

    values: dict[str, float]
    t_rx_ns: int
    size: int  # bytes on the wire, $ to LF


def parse_body(body: bytes) -> dict[str, float] | str:
    """Values of the characters between ``$`` and ``*``, or the reason they are bad.

    ``C`` is the sentence's name; the heading, when enabled, follows it
    directly (``$C212.4P...``), otherwise the first tag does (``$CP2.5R...``).
    """
    if not body.startswith(b"C"):
        return "parse"
    values: dict[str, float] = {}
    pos = 1
    heading = _NUMBER.match(body, pos)
    if heading:
        values["heading"] = float(heading.group(0))
        pos = heading.end()
    while pos < len(body):
        match = _TOKEN.match(body, pos)
        if not match:
            return "parse"
        tag = match.group(1)
        if tag in _KNOWN:
            values[_KNOWN[tag]] = float(match.group(2))
        pos = match.end()
    if not values:
        return "parse"
    if not all(math.isfinite(v) for v in values.values()):
        return "range"
    heading_deg = values.get("heading")
    if heading_deg is not None and not 0.0 <= heading_deg <= 360.0:
        return "range"
    for name in ("pitch", "roll"):
        if name in values and abs(values[name]) > 180.0:
            return "range"
    return values


class CompassParser:
    """Splits a byte stream into OS5000 sentences and validates them."""

    def __init__(self, byte_ns: int = 0):
        self.byte_ns = byte_ns
        self.bad: Counter[str] = Counter()
        self.ok = 0
        self.lines = LineSplitter(self.bad, MAX_SENTENCE, byte_ns)

    def reset(self) -> None:
        """A new connection: an unfinished sentence is dropped (``framing``)."""
        self.lines.reset()

    def feed(self, data: bytes, t_rx_ns: int = 0, final: bool = False) -> list[CompassSentence]:
        out: list[CompassSentence] = []
        for line, t_line_ns, size in self.lines.feed(data, t_rx_ns, final):
            reason = self._check(line)
            if isinstance(reason, str):
                self.bad[reason] += 1
            else:
                self.ok += 1
                out.append(CompassSentence(reason, t_line_ns, size))
        return out

    @staticmethod
    def _check(line: bytes) -> dict[str, float] | str:
        body = checked_body(line)
        return body if isinstance(body, str) else parse_body(body)


def to_fields(values: dict[str, float], *, mag_units: str = "mG", true_north: bool = False) -> dict:
    """CompassSample fields from a sentence's values (device axes and units -> bus, see module doc)."""

    def vec(x: str, y: str, z: str, scale: float):
        if x in values and y in values and z in values:
            return [values[x] * scale * TO_BODY[0], values[y] * scale * TO_BODY[1], values[z] * scale * TO_BODY[2]]
        return None

    mag = vec("mx", "my", "mz", UT_PER_MILLIGAUSS) if mag_units == "mG" else None
    return dict(heading_deg=values.get("heading"), true_north=true_north, pitch_deg=values.get("pitch"),
                roll_deg=values.get("roll"), temp_c=values.get("temp"), mag_ut=mag,
                accel_mps2=vec("ax", "ay", "az", STANDARD_GRAVITY_MPS2))


def body(values: dict[str, float | None]) -> str:
    """The characters between ``$`` and ``*`` of the sentence of ``values`` (as the compass formats them).

    ``values``: the names :func:`parse_body` gives (``heading``, ``pitch``,
    ``roll``, ``temp``, ``mx`` ... ``az``); an absent or None value is left out.
    """
    order = (("heading", "", 1), ("pitch", "P", 1), ("roll", "R", 1), ("temp", "T", 1), ("mx", "Mx", 2),
             ("my", "My", 2), ("mz", "Mz", 2), ("ax", "Ax", 3), ("ay", "Ay", 3), ("az", "Az", 3))
    return "C" + "".join(f"{tag}{values[name]:.{digits}f}" for name, tag, digits in order
                         if values.get(name) is not None)


def encode(values: dict[str, float | None]) -> bytes:
    """One sentence from values, with checksum and CR LF: the inverse of :class:`CompassParser`."""
    return frame(body(values))
