"""NMEA-0183 to GpsFix fields: sentence splitting and checking, and the epoch assembler (pure, no I/O).

:class:`NmeaParser` splits a byte stream into ``$...*hh`` sentences, checks
the checksum itself (so that "no checksum" and "bad checksum" are counted
apart) and parses the sentence types a fix is built from with pynmeagps:
GGA, RMC, GLL, VTG, GSA, GST, ZDA, from any talker (GP, GN, GL, GA, BD,
GB, ...). Other valid sentences (GSV, proprietary ``$P...``) are counted in
``ignored`` and skipped. Bad ones are counted in ``bad`` by reason:
``no_checksum``, ``checksum``, ``parse`` (pynmeagps cannot make sense of
it), ``framing`` (bytes outside any sentence, a sentence cut by the next
``$`` or longer than NMEA allows). Nothing raises.

:class:`EpochAssembler` groups the sentences of one fix time into one fix.
Time-bearing sentences (GGA, RMC, GLL, GST, ZDA) carry the epoch's UTC
time of day; VTG and GSA carry none and belong to the epoch they arrive in.
An epoch ends when a sentence with another time arrives, or when the
sentence type that ended the two previous epochs arrives (the receiver's
cycle, learnt, so a fix is published as soon as it is complete instead of
one cycle late). Every field the receiver did not give is None:

- ``fix``: GGA quality; without GGA, RMC/GLL mode (A 1, D 2, E 6, R 4,
  F 5, N 0) or status (V 0); 0 when nothing says.
- ``lat_deg``/``lon_deg``: GGA when its quality is not 0, else RMC or GLL
  when their status is A. A sentence that says its position is invalid
  has not given one.
- ``alt_msl_m``, ``geoid_sep_m``, ``num_sats``: GGA. ``hdop``: GGA, else GSA.
- ``speed_mps``, ``course_deg`` (true): RMC, else VTG.
- ``pos_std_m``: GST [std lat, std lon, std alt] = [N, E, D] in metres.
- ``t_utc_ns``: the epoch's time of day on the date from RMC or ZDA of the
  same epoch, else the last date seen (rolled over at midnight), else None:
  a time of day without a date is not a time.

A checksum only says the sentence arrived as sent, not that the receiver
sent sense. A value no receiver can mean (:data:`RANGES`: a negative HDOP,
a course of 999 deg, an altitude of 1e300 m, a satellite count beyond 255; a
date outside :data:`UTC_YEARS`) becomes None and counts one ``range_errors``;
the rest of the fix is kept. A position that cannot be one
(latitude above 90 deg, minutes of 60 or more, a hemisphere other than
N/S and E/W, a GGA quality outside 0..9) gives no position, also counted.

:func:`encode_epoch` is the other way: the sentences a receiver sends for one
fix (the simulator's receiver; tests).
"""

from __future__ import annotations

import datetime as dt
import math
from collections import Counter
from dataclasses import dataclass, field

from pynmeagps import GET, VALCKSUM, NMEAMessage, NMEAReader

from .sentences import LineSplitter, checked_body

KNOT_MPS = 1852.0 / 3600.0
MAX_SENTENCE = 120  # NMEA says 82 characters; receivers exceed it, nothing sane exceeds this
BAD_REASONS = ("no_checksum", "checksum", "parse", "framing")   # what NmeaParser counts in ``bad``
USED = frozenset({"GGA", "RMC", "GLL", "VTG", "GSA", "GST", "ZDA"})
TIMED = frozenset({"GGA", "RMC", "GLL", "GST", "ZDA"})
MODE_FIX = {"A": 1, "D": 2, "E": 6, "R": 4, "F": 5, "N": 0, "M": 0, "S": 0}
# What a receiver can mean, per GpsFix field (inclusive); outside it the field is nil and counted.
# HDOP 99.99 is what receivers send for "unknown"; altitude and speed are the COCOM limits and then some.
RANGES = {"hdop": (0.0, 100.0), "course_deg": (0.0, 360.0), "speed_mps": (0.0, 1000.0),
          "alt_msl_m": (-1000.0, 20000.0), "geoid_sep_m": (-200.0, 200.0), "num_sats": (0, 255)}
UTC_YEARS = (1980, 2100)   # a date outside (a ZDA's two-digit year read as 94 AD) is no date at all
POSITION_AT = {"GGA": 1, "RMC": 2, "GLL": 0}  # where lat, N/S, lon, E/W start among a sentence's fields


