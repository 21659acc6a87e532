"""Cursor-on-Target for TAK: the events ATAK and WinTAK show well, and a sender that never blocks.

Events (pure, no I/O)
---------------------
:func:`position_event` turns one fused :class:`bus_schema.NavState` into a
friendly-ground-unit report (``a-f-G-U-C``) in the form ATAK's own
self-reports take:

- ``uid`` ``d2s2-{unit}``; ``how`` ``m-g`` (machine, GPS) when the fusion
  mode is ``gps``, else ``h-e`` (estimated: dead reckoning, standing still,
  initializing).
- ``time``/``start`` are the station's clock when the event is made;
  ``stale`` is :attr:`CotOptions.stale_s` after the fix was first heard, so
  a unit that goes quiet greys out on every TAK client by itself, and a CIM
  whose clock is off does not make its events stale on arrival.
- ``point``: ``ce`` is ``sqrt(sigma_n² + sigma_e²)`` and ``le`` is
  ``sigma_d``, both one sigma in metres from ``pos_std_ned_m`` (the CoT
  schema defines both as 1-sigma; ATAK stores them in its CE90/LE90 fields
  and shows them as the accuracy); 9999999.0 is CoT's "unknown".
- ``detail``: ``contact callsign``, ``__group name role`` (ATAK's team
  colour and role), ``track course speed``, ``precisionlocation
  geopointsrc altsrc`` with ATAK's source words (``GeoPointMetaData``):
  ``GPS`` for a GPS-aided fix, ``ESTIMATED`` for dead reckoning, ``???``
  (ATAK's unknown) for an unknown height; ``remarks`` in words.

:func:`alert_event` turns a man-down :class:`bus_schema.Alert` into ATAK's
emergency, in the form ATAK's ``EmergencyManager`` sends: an ``alarm`` or a
``manual`` alert is a "911 Alert" (``b-a-o-tbl``, uid ``d2s2-{unit}-9-1-1``,
``<link uid="d2s2-{unit}" type="a-f-G-U-C" relation="p-p"/>``, contact
callsign ``{callsign}-Alert``, ``<emergency type="911 Alert">callsign``);
``cleared`` is its cancel (``b-a-o-can``, the same uid,
``<emergency cancel="true">``). A ``pre_alarm`` is *not* an emergency:
a PASS pre-alarm is the device warning its own wearer, who resets it by
moving; raising a 911 on every TAK screen for it would train the team to
ignore the real one. It gives ``None``; the station can put it into the
unit's position remarks (``position_event(..., note="PASS pre-alarm")``).
ATAK repeats its own emergency while it lasts and so should the station
(every CoT period); a lost packet on the mesh then costs one period, and
the emergency's own ``stale`` (:attr:`CotOptions.alert_stale_s`) keeps it
on screen if the station itself goes silent.

Sender
------
:class:`CotOut` takes bytes through :meth:`CotOut.send`, which only appends
to a bounded in-memory queue (a few microseconds, whatever the network
does), and sends from its own thread running an asyncio loop: ``udp://``
(mesh SA, unicast or multicast), ``tcp://`` (TAK server streaming) and
``tls://`` (TAK server SSL, client certificate). A server that is away is
retried with exponential backoff (0.5 s doubling to 30 s); when the queue
is full the oldest position report is dropped, never an emergency (those
have their own queue and go first).

Why not ``pytak``: pytak (7.x) is asyncio too, but its ``CLITool`` opens
the connection once and stops on the first error (no reconnect), its
full-queue policy drops the oldest item whatever it is (an emergency
included), and it wants its own configparser config and loggers. What the
station needs is a small stdlib asyncio sender, written here.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import ssl
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Mapping
from urllib.parse import urlparse

from bus_schema import Alert, NavState

log = logging.getLogger("bft.cot")

UNKNOWN = 9999999.0          # CoT's value for an unknown height or error
UNIT_TYPE = "a-f-G-U-C"      # MIL-STD-2525: friendly, ground, unit, combat
EMERGENCY_TYPE = "b-a-o-tbl"  # ATAK's "911 Alert"
CANCEL_TYPE = "b-a-o-can"
XML_DECLARATION = b'<?xml version="1.0" encoding="UTF-8" standalone="yes"?>'

# ATAK's team colours and roles (``__group name`` / ``role``); anything else shows as unknown.
TEAM_COLOURS = ("White", "Yellow", "Orange", "Magenta", "Red", "Maroon", "Purple", "Dark Blue", "Blue",
                "Cyan", "Teal", "Green", "Dark Green", "Brown")
TEAM_ROLES = ("Team Member", "Team Lead", "HQ", "Sniper", "Medic", "Forward Observer", "RTO", "K9")

COURSE_FROM_VELOCITY_MPS = 0.3  # slower than this the velocity's direction is noise: use the heading


@dataclass(frozen=True)
class CotOptions:
    """How the team appears on TAK.

    ``stale_s``: a position report is valid this long after its fix was
    heard (a few CoT periods, so one lost datagram does not grey a unit).
    ``alert_stale_s``: the same for an emergency, longer, so a station that
    goes silent does not take a man-down alarm off the screens.
    """

    callsign_prefix: str = ""
    group: str = "Cyan"
    role: str = "Team Member"
    stale_s: float = 10.0
    alert_stale_s: float = 60.0

    def __post_init__(self):
        if self.group not in TEAM_COLOURS:
            raise ValueError(f"team colour must be one of {', '.join(TEAM_COLOURS)}; got {self.group!r}")
        if self.role not in TEAM_ROLES:
            raise ValueError(f"role must be one of {', '.join(TEAM_ROLES)}; got {self.role!r}")
        if not all(math.isfinite(s) and s > 0 for s in (self.stale_s, self.alert_stale_s)):
            raise ValueError("stale times must be finite numbers of seconds > 0")

    def callsign(self, unit: str) -> str:
        return f"{self.callsign_prefix}{unit}"


def unit_uid(unit: str) -> str:
    return f"d2s2-{unit}"


def _iso(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def _event(uid: str, kind: str, how: str, now_ns: int, stale_s: float) -> ET.Element:
    return ET.Element("event", {"version": "2.0", "uid": uid, "type": kind, "how": how,
                                "time": _iso(now_ns), "start": _iso(now_ns),
                                "stale": _iso(now_ns + int(max(stale_s, 0.0) * 1e9))})


def _point(parent: ET.Element, lat_deg: float, lon_deg: float, h_m: float | None, nav: NavState | None) -> None:
    """``ce``/``le`` one sigma from ``nav.pos_std_ned_m`` [n, e, d] in metres; unknown without a nav."""
    ce = le = UNKNOWN
    if nav is not None:
        sigma_n_m, sigma_e_m, sigma_d_m = nav.pos_std_ned_m
        ce = math.hypot(sigma_n_m, sigma_e_m)
        if h_m is not None:
            le = sigma_d_m
    ET.SubElement(parent, "point", {
        "lat": f"{lat_deg:.7f}", "lon": f"{lon_deg:.7f}",
        "hae": f"{h_m:.1f}" if h_m is not None else f"{UNKNOWN:.1f}",
        "ce": f"{ce:.1f}", "le": f"{le:.1f}",
    })


def _how(nav: NavState | None) -> str:
    return "m-g" if nav is not None and nav.mode == "gps" else "h-e"


def _bytes(event: ET.Element) -> bytes:
    return XML_DECLARATION + ET.tostring(event, encoding="utf-8", xml_declaration=False)


_MODE_WORDS = {"gps": "GPS", "dead_reckoning": "dead reckoning", "stationary": "standing still",
               "initializing": "initializing"}


def position_event(nav: NavState, *, now_ns: int, age_s: float = 0.0, options: CotOptions = CotOptions(),
                   note: str | None = None) -> bytes:
    """One unit's position report (``a-f-G-U-C``), as UTF-8 XML with a declaration.

    Parameters
    ----------
    nav : NavState
        The unit's newest fused state; it must have a position.
    now_ns : int
        The station's time, ns since the Unix epoch: ``time`` and ``start``.
    age_s : float
        How long ago the station first heard this fix, s; ``stale`` is
        ``options.stale_s - age_s`` after ``now_ns``.
    note : str, optional
        Words put first in ``remarks`` (e.g. a PASS pre-alarm).
    """
    if nav.lat_deg is None or nav.lon_deg is None:
        raise ValueError(f"{nav.unit}: no position to report")
    event = _event(unit_uid(nav.unit), UNIT_TYPE, _how(nav), now_ns, options.stale_s - age_s)
    _point(event, nav.lat_deg, nav.lon_deg, nav.h_m, nav)
    detail = ET.SubElement(event, "detail")
    callsign = options.callsign(nav.unit)
    ET.SubElement(detail, "contact", {"callsign": callsign})
    ET.SubElement(detail, "__group", {"name": options.group, "role": options.role})
    speed_mps = math.hypot(nav.vel_ned_mps[0], nav.vel_ned_mps[1])
    # ATAK draws the course as the marker's direction of travel; a walker's velocity direction
    # is meaningful only while walking, the filter's heading always.
    course_deg = (math.degrees(math.atan2(nav.vel_ned_mps[1], nav.vel_ned_mps[0]))
                  if speed_mps >= COURSE_FROM_VELOCITY_MPS else nav.yaw_deg)
    course_deg = round(course_deg % 360.0, 1) % 360.0   # 359.96 is written 0.0, not 360.0
    ET.SubElement(detail, "track", {"course": f"{course_deg:.1f}", "speed": f"{speed_mps:.2f}"})
    source = "GPS" if nav.mode == "gps" else "ESTIMATED"
    ET.SubElement(detail, "precisionlocation", {"geopointsrc": source,
                                                "altsrc": source if nav.h_m is not None else "???"})
    sigma_h_m = math.hypot(nav.pos_std_ned_m[0], nav.pos_std_ned_m[1])
    words = f"d2s2 {_MODE_WORDS.get(nav.mode, nav.mode)}, ±{sigma_h_m:.1f} m (1σ), walked {nav.dist_m:.0f} m"
    ET.SubElement(detail, "remarks").text = f"{note}; {words}" if note else words
    return _bytes(event)


def alert_event(alert: Alert, nav: NavState | None = None, *, now_ns: int | None = None,
                options: CotOptions = CotOptions()) -> bytes | None:
    """ATAK's emergency for a man-down alert: ``b-a-o-tbl`` for ``alarm``/``manual``,
    ``b-a-o-can`` for ``cleared``, ``None`` for a ``pre_alarm`` (see the module docstring).

    The point is the alert's own position (the unit's last fused one), else
    ``nav``'s, with ``ce``/``le`` from ``nav`` when given. An alarm with no
    position at all is still sent, at 0°, 0° with unknown errors and saying
    so in ``remarks``: who is down matters more than where.
    """
    if alert.kind == "pre_alarm":
        return None
    now_ns = time.time_ns() if now_ns is None else now_ns
    uid, callsign = unit_uid(alert.unit), options.callsign(alert.unit)
    cancel = alert.kind == "cleared"
    event = _event(f"{uid}-9-1-1", CANCEL_TYPE if cancel else EMERGENCY_TYPE, _how(nav), now_ns,
                   options.stale_s if cancel else options.alert_stale_s)
    if alert.lat_deg is not None and alert.lon_deg is not None:
        lat, lon, h_m, known = alert.lat_deg, alert.lon_deg, alert.h_m, True
    elif nav is not None and nav.lat_deg is not None and nav.lon_deg is not None:
        lat, lon, h_m, known = nav.lat_deg, nav.lon_deg, nav.h_m, True
    else:
        lat, lon, h_m, known = 0.0, 0.0, None, False
    _point(event, lat, lon, h_m, nav if known else None)
    detail = ET.SubElement(event, "detail")
    if cancel:
        ET.SubElement(detail, "emergency", {"cancel": "true"}).text = callsign
    else:
        ET.SubElement(detail, "link", {"uid": uid, "type": UNIT_TYPE, "relation": "p-p"})
        ET.SubElement(detail, "contact", {"callsign": f"{callsign}-Alert"})
        ET.SubElement(detail, "emergency", {"type": "911 Alert"}).text = callsign
    words = {"alarm": "PASS alarm", "manual": "manual alarm", "cleared": "alarm cleared"}[alert.kind]
    remarks = f"{callsign}: {words}" + (f": {alert.reason}" if alert.reason else "")
    ET.SubElement(detail, "remarks").text = remarks if known else f"{remarks} (position unknown)"
    return _bytes(event)


class PositionFeed:
    """The team's newest fixes as position events, once per CoT period.

    A fix's age is the station's: the team picture's receipt age when given
    (``ages_s``), else since this feed first saw that fix (by its ``t_ns``);
    either way ``stale`` counts on the station's own clock, whatever the
    CIM's says. A unit whose newest fix is ``options.stale_s`` old is no
    longer sent: every TAK client already shows it stale.
    """

    def __init__(self, options: CotOptions = CotOptions()):
        self.options = options
        self._first_seen_ns: dict[str, tuple[int, int]] = {}   # unit -> (nav.t_ns, station ns)

    def events(self, navs: Iterable[NavState], now_ns: int, *, ages_s: Mapping[str, float | None] | None = None,
               notes: Mapping[str, str] | None = None) -> list[bytes]:
        """Position events for ``navs`` at station time ``now_ns``; ``notes`` go first in a unit's remarks."""
        out = []
        for nav in navs:
            if nav.lat_deg is None:
                continue
            t_ns, seen_ns = self._first_seen_ns.get(nav.unit, (None, now_ns))
            if nav.t_ns != t_ns:
                self._first_seen_ns[nav.unit] = (nav.t_ns, now_ns)
                seen_ns = now_ns
            age_s = (ages_s or {}).get(nav.unit)
            if age_s is None:
                age_s = (now_ns - seen_ns) / 1e9
            if age_s >= self.options.stale_s:
                continue
            out.append(position_event(nav, now_ns=now_ns, age_s=age_s, options=self.options,
                                      note=(notes or {}).get(nav.unit)))
        return out


