"""Service runtime: session, liveliness, 1 Hz health, publishers, subscribers, signals.

A service is ``main()`` (arguments, environment, validation, one-line errors)
-> a typed ``run(config)`` -> a loop -> cleanup::

    with Service("imu-reader", bus) as svc:
        pub = svc.publisher(keys.sensor(svc.prefix, svc.unit, "imu"), ImuSample)
        while not svc.stopping:
            ...
            pub.put(t_ns=..., t_rx_ns=..., ...)

SIGINT and SIGTERM set ``svc.stop``; the loop ends and the context manager
closes the session, which withdraws the liveliness token.
"""

from __future__ import annotations

import faulthandler
import logging
import math
import os
import queue
import secrets
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import zenoh

from bus_schema import codec, keys
from bus_schema.mcap import RecordingError
from bus_schema.messages import Health, Message

from .bus import BusConfig, ConfigError, open_session_within

log = logging.getLogger("d2s2")


class Counters:
    """Thread-safe integer counters reported in Health."""

    def __init__(self):
        self._lock = threading.Lock()
        self._values: Counter[str] = Counter()

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._values[name] += n

    def set(self, name: str, value: int) -> None:
        with self._lock:
            self._values[name] = int(value)

    def declare(self, names: Iterable[str]) -> None:
        """Report each of ``names`` from now on, zero until it is counted: a counter a service
        documents is in its first Health, so a script can index it."""
        with self._lock:
            for name in names:
                self._values.setdefault(name, 0)

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._values[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class Publisher:
    """Publishes one message type on one key, filling ``v``, ``unit``, ``src`` and ``seq``.

    Sensor and nav streams are reliable with blocking congestion control:
    under a burst the publisher waits instead of dropping (Zenoh's default
    drops).
    """

    def __init__(self, session: zenoh.Session, key: str, cls: type[Message], *, unit: str, src: str,
                 block: bool = True, priority: zenoh.Priority | None = None, express: bool = False):
        self.key = key
        self.cls = cls
        self.unit = unit
        self.src = src
        self.seq = 0
        self._pub = session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(f"msgpack/{cls.TYPE_NAME}/v1")
            if hasattr(zenoh.Encoding.APPLICATION_OCTET_STREAM, "with_schema") else None,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
            priority=priority,
            express=express,
        )

    def build(self, **fields) -> Message:
        """Make the next message (without sending it)."""
        msg = self.cls(v=1, unit=self.unit, src=self.src, seq=self.seq, **fields)
        self.seq += 1
        return msg

    def put(self, **fields) -> Message:
        """Build, encode and send the next message; returns it."""
        msg = self.build(**fields)
        self._pub.put(codec.encode(msg))
        return msg

    def put_message(self, msg: Message) -> None:
        """Send a message as it is (replay keeps the original ``src`` and ``seq``)."""
        self._pub.put(codec.encode(msg))

    def put_bytes(self, data: bytes) -> None:
        self._pub.put(data)

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass


@dataclass(frozen=True)
class Received:
    """A decoded message as it came off the bus."""

    key: str
    msg: Message | None
    data: bytes
    t_recv_ns: int