@dataclass(frozen=True)
class Sentence:
    """One valid sentence of a used type."""

    talker: str
    kind: str  # GGA, RMC, ...
    msg: object  # pynmeagps NMEAMessage
    t_rx_ns: int
    size: int
    index: int  # position in the stream of valid used sentences, 0, 1, ...
    fields: tuple[bytes, ...] = ()  # the raw fields after the address


    @property
    def name(self) -> str:
        return self.talker + self.kind


def _value(msg, name: str):
    """A field of a pynmeagps message, None when empty or absent or not finite."""
    value = getattr(msg, name, "")
    if value == "" or value is None:
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# Fields pynmeagps turns into "" when it cannot read them, by position after the address.
# A field that was sent but could not be read makes the sentence a parse error, not a nil.
_STRICT = {"GGA": {"time": 0, "lat": 1, "lon": 3}, "RMC": {"time": 0, "lat": 2, "lon": 4, "date": 8},
           "GLL": {"lat": 0, "lon": 2, "time": 4}, "GST": {"time": 0}, "ZDA": {"time": 0}}


class NmeaParser:
    """Byte stream -> checked, parsed sentences of the used types."""

    def __init__(self, byte_ns: int = 0):
        self.byte_ns = byte_ns
        self.bad: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.ok = 0
        self._index = 0
        # a log may end without CR LF: its last sentence still counts
        self.lines = LineSplitter(self.bad, MAX_SENTENCE, byte_ns, partial_is_line=True)

    def reset(self) -> None:
        """A new connection: an unfinished sentence is dropped (``framing``)."""
        self.lines.reset()

    def feed(self, data: bytes, t_rx_ns: int = 0, final: bool = False) -> list[Sentence]:
        out: list[Sentence] = []
        for line, t_line_ns, size in self.lines.feed(data, t_rx_ns, final):
            self._line(line, t_line_ns, size, out)
        return out

    @staticmethod
    def _lost_field(kind: str, body: bytes, msg) -> bool:
        raw = body.split(b",")[1:]
        for name, pos in _STRICT.get(kind, {}).items():
            if pos < len(raw) and raw[pos].strip() and getattr(msg, name, "") == "":
                return True
        return False

    def _line(self, line: bytes, t_rx_ns: int, size: int, out: list[Sentence]) -> None:
        body = checked_body(line, strip_checksum=True)
        if isinstance(body, str):
            self.bad[body] += 1
            return
        address = body.split(b",", 1)[0]
        if address[:1] == b"P" or len(address) != 5:
            self.ignored[address.decode(errors="replace")[:8]] += 1
            return
        kind = address[2:].decode(errors="replace")
        if kind not in USED:
            self.ignored[kind] += 1
            return
        try:
            msg = NMEAReader.parse(line + b"\r\n", validate=VALCKSUM)
        except Exception:  # pynmeagps raises several error types (and builtins) on malformed fields
            msg = None
        if msg is None or getattr(msg, "msgID", None) != kind or self._lost_field(kind, body, msg):
            self.bad["parse"] += 1
            return
        self.ok += 1
        out.append(Sentence(address[:2].decode(), kind, msg, t_rx_ns, size, self._index,
                            tuple(body.split(b",")[1:])))
        self._index += 1


@dataclass
class Epoch:
    """The sentences of one fix time, as they arrive."""

    tod: dt.time | None = None
    sentences: list[Sentence] = field(default_factory=list)

    def kinds(self) -> set[str]:
        return {s.kind for s in self.sentences}

    def first(self, kind: str) -> Sentence | None:
        for s in self.sentences:
            if s.kind == kind:
                return s
        return None


@dataclass(frozen=True)
class Fix:
    """An assembled fix: GpsFix fields (without bus header and times) plus provenance."""

    fields: dict
    tod: dt.time | None
    date: dt.date | None
    t_utc_ns: int | None
    t_rx_first_ns: int
    tx_first_ns: int
    t_rx_last_ns: int
    indices: tuple[int, ...]


def _minutes_ok(text: bytes) -> bool:
    """``ddmm.mmmm`` / ``dddmm.mmmm``: are the minutes below 60?"""
    dot = text.find(b".")
    whole = text if dot < 0 else text[:dot]
    try:
        return float(text[len(whole) - 2:]) < 60.0
    except ValueError:
        return False


