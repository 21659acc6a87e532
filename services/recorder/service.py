"""``recorder``: the live shell around :class:`~services.recorder.sink.RecordingSink`.

Zenoh delivery threads put every sample, as raw bytes, on one unbounded
queue (nothing is dropped; a reliable, blocking publisher is slowed down by
the router if the recorder ever falls behind). The main thread is the only
writer: it drains the queue into the sink and ticks it so chunks are flushed
at least every ``flush_s`` and segments rotate on time.

Recovery after a radio cut: when a unit's ``nav/fused`` resumes after a silence
longer than ``recover_gap_s``, a background query asks that unit's fusion
(``nav/history``, answered on the CIM) for the NavStates of the silence, one per
``recover_period_s``, and they go into the file like the rest (counted as
``recovered``). The query and its replies are not puts, so the routers' radio
throttling does not touch them; they cross once, after the cut.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from bus_schema import codec, keys
from bus_schema.messages import NavState
from services.common import BusConfig, ConfigError, Received, RunError, Service

from .sink import RecordingSink, SinkConfig

SERVICE = "recorder"
DRAIN_S = 5.0  # at shutdown: at most this long to write what is queued


@dataclass(frozen=True)
class RecorderConfig:
    bus: BusConfig
    sink: SinkConfig
    keyexprs: tuple[str, ...] = ()
    options: dict = field(default_factory=dict)
    recover_gap_s: float = 2.0
    recover_period_s: float = 1.0


def _unrecorded_device_facts(keyexprs: tuple[str, ...], prefix: str) -> list[str]:
    """The key expressions of what describes the readers' devices (Health, DeviceInfo) that ``keyexprs`` leave out."""
    wanted = [keys.team(prefix, "health/*"), keys.team(prefix, "device/*")]
    return [w for w in wanted if not any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(w)) for k in keyexprs)]


def run(config: RecorderConfig) -> int:
    work: queue.SimpleQueue[tuple[str, Received]] = queue.SimpleQueue()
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
                work.put(("record", item))

            def watch(item: Received) -> None:
                work.put(("watch", item))

            recovery = Recovery(svc, work, config.recover_gap_s, config.recover_period_s)

            subs = [svc.subscriber(keyexpr, decode=False, callback=inflight.wrap(record))
                    for keyexpr in config.keyexprs]
            for keyexpr in _unrecorded_device_facts(config.keyexprs, svc.prefix):
                # DeviceInfo and Health describe the readers' devices; watch them without recording them.
                subs.append(svc.subscriber(keyexpr, decode=False, callback=inflight.wrap(watch)))
            print(f"recorder: recording {', '.join(config.keyexprs)} to {sink.current_file}", flush=True)
            try:
                _loop(svc, sink, work, recovery)
            except OSError as exc:      # the disk is full (or gone): what was flushed stays readable
                sink.abandon(exc)
            finally:
                # No new input first (a live bus would keep the queue full forever), then everything
                # that already arrived goes into the file before it is finished. Whatever a deadline
                # leaves behind is counted as dropped, in the counters and the summary record.
                for sub in subs:
                    sub.close()
                if sink.write_error is None:
                    try:
                        sink.dropped += _drain(sink, work, inflight, deadline=time.monotonic() + DRAIN_S)
                        sink.close("stopped")
                    except OSError as exc:
                        sink.abandon(exc)
                if sink.write_error is not None:
                    sink.dropped += _discard(work)
                _publish_counters(svc, sink, work)
                received = svc.counters["received"]
    finally:
        try:
            sink.close("stopped")  # also when stopped before the router answered (no-op otherwise)
        except OSError as exc:
            sink.abandon(exc)
    if sink.write_error is not None:
        raise RunError(f"{sink.write_error}; {sink.flushed} messages were flushed to it before "
                         f"(`recorder recover {sink.current_file} -o FIXED.mcap` salvages them), "
                         f"{sink.dropped} dropped after")
    print(f"recorder: received {received} messages to record; wrote {sink.recorded} messages "
          f"({sink.bad_messages} undecodable, {sink.loss.duplicates} duplicates, {sink.loss.lost} lost upstream, "
          f"{sink.dropped} dropped at shutdown) to {', '.join(str(p) for p in sink.files)}", flush=True)
    return 0


