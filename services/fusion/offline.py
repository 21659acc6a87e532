"""``fusion offline``: the engine on a recording, as fast as the CPU allows.

A recording is one MCAP file or several read as one (a recording's rotated
segments, the recordings of the team's CIMs: :func:`bus_schema.mcap.iter_merged`),
in ``t_ns`` order; a recording across a step back of the CIM's clock in the
order it was recorded (:func:`bus_schema.mcap.recorded_order`, then each file
as written: :func:`bus_schema.mcap.iter_recorded_order`), as the live fusion
had it.
Reads any contract-following MCAP (any prefix and unit; extra channels
ignored; a missing compass or GPS channel is fine; channels recorded under
another publisher's schema name are accepted when the key says what they
carry and the messages decode as v1). Writes NavState on
``{prefix}/{unit}/nav/{fused|ins}`` and AidReports on
``{prefix}/{unit}/nav/aid/{aid}`` with :class:`bus_schema.mcap.BusMcapWriter`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

from bus_schema import OFFLINE_INS_SRC, OFFLINE_SRC, SMOOTHER_SRC, codec, keys
from bus_schema.mcap import BusMcapWriter, iter_message_data, iter_recorded_order, read_metadata, recorded_order, steps_back, topics

from .engine import FusionConfig, FusionEngine
from .outputs import OutputStamper

@dataclass
class OfflineResult:
    prefix: str
    unit: str
    imu_samples: int = 0
    nav_messages: int = 0
    aid_reports: int = 0
    bad_messages: int = 0
    counters: dict = field(default_factory=dict)
    stepped: list = field(default_factory=list)     # files in which the CIM's clock stepped back


class NoImuError(ValueError):
    """The recording has no IMU channel to navigate from."""


class OutputError(ValueError):
    """The output file cannot be created."""


def _paths(recording) -> list:
    """The files of a recording: one path, or a list of them."""
    return [recording] if isinstance(recording, (str, os.PathLike)) else list(recording)


def _names(recording) -> str:
    return ", ".join(str(p) for p in _paths(recording))


def sensor_channels(recording, unit: str | None = None) -> tuple[str, str, dict[str, str]]:
    """(prefix, unit, {device: topic}) of the recording's sensor channels (the first unit, or ``unit``)."""
    candidates = [c for c in all_units(recording, required=False) if unit is None or c[1] == unit]
    if not candidates:
        raise NoImuError(f"{_names(recording)}: no sensor/imu channel" + (f" for unit {unit}" if unit else ""))
    return candidates[0]


def scenario_declination_deg(recording) -> float | None:
    """Declination from a simulator recording's "scenario" metadata, when it has one (the first file's that has)."""
    for path in _paths(recording):
        value = _file_declination_deg(path)
        if value is not None:
            return value
    return None


def _file_declination_deg(path) -> float | None:
    try:
        meta = read_metadata(path)
    except Exception:  # a recording without a readable summary has no metadata to give
        return None
    for record in meta.get("scenario", []):
        for name in ("declination_deg", "magnetic_declination_deg"):
            if name in record:
                try:
                    value = float(record[name])
                except ValueError:
                    continue
                if math.isfinite(value):
                    return value
        if "json" in record or "scenario" in record:
            try:
                data = json.loads(record.get("json") or record.get("scenario"))
                value = float(data["magnetic"]["declination_deg"])
                return value
            except (ValueError, KeyError, TypeError):
                continue
    return None


def _open_writer(out_path) -> BusMcapWriter:
    try:
        return BusMcapWriter(out_path)
    except OSError as exc:
        raise OutputError(f"{out_path}: cannot write ({exc.strerror or exc})") from None