# --------------------------------------------------------------------------- destinations


@dataclass(frozen=True)
class CotTarget:
    """Where CoT goes: ``scheme`` udp | tcp | tls; for tls the client's certificate files."""

    scheme: str
    host: str
    port: int
    cert: Path | None = None
    key: Path | None = None
    ca: Path | None = None

    @property
    def url(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}"

    def ssl_context(self) -> ssl.SSLContext:
        """The client context for ``tls``: verifies the server against ``ca`` (the system's
        CAs without it) and presents ``cert``/``key``. Raises ValueError with the reason."""

        def no_password():
            raise ValueError("the key is encrypted; give an unencrypted key")

        try:
            context = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(self.ca) if self.ca else None)
            if self.cert:
                context.load_cert_chain(str(self.cert), str(self.key) if self.key else None, password=no_password)
        except (OSError, ssl.SSLError) as exc:
            reason = getattr(exc, "strerror", None) or exc
            raise ValueError(f"{self.url}: cannot load the TLS files: {reason}") from None
        return context


def parse_target(text: str, *, cert: str | None = None, key: str | None = None, ca: str | None = None) -> CotTarget:
    """``udp://HOST:PORT``, ``tcp://HOST:PORT`` or ``tls://HOST:PORT`` (with the cert files);
    raises ValueError naming what is wrong."""
    url = urlparse(text)
    try:
        port = url.port
    except ValueError:
        port = None
    if url.scheme not in ("udp", "tcp", "tls") or not url.hostname or not port or url.path not in ("", "/"):
        raise ValueError(f"--cot must be udp://HOST:PORT, tcp://HOST:PORT or tls://HOST:PORT, got {text!r}")
    paths = {}
    for name, value in (("cert", cert), ("key", key), ("ca", ca)):
        if value and url.scheme == "tls":
            path = Path(value)
            if not path.is_file():
                raise ValueError(f"--cot-{name} {value}: no such file")
            paths[name] = path
    target = CotTarget(url.scheme, url.hostname, port, **paths)
    if target.scheme == "tls":
        target.ssl_context()   # a bad certificate is a start-up error, not a retry loop
    return target


