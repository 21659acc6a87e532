"""``fusion`` live: the engine as a bus service.

Subscribes ``{prefix}/{unit}/sensor/{imu,compass,gps}`` into ONE queue (so
arrival order across devices is kept), feeds the same
:class:`~.engine.FusionEngine` as ``fusion offline``, and publishes what it
outputs: NavState on ``nav/fused`` (or ``nav/ins``), AidReports on
``nav/aid/{aid}``. ``nav/last`` is a queryable replying the latest NavState.

When no message has arrived for ``idle_flush_s`` of wall time (end of a
replay, sensors unplugged) the reorder buffer is flushed; that is the only
use of the wall clock, and it does not change the outputs for an input whose
streams are each in order.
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


def service_name(aiding: str) -> str:
    return "fusion" if aiding == "full" else "fusion-ins"


def run(config: LiveConfig) -> int:
    engine = FusionEngine(config.fusion)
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
                item = inbox.get(timeout=0.1)
            except queue.Empty:
                if not flushed and time.monotonic() - last_rx > config.idle_flush_s:
                    engine.finish()
                    flushed = True
                    publish_outputs()
                continue
            last_rx = time.monotonic()
            flushed = False
            try:
                kind = keys.parse(item.key).name
                engine.push(kind, item.msg)
            except Exception:  # a bug on one odd message must not stop navigation
                svc.counters.inc("engine_errors")
                log.exception("engine failed on a message from %s", item.key)
            if inbox.empty():
                publish_outputs()
            elif len(engine.outputs) > 50:
                publish_outputs()
        engine.finish()
        publish_outputs()
        try:
            queryable.undeclare()
        except zenoh.ZError:
            pass
    return 0