def _forward(recording, writer: BusMcapWriter, engine: FusionEngine, prefix: str, unit: str,
             devs: dict[str, str], src: str) -> OfflineResult:
    """One unit through the engine, its outputs written as they come."""
    stamper = OutputStamper(prefix, unit, src, engine.source)
    kind_of = {topic: dev for dev, topic in devs.items()}
    cls_of = {topic: keys.SENSOR_TYPES[dev] for dev, topic in devs.items()}
    result = OfflineResult(prefix, unit)
    decode = codec.decode_fast
    MessageError = codec.MessageError
    push = engine.push

    def write_outputs():
        for key, msg in stamper.messages(engine.drain()):
            writer.write(key, msg)
            if key == stamper.nav_key:
                result.nav_messages += 1
            else:
                result.aid_reports += 1

    count = 0
    paths = _paths(recording)
    # the CIM's clock stepped back during the recording: log-time order would mix the two stretches of
    # the same time, so the messages go to the engine as they came (its own time runs on across the step)
    step_ns = int(engine.cfg.clock_step_s * 1e9)
    ordered = recorded_order(paths)
    result.stepped = [str(p) for p in steps_back(ordered, devs["imu"], step_ns)]
    if result.stepped:
        stream = iter_recorded_order(ordered, kind_of)
    else:
        stream = iter_message_data(paths[0] if len(paths) == 1 else paths, kind_of)
    for topic, data in stream:
        try:
            msg = decode(cls_of[topic], data)
        except MessageError:
            result.bad_messages += 1
            continue
        push(kind_of[topic], msg)
        count += 1
        if count >= 2000:
            count = 0
            write_outputs()
    engine.finish()
    write_outputs()
    result.imu_samples = engine.counters["imu"]
    result.counters = dict(engine.counters)
    return result


def run_offline(recording, out_path, config: FusionConfig, *, unit: str | None = None,
                src: str | None = None, engine: FusionEngine | None = None) -> OfflineResult:
    """Run the engine over ``recording`` (a path, or a list of them read as one) and write its outputs to ``out_path``."""
    prefix, unit, devs = sensor_channels(recording, unit)
    engine = engine or FusionEngine(config)
    src = src or (OFFLINE_SRC if engine.full else OFFLINE_INS_SRC)
    with _open_writer(out_path) as writer:
        return _forward(recording, writer, engine, prefix, unit, devs, src)


@dataclass
class SmoothResult(OfflineResult):
    smoothed_messages: int = 0
    steps: int = 0
    log_bytes: int = 0
    forward_s: float = 0.0
    backward_s: float = 0.0


def all_units(recording, required: bool = True) -> list[tuple[str, str, dict[str, str]]]:
    """(prefix, unit, {device: topic}) of every unit with a sensor/imu channel (``required``: none is an error)."""
    found: dict[tuple[str, str], dict[str, str]] = {}
    for topic in {t for path in _paths(recording) for t in topics(path)}:
        try:
            key = keys.parse(topic)
        except ValueError:
            continue
        if key.kind == "sensor":
            found.setdefault((key.prefix, key.unit), {})[key.name] = topic
    units = [(p, u, devs) for (p, u), devs in sorted(found.items()) if "imu" in devs]
    if not units and required:
        raise NoImuError(f"{_names(recording)}: no sensor/imu channel")
    return units


def run_smooth(recording, out_path, config: FusionConfig, *, src: str = SMOOTHER_SRC,
               engines: list[FusionEngine] | None = None) -> list[SmoothResult]:
    """Forward filter and fixed-interval smoother for every unit of ``recording`` (a path or a list of them).

    Writes each unit's forward ``nav/fused`` and AidReports (as ``fusion offline``) and its
    ``nav/smoothed`` (NavState, ``source`` "smoothed") to ``out_path``. ``engines``: one
    per unit, each with a ``smoother_log`` (a benchmark that looks inside them).
    """
    import time

    from .smoother import SmootherLog, smoothed_navs

    if config.aiding != "full":
        raise ValueError("smoothing needs the full aiding")
    results = []
    with _open_writer(out_path) as writer:
        for i, (prefix, unit, devs) in enumerate(all_units(recording)):
            if engines is not None and i < len(engines):
                engine = engines[i]
                log = engine.smoother_log
            else:
                log = SmootherLog()
                engine = FusionEngine(config, smoother_log=log)
            t0 = time.perf_counter()
            fwd = _forward(recording, writer, engine, prefix, unit, devs, src)
            t1 = time.perf_counter()
            res = SmoothResult(**vars(fwd))
            res.forward_s = t1 - t0
            if engine.ekf is not None:
                stamper = OutputStamper(prefix, unit, src, "smoothed")
                navs = smoothed_navs(log, engine.ekf.P)
                host = engine.host_time            # the filter's time back on the recording's clock
                for key, msg in stamper.messages(("nav", dict(nav, t_ns=host(nav["t_ns"]))) for nav in navs):
                    writer.write(key, msg)
                res.smoothed_messages = len(navs)
            res.steps, res.log_bytes = log.steps, log.nbytes
            res.backward_s = time.perf_counter() - t1
            results.append(res)
    return results