def _position(s: Sentence) -> tuple[float, float] | str | None:
    """The sentence's position in degrees, "range" if it cannot be one, None if it has none."""
    lat, lon = _value(s.msg, "lat"), _value(s.msg, "lon")
    if not (isinstance(lat, float) and isinstance(lon, float)):
        return None
    at = POSITION_AT[s.kind]
    raw = s.fields[at:at + 4]
    if (len(raw) == 4 and raw[1] in (b"N", b"S") and raw[3] in (b"E", b"W") and _minutes_ok(raw[0])
            and _minutes_ok(raw[2]) and abs(lat) <= 90.0 and abs(lon) <= 180.0):
        return lat, lon
    return "range"


def _tod_of(s: Sentence) -> dt.time | None:
    value = _value(s.msg, "time")
    return value if isinstance(value, dt.time) else None


class EpochAssembler:
    """Sentences -> fixes, one per epoch (see the module doc)."""

    def __init__(self, byte_ns: int = 0):
        self.byte_ns = byte_ns
        self.epoch = Epoch()
        self.last_date: dt.date | None = None
        self.last_tod: dt.time | None = None
        self._ends: list[str] = []  # last kind of the epochs closed by a time change
        self.range_errors = 0

    @property
    def end_kind(self) -> str | None:
        return self._ends[-1] if len(self._ends) >= 2 and self._ends[-1] == self._ends[-2] else None

    def push(self, s: Sentence) -> list[Fix]:
        out: list[Fix] = []
        tod = _tod_of(s) if s.kind in TIMED else None
        ep = self.epoch
        if ep.sentences:
            new_time = tod is not None and ep.tod is not None and tod != ep.tod
            repeated = s.kind in TIMED and s.kind in ep.kinds()
            if new_time or repeated:
                if new_time:
                    self._ends = (self._ends + [ep.sentences[-1].kind])[-2:]
                out.extend(self._close())
        ep = self.epoch
        if tod is not None and ep.tod is None:
            ep.tod = tod
        ep.sentences.append(s)
        if s.kind == self.end_kind:
            out.extend(self._close())
        return out

    def flush(self) -> list[Fix]:
        """Close the open epoch (end of stream, or the receiver went quiet)."""
        return self._close()

    def _close(self) -> list[Fix]:
        ep, self.epoch = self.epoch, Epoch()
        if not ep.sentences:
            return []
        return [self._build(ep)]

    def _date_of(self, ep: Epoch) -> dt.date | None:
        rmc, zda = ep.first("RMC"), ep.first("ZDA")
        date = None
        if rmc is not None and isinstance(_value(rmc.msg, "date"), dt.date):
            date = rmc.msg.date
        elif zda is not None:
            try:
                date = dt.date(int(zda.msg.year), int(zda.msg.month), int(zda.msg.day))
            except (TypeError, ValueError, AttributeError, OverflowError):
                date = None
        if date is not None and not UTC_YEARS[0] <= date.year <= UTC_YEARS[1]:
            self.range_errors += 1
            date = None
        if date is None and self.last_date is not None and ep.tod is not None:
            date = self.last_date
            if self.last_tod is not None and _seconds(ep.tod) < _seconds(self.last_tod) - 43200:
                date = date + dt.timedelta(days=1)  # midnight passed since the last dated epoch
        if date is not None and ep.tod is not None:
            self.last_date, self.last_tod = date, ep.tod
        return date

    def _build(self, ep: Epoch) -> Fix:
        gga, rmc, gll = ep.first("GGA"), ep.first("RMC"), ep.first("GLL")
        vtg, gsa, gst = ep.first("VTG"), ep.first("GSA"), ep.first("GST")
        f: dict = dict(fix=0, lat_deg=None, lon_deg=None, alt_msl_m=None, geoid_sep_m=None, num_sats=None,
                       hdop=None, speed_mps=None, course_deg=None, pos_std_m=None)
        quality = _value(gga.msg, "quality") if gga else None
        if quality is not None and not 0 <= int(quality) <= 9:
            self.range_errors += 1  # not a GGA quality: GGA has not said whether its position holds
            quality = None
        if quality is not None:
            f["fix"] = int(quality)
        else:
            for s in (rmc, gll):
                if s is None:
                    continue
                mode = _value(s.msg, "posMode")
                if _value(s.msg, "status") == "V":
                    f["fix"] = 0
                elif mode in MODE_FIX:
                    f["fix"] = MODE_FIX[mode]
                elif _value(s.msg, "status") == "A":
                    f["fix"] = 1
                break
        claimed = f["fix"]
        for s, valid in ((gga, bool(quality)), (rmc, rmc is not None and _value(rmc.msg, "status") == "A"),
                         (gll, gll is not None and _value(gll.msg, "status") == "A")):
            if s is None or not valid:
                continue
            position = _position(s)
            if position == "range":
                self.range_errors += 1  # and the next sentence with a position may still give one
                f["fix"] = 0  # a fix is a position: none unless that next sentence gives one
            elif position is not None:
                f["lat_deg"], f["lon_deg"], f["fix"] = *position, claimed
                break
        if gga is not None:
            f["alt_msl_m"] = _float(_value(gga.msg, "alt"))
            f["geoid_sep_m"] = _float(_value(gga.msg, "sep"))
            sats = _value(gga.msg, "numSV")
            f["num_sats"] = int(sats) if isinstance(sats, int) and sats >= 0 else None
            f["hdop"] = _float(_value(gga.msg, "HDOP"))
        if f["hdop"] is None and gsa is not None:
            f["hdop"] = _float(_value(gsa.msg, "HDOP"))
        if rmc is not None and _float(_value(rmc.msg, "spd")) is not None:
            f["speed_mps"] = _float(_value(rmc.msg, "spd")) * KNOT_MPS
        elif vtg is not None:
            kmh, kn = _float(_value(vtg.msg, "sogk")), _float(_value(vtg.msg, "sogn"))
            f["speed_mps"] = kmh / 3.6 if kmh is not None else (kn * KNOT_MPS if kn is not None else None)
        course = _float(_value(rmc.msg, "cog")) if rmc is not None else None
        if course is None and vtg is not None:
            course = _float(_value(vtg.msg, "cogt"))
        f["course_deg"] = course
        if gst is not None:
            std = [_float(_value(gst.msg, n)) for n in ("stdLat", "stdLong", "stdAlt")]
            f["pos_std_m"] = std if all(v is not None and v >= 0 for v in std) else None
        for name, (low, high) in RANGES.items():
            if f[name] is not None and not low <= f[name] <= high:
                f[name] = None
                self.range_errors += 1
        if f["course_deg"] == 360.0:
            f["course_deg"] = 0.0
        seen: list[str] = []
        for s in ep.sentences:
            if s.name not in seen:
                seen.append(s.name)
        f["sentences"] = seen
        date = self._date_of(ep)
        t_utc_ns = None
        if date is not None and ep.tod is not None:
            stamp = dt.datetime.combine(date, ep.tod.replace(tzinfo=None), tzinfo=dt.timezone.utc)
            t_utc_ns = int(stamp.timestamp()) * 1_000_000_000 + ep.tod.microsecond * 1000
        first = ep.sentences[0]
        return Fix(f, ep.tod, date, t_utc_ns, first.t_rx_ns, first.size * self.byte_ns, ep.sentences[-1].t_rx_ns,
                   tuple(s.index for s in ep.sentences))