class Subscriber:
    """Subscribes a key expression; decodes and validates what arrives.

    A message that fails to decode is counted (``bad_messages``) and dropped,
    never raised into the caller's loop. Messages are queued without loss:
    when ``maxsize`` is reached the Zenoh delivery thread waits, which pushes
    back on reliable, blocking publishers.

    ``check_unit``: a message whose body names another unit than its key
    (:func:`bus_schema.keys.same_unit`) is bad too (counted also as
    ``bad_unit``); for subscribers that file the team's messages by unit.
    """

    def __init__(self, session: zenoh.Session, keyexpr: str, counters: Counters, *,
                 decode: bool = True, maxsize: int = 0, callback: Callable[[Received], None] | None = None,
                 check_unit: bool = False):
        self.keyexpr = keyexpr
        self.counters = counters
        self.decode = decode
        self.check_unit = check_unit
        self.queue: queue.Queue[Received] = queue.Queue(maxsize)
        self._callback = callback
        self._closed = False
        self._sub = session.declare_subscriber(keyexpr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t_recv_ns = time.time_ns()
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        msg = None
        if self.decode:
            try:
                cls = keys.message_type(key)
                if cls is None:
                    raise codec.MessageError("?", None, f"key {key} carries no message type")
                msg = codec.decode(cls, data)
            except (codec.MessageError, ValueError) as exc:
                self.counters.inc("bad_messages")
                log.debug("dropped bad message on %s: %s", key, exc)
                return
            except Exception as exc:  # e.g. RecursionError on a payload nested 100k deep: still just bad
                self.counters.inc("bad_messages")
                log.debug("dropped undecodable message on %s: %r", key, exc)
                return
            if self.check_unit and not keys.same_unit(key, msg):
                self.counters.inc("bad_messages")
                self.counters.inc("bad_unit")
                log.debug("dropped a message on %s naming unit %r", key, msg.unit)
                return
        self.counters.inc("messages_in")
        item = Received(key, msg, data, t_recv_ns)
        if self._callback is not None:
            try:
                self._callback(item)
            except Exception:  # a handler bug must not kill Zenoh's delivery thread
                self.counters.inc("handler_errors")
                log.exception("handler failed on %s", key)
            return
        # A full queue holds Zenoh's delivery thread here, but never past close(): a thread still
        # waiting then keeps the process from exiting, after the session has closed.
        while not self._closed:
            try:
                self.queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue
        self.counters.inc("dropped_at_close")

    def get(self, timeout: float | None = 0.2) -> Received | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self) -> Iterable[Received]:
        while True:
            try:
                yield self.queue.get_nowait()
            except queue.Empty:
                return

    def close(self) -> None:
        self._closed = True
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass


HealthFn = Callable[[], tuple[str, str]]


class Service:
    """The runtime of one service process.

    Parameters
    ----------
    name : str
        Service name, used in ``health/{name}``, ``alive/{name}`` and ``src``.
    bus : BusConfig
        Where to connect and under which prefix and unit to live.
    rates : iterable of str
        Counters whose per-second rate is reported in Health ``rates_hz``.
    """

    def __init__(self, name: str, bus: BusConfig, *, rates: Iterable[str] = (), health_period_s: float = 1.0,
                 install_signals: bool = True):
        keys.health(bus.prefix, bus.unit, name)  # validates the name
        self.name = name
        self.bus = bus
        self.prefix = bus.prefix
        self.unit = bus.unit
        self.src = f"{name}-{secrets.token_hex(3)}"
        self.stop = threading.Event()
        self.counters = Counters()
        self.status_fn: HealthFn | None = None
        self._rates = tuple(rates)
        self._health_period_s = health_period_s
        self._install_signals = install_signals
        self._closeables: list = []
        self.session: zenoh.Session | None = None

    @property
    def stopping(self) -> bool:
        return self.stop.is_set()

    def sleep(self, seconds: float) -> bool:
        """Sleep unless asked to stop; True if stopping."""
        return self.stop.wait(seconds)

    def __enter__(self) -> "Service":
        if self._install_signals and threading.current_thread() is threading.main_thread():
            stop_on_signals(self.stop)
        self.session = self._open_session()
        self._token = self.session.liveliness().declare_token(keys.alive(self.prefix, self.unit, self.name))
        self._health_pub = Publisher(self.session, keys.health(self.prefix, self.unit, self.name), Health,
                                     unit=self.unit, src=self.src, block=False,
                                     priority=zenoh.Priority.BACKGROUND)
        self._health_thread = threading.Thread(target=self._health_loop, name="health", daemon=True)
        self._health_thread.start()
        return self

    def _open_session(self) -> zenoh.Session:
        """Open the session; SIGTERM/SIGINT while the router is unreachable ends the process (exit 0)."""
        session = open_session_within(self.bus, math.inf, self.stop)
        if session is None:
            raise SystemExit(0)
        return session

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self._health_thread.join(timeout=2.0)
        # The session is closed whatever fails before: a session left open with a subscriber or a
        # queryable declared keeps the interpreter from exiting, so the process would hang, not end.
        try:
            for item in reversed(self._closeables):
                try:
                    item.close()
                except Exception:
                    log.exception("closing %r failed", item)
            try:
                self._token.undeclare()
            except zenoh.ZError:
                pass
        finally:
            self.session.close()

    def publisher(self, key: str, cls: type[Message], *, block: bool = True, priority: zenoh.Priority | None = None,
                  express: bool = False) -> Publisher:
        pub = Publisher(self.session, key, cls, unit=self.unit, src=self.src, block=block, priority=priority,
                        express=express)
        self._closeables.append(pub)
        return pub

    def subscriber(self, keyexpr: str, **kwargs) -> Subscriber:
        sub = Subscriber(self.session, keyexpr, self.counters, **kwargs)
        self._closeables.append(sub)
        return sub

    def health_now(self) -> Health:
        counters = self.counters.snapshot()
        try:
            status, detail = self.status_fn() if self.status_fn else ("ok", "")
        except Exception as exc:    # the report still goes out, and says what is wrong with it
            log.exception("status failed")
            status, detail = "error", f"status unknown: {type(exc).__name__}: {exc}"[:200]
        return self._health_pub.build(t_ns=time.time_ns(), service=self.name, status=status, detail=detail,
                                      counters=counters, rates_hz=self._rates_now(counters))

    def _rates_now(self, counters: dict[str, int]) -> dict[str, float]:
        now = time.monotonic()
        last_t, last = getattr(self, "_last_rates", (None, {}))
        self._last_rates = (now, counters)
        if last_t is None or now <= last_t:
            return {name: 0.0 for name in self._rates}
        return {name: (counters.get(name, 0) - last.get(name, 0)) / (now - last_t) for name in self._rates}

    def _health_loop(self) -> None:
        while not self.stop.wait(self._health_period_s):
            try:
                self._health_pub.put_message(self.health_now())
            except zenoh.ZError:
                self.counters.inc("health_errors")
            except Exception:
                log.exception("health report failed")


