"""``fusion`` live: the engine as a bus service.

Subscribes ``{prefix}/{unit}/sensor/{imu,compass,gps}`` into ONE queue (so
arrival order across devices is kept), feeds the same
:class:`~.engine.FusionEngine` as ``fusion offline``, and publishes what it
outputs: NavState on ``nav/fused`` (or ``nav/ins``), AidReports on
``nav/aid/{aid}``. ``nav/last`` is a queryable replying the latest NavState.

Zenoh keeps each publisher's order but not the order across keys (a replay at
full speed can deliver a second of GPS before the IMU samples of that
second), so messages are released to the engine up to a *watermark*: the
oldest of the newest ``t_ns`` of every live stream. Every message is then
processed in the same ``(t_ns, kind)`` order as ``fusion offline`` gives it,
so the outputs are identical. The wall clock is used only to decide that a
stream is silent (no message for ``stale_s``, 3 s: unplugged, or no GPS
receiver) and to flush the buffer when nothing at all arrives for
``idle_flush_s`` (end of a replay).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass

import zenoh

from bus_schema import codec, keys
from bus_schema.messages import AidReport, NavState
from services.common.bus import BusConfig
from services.common.service import Service

from .engine import FusionConfig, FusionEngine

log = logging.getLogger("d2s2.fusion")


@dataclass(frozen=True)
class LiveConfig:
    bus: BusConfig
    fusion: FusionConfig
    idle_flush_s: float = 0.5
    stale_s: float = 3.0        # > the slowest stream's period (1 Hz GPS) plus its delivery delay
    startup_hold_s: float = 2.0


class Watermark:
    """Release bound: no message still to come from a live stream is older than it.

    A stream in order promises that its next message is at least its shortest
    interval so far (times 0.9) after its newest one: a 1 Hz GPS does not hold
    the IMU back for a second. The wall clock only decides "alive".
    """

    def __init__(self, stale_s: float, startup_hold_s: float, streams=("imu", "compass", "gps")):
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

    def value(self, now: float) -> int | None:
        """Release bound, or None to hold (a stream is expected but not heard yet)."""
        if self.first_wall is None:
            return None
        starting = now - self.first_wall < self.startup_hold_s
        bound = None
        for kind in self.streams:
            if kind not in self.latest:
                if starting:
                    return None
                continue
            if now - self.seen_wall[kind] > self.stale_s:
                continue
            t = self.latest[kind] + (self.min_gap.get(kind, 0) * 9) // 10
            bound = t if bound is None else min(bound, t)
        return bound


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

        def status():
            nav = engine.latest_nav
            if nav is None:
                return "degraded", "no IMU data yet"
            if nav["mode"] == "initializing":
                return "degraded", "initializing (waiting for position/attitude)"
            return "ok", f"mode {nav['mode']}"

        svc.status_fn = status

        def publish_outputs():
            for item in engine.drain():
                if item[0] == "nav":
                    msg = nav_pub.build(**item[1])
                    data = codec.encode(msg)
                    nav_pub.put_bytes(data)
                    with lock:
                        latest["data"] = data
                    svc.counters.inc("nav_out")
                else:
                    aid_name, fields = item[1], item[2]
                    pub = aid_pubs.get(aid_name)
                    if pub is None:
                        pub = aid_pubs[aid_name] = svc.publisher(keys.aid(prefix, unit, aid_name), AidReport)
                    pub.put(**fields)
            for k, v in engine.counters.items():
                svc.counters.set(k, v)

        last_rx = time.monotonic()
        flushed = True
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
                    bound = mark.value(now)     # a stream may have gone silent
                    if bound is not None:
                        engine.release(bound)
                        publish_outputs()
                continue
            now = last_rx = time.monotonic()
            flushed = False
            try:
                kind = keys.parse(item.key).name
                # the engine refuses a t_ns far in the future; it must not lift the watermark
                if engine.push(kind, item.msg):
                    mark.update(kind, item.msg.t_ns, now)
                bound = mark.value(now)
                if bound is not None:
                    engine.release(bound)
            except Exception:  # a bug on one odd message must not stop navigation
                svc.counters.inc("engine_errors")
                log.exception("engine failed on a message from %s", item.key)
            if inbox.empty() or len(engine.outputs) > 50:
                publish_outputs()
        engine.finish()
        publish_outputs()
        try:
            queryable.undeclare()
        except zenoh.ZError:
            pass
    return 0