def _seconds(t: dt.time) -> float:
    return t.hour * 3600 + t.minute * 60 + t.second + t.microsecond * 1e-6


def _float(value) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


class NmeaDecoder:
    """Bytes -> fixes: :class:`NmeaParser` and :class:`EpochAssembler` together."""

    def __init__(self, byte_ns: int = 0):
        self.parser = NmeaParser(byte_ns)
        self.assembler = EpochAssembler(byte_ns)

    def feed(self, data: bytes, t_rx_ns: int = 0, final: bool = False) -> list[Fix]:
        out: list[Fix] = []
        for s in self.parser.feed(data, t_rx_ns, final=final):
            out.extend(self.assembler.push(s))
        if final:
            out.extend(self.assembler.flush())
        return out

    def flush(self) -> list[Fix]:
        return self.assembler.flush()

    def reset(self) -> list[Fix]:
        """A new connection: drop the unfinished sentence, and close the open epoch (its
        sentences are complete, but the new connection's must not join it): its fix, if any."""
        self.parser.reset()
        return self.assembler.flush()


# --------------------------------------------------------------------------- encoder
def _utc(t_utc_ns: int) -> dt.datetime:
    return dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc) + dt.timedelta(microseconds=t_utc_ns // 1000)


def _svids(prns) -> dict:
    # unused slots must be empty fields, not 0 (pynmeagps fills missing ones with 0)
    return {f"svid_{i + 1:02d}": (int(prns[i]) if i < len(prns) else "") for i in range(12)}


def encode_epoch(talker: str, t_utc_ns: int, fix: dict | None, *, gst: bool) -> list[bytes]:
    """The sentences a receiver sends for one epoch (GGA, RMC, GSA, VTG and optionally GST), built with pynmeagps.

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
    knots = round(fix["speed_mps"] / KNOT_MPS, 3)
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
