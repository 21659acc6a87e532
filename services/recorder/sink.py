"""The recording itself, without Zenoh: bus messages in, MCAP segments out.

:class:`RecordingSink` takes what the bus delivered (key, the payload bytes as
received, the receive time) and writes it per DESIGN.md section 9:

- one msgpack channel per key, schema (jsonschema) named after the bus type;
- ``log_time`` = the message's ``t_ns``, ``publish_time`` = receive time,
  ``sequence`` = ``seq``;
- a "session" metadata record at the start of every segment, a "device"
  record per reader (see :class:`DeviceTracker`), a "summary" record at the
  end of every segment;
- chunks closed and pushed to the file at least every ``flush_s`` so a crash
  loses at most that much;
- rotation to a new segment by size or duration;
- loss accounting: gaps in each publisher's ``seq``.

A payload that does not decode as its key's type is still written, byte for
byte, on a second channel of the same topic with message encoding
:data:`INVALID_ENCODING` and no schema (readers of bus messages skip it), and
counted as ``bad_messages``. Its log time is the receive time.

The sink is driven by one thread; it is not thread-safe.
"""

from __future__ import annotations

import json
import platform
import re
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import msgspec

from bus_schema import codec, keys
from bus_schema.mcap import BusMcapWriter
from bus_schema.messages import SCHEMA_VERSION, DeviceInfo, Health, Message, NavState

from . import foxglove

INVALID_ENCODING = "d2s2.invalid"
"""Message encoding of the channel that keeps undecodable payloads as received."""

DEFAULT_FLUSH_S = 0.5


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("d2s2-nav")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


class _Header(msgspec.Struct):
    """The common fields, read without validating the rest (for invalid messages)."""

    unit: object = None
    src: object = None
    seq: object = None
    t_ns: object = None


_header = msgspec.msgpack.Decoder(_Header)


@dataclass
class PublisherStats:
    """Sequence accounting of one publisher (one ``src`` on one key)."""

    key: str
    src: str
    first_seq: int
    last_seq: int
    received: int = 1
    lost: int = 0
    reordered: int = 0
    duplicates: int = 0
    repeated_seq: int = 0      # a different message with the last one's seq: kept, a publisher's fault
    last_data: bytes = b""

    def see(self, seq: int, data: bytes = b"") -> str:
        """Account for ``seq``; returns "ok", "gap", "reordered", "duplicate" (the same bytes again)
        or "repeated" (another message under the last one's seq: written all the same)."""
        last_data, self.last_data = self.last_data, data
        if seq == self.last_seq + 1:
            self.last_seq = seq
            self.received += 1
            return "ok"
        if seq > self.last_seq + 1:
            self.lost += seq - self.last_seq - 1
            self.last_seq = seq
            self.received += 1
            return "gap"
        if seq == self.last_seq:
            if data == last_data:
                # Overlapping --keys deliver the same sample twice, back to back.
                self.duplicates += 1
                return "duplicate"
            # A publisher that does not count (a third party's seq stuck at 0): its messages are
            # kept, the recording loses nothing, and the count says what is wrong upstream.
            self.repeated_seq += 1
            self.received += 1
            return "repeated"
        # Late arrival of a message counted lost: it was not lost after all.
        self.reordered += 1
        self.received += 1
        if self.lost > 0:
            self.lost -= 1
        return "reordered"


class LossTracker:
    """Gaps in each publisher's ``seq``. A publisher is a (key, src) pair."""

    def __init__(self):
        self.publishers: dict[tuple[str, str], PublisherStats] = {}

    def see(self, key: str, src: str, seq: int, data: bytes = b"") -> str:
        stats = self.publishers.get((key, src))
        if stats is None:
            self.publishers[(key, src)] = PublisherStats(key, src, seq, seq, last_data=data)
            return "ok"
        return stats.see(seq, data)

    @property
    def lost(self) -> int:
        return sum(p.lost for p in self.publishers.values())

    @property
    def duplicates(self) -> int:
        return sum(p.duplicates for p in self.publishers.values())

    @property
    def reordered(self) -> int:
        return sum(p.reordered for p in self.publishers.values())

    @property
    def repeated_seq(self) -> int:
        return sum(p.repeated_seq for p in self.publishers.values())

    def report(self) -> list[dict]:
        return [{"key": p.key, "src": p.src, "first_seq": p.first_seq, "last_seq": p.last_seq,
                 "received": p.received, "lost": p.lost, "reordered": p.reordered, "duplicates": p.duplicates}
                for p in self.publishers.values()]


