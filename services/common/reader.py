"""The one serial read loop shared by the device readers.

A reader service is a pure parser plus this loop::

    with ReaderService("imu-reader", bus, rates=("frames_ok",)) as svc:
        port = PortConfig(url, baud, device="imu")
        read_loop(svc, port, on_data=lambda data, t_rx_ns: ...)

The loop opens the port with ``serial.serial_for_url`` (so ``/dev/ttyUSB0``,
``/dev/pts/N``, ``socket://host:port`` and ``rfc2217://...`` all work),
reads whatever bytes are waiting, stamps them with the host clock
(``t_rx_ns``, taken right after the read returns, i.e. when the chunk's last
byte was read), publishes them as a :class:`~bus_schema.messages.RawChunk`
(unless ``raw`` is off) and hands them to the parser; it says once at start, on
stdout, what it reads and what it publishes (:func:`start_line`). When the port is
missing, disappears or errors, it is reopened with exponential backoff;
every reopen after a loss counts one ``reconnects`` once the port proves
alive (bytes arrive, or it stays open a second without error). Nothing
raised by the port or by the parser leaves the loop: a parser bug is counted
(``parser_errors``) and logged, and the loop goes on with the next bytes.

Health status is "degraded" while the port is not open (Bluetooth serial
ports come and go), "ok" otherwise; its ``detail`` says so in words for a
person. What the reader knows of its device (model, port, baud, format, ...)
is a typed :class:`~bus_schema.messages.DeviceInfo` on ``device/{device}``,
published by :class:`ReaderService` at start and repeated (docs/bus.md).
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
import urllib.parse
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping, TypeVar

import serial

from bus_schema import codec, keys
from bus_schema.messages import DeviceInfo, RawChunk
from devices.constants import BITS_PER_BYTE

from .bus import ConfigError
from .service import Service

log = logging.getLogger("d2s2.reader")

RECONNECT_PROOF_S = 1.0
NO_VALID_FRAME_S = 5.0  # bytes without one valid frame this long: "degraded" (a wrong baud, format or channels)
DEVICE_INFO_FIRST_S = 1.0  # the first repeats come soon: a subscriber's declaration may still be on its way
DEVICE_INFO_PERIOD_S = 10.0  # then this often, for a subscriber that joins late
NETWORK_SCHEMES = ("socket", "rfc2217")  # URL schemes that name a TCP host and port
LOOP_COUNTERS = ("bytes", "reconnects", "open_failures", "port_errors", "parser_errors")  # read_loop's
STANDARD_BAUDS = (300, 600, 1200, 2400, 4800, 9600, 14400, 19200, 28800, 38400, 57600, 115200, 230400,
                  460800, 500000, 921600, 1000000)


def byte_time_ns(baud: int) -> int:
    """Transmission time of one byte at ``baud`` (8N1), ns."""
    return round(BITS_PER_BYTE * 1e9 / baud)


@dataclass(frozen=True)
class PortConfig:
    """A device port.

    Attributes
    ----------
    url : str
        Anything ``serial.serial_for_url`` accepts.
    baud : int
        Line rate, bit/s.
    device : str
        ``imu`` | ``compass`` | ``gps``: names the raw key.
    raw : bool
        Publish the bytes read as RawChunk on ``raw/{device}``.
    read_timeout_s : float
        How long one read waits for the first byte; bounds the reaction to a stop.
    backoff_min_s, backoff_max_s : float
        First and largest wait between reopen attempts (doubling in between).
    """

    url: str
    baud: int
    device: str
    raw: bool = True
    read_timeout_s: float = 0.05
    backoff_min_s: float = 0.1
    backoff_max_s: float = 2.0


def add_port_arguments(parser: argparse.ArgumentParser, device: str, baud: int, port_group=None) -> None:
    """The options every reader has: ``--port URL``, ``--baud`` (default ``baud``), ``--no-raw``.

    ``port_group``: a mutually exclusive group to put ``--port`` in (gps-reader's ``--gpsd``
    alternative); otherwise ``--port`` is required.
    """
    (port_group or parser).add_argument(
        "--port", required=port_group is None, metavar="URL",
        help="serial port, anything serial_for_url accepts (/dev/ttyUSB0, /dev/pts/N, socket://h:p, rfc2217://h:p)")
    parser.add_argument("--baud", type=int, default=baud, help=f"line rate of --port (default {baud})")
    parser.add_argument("--no-raw", action="store_true", help=f"do not publish raw/{device}")


def port_config_from_args(args: argparse.Namespace, device: str) -> PortConfig:
    """The checked :class:`PortConfig` of the options of :func:`add_port_arguments` (ConfigError if bad)."""
    check_port(args.port, args.baud)
    return PortConfig(args.port, args.baud, device, raw=not args.no_raw)


def check_port(url: str, baud: int) -> None:
    """Reject a port configuration that can never work (exit 2), but not a path that may appear later.

    Raises
    ------
    ConfigError
        For an empty or malformed URL, an unknown URL scheme, a ``socket://`` or
        ``rfc2217://`` URL without a host or with a port outside 1..65535, or a
        bad baud rate.
    """
    if not url or not url.strip():
        raise ConfigError("--port must not be empty")
    try:        # the path travels in DeviceInfo and Health, which are UTF-8 text
        url.encode("utf-8")
    except UnicodeEncodeError:
        raise ConfigError(f"--port {url.encode('utf-8', 'surrogateescape')!r}: not a UTF-8 path; "
                          "give the device a name that is (a udev symlink)") from None
    if baud <= 0 or baud > 4_000_000:
        raise ConfigError(f"--baud {baud}: must be a positive line rate up to 4000000")
    if "://" not in url:
        return
    scheme = url.split("://", 1)[0].lower()
    if scheme in NETWORK_SCHEMES:
        _check_host_port(url, scheme)
    try:
        # do_not_open: only the URL is parsed and the scheme's handler found. pyserial's URL
        # parsers raise TypeError / KeyError / ... on URLs they do not expect: any of them is
        # a configuration error here, never a traceback.
        port = serial.serial_for_url(url, baudrate=baud, do_not_open=True)
        if scheme in NETWORK_SCHEMES:
            port.from_url(url)
    except Exception as exc:  # noqa: BLE001 - see above
        raise ConfigError(f"--port {url}: {exc}") from None


def _check_host_port(url: str, scheme: str) -> None:
    form = f"expected {scheme}://HOST:PORT with PORT in 1..65535"
    parts = urllib.parse.urlsplit(url)
    try:
        port = parts.port
    except ValueError as exc:  # not a number, or above 65535
        raise ConfigError(f"--port {url}: {exc}; {form}") from None
    if not parts.hostname:
        raise ConfigError(f"--port {url}: no host; {form}")
    if port is None or not 1 <= port <= 65535:
        raise ConfigError(f"--port {url}: {'no port' if port is None else f'port {port}'}; {form}")


def device_facts(device: str, model: str, *, port: PortConfig | None = None, gpsd: str | None = None,
                 **fields: object) -> dict[str, object]:
    """The fields of a :class:`~bus_schema.messages.DeviceInfo` (without the header), every one given.

    ``port``: the serial port (its URL and baud), None in gpsd mode; ``fields``:
    the device's own (``format``, ``calibration``, ``channels``,
    ``accel_range_g``, ``mag_units``, ``true_north``); those not given are nil.
    """
    facts: dict[str, object] = dict(device=device, model=model, port=port.url if port else None,
                                    baud=port.baud if port else None, gpsd=gpsd, format=None, calibration=None,
                                    channels=None, accel_range_g=None, mag_units=None, true_north=None)
    unknown = set(fields) - set(facts)
    if unknown:
        raise TypeError(f"not DeviceInfo fields: {sorted(unknown)}")
    facts.update(fields)
    return facts


class ReaderService(Service):
    """:class:`Service` of a device reader: measured rates in Health, its device on ``device/{device}``.

    ``extra_rates`` returns e.g. ``{"sample_rate_hz": 100.02}`` from the IMU
    clock model: the device's real rate, as opposed to counter rates that
    follow the arrival of bytes. ``device`` (from :func:`device_facts`) is
    published as a DeviceInfo when the service starts, again after
    :data:`DEVICE_INFO_FIRST_S`, doubling up to every
    :data:`DEVICE_INFO_PERIOD_S`. Status is "degraded" while the port is not open, and while
    bytes come but no valid frame has for :data:`NO_VALID_FRAME_S`.

    Health has every counter of a reader from the first report, zero until it happens:
    ``frames_ok``, ``frames_bad``, ``frames_bad_<reason>`` for each of ``bad_reasons`` (the
    parser's) and ``invalid`` (:class:`FrameBook`), :data:`LOOP_COUNTERS`, and the reader's own
    ``counters`` (``dropped``, ``fixes``, ...).
    """

    def __init__(self, *args, extra_rates: Callable[[], dict[str, float]] | None = None,
                 device: dict[str, object] | None = None, bad_reasons: Iterable[str] = (),
                 counters: Iterable[str] = (), **kwargs):
        super().__init__(*args, **kwargs)
        self.counters.declare(["frames_ok", "frames_bad",
                               *(f"frames_bad_{reason}" for reason in (*bad_reasons, FrameBook.INVALID)),
                               *LOOP_COUNTERS, *counters])
        self.extra_rates = extra_rates
        self.port_open = False
        self.port_detail = "starting"
        self.device = device
        self.status_fn = self._status
        self._device_thread: threading.Thread | None = None
        self._good_since: float | None = None       # when frames_ok last moved (monotonic s)
        self._good_count = 0
        self._bytes_at_good = 0

    def __enter__(self) -> "ReaderService":
        super().__enter__()
        if self.device is not None:
            try:  # refuse bad facts here, at start, rather than in the thread that repeats them
                codec.decode(DeviceInfo, codec.encode(DeviceInfo(v=1, unit=self.unit, src=self.src, seq=0, t_ns=0,
                                                                 **self.device)))
            except BaseException:
                super().__exit__(None, None, None)  # a failed __enter__ gets no __exit__: close the session here
                raise
            pub = self.publisher(keys.device(self.prefix, self.unit, str(self.device["device"])), DeviceInfo,
                                 block=False)
            self._device_thread = threading.Thread(target=self._device_loop, args=(pub,), name="device-info",
                                                   daemon=True)
            self._device_thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        if self._device_thread is not None:
            self._device_thread.join(timeout=2.0)
        super().__exit__(*exc)

    def _device_loop(self, pub) -> None:
        wait_s = DEVICE_INFO_FIRST_S
        while True:
            try:
                pub.put(t_ns=time.time_ns(), **self.device)
            except Exception:  # the facts must never stop the reader
                log.exception("device info not published")
            if self.stop.wait(wait_s):
                return
            wait_s = min(2 * wait_s, DEVICE_INFO_PERIOD_S)

    def opened(self, detail: str) -> None:
        """The port is open: status "ok" until it is lost or only garbage comes from it."""
        self.port_open, self.port_detail = True, detail
        self._good_since = None

    def _status(self) -> tuple[str, str]:
        if not self.port_open:
            return "degraded", self.port_detail
        # bytes keep coming and not one valid frame among them: a wrong baud, format or channel
        # setting (a reader that says "ok" while it publishes nothing misleads whoever watches it)
        counts = self.counters.snapshot()
        now, good, got = time.monotonic(), counts.get("frames_ok", 0), counts.get("bytes", 0)
        if self._good_since is None or good != self._good_count:
            self._good_since, self._good_count, self._bytes_at_good = now, good, got
        elif got > self._bytes_at_good and now - self._good_since >= NO_VALID_FRAME_S:
            return "degraded", (f"{got - self._bytes_at_good} bytes in {now - self._good_since:.0f} s and no valid "
                                f"frame: wrong baud, format or channels? ({self.port_detail})")[:200]
        return "ok", self.port_detail

    def _rates_now(self, counters: dict[str, int]) -> dict[str, float]:
        rates = super()._rates_now(counters)
        if self.extra_rates is not None:
            try:
                rates.update({k: float(v) for k, v in self.extra_rates().items() if v is not None})
            except Exception:  # a rate estimate must never stop Health
                log.exception("extra rates failed")
        return rates


def read_loop(svc: ReaderService, port: PortConfig, on_data: Callable[[bytes, int], None],
              on_open: Callable[[serial.SerialBase], None] | None = None,
              on_idle: Callable[[int], None] | None = None) -> None:
    """Read ``port`` until ``svc`` is stopping, feeding ``on_data(data, t_rx_ns)``.

    Parameters
    ----------
    svc : ReaderService
        Counters: ``bytes``, ``reconnects`` (successful reopens after a loss),
        ``open_failures``, ``port_errors``, ``parser_errors``.
    port : PortConfig
    on_data : callable
        Called with each chunk and its host receive time, ns since the epoch.
    on_open : callable, optional
        Called with the freshly opened port (gpsd mode sends its ``?WATCH`` here).
    on_idle : callable, optional
        Called with the host time when a read returned nothing (flush timeouts).
    """
    raw_pub = svc.publisher(keys.raw(svc.prefix, svc.unit, port.device), RawChunk) if port.raw else None
    print(start_line(svc, port), flush=True)
    backoff = port.backoff_min_s
    was_open = False
    while not svc.stopping:
        ser = None
        try:
            ser = serial.serial_for_url(port.url, baudrate=port.baud, timeout=port.read_timeout_s)
            if on_open is not None:
                on_open(ser)
        except (OSError, serial.SerialException, ValueError) as exc:
            if ser is not None:  # opened, but on_open failed (gpsd ?WATCH): do not leak the socket
                _close(ser)
            svc.counters.inc("open_failures")
            svc.port_detail = f"cannot open {port.url}: {exc}"[:200]
            log.info("%s; retrying in %.1f s", svc.port_detail, backoff)
            if svc.sleep(backoff):
                break
            backoff = min(backoff * 2, port.backoff_max_s)
            continue
        backoff = port.backoff_min_s
        svc.opened(f"reading {_describe(port.url)}")
        try:
            _pump(svc, ser, port, raw_pub, on_data, on_idle, reconnecting=was_open)
        except (OSError, serial.SerialException) as exc:
            was_open = True
            svc.counters.inc("port_errors")
            svc.port_detail = f"lost {port.url}: {exc}"[:200]
            log.warning("%s", svc.port_detail)
        finally:
            svc.port_open = False
            _close(ser)
        if not svc.stopping and svc.sleep(backoff):
            break


def start_line(svc: ReaderService, port: PortConfig) -> str:
    """What a reader says once at start, as fusion and the recorder do: its device, where it reads
    it, the keys it publishes (``imu-reader: sparkfun-imu-6dof-v4 (binary) on /dev/ttyUSB0 at
    115200 baud -> d2s2/unit1/sensor/imu, d2s2/unit1/raw/imu``)."""
    facts = svc.device or {}
    device = str(facts.get("model") or port.device)
    if facts.get("format"):
        device += f" ({facts['format']})"
    where = str(facts["gpsd"]) if facts.get("gpsd") else f"{port.url} at {port.baud} baud"
    published = [keys.sensor(svc.prefix, svc.unit, port.device)]
    if port.raw:
        published.append(keys.raw(svc.prefix, svc.unit, port.device))
    return f"{svc.name}: {device} on {where} -> {', '.join(published)}"


def _close(ser) -> None:
    try:
        ser.close()
    except (OSError, serial.SerialException):
        pass


def _describe(url: str) -> str:
    """The URL, and for a local path the device it resolves to (a udev or test symlink)."""
    if "://" in url:
        return url
    real = os.path.realpath(url)
    return url if real == url else f"{url} -> {real}"


def _pump(svc: ReaderService, ser, port: PortConfig, raw_pub, on_data, on_idle, reconnecting: bool) -> None:
    # A reopen counts as a reconnect once the port proves alive (bytes, or a second without
    # error): a dying pty or USB node can still open and fail at the first read.
    opened = time.monotonic()
    while not svc.stopping:
        data = ser.read(1)
        if data:
            waiting = ser.in_waiting
            if waiting:
                data += ser.read(waiting)
        if reconnecting and (data or time.monotonic() - opened > RECONNECT_PROOF_S):
            svc.counters.inc("reconnects")
            reconnecting = False
        t_rx_ns = time.time_ns()
        if not data:
            if on_idle is not None:
                _guard(svc, on_idle, t_rx_ns)
            continue
        svc.counters.inc("bytes", len(data))
        if raw_pub is not None:
            raw_pub.put(t_ns=t_rx_ns, t_rx_ns=t_rx_ns, device=port.device, data=bytes(data))
        _guard(svc, on_data, data, t_rx_ns)


def _guard(svc: ReaderService, fn, *args) -> None:
    try:
        fn(*args)
    except Exception:  # never raise out of the read loop: count, log, go on
        svc.counters.inc("parser_errors")
        log.exception("parser failed; bytes skipped")


T = TypeVar("T")


class FrameBook:
    """Health bookkeeping of a reader's frames: ``frames_bad`` and ``frames_bad_<reason>``.

    A parser keeps cumulative counts of bad frames by reason; :meth:`count_bad`
    adds what is new since the last call to ``frames_bad`` and
    ``frames_bad_<reason>``. :meth:`each` handles the frames of a chunk one by
    one, so that one frame whose handling raises (a value the bus schema
    refuses, a publisher error) loses only itself: it is counted as
    ``frames_bad`` and ``frames_bad_invalid``, the first such failure is logged
    with its traceback, later ones only counted (a steady fault must not flood
    the log).
    """

    INVALID = "invalid"

    def __init__(self, svc: Service):
        self.counters = svc.counters
        self.reported: dict[str, int] = {}
        self.failures = 0

    def count_bad(self, bad: Mapping[str, int]) -> None:
        """Add the parser's new bad frames (``bad``: cumulative counts by reason)."""
        for reason, n in bad.items():
            new = n - self.reported.get(reason, 0)
            if new:
                self._bad(reason, new)
                self.reported[reason] = n

    def each(self, frames: Iterable[T], handle: Callable[[T], None]) -> None:
        """Call ``handle(frame)`` for every frame; a frame that raises is counted and skipped."""
        for frame in frames:
            try:
                handle(frame)
            except Exception:  # noqa: BLE001 - one bad frame must not cost the rest of the chunk
                self.failures += 1
                self._bad(self.INVALID, 1)
                if self.failures == 1:
                    log.exception("a frame could not be published; counted as frames_bad_%s "
                                  "(further failures are only counted)", self.INVALID)

    def _bad(self, reason: str, n: int) -> None:
        self.counters.inc("frames_bad", n)
        self.counters.inc(f"frames_bad_{reason}", n)