class Recovery:
    """Notices a unit's nav/fused resuming after a silence and asks its fusion for what was missed."""

    def __init__(self, svc: Service, work: queue.SimpleQueue, gap_s: float, period_s: float):
        self.svc, self.work = svc, work
        self.gap_ns, self.period_s = int(gap_s * 1e9), period_s
        self._last: dict[str, int] = {}

    def seen(self, key: str, data: bytes) -> None:
        """A recorded message (main thread): start a recovery when it ends a long silence."""
        if not self.gap_ns:
            return
        try:
            parsed = keys.parse(key)
        except ValueError:
            return
        if parsed.kind != "nav" or parsed.name != "fused":
            return
        try:
            t_ns = codec.decode(NavState, data).t_ns
        except codec.MessageError:
            return
        missed = self.missed(key, t_ns)
        if missed is not None:
            selector = (f"{keys.nav_history(parsed.prefix, parsed.unit)}"
                        f"?since={missed[0]};until={missed[1]};period_s={self.period_s}")
            threading.Thread(target=self._ask, args=(key, selector), daemon=True).start()

    def missed(self, key: str, t_ns: int) -> tuple[int, int] | None:
        """(since, until) of the silence that a nav message at ``t_ns`` ends, if it was longer than the
        gap; None otherwise. A message that far *behind* the newest is the CIM's clock stepped back:
        the watch goes on from there, so a silence after the step is noticed on the new clock too."""
        last = self._last.get(key)
        if last is None or t_ns > last or last - t_ns > self.gap_ns:
            self._last[key] = t_ns
        if last is not None and t_ns - last > self.gap_ns:
            return last, t_ns
        return None

    def _ask(self, key: str, selector: str) -> None:
        got = 0
        try:
            # every reply has the same key: no consolidation (the default keeps the latest only)
            for reply in self.svc.session.get(selector, timeout=30.0,
                                              consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    continue
                self.work.put(("recovered", Received(key, None, reply.ok.payload.to_bytes(), time.time_ns())))
                got += 1
        except zenoh.ZError:
            self.svc.counters.inc("recovery_errors")
            return
        self.svc.counters.inc("recoveries")
        log_line = f"recorder: recovered {got} messages of {key} ({selector.split('?', 1)[1]})"
        print(log_line, flush=True)


def _loop(svc: Service, sink: RecordingSink, work: queue.SimpleQueue, recovery: Recovery | None = None) -> None:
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
            if record == "record" and recovery is not None:
                recovery.seen(item.key, item.data)
        sink.tick()
        now = time.monotonic()
        if now - last_counters >= 0.5:
            _publish_counters(svc, sink, work)
            last_counters = now


def _add(sink: RecordingSink, kind: str, item: Received) -> None:
    if kind == "record":
        sink.add(item.key, item.data, item.t_recv_ns)
    elif kind == "recovered":
        sink.add(item.key, item.data, item.t_recv_ns, recovered=True)
    else:
        sink.note(item.key, item.data)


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
    return _discard(work)


def _discard(work: queue.SimpleQueue) -> int:
    """Empty the queue of what can no longer be written; returns how many recordable items it held."""
    left = 0
    while True:
        try:
            kind, _ = work.get_nowait()
        except queue.Empty:
            return left
        left += kind != "watch"


def _publish_counters(svc: Service, sink: RecordingSink, work: queue.SimpleQueue) -> None:
    c = svc.counters
    c.set("recorded", sink.recorded)
    c.set("flushed", sink.flushed)
    c.set("bad_messages", sink.bad_messages + c["handler_errors"])
    c.set("lost", sink.loss.lost)
    c.set("duplicates", sink.loss.duplicates)
    c.set("repeated_seq", sink.loss.repeated_seq)
    c.set("reordered", sink.loss.reordered)
    c.set("dropped", sink.dropped)
    c.set("files", len(sink.files))
    c.set("queue_depth", work.qsize())
    c.set("publishers", len(sink.loss.publishers))
    c.set("recovered", sink.recovered)


def _status(sink: RecordingSink, work: queue.SimpleQueue) -> tuple[str, str]:
    depth = work.qsize()
    status = "degraded" if depth > 10_000 else "ok"
    return status, f"file={sink.current_file} queue={depth}"


def default_output(unit: str) -> Path:
    return Path(f"d2s2-{unit}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.mcap")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