# The device record's fields from a reader's DeviceInfo (docs/recording.md): its own, not the header's.
DEVICE_FIELDS = tuple(f.name for f in msgspec.structs.fields(DeviceInfo)
                      if f.name not in {h.name for h in msgspec.structs.fields(Message)} | {"device"})


def _text(value: object) -> str:
    """A DeviceInfo value as a metadata string (MCAP metadata holds strings only): nil is empty."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(str(item) for item in value)
    return str(value)


@dataclass
class DeviceRecord:
    """What the recorder knows of one reader's device: its streams, its DeviceInfo, its last Health."""

    device: str
    unit: str
    src: str
    keys: set[str] = field(default_factory=set)
    first_t_ns: int = 0
    facts: DeviceInfo | None = None
    health: Health | None = None
    written: bool = False

    @property
    def complete(self) -> bool:
        return self.facts is not None and self.health is not None

    def record(self) -> dict[str, str]:
        out = {"device": self.device, "unit": self.unit, "src": self.src, "keys": ",".join(sorted(self.keys)),
               "first_t_ns": str(self.first_t_ns)}
        for name in DEVICE_FIELDS:
            out[name] = _text(getattr(self.facts, name)) if self.facts is not None else ""
        if self.health is not None:
            out["service"] = self.health.service
            out["detail"] = self.health.detail
            for name, rate in sorted(self.health.rates_hz.items()):
                out[f"rate_hz.{name}"] = f"{rate:.3f}"
        return out


class DeviceTracker:
    """Learns the readers from what they publish.

    A reader publishes ``sensor/{device}`` and ``raw/{device}``, its
    DeviceInfo on ``device/{device}`` and a 1 Hz Health, all with the same
    ``src`` (one Service, one src). Once a device stream, that DeviceInfo and
    that Health have been seen, the "device" record is ready; a device whose
    DeviceInfo or Health never came is written with what is known at the end
    of the segment.
    """

    def __init__(self):
        self.devices: dict[tuple[str, str], DeviceRecord] = {}
        self.health_by_src: dict[str, Health] = {}
        self.facts: dict[tuple[str, str], DeviceInfo] = {}

    def see(self, parsed: keys.Key, key: str, src: str, t_ns: int) -> DeviceRecord | None:
        """Note a sensor/raw message; returns the device if its record became ready."""
        info = self.devices.get((parsed.name, src))
        if info is None:
            info = self.devices[(parsed.name, src)] = DeviceRecord(parsed.name, parsed.unit, src, first_t_ns=t_ns)
            info.health = self.health_by_src.get(src)
            info.facts = self.facts.get((parsed.name, src))
        info.keys.add(key)
        return info if (info.complete and not info.written) else None

    def see_health(self, health: Health) -> list[DeviceRecord]:
        self.health_by_src[health.src] = health
        ready = []
        for info in self.devices.values():
            if info.src == health.src:
                info.health = health
                if info.complete and not info.written:
                    ready.append(info)
        return ready

    def see_facts(self, facts: DeviceInfo) -> DeviceRecord | None:
        """Note a DeviceInfo; returns the device if its record became ready."""
        self.facts[(facts.device, facts.src)] = facts
        info = self.devices.get((facts.device, facts.src))
        if info is None:
            return None
        info.facts = facts
        return info if (info.complete and not info.written) else None