@dataclass(frozen=True)
class CotConfig:
    """Everything ``bft --cot`` needs: the destinations and how the team looks."""

    targets: tuple[CotTarget, ...]
    options: CotOptions = field(default_factory=CotOptions)
    period_s: float = 1.0


# --------------------------------------------------------------------------- sender


class _Link:
    """One destination: its queues, counters and the coroutine that keeps it connected."""

    def __init__(self, target: CotTarget, queue_len: int, backoff_s: tuple[float, float],
                 connect_timeout_s: float, write_timeout_s: float):
        self.target = target
        self.context = target.ssl_context() if target.scheme == "tls" else None
        self.positions: deque[bytes] = deque()
        self.urgent: deque[bytes] = deque()   # emergencies: never dropped, always first
        self.queue_len = queue_len
        self.backoff_s = backoff_s
        self.connect_timeout_s = connect_timeout_s
        self.write_timeout_s = write_timeout_s
        self.counts = {"sent": 0, "dropped": 0, "errors": 0, "reconnects": 0}
        self.connected = False
        self.wake: asyncio.Event | None = None   # made on the sender's loop

    def put(self, payload: bytes, urgent: bool) -> None:
        # Runs in the caller's thread. deque appends and pops are atomic; the length
        # check racing with the sender at worst drops one position too few.
        if urgent:
            self.urgent.append(payload)
            return
        if len(self.positions) >= self.queue_len:
            try:
                self.positions.popleft()
                self.counts["dropped"] += 1
            except IndexError:
                pass
        self.positions.append(payload)

    def _take(self) -> list[bytes]:
        out = []
        for queue in (self.urgent, self.positions):
            while True:
                try:
                    out.append(queue.popleft())
                except IndexError:
                    break
        return out

    async def run(self, stopping: asyncio.Event) -> None:
        """Connect, send, and on any failure wait (0.5 s doubling to the cap) and connect again."""
        delay_s = self.backoff_s[0]
        failures = 0
        ever_connected = False
        while not stopping.is_set():
            try:
                up = await asyncio.wait_for(self._open(), self.connect_timeout_s)
            except (OSError, asyncio.TimeoutError, ssl.SSLError) as exc:
                self.counts["errors"] += 1
                if failures == 0:   # one line per outage, not one per retry
                    log.warning("cot %s: cannot connect (%s); retrying with backoff up to %g s",
                                self.target.url, _reason(exc), self.backoff_s[1])
                failures += 1
            else:
                if ever_connected:
                    self.counts["reconnects"] += 1
                ever_connected, self.connected = True, True
                log.info("cot %s: connected", self.target.url)
                t_up = time.monotonic()
                try:
                    await self._pump(up, stopping)
                except (OSError, asyncio.TimeoutError, ssl.SSLError) as exc:
                    self.counts["errors"] += 1
                    log.warning("cot %s: connection lost (%s)", self.target.url, _reason(exc))
                finally:
                    self.connected = False
                    up.close()
                # A connection that held resets the backoff; one ended at once (a server
                # that rejects our certificate) keeps doubling it.
                if time.monotonic() - t_up >= self.backoff_s[1] / 2:
                    delay_s, failures = self.backoff_s[0], 0
                else:
                    failures += 1
            if stopping.is_set():
                break
            try:
                await asyncio.wait_for(stopping.wait(), delay_s)
            except asyncio.TimeoutError:
                pass
            delay_s = min(delay_s * 2, self.backoff_s[1])

    async def _open(self) -> _Stream | _Datagram:
        loop = asyncio.get_running_loop()
        if self.target.scheme == "udp":
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _DatagramErrors(self.counts), remote_addr=(self.target.host, self.target.port))
            return _Datagram(transport)
        reader, writer = await asyncio.open_connection(
            self.target.host, self.target.port, ssl=self.context,
            server_hostname=self.target.host if self.context else None)
        return _Stream(reader, writer, self.wake)

    async def _pump(self, up: _Stream | _Datagram, stopping: asyncio.Event) -> None:
        while True:
            if up.lost is not None:
                raise up.lost
            for payload in self._take():
                up.write(payload)
                self.counts["sent"] += 1
            await asyncio.wait_for(up.drain(), self.write_timeout_s)
            if stopping.is_set():
                return
            await self.wake.wait()
            self.wake.clear()


