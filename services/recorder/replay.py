"""``recorder replay``: republish a recording in ``t_ns`` order, paced like the original.

Pacing compares log-time deltas with a monotonic clock, scaled by ``speed``
(``max``: no pacing). Messages go out with their original ``src`` and ``seq``
(bytes as recorded) on reliable, blocking publishers, so a recorder listening
to the replay gets the same messages. ``--unit NEW`` decodes each message,
replaces ``unit`` and re-encodes it, and publishes it under NEW's key.

Health messages are not replayed unless ``--topics`` asks for them: the
services that sent them are not running. Nor are alert commands
(``alert/cmd``): on a bus where the unit is live, a recorded clear would end
its real alarm (pass-monitor ignores old commands too, see its docs).

``--raw-to-pty`` opens one pseudo-terminal per recorded ``raw/{device}`` and
writes each RawChunk's bytes there at its time, so the readers themselves can
be re-run on the recorded bytes. In that mode only the raw chunks are
replayed, unless ``--topics`` names other keys to publish as well.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import select
import sys
import termios
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import msgspec
import zenoh

from bus_schema import codec, keys
from bus_schema.mcap import Record, iter_records, topics as file_topics
from services.common import BusConfig, Service

SERVICE = "recorder-replay"


@dataclass(frozen=True)
class ReplayConfig:
    path: Path
    bus: BusConfig | None
    speed: float | None  # None = as fast as possible
    topics: tuple[str, ...] = ()
    unit: str | None = None
    raw_to_pty: bool = False
    ports_file: Path | None = None
    start_delay_s: float = 0.0
    wait_readers_s: float = 30.0
    progress: bool = True
    hold_s: float = 2.0


@dataclass
class ReplayStats:
    published: dict[str, int] = field(default_factory=dict)
    to_pty: dict[str, int] = field(default_factory=dict)
    skipped_bad: int = 0
    elapsed_s: float = 0.0
    span_s: float = 0.0


def _matches(topic: str, exprs: list[zenoh.KeyExpr]) -> bool:
    ke = zenoh.KeyExpr(topic)
    return any(e.intersects(ke) for e in exprs)


def plan(config: ReplayConfig) -> tuple[list[str], list[str]]:
    """Topics to publish and topics (raw/{device}) to write to pseudo-terminals."""
    present = file_topics(config.path)
    exprs = [zenoh.KeyExpr(t) for t in config.topics]
    publish, pty = [], []
    for topic in sorted(present):
        try:
            parsed = keys.parse(topic)
        except ValueError:
            continue
        if config.raw_to_pty and parsed.kind == "raw":
            pty.append(topic)
            continue
        if exprs:
            if _matches(topic, exprs):
                publish.append(topic)
        elif config.raw_to_pty:
            continue
        elif parsed.kind not in ("health", "alive", "nav_last", "alert_cmd"):
            publish.append(topic)
    return publish, pty


class Pacer:
    """When each record is due: its log-time offset from the first record, divided by ``speed``,
    on a monotonic clock started at the first record. ``speed`` None: always due (``--speed max``).

    Pacing against the start, not from one record to the next, keeps sleep
    overshoot from accumulating over a long replay.
    """

    def __init__(self, speed: float | None, clock=time.monotonic):
        self.speed = speed
        self.clock = clock
        self._t0_log: int | None = None
        self._t0_clock = 0.0

    def delay_s(self, log_time_ns: int) -> float:
        """Seconds to wait before sending a record logged at ``log_time_ns`` (<= 0: send now)."""
        if self.speed is None:
            return 0.0
        if self._t0_log is None:
            self._t0_log, self._t0_clock = log_time_ns, self.clock()
        return self._t0_clock + (log_time_ns - self._t0_log) / 1e9 / self.speed - self.clock()


def rewrite_unit(record: Record, unit: str) -> tuple[str, bytes]:
    """The record's key and payload moved to ``unit`` (decode, replace ``unit``, re-encode)."""
    key = keys.parse(record.topic).with_unit(unit)
    msg = msgspec.structs.replace(record.decode(), unit=unit)
    return key, codec.encode(msg)


