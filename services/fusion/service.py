"""``fusion`` live: the engine as a bus service.

Subscribes ``{prefix}/{unit}/sensor/{imu,compass,gps}`` into ONE queue (so
arrival order across devices is kept), feeds the same
:class:`~.engine.FusionEngine` as ``fusion offline``, and publishes what it
outputs: NavState on ``nav/fused`` (or ``nav/ins``), AidReports on
``nav/aid/{aid}``. ``nav/last`` is a queryable replying the latest NavState.

The engine's filter runs ``horizon_s`` (1 s) behind the newest IMU sample and
its output predictor gives nav/fused at the newest sample, so each NavState
is published right after the IMU sample that crosses its output instant.
Zenoh keeps each publisher's order but not the order across keys: a replay
faster than real time can deliver IMU samples seconds (of sample time) ahead
of the GPS. An IMU sample is therefore processed once the other live streams
(GPS, compass) have reached its horizon, a *watermark*: in real time they
always have (a fix is at most 0.7 s late), so nothing waits; at replay speed
the IMU waits for them. Every message then reaches the filter in the same
``(t_ns, kind)`` order as in ``fusion offline``, so the outputs are
identical. The wall clock is used only to decide that a stream is silent (no
message for ``stale_s``, 3 s: unplugged, or no GPS receiver) and to flush the
buffer when nothing at all arrives for ``idle_flush_s`` (end of a replay).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

import zenoh

from bus_schema import codec, keys
from bus_schema.messages import AidReport, NavState
from services.common.bus import BusConfig
from services.common.service import Service

from .engine import FusionConfig, FusionEngine
from .outputs import OutputStamper

log = logging.getLogger("d2s2.fusion")


@dataclass(frozen=True)
class LiveConfig:
    bus: BusConfig
    fusion: FusionConfig
    idle_flush_s: float = 1.5    # nothing at all for this long: flush (longer than the horizon, or a
                                 # hiccup of the IMU would turn the GPS fixes still on their way into "late")
    stale_s: float = 3.0        # > the slowest stream's period (1 Hz GPS) plus its delivery delay
    startup_hold_s: float = 2.0
    history_s: float = 900.0    # nav kept for the station to recover what a radio cut lost (nav/history)


class Watermark:
    """Release bound: no message still to come from a live measurement stream is older than it.

    A stream in order promises that its next message is at least its shortest
    interval so far (times 0.9) after its newest one: a 1 Hz GPS does not hold
    the IMU back for a second. The wall clock only decides "alive".
    """

    def __init__(self, stale_s: float, startup_hold_s: float, streams=("compass", "gps")):
        self.stale_s = stale_s
        self.startup_hold_s = startup_hold_s
        self.streams = streams
        self.latest: dict[str, int] = {}
        self.min_gap: dict[str, int] = {}
        self.seen_wall: dict[str, float] = {}
        self.first_wall: float | None = None

    def update(self, kind: str, t_ns: int, now: float) -> None:
        if self.first_wall is None:
            self.first_wall = now
        last = self.latest.get(kind)
        if last is None or t_ns > last:
            if last is not None:
                gap = t_ns - last
                self.min_gap[kind] = min(self.min_gap.get(kind, gap), gap)
            self.latest[kind] = t_ns
        self.seen_wall[kind] = now

    def rebase(self, delta_ns: int, newest_t: int) -> None:
        """The filter's time moved by ``delta_ns`` against the CIM's clock (a step ahead): a
        stream's newest that ``delta_ns`` brings nearer ``newest_t`` was on the new clock."""
        for kind, t in self.latest.items():
            if abs(t + delta_ns - newest_t) < abs(t - newest_t):
                self.latest[kind] = t + delta_ns

    def value(self, now: float) -> int:
        """Release bound; ``HOLD`` while a stream may still be starting, ``OPEN`` when none constrains."""
        if self.first_wall is None or now - self.first_wall < self.startup_hold_s:
            if any(kind not in self.latest for kind in self.streams):
                return HOLD
        bound = OPEN
        for kind in self.streams:
            if kind not in self.latest or now - self.seen_wall[kind] > self.stale_s:
                continue
            bound = min(bound, self.latest[kind] + (self.min_gap.get(kind, 0) * 9) // 10)
        return bound


HOLD = -(1 << 62)     # no IMU sample may be processed yet
OPEN = 1 << 62        # no measurement stream holds the IMU back


class NavHistory:
    """The NavStates (encoded) published in the last ``keep_s``, for ``nav/history`` queries: after
    a radio cut the station asks for what it missed, at the rate its link carries (``period_s``).

    Kept by when they were published (``clock``, monotonic), not by their ``t_ns``: a step of the
    CIM's clock an hour ahead would otherwise drop at once what the station may still ask for."""

    def __init__(self, keep_s: float, clock=time.monotonic_ns):
        self.keep_ns = int(keep_s * 1e9)
        self._clock = clock
        self._items: deque = deque()       # (t_ns, bytes, published at), in publishing order
        self._lock = threading.Lock()

    def add(self, t_ns: int, data: bytes) -> None:
        now = self._clock()
        with self._lock:
            items = self._items
            items.append((t_ns, data, now))
            while items and now - items[0][2] > self.keep_ns:
                items.popleft()

    def between(self, since_ns: int, until_ns: int, period_s: float = 0.0) -> list[bytes]:
        """Messages with ``since < t_ns < until``; with ``period_s`` one per period: the first at or
        after each multiple of it from ``since`` (less 5 % of a period, for the source's jitter)."""
        with self._lock:
            items = [(t, d) for t, d, _ in self._items if since_ns < t < until_ns]
        if period_s <= 0.0:
            return [d for _, d in items]
        # at most one per period, the first at or after each multiple of it from ``since``: the grid
        # does not drift by a sample interval a period, as "a period after the last one" would
        period = int(period_s * 1e9)
        slack = period // 20           # a message a few ms before its grid point still counts for it
        out, k = [], 1
        for t, d in items:
            if t >= since_ns + k * period - slack:
                out.append(d)
                k = (t - since_ns + slack) // period + 1
        return out


def service_name(aiding: str) -> str:
    return "fusion" if aiding == "full" else "fusion-ins"


def run(config: LiveConfig) -> int:
    engine = FusionEngine(config.fusion, auto_release=False)
    mark = Watermark(config.stale_s, config.startup_hold_s)
    name = service_name(config.fusion.aiding)
    inbox: queue.Queue = queue.Queue()
    with Service(name, config.bus, rates=("messages_in", "nav_out")) as svc:
        prefix, unit = svc.prefix, svc.unit
        for dev in keys.DEVICES:
            svc.subscriber(keys.sensor(prefix, unit, dev), callback=inbox.put)
        nav_pub = svc.publisher(keys.nav(prefix, unit, engine.source), NavState)
        aid_pubs: dict = {}
        latest: dict = {"data": None}
        lock = threading.Lock()

        def on_query(query: zenoh.Query) -> None:
            with lock:
                data = latest["data"]
            if data is not None:
                query.reply(keys.nav_last(prefix, unit), data)

        queryable = svc.session.declare_queryable(keys.nav_last(prefix, unit), on_query)
        history = NavHistory(config.history_s)
        history_key = keys.nav_history(prefix, unit)

        def on_history(query: zenoh.Query) -> None:
            try:
                params = query.parameters
                since = int(params.get("since") or 0)
                until = int(params.get("until") or (1 << 62))
                # absent: one a second, what a radio link carries (period_s=0 asks for every one);
                # under a millisecond is every one too
                period_s = float(params.get("period_s") if params.get("period_s") is not None else 1.0)
                if not math.isfinite(period_s) or period_s < 0.0:
                    raise ValueError(period_s)
                period_s = period_s if period_s >= 0.001 else 0.0
            except (TypeError, ValueError):
                svc.counters.inc("history_bad_queries")
                return
            replies = history.between(since, until, period_s)
            for data in replies:
                query.reply(history_key, data)
            svc.counters.inc("history_replies", len(replies))

        history_queryable = (svc.session.declare_queryable(history_key, on_history)
                             if engine.source == "fused" else None)

        def status():
            nav = engine.latest_nav
            if nav is None:
                return "degraded", "no IMU data yet"
            if nav["mode"] == "initializing":
                return "degraded", "initializing (waiting for position/attitude)"
            return "ok", f"mode {nav['mode']}"

        svc.status_fn = status

        stamper = OutputStamper(prefix, unit, svc.src, engine.source)

        def publish_outputs():
            items, done = engine.drain(), 0
            while done < len(items):
                try:        # an output the bus refuses (a non-finite value) is counted, never fatal
                    for key, msg in stamper.messages(items[done:]):
                        publish_one(key, msg)
                        done += 1
                except (ValueError, OverflowError, codec.MessageError):
                    svc.counters.inc("output_errors")
                    log.exception("an output could not be published")
                    done += 1
            for k, v in engine.counters.items():
                svc.counters.set(k, v)

        def publish_one(key, msg):
            if key == stamper.nav_key:
                data = codec.encode(msg)
                nav_pub.put_bytes(data)
                history.add(msg.t_ns, data)
                with lock:
                    latest["data"] = data
                svc.counters.inc("nav_out")
                return
            pub = aid_pubs.get(key)
            if pub is None:
                pub = aid_pubs[key] = svc.publisher(key, AidReport)
            pub.put_message(msg)

        last_rx = time.monotonic()
        flushed = True
        rebased = None          # the engine's latest step ahead, once the watermark followed it
        print(f"{name}: running on {keys.unit_all(prefix, unit)}", flush=True)
        while not svc.stopping:
            try:
                item = inbox.get(timeout=0.05)
            except queue.Empty:
                now = time.monotonic()
                if not flushed and now - last_rx > config.idle_flush_s:
                    engine.finish()
                    flushed = True
                    publish_outputs()
                else:
                    engine.advance(mark.value(now))     # a stream may have gone silent
                    if engine.outputs:
                        publish_outputs()
                continue
            now = last_rx = time.monotonic()
            flushed = False
            try:
                kind = keys.parse(item.key).name
                # the engine refuses a t_ns far in the future; it must not lift the watermark
                if engine.push(kind, item.msg):
                    if engine.clock_rebased is not rebased:
                        rebased = engine.clock_rebased
                        mark.rebase(rebased[1], rebased[2])
                    mark.update(kind, item.msg.t_ns, now)
                engine.advance(mark.value(now))
            except Exception:  # a bug on one odd message must not stop navigation
                svc.counters.inc("engine_errors")
                log.exception("engine failed on a message from %s", item.key)
            if engine.outputs:          # a NavState leaves right after the IMU sample that made it
                publish_outputs()
        engine.finish()
        publish_outputs()
        for q in (queryable, history_queryable):
            try:
                if q is not None:
                    q.undeclare()
            except zenoh.ZError:
                pass
    return 0