def _reason(exc: BaseException) -> str:
    if isinstance(exc, asyncio.TimeoutError):
        return "timed out"
    if isinstance(exc, ssl.SSLError):
        return f"TLS: {exc.reason or exc}"
    if isinstance(exc, OSError) and exc.errno:   # asyncio's "Connect call failed (...)" hides the reason
        return os.strerror(exc.errno)
    return str(exc) or type(exc).__name__


class _Stream:
    """A TCP or TLS connection to a TAK server. What the server sends (the other clients'
    reports) is read and dropped, so that it never backs up; its end wakes the pump."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, wake: asyncio.Event):
        self.writer = writer
        self.lost: OSError | None = None
        self._wake = wake
        self._reader = asyncio.get_running_loop().create_task(self._drain(reader))

    async def _drain(self, reader: asyncio.StreamReader) -> None:
        try:
            while await reader.read(65536):
                pass
            self.lost = ConnectionResetError("the server closed the connection")
        except OSError as exc:   # ssl.SSLError is an OSError
            self.lost = exc
        self._wake.set()

    def write(self, payload: bytes) -> None:
        self.writer.write(payload)

    async def drain(self) -> None:
        await self.writer.drain()

    def close(self) -> None:
        self._reader.cancel()
        self.writer.close()


class _Datagram:
    lost = None

    def __init__(self, transport: asyncio.DatagramTransport):
        self.transport = transport

    def write(self, payload: bytes) -> None:
        self.transport.sendto(payload)

    async def drain(self) -> None:
        return None

    def close(self) -> None:
        self.transport.close()


class _DatagramErrors(asyncio.DatagramProtocol):
    """UDP is fire and forget: an ICMP error (nobody listening) is counted, not fatal."""

    def __init__(self, counts: dict[str, int]):
        self.counts = counts

    def error_received(self, exc: Exception) -> None:
        self.counts["errors"] += 1


class CotOut:
    """Sends CoT to every target from its own thread; :meth:`send` never blocks the caller.

    Parameters
    ----------
    targets : iterable of CotTarget
        Each gets every event, with its own queue and connection.
    queue_len : int
        Position events kept per target while it is away; when full the
        oldest is dropped (counted in ``dropped``). Emergencies are never
        dropped.
    backoff_s : (float, float)
        First and largest wait between connection attempts, s.
    connect_timeout_s, write_timeout_s : float
        A connect (TLS handshake included), or a server that stops reading,
        taking longer than this counts as the server being away.
    """

    def __init__(self, targets: Iterable[CotTarget], *, queue_len: int = 256,
                 backoff_s: tuple[float, float] = (0.5, 30.0), connect_timeout_s: float = 5.0,
                 write_timeout_s: float = 10.0):
        self.links = [_Link(t, queue_len, backoff_s, connect_timeout_s, write_timeout_s) for t in targets]
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._wake_pending = False
        self._closed = False
        self._flush_s = 1.0
        self._thread = threading.Thread(target=self._run, name="cot-out", daemon=True)
        self._thread.start()
        self._ready.wait(5.0)

    def send(self, payload: bytes, *, urgent: bool = False) -> None:
        """Queue one event for every target and return at once. ``urgent`` for emergencies."""
        if self._closed:
            return
        for link in self.links:
            link.put(payload, urgent)
        if not self._wake_pending:   # one wake-up per burst, not one per event
            self._wake_pending = True
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:     # the loop has just closed
                pass

    def _wake(self) -> None:
        self._wake_pending = False
        for link in self.links:
            link.wake.set()

    def counters(self) -> dict[str, int]:
        """Summed over the targets: sent, dropped, errors, reconnects, queued, connected."""
        out = {name: sum(link.counts[name] for link in self.links) for name in ("sent", "dropped", "errors",
                                                                                 "reconnects")}
        out["queued"] = sum(len(link.positions) + len(link.urgent) for link in self.links)
        out["connected"] = sum(link.connected for link in self.links)
        return out

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stopping = asyncio.Event()
        for link in self.links:
            link.wake = asyncio.Event()
        self._ready.set()
        tasks = [asyncio.ensure_future(link.run(self._stopping)) for link in self.links]
        await self._stopping.wait()
        for link in self.links:
            link.wake.set()
        # What is queued gets a moment to go out on a live connection; a hanging connect does not wait.
        live = [task for task, link in zip(tasks, self.links) if link.connected]
        _, pending = await asyncio.wait(live, timeout=self._flush_s) if live else (set(), set())
        pending |= {task for task in tasks if not task.done()}
        for task in pending:
            task.cancel()
        await asyncio.gather(*pending, return_exceptions=True)

    def close(self, flush_s: float = 1.0) -> None:
        """Stop the sender: a live connection gets ``flush_s`` to send what is queued."""
        if self._closed:
            return
        self._closed = True
        self._flush_s = flush_s
        try:
            self._loop.call_soon_threadsafe(self._stopping.set)
        except RuntimeError:
            pass
        self._thread.join(flush_s + 2.0)
        for link in self.links:
            link.counts["dropped"] += len(link.positions)
            link.positions.clear()

    def __enter__(self) -> "CotOut":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
