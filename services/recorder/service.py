"""``recorder``: the live shell around :class:`~services.recorder.sink.RecordingSink`.

Zenoh delivery threads put every sample, as raw bytes, on one unbounded
queue (nothing is dropped; a reliable, blocking publisher is slowed down by
the router if the recorder ever falls behind). The main thread is the only
writer: it drains the queue into the sink and ticks it so chunks are flushed
at least every ``flush_s`` and segments rotate on time.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from bus_schema import keys
from services.common import BusConfig, ConfigError, Received, Service

from .sink import RecordingSink, SinkConfig

SERVICE = "recorder"
DRAIN_S = 5.0  # at shutdown: at most this long to write what is queued


@dataclass(frozen=True)
class RecorderConfig:
    bus: BusConfig
    sink: SinkConfig
    keyexprs: tuple[str, ...] = ()
    options: dict = field(default_factory=dict)


def _covers_health(keyexprs: tuple[str, ...], prefix: str) -> bool:
    probe = zenoh.KeyExpr(keys.team(prefix, "health/*"))
    return any(zenoh.KeyExpr(k).includes(probe) for k in keyexprs)


def run(config: RecorderConfig) -> int:
    work: queue.SimpleQueue[tuple[bool, Received]] = queue.SimpleQueue()
    received = 0
    inflight = _InFlight()
    try:  # the file first: a path that cannot be written is a one-line error, before any session
        sink = RecordingSink(config.sink)
    except OSError as exc:
        raise ConfigError(f"cannot write {config.sink.path}: {exc.strerror or exc}") from None
    try:
        with Service(SERVICE, config.bus, rates=("messages_in", "recorded")) as svc:
            svc.status_fn = lambda: _status(sink, work)

            def record(item: Received) -> None:
                svc.counters.inc("received")
                work.put((True, item))

            def watch(item: Received) -> None:
                work.put((False, item))

            subs = [svc.subscriber(keyexpr, decode=False, callback=inflight.wrap(record))
                    for keyexpr in config.keyexprs]
            if not _covers_health(config.keyexprs, svc.prefix):
                # Health is how readers describe their device; watch it without recording it.
                subs.append(svc.subscriber(keys.team(svc.prefix, "health/*"), decode=False,
                                           callback=inflight.wrap(watch)))
            print(f"recorder: recording {', '.join(config.keyexprs)} to {sink.current_file}", flush=True)
            try:
                _loop(svc, sink, work)
            finally:
                # No new input first (a live bus would keep the queue full forever), then everything
                # that already arrived goes into the file before it is finished. Whatever a deadline
                # leaves behind is counted as dropped, in the counters and the summary record.
                for sub in subs:
                    sub.close()
                sink.dropped += _drain(sink, work, inflight, deadline=time.monotonic() + DRAIN_S)
                _publish_counters(svc, sink, work)
                received = svc.counters["received"]
                sink.close("stopped")
    finally:
        sink.close("stopped")  # also when stopped before the router answered (no-op otherwise)
    print(f"recorder: received {received} messages to record; wrote {sink.recorded} messages "
          f"({sink.bad_messages} undecodable, {sink.loss.duplicates} duplicates, {sink.loss.lost} lost upstream, "
          f"{sink.dropped} dropped at shutdown) to {', '.join(str(p) for p in sink.files)}", flush=True)
    return 0


def _loop(svc: Service, sink: RecordingSink, work: queue.SimpleQueue) -> None:
    last_counters = 0.0
    tick_s = min(0.1, sink.config.flush_s / 2)
    while not svc.stopping:
        deadline = time.monotonic() + tick_s
        while True:
            timeout = deadline - time.monotonic()
            if timeout <= 0:
                break
            try:
                record, item = work.get(timeout=timeout)
            except queue.Empty:
                break
            _add(sink, record, item)
        sink.tick()
        now = time.monotonic()
        if now - last_counters >= 0.5:
            _publish_counters(svc, sink, work)
            last_counters = now


def _add(sink: RecordingSink, record: bool, item: Received) -> None:
    if record:
        sink.add(item.key, item.data, item.t_recv_ns)
    else:
        sink.note_health(item.key, item.data)


class _InFlight:
    """How many subscriber callbacks are running (one may still finish after its undeclare returned)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.n = 0

    def wrap(self, fn):
        def callback(item: Received) -> None:
            with self._lock:
                self.n += 1
            try:
                fn(item)
            finally:
                with self._lock:
                    self.n -= 1
        return callback


def _drain(sink: RecordingSink, work: queue.SimpleQueue, inflight: _InFlight, deadline: float) -> int:
    """Write everything queued (the subscribers are gone); returns how many recordable items are left
    when ``deadline`` passes first (0 normally)."""
    while time.monotonic() < deadline:
        try:
            record, item = work.get(timeout=0.02)
        except queue.Empty:
            if inflight.n == 0:
                return 0
            continue
        _add(sink, record, item)
    left = 0
    while True:
        try:
            record, _ = work.get_nowait()
        except queue.Empty:
            return left
        left += record


def _publish_counters(svc: Service, sink: RecordingSink, work: queue.SimpleQueue) -> None:
    c = svc.counters
    c.set("recorded", sink.recorded)
    c.set("flushed", sink.flushed)
    c.set("bad_messages", sink.bad_messages + c["handler_errors"])
    c.set("lost", sink.loss.lost)
    c.set("duplicates", sink.loss.duplicates)
    c.set("reordered", sink.loss.reordered)
    c.set("dropped", sink.dropped)
    c.set("files", len(sink.files))
    c.set("queue_depth", work.qsize())
    c.set("publishers", len(sink.loss.publishers))


def _status(sink: RecordingSink, work: queue.SimpleQueue) -> tuple[str, str]:
    depth = work.qsize()
    status = "degraded" if depth > 10_000 else "ok"
    return status, f"file={sink.current_file} queue={depth}"


def default_output(unit: str) -> Path:
    return Path(f"d2s2-{unit}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.mcap")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