def stop_on_signals(event: threading.Event) -> None:
    """SIGTERM and SIGINT set ``event``: from a thread of its own, never from the handler.

    A handler runs in the main thread between two bytecodes, and that thread may hold the
    lock inside ``event.wait()`` just then (re-acquired on waking, before it returns):
    ``Event.set()`` in the handler would wait for that lock for ever, and the process never
    ends on SIGTERM (seen once in d2s2-router, with its stack). The handler only writes a byte
    to a pipe; the thread reading it sets the event.
    """
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def relay() -> None:
        while os.read(read_fd, 1):
            event.set()

    threading.Thread(target=relay, name="signals", daemon=True).start()

    def handler(signum, frame) -> None:
        try:
            os.write(write_fd, b"!")
        except OSError:         # the pipe is full of earlier signals: the event is set already
            pass

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


class RunError(Exception):
    """A failure at run time that ends the program (a full disk): one line, exit status 1."""


def cli(main: Callable[[list[str] | None], int | None], /, *,
        subcommands: Mapping[str, Callable[[list[str]], int | None]] | None = None,
        ) -> Callable[[list[str] | None], None]:
    """Wrap a ``main(argv)`` so a bad configuration exits 2 with a one-line reason, and a
    :class:`RunError` exits 1 with one.

    ``subcommands`` (``{"offline": offline_main}``): a first argument that names one runs it on
    the other arguments instead of ``main``, and its one-line errors name it (``fusion offline:
    error: ...``), as its ``--help`` does.
    """

    def wrapper(argv: list[str] | None = None) -> None:
        logging.basicConfig(level=os.environ.get("D2S2_LOG", "WARNING").upper(),
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
        # `kill -USR1 PID` prints every thread's stack to stderr: what a process that does not stop is doing
        faulthandler.register(signal.SIGUSR1, all_threads=True)
        prog = os.path.basename(sys.argv[0]) or "d2s2"
        if prog == "__main__.py":  # python -m services.xyz -> the script's name
            folder = os.path.basename(os.path.dirname(sys.argv[0]))
            prog = {"router": "d2s2-router", "simulator": "device-sim"}.get(folder, folder.replace("_", "-"))
        args = list(sys.argv[1:] if argv is None else argv)
        run = main
        if subcommands and args and args[0] in subcommands:
            prog, run, args = f"{prog} {args[0]}", subcommands[args[0]], args[1:]
        try:
            code = run(args)
        except (ConfigError, RecordingError) as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            sys.exit(2)
        except RunError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            sys.exit(1)
        except KeyboardInterrupt:
            code = 0
        sys.exit(code or 0)

    wrapper.__wrapped__ = main
    return wrapper