@dataclass(frozen=True)
class SinkConfig:
    """What and how to record.

    ``path`` is the output file; with rotation the segments are
    ``{stem}-{NNN}{suffix}`` beside it.
    """

    path: Path
    rotate_bytes: int | None = None
    rotate_s: float | None = None
    flush_s: float = DEFAULT_FLUSH_S
    fsync: bool = True
    foxglove: bool = False
    compression: str = "zstd"
    chunk_size: int = 1024 * 1024
    session: dict = field(default_factory=dict)


class RecordingSink:
    """Writes bus payloads to MCAP segments. See the module docstring.

    Parameters
    ----------
    config : SinkConfig
    clock : callable
        Monotonic seconds, for flushing and rotation (a test or a benchmark
        passes a simulated clock).
    """

    def __init__(self, config: SinkConfig, *, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.clock = clock
        self.loss = LossTracker()
        self.devices = DeviceTracker()
        self.recorded = 0
        self.bad_messages = 0
        self.write_error: str | None = None     # why the file could not be written (abandon)
        self.dropped = 0  # received but not written (queued past the shutdown deadline)
        self.recovered = 0  # written from a nav/history reply after a radio cut
        self.flushed = 0  # of ``recorded``, how many are out of the process (flushed, fsynced unless disabled)
        self.files: list[Path] = []
        self.started_ns = time.time_ns()
        self._writer: BusMcapWriter | None = None
        first, self._earlier_file = self._earlier_run()
        self._segment = first - 1
        self._invalid_channels: dict[str, int] = {}
        self._foxglove_channels: dict[str, int] = {}
        self._seg_counts: dict[str, int] = {}
        self._seg_bad = 0
        self._seg_t0 = 0.0
        self._seg_lost0 = 0
        self._seg_first_log = None
        self._seg_last_log = None
        self._last_flush = 0.0
        self._dirty = False
        self._units: set[str] = set()
        self._open_segment()

    # -- segments ---------------------------------------------------------------------------------------------

    @property
    def rotating(self) -> bool:
        return bool(self.config.rotate_bytes or self.config.rotate_s)

    def _segment_path(self, index: int) -> Path:
        path = self.config.path
        if not self.rotating and index == 0:
            return path
        return path.with_name(f"{path.stem}-{index:03d}{path.suffix or '.mcap'}")

    def _earlier_run(self) -> tuple[int, str]:
        """(first segment index, name of the last file) after what an earlier run left under this name:
        a recorder restarted with the same -o (after a crash, a reboot, by its supervisor) goes on
        after the highest segment there (PATH itself counting as 0), never over any of it."""
        path = self.config.path
        pattern = re.compile(rf"{re.escape(path.stem)}-(\d{{3,}}){re.escape(path.suffix or '.mcap')}")
        found = {0: path.name} if path.exists() else {}
        if path.parent.is_dir():
            for other in path.parent.iterdir():
                match = pattern.fullmatch(other.name)
                if match:
                    found[int(match.group(1))] = other.name
        if not found:
            return 0, ""
        last = max(found)
        return last + 1, found[last]

    def _open_segment(self) -> None:
        self._segment += 1
        path = self._segment_path(self._segment)
        path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                self._writer = BusMcapWriter(path, chunk_size=self.config.chunk_size,
                                             compression=self.config.compression, exclusive=True)
                break
            except FileExistsError:          # another recorder took this name first
                self._segment += 1
                path = self._segment_path(self._segment)
        self.files.append(path)
        self._invalid_channels = {}
        self._foxglove_channels = {}
        self._seg_counts = {}
        self._seg_bad = 0
        self._seg_lost0 = self.loss.lost
        self._seg_first_log = self._seg_last_log = None
        self._seg_t0 = self.clock()
        self._last_flush = self._seg_t0
        now_ns = time.time_ns()
        session = {
            "software": "d2s2-nav",
            "software_version": software_version(),
            "schema_version": str(SCHEMA_VERSION),
            "start_time_ns": str(self.started_ns),
            "start_time_utc": _iso(self.started_ns),
            "segment": str(self._segment),
            "segment_start_time_ns": str(now_ns),
            "previous_file": self.files[-2].name if len(self.files) > 1 else self._earlier_file,
            "host": socket.gethostname(),
            "python": platform.python_version(),
            "units": ",".join(sorted(self._units)),
            "time_base": "log_time = message t_ns (CIM clock, ns since the Unix epoch); "
                         "publish_time = recorder receive time",
            "units_of_measure": "SI; angles in degrees (_deg); field names carry their unit",
        }
        for name, value in self.config.session.items():
            session[name] = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
        self._writer.add_metadata("session", session)
        # Each segment is self-contained: repeat what is known of the devices.
        for info in self.devices.devices.values():
            self._writer.add_metadata("device", info.record())
        self._writer.flush(fsync=self.config.fsync)

    def _close_segment(self, reason: str) -> None:
        writer = self._writer
        if writer is None:
            return
        for info in self.devices.devices.values():
            if not info.written:
                writer.add_metadata("device", info.record())
                info.written = True
        writer.add_metadata("summary", self.summary(reason))
        writer.close()
        self._writer = None
        self.flushed = self.recorded

    def summary(self, reason: str) -> dict[str, str]:
        """The "summary" record of the segment being written (all values are strings)."""
        return {
            "end_reason": reason,
            "end_time_ns": str(time.time_ns()),
            "messages": str(sum(self._seg_counts.values())),
            "messages_per_topic": json.dumps(self._seg_counts, sort_keys=True),
            "bad_messages": str(self._seg_bad),
            "dropped": str(self.dropped),
            "lost_in_segment": str(self.loss.lost - self._seg_lost0),
            "lost_total": str(self.loss.lost),
            "duplicates_total": str(self.loss.duplicates),
            "repeated_seq_total": str(self.loss.repeated_seq),
            "reordered_total": str(self.loss.reordered),
            "publishers": json.dumps(self.loss.report(), sort_keys=True),
            "first_log_time_ns": str(self._seg_first_log or 0),
            "last_log_time_ns": str(self._seg_last_log or 0),
            "units": ",".join(sorted(self._units)),
        }

    # -- messages ---------------------------------------------------------------------------------------------

    def add(self, key: str, data: bytes, t_recv_ns: int, *, recovered: bool = False) -> str:
        """Record one payload as received on ``key``.

        Returns what happened: "ok", "gap", "reordered", "duplicate" (not
        written again), "bad" (written on the invalid channel) or, with
        ``recovered`` (a reply after a radio cut, not a live sample: its ``seq``
        is not checked for losses, the gap it fills was counted already),
        "recovered".
        """
        try:
            parsed = keys.parse(key)
            cls = parsed.message_type
            if cls is None:
                raise ValueError(f"key {key} carries no message type")
            msg = codec.decode(cls, data)
            if msg.t_ns < 0:
                raise ValueError("negative t_ns")
        except (codec.MessageError, ValueError) as exc:
            self._add_invalid(key, data, t_recv_ns, str(exc))
            return "bad"
        if recovered:
            outcome = "recovered"
            self.recovered += 1
        else:
            outcome = self.loss.see(key, msg.src, msg.seq, bytes(data))
            if outcome == "duplicate":
                return outcome
        writer = self._writer
        writer.write_bytes(key, data, log_time_ns=msg.t_ns, publish_time_ns=t_recv_ns, sequence=msg.seq,
                           type_name=cls.TYPE_NAME)
        self._count(key, msg.t_ns)
        self._units.add(msg.unit)
        if parsed.kind in ("sensor", "raw"):
            ready = self.devices.see(parsed, key, msg.src, msg.t_ns)
            if ready is not None:
                self._write_device(ready)
        else:
            self._learn(parsed.kind, msg)
        if parsed.kind == "nav" and parsed.name == "fused" and self.config.foxglove:
            self._add_foxglove(key, msg, t_recv_ns)
        return outcome

    def note(self, key: str, data: bytes) -> None:
        """A Health or DeviceInfo seen only to learn about devices (its key is not being recorded)."""
        try:
            kind = keys.parse(key).kind
            cls = {"health": Health, "device": DeviceInfo}[kind]
            msg = codec.decode(cls, data)
        except (KeyError, ValueError, codec.MessageError):
            return
        self._learn(kind, msg)

    def _learn(self, kind: str, msg: Message) -> None:
        if kind == "health":
            ready = self.devices.see_health(msg)
        elif kind == "device":
            ready = [info for info in (self.devices.see_facts(msg),) if info is not None]
        else:
            return
        for info in ready:
            self._write_device(info)

    def _write_device(self, info: DeviceRecord) -> None:
        self._writer.add_metadata("device", info.record())
        info.written = True

    def _count(self, topic: str, log_time_ns: int) -> None:
        self.recorded += 1
        self._seg_counts[topic] = self._seg_counts.get(topic, 0) + 1
        self._dirty = True
        if self._seg_first_log is None or log_time_ns < self._seg_first_log:
            self._seg_first_log = log_time_ns
        if self._seg_last_log is None or log_time_ns > self._seg_last_log:
            self._seg_last_log = log_time_ns

    def _add_invalid(self, key: str, data: bytes, t_recv_ns: int, reason: str) -> None:
        self.bad_messages += 1
        self._seg_bad += 1
        cid = self._invalid_channels.get(key)
        if cid is None:
            cid = self._writer.register_channel(key, INVALID_ENCODING, 0, {
                "d2s2.invalid": "payloads that did not decode as the key's type, bytes as received; "
                                "log_time = receive time",
                "first_error": reason[:500]})
            self._invalid_channels[key] = cid
        seq = 0
        try:
            header = _header.decode(data)
            if isinstance(header.seq, int) and header.seq >= 0:
                seq = header.seq
        except (msgspec.DecodeError, msgspec.ValidationError):
            pass
        self._writer.write_channel(cid, data, log_time_ns=t_recv_ns, publish_time_ns=t_recv_ns, sequence=seq)
        self._dirty = True

    def _add_foxglove(self, key: str, msg: NavState, t_recv_ns: int) -> None:
        fix = foxglove.location_fix(msg)
        if fix is None:
            return
        cid = self._foxglove_channels.get(key)
        if cid is None:
            sid = self._writer.schema_id(foxglove.LOCATION_FIX, data=foxglove.LOCATION_FIX_SCHEMA)
            cid = self._writer.register_channel(foxglove.topic(key), "json", sid, {"source_key": key})
            self._foxglove_channels[key] = cid
        self._writer.write_channel(cid, fix, log_time_ns=msg.t_ns, publish_time_ns=t_recv_ns, sequence=msg.seq)

    # -- time -------------------------------------------------------------------------------------------------

    def tick(self) -> None:
        """Flush when due, rotate when due. Call at least every ``flush_s / 2``."""
        now = self.clock()
        if self._dirty and now - self._last_flush >= self.config.flush_s:
            self.flush()
        if self.rotating and self._rotation_due(now):
            self.rotate()

    def _rotation_due(self, now: float) -> bool:
        if self.config.rotate_s and now - self._seg_t0 >= self.config.rotate_s:
            return True
        return bool(self.config.rotate_bytes and self._writer.size_bytes >= self.config.rotate_bytes)

    def flush(self) -> None:
        self._writer.flush(fsync=self.config.fsync)
        self._last_flush = self.clock()
        self._dirty = False
        self.flushed = self.recorded

    def rotate(self) -> None:
        self._close_segment("rotated")
        self._open_segment()

    def close(self, reason: str = "stopped") -> None:
        if self.write_error is None:
            self._close_segment(reason)

    def abandon(self, exc: OSError) -> None:
        """A write to the file failed (a full disk): nothing more is written to it, not even its
        summary, so that it ends where its last complete write did."""
        self.write_error = f"cannot write {self.current_file}: {exc.strerror or exc}"
        if self._writer is not None:
            self._writer.abandon()
            self._writer = None

    @property
    def current_file(self) -> Path:
        return self.files[-1]


def _iso(t_ns: int) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t_ns / 1e9)) + f".{(t_ns // 1_000_000) % 1000:03d}Z"