class PtyOut:
    """A pseudo-terminal that receives one device's recorded bytes.

    The slave side is left closed so that the master shows POLLHUP until a
    reader opens the terminal: :meth:`wait_open` uses that to start only once
    the reader is there (pyserial flushes the input on open, so bytes written
    earlier would be lost to it).
    """

    def __init__(self, device: str):
        self.device = device
        self.master, slave = os.openpty()
        # Raw mode: no echo, no CR/LF translation (a reader with pyserial sets the same).
        tty.setraw(slave, termios.TCSANOW)
        self.path = os.ttyname(slave)
        os.close(slave)
        flags = fcntl.fcntl(self.master, fcntl.F_GETFL)
        fcntl.fcntl(self.master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self._poll = select.poll()
        self._poll.register(self.master, select.POLLOUT | select.POLLHUP)

    def is_open(self) -> bool:
        """True while some process has the terminal open."""
        return not any(ev & select.POLLHUP for _, ev in self._poll.poll(0))

    def write(self, data: bytes, stop) -> None:
        view = memoryview(data)
        while view and not stop():
            try:
                n = os.write(self.master, view)
                view = view[n:]
            except BlockingIOError:
                # The reader is behind: wait for room instead of dropping bytes.
                select.select([], [self.master], [], 0.1)
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                select.select([], [], [], 0.05)

    def pending(self) -> int:
        """Bytes written but not yet read by the reader."""
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return 0
        try:
            buf = fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0")
        finally:
            os.close(fd)
        return int.from_bytes(buf, sys.byteorder)

    def close(self) -> None:
        try:
            os.close(self.master)
        except OSError:
            pass


def wait_readers(ptys: dict[str, "PtyOut"], timeout_s: float, stop) -> list[str]:
    """Wait until every terminal has been opened; returns the devices still unopened at the timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop():
        missing = [d for d, out in ptys.items() if not out.is_open()]
        if not missing:
            # The reader's open() flushes the input after the terminal shows as open.
            time.sleep(0.3)
            return []
        time.sleep(0.05)
    return [d for d, out in ptys.items() if not out.is_open()]


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="msg", file=sys.stderr, disable=not (enabled and sys.stderr.isatty()),
                dynamic_ncols=True, mininterval=0.5)


def _message_count(path: Path, wanted: set[str]) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    if summary is None or summary.statistics is None:
        return 0
    ids = {cid for cid, ch in summary.channels.items() if ch.topic in wanted}
    return sum(n for cid, n in summary.statistics.channel_message_counts.items() if cid in ids)


def records(config: ReplayConfig, wanted: list[str]) -> Iterator[Record]:
    return iter_records(config.path, topics=wanted, log_time_order=True)


def run(config: ReplayConfig) -> int:
    publish, pty_topics = plan(config)
    ptys: dict[str, PtyOut] = {}
    stats = ReplayStats()
    try:
        for topic in pty_topics:
            device = keys.parse(topic).name
            if device in ptys:
                raise ValueError(f"{config.path} has raw/{device} of several units; pick one with --topics")
            ptys[device] = PtyOut(device)
        for device, out in ptys.items():
            print(f"{device}: {out.path}", flush=True)
        if config.ports_file is not None:
            tmp = config.ports_file.with_name(config.ports_file.name + ".tmp")
            tmp.write_text(json.dumps({d: p.path for d, p in ptys.items()}))
            os.replace(tmp, config.ports_file)
        wanted = publish + pty_topics
        if not wanted:
            print("recorder replay: nothing to replay", flush=True)
            return 0
        with Service(SERVICE, config.bus) as svc:
            _replay(svc, config, publish, ptys, stats, wanted)
            if ptys and not svc.stopping:
                print(f"recorder replay: all raw chunks written, holding the terminals open "
                      f"(until read, then {config.hold_s:g} s)", flush=True)
                _let_readers_drain(svc, ptys, config.hold_s)
    finally:
        for out in ptys.values():
            out.close()
    total = sum(stats.published.values())
    print(f"recorder replay: published {total} messages on {len(stats.published)} keys"
          + (f", wrote {sum(stats.to_pty.values())} raw chunks to {len(ptys)} pseudo-terminals" if ptys else "")
          + f" in {stats.elapsed_s:.2f} s (recording span {stats.span_s:.2f} s)"
          + (f", skipped {stats.skipped_bad} undecodable" if stats.skipped_bad else ""), flush=True)
    return 0


def _replay(svc: Service, config: ReplayConfig, publish: list[str], ptys: dict[str, PtyOut], stats: ReplayStats,
            wanted: list[str]) -> None:
    pubs = {}
    publish_set = set(publish)
    if ptys:
        missing = wait_readers(ptys, config.wait_readers_s, svc.stop.is_set)
        if missing:
            print(f"recorder replay: no reader opened {', '.join(missing)} after {config.wait_readers_s:.0f} s; "
                  "writing anyway", file=sys.stderr, flush=True)
    if config.start_delay_s > 0:
        svc.sleep(config.start_delay_s)
    bar = _progress(_message_count(config.path, set(wanted)), config.progress)
    t0_log = last_log = None
    start = time.monotonic()
    pacer = Pacer(config.speed)
    try:
        for rec in records(config, wanted):
            if svc.stopping:
                break
            if t0_log is None:
                t0_log = rec.log_time_ns
            last_log = rec.log_time_ns
            delay = pacer.delay_s(rec.log_time_ns)
            if delay > 0 and svc.sleep(delay):
                break
            if rec.topic in publish_set:
                key, data = rec.topic, rec.data
                if config.unit is not None:
                    try:
                        key, data = rewrite_unit(rec, config.unit)
                    except (codec.MessageError, ValueError):
                        stats.skipped_bad += 1
                        continue
                pub = pubs.get(key)
                if pub is None:
                    cls = keys.message_type(key)
                    pub = pubs[key] = svc.publisher(key, cls)
                pub.put_bytes(data)
                stats.published[key] = stats.published.get(key, 0) + 1
            else:
                device = keys.parse(rec.topic).name
                try:
                    chunk = rec.decode()
                except codec.MessageError:
                    stats.skipped_bad += 1
                    continue
                ptys[device].write(chunk.data, svc.stop.is_set)
                stats.to_pty[device] = stats.to_pty.get(device, 0) + 1
            bar.update(1)
    finally:
        bar.close()
    stats.elapsed_s = time.monotonic() - start
    stats.span_s = ((last_log - t0_log) / 1e9) if t0_log is not None else 0.0
    # Reliable publishers: give the router the tail before the session closes.
    svc.sleep(0.5)


def _let_readers_drain(svc: Service, ptys: dict[str, PtyOut], hold_s: float) -> None:
    """Keep the terminals open until the readers have read what was written, then ``hold_s`` more."""
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not svc.stopping:
        if all(out.pending() == 0 for out in ptys.values()):
            break
        svc.sleep(0.1)
    svc.sleep(hold_s)
