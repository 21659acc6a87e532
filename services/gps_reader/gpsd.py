"""gpsd JSON (``?WATCH={"enable":true,"json":true}``) to GpsFix fields (pure, no I/O).

gpsd reports a TPV object per fix update, SKY with the dilutions and the
satellites used, and GST with the error estimates. :class:`GpsdDecoder`
splits the stream into JSON lines and turns each TPV into a fix, with
``hdop``/``num_sats`` from the latest SKY and ``pos_std_m`` from the latest
GST of the same time. gpsd's ``mode`` (0/1 no fix, 2 2D, 3 3D) and
``status`` (2 DGPS, 3 RTK fixed, 4 RTK float, 5 dead reckoning, 6 GNSS+DR)
map to the GGA quality of ``fix``: no fix 0, DGPS 2, RTK 4, float RTK 5,
DR 6, anything else with a fix 1. Position only when ``mode >= 2``,
altitude only when ``mode == 3``. Lines that are not JSON objects count as
``parse`` errors; objects of other classes are ignored. A value no receiver
can mean (the ranges of :data:`devices.nmea.RANGES`, a position beyond
+-90 / +-180 deg) becomes nil and counts one ``range``; the rest of the fix
is kept.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from collections import Counter
from dataclasses import dataclass

from devices.nmea import RANGES, UTC_YEARS

WATCH = b'?WATCH={"enable":true,"json":true}\n'
STATUS_FIX = {2: 2, 3: 4, 4: 5, 5: 6, 6: 6}
MAX_LINE = 65536


@dataclass(frozen=True)
class GpsdFix:
    fields: dict
    t_utc_ns: int | None
    t_rx_ns: int


def parse_time(text) -> int | None:
    """gpsd's ISO 8601 UTC time ("2015-04-13T20:26:40.000Z") -> ns since the epoch."""
    if not isinstance(text, str):
        return None
    try:
        stamp = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        return None
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=dt.timezone.utc)
    if not UTC_YEARS[0] <= stamp.year <= UTC_YEARS[1]:
        return None
    seconds = int(stamp.replace(microsecond=0).timestamp())
    return seconds * 1_000_000_000 + stamp.microsecond * 1000


def _num(obj: dict, name: str) -> float | None:
    value = obj.get(name)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


class GpsdDecoder:
    def __init__(self):
        self.buf = bytearray()
        self.bad: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.ok = 0
        self.sky: dict | None = None
        self.gst: dict | None = None

    def feed(self, data: bytes, t_rx_ns: int = 0) -> list[GpsdFix]:
        self.buf += data
        out: list[GpsdFix] = []
        while True:
            end = self.buf.find(b"\n")
            if end < 0:
                if len(self.buf) > MAX_LINE:
                    self.bad["framing"] += 1
                    self.buf.clear()
                break
            line = bytes(self.buf[:end]).strip()
            del self.buf[:end + 1]
            if not line:
                continue
            try:
                obj = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                obj = None
            if not isinstance(obj, dict):
                self.bad["parse"] += 1
                continue
            kind = obj.get("class")
            if kind == "SKY":
                self.sky = obj
            elif kind == "GST":
                self.gst = obj
            elif kind == "TPV":
                fix = self._tpv(obj, t_rx_ns)
                if fix is not None:
                    out.append(fix)
                    self.ok += 1
                continue
            self.ignored[str(kind)] += 1
        return out

    def _tpv(self, tpv: dict, t_rx_ns: int) -> GpsdFix | None:
        mode = tpv.get("mode", 0)
        if not isinstance(mode, int):
            self.bad["parse"] += 1
            return None
        status = tpv.get("status", 1)
        used = ["TPV"]
        f: dict = dict(fix=0, lat_deg=None, lon_deg=None, alt_msl_m=None, geoid_sep_m=None, num_sats=None,
                       hdop=None, speed_mps=None, course_deg=None, pos_std_m=None)
        if mode >= 2:
            lat, lon = _num(tpv, "lat"), _num(tpv, "lon")
            if lat is not None and lon is not None and abs(lat) <= 90 and abs(lon) <= 180:
                f["lat_deg"], f["lon_deg"] = lat, lon
                f["fix"] = STATUS_FIX.get(status, 1) if isinstance(status, int) else 1
            elif lat is not None and lon is not None:
                self.bad["range"] += 1
        if mode >= 3:
            f["alt_msl_m"] = _num(tpv, "altMSL") if "altMSL" in tpv else _num(tpv, "alt")
        f["geoid_sep_m"] = _num(tpv, "geoidSep")
        speed = _num(tpv, "speed")
        f["speed_mps"] = speed if speed is not None and speed >= 0 else None
        f["course_deg"] = _num(tpv, "track")
        t_utc_ns = parse_time(tpv.get("time"))
        if t_utc_ns is None and isinstance(tpv.get("time"), str):
            self.bad["range"] += 1      # a time no receiver means (year 1): no time, the position kept
        if self.sky is not None:
            f["hdop"] = _num(self.sky, "hdop")
            n_used = self.sky.get("uSat")
            if not isinstance(n_used, int) and isinstance(self.sky.get("satellites"), list):
                n_used = sum(1 for s in self.sky["satellites"] if isinstance(s, dict) and s.get("used"))
            f["num_sats"] = n_used if isinstance(n_used, int) and n_used >= 0 else None
            used.append("SKY")
        if self.gst is not None and (t_utc_ns is None or parse_time(self.gst.get("time")) == t_utc_ns):
            std = [_num(self.gst, n) for n in ("lat", "lon", "alt")]
            if all(v is not None and v >= 0 for v in std):
                f["pos_std_m"] = std
                used.append("GST")
        for name, (low, high) in RANGES.items():
            if f[name] is not None and not low <= f[name] <= high:
                f[name] = None
                self.bad["range"] += 1
        if f["course_deg"] == 360.0:
            f["course_deg"] = 0.0
        f["sentences"] = used
        return GpsdFix(f, t_utc_ns, t_rx_ns)
