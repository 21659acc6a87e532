"""Salvage an MCAP file that was never finished (kill -9, power loss, full disk).

The file is read record by record from the start, as mcap's stream reader
does, but with the length of each record checked against what is left of the
file: the first record that is cut short, or a chunk whose CRC or compression
is broken, ends the data. Everything before it is rewritten into a new, valid
file: schemas, channels (ids remapped), messages, metadata and attachments.
Records of the summary section (after DataEnd) are not copied; the writer
builds a new summary.
"""

from __future__ import annotations

import io
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema)
from mcap.stream_reader import breakup_chunk

from bus_schema.mcap import BusMcapWriter

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = 9  # opcode (1) + length (8)


class NotMcapError(ValueError):
    """The input is not an MCAP file at all."""


@dataclass
class RecoveryReport:
    """What :func:`recover` salvaged."""

    input_bytes: int = 0
    good_bytes: int = 0
    chunks: int = 0
    bad_chunks: int = 0
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    complete: bool = False
    stopped_at: str = ""
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    seconds: float = 0.0

    @property
    def bytes_dropped(self) -> int:
        return self.input_bytes - self.good_bytes

    def lines(self) -> list[str]:
        out = [f"salvaged {self.messages} messages in {self.chunks} chunks on {len(self.per_topic)} channels, "
               f"{self.metadata} metadata records, {self.attachments} attachments"]
        for topic, count in sorted(self.per_topic.items()):
            out.append(f"  {topic}: {count}")
        state = "file was complete" if self.complete else f"unfinished: {self.stopped_at}"
        out.append(f"{self.good_bytes} of {self.input_bytes} bytes used, {self.bytes_dropped} dropped at the tail"
                   f" ({state}); {self.bad_chunks} damaged chunks")
        if self.first_log_time_ns is not None:
            span = (self.last_log_time_ns - self.first_log_time_ns) / 1e9
            out.append(f"log time span {span:.3f} s")
        return out


_READERS = {
    Opcode.HEADER: Header.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.METADATA: Metadata.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.DATA_END: DataEnd.read,
    Opcode.FOOTER: Footer.read,
}


class _Copier:
    """Writes salvaged records, remapping schema and channel ids."""

    def __init__(self, out: BusMcapWriter, report: RecoveryReport):
        self.out = out
        self.report = report
        self.schemas: dict[int, int] = {0: 0}
        self.channels: dict[int, int] = {}
        self.topics: dict[int, str] = {}
        self._pending_schemas: dict[int, Schema] = {}

    def schema(self, rec: Schema) -> None:
        if rec.id in self.schemas:
            return
        self.schemas[rec.id] = self.out.register_schema(rec.name, rec.encoding, rec.data)
        self.report.schemas += 1

    def channel(self, rec: Channel) -> None:
        if rec.id in self.channels:
            return
        self.channels[rec.id] = self.out.register_channel(rec.topic, rec.message_encoding,
                                                          self.schemas.get(rec.schema_id, 0), dict(rec.metadata))
        self.topics[rec.id] = rec.topic
        self.report.channels += 1

    def message(self, rec: Message) -> None:
        cid = self.channels.get(rec.channel_id)
        if cid is None:  # a message before its channel: not a valid file, keep going
            return
        self.out.write_channel(cid, rec.data, log_time_ns=rec.log_time, publish_time_ns=rec.publish_time,
                               sequence=rec.sequence)
        report = self.report
        report.messages += 1
        topic = self.topics[rec.channel_id]
        report.per_topic[topic] = report.per_topic.get(topic, 0) + 1
        if report.first_log_time_ns is None or rec.log_time < report.first_log_time_ns:
            report.first_log_time_ns = rec.log_time
        if report.last_log_time_ns is None or rec.log_time > report.last_log_time_ns:
            report.last_log_time_ns = rec.log_time

    def record(self, rec) -> None:
        if isinstance(rec, Schema):
            self.schema(rec)
        elif isinstance(rec, Channel):
            self.channel(rec)
        elif isinstance(rec, Message):
            self.message(rec)


def recover(src: str | os.PathLike, dst: str | os.PathLike) -> RecoveryReport:
    """Rewrite every complete record of ``src`` into a new, finished MCAP ``dst``.

    Raises
    ------
    NotMcapError
        When ``src`` does not start with the MCAP magic.
    """
    started = time.monotonic()
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("the output must be another file than the input")
    data = src.read_bytes()
    report = RecoveryReport(input_bytes=len(data))
    if len(data) < len(MAGIC) and MAGIC.startswith(data):
        raise NotMcapError(f"{src} holds no MCAP records ({len(data)} bytes)")
    if len(data) < len(MAGIC) or data[:len(MAGIC)] != MAGIC:
        raise NotMcapError(f"{src} is not an MCAP file (no MCAP magic at the start)")
    pos = len(MAGIC)
    report.good_bytes = pos
    out = BusMcapWriter(dst)
    copier = _Copier(out, report)
    try:
        while True:
            if pos == len(data):
                report.stopped_at = "end of file without a footer"
                break
            if len(data) - pos < _RECORD_HEADER:
                report.stopped_at = f"record header cut short at byte {pos}"
                break
            opcode, length = struct.unpack_from("<BQ", data, pos)
            body_start = pos + _RECORD_HEADER
            if length > len(data) - body_start:
                name = _opcode_name(opcode)
                report.stopped_at = f"{name} record at byte {pos} cut short ({len(data) - body_start} of {length} bytes)"
                break
            body = data[body_start:body_start + length]
            reader = _READERS.get(opcode)
            if opcode == Opcode.MESSAGE:
                reader = lambda stream, n=length: Message.read(stream, n)  # noqa: E731
            try:
                rec = reader(ReadDataStream(io.BytesIO(body))) if reader else None
            except Exception as exc:  # a record whose fields run past its length
                report.stopped_at = f"{_opcode_name(opcode)} record at byte {pos} is damaged ({exc})"
                break
            if isinstance(rec, Chunk):
                try:
                    records = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:
                    # A chunk that was fully written but is corrupt: skip it, later chunks may be fine.
                    report.bad_chunks += 1
                    pos = body_start + length
                    report.good_bytes = pos
                    report.stopped_at = f"damaged chunk ({exc})"
                    continue
                report.chunks += 1
                for item in records:
                    copier.record(item)
            elif isinstance(rec, Metadata):
                out.add_metadata(rec.name, dict(rec.metadata))
                report.metadata += 1
            elif isinstance(rec, Attachment):
                out.add_attachment(rec.name, rec.media_type, rec.data, log_time_ns=rec.log_time,
                                   create_time_ns=rec.create_time)
                report.attachments += 1
            elif isinstance(rec, DataEnd):
                report.good_bytes = body_start + length
                report.complete = True
                report.stopped_at = ""
                break
            elif rec is not None:
                copier.record(rec)
            pos = body_start + length
            report.good_bytes = pos
        if report.complete:
            report.good_bytes = len(data)  # the summary after DataEnd is rebuilt, not dropped
        out.add_metadata("recovery", {
            "source_file": src.name,
            "source_bytes": str(report.input_bytes),
            "bytes_dropped": str(report.bytes_dropped),
            "messages": str(report.messages),
            "chunks": str(report.chunks),
            "damaged_chunks": str(report.bad_chunks),
            "source_complete": str(report.complete).lower(),
            "stopped_at": report.stopped_at,
            "recovered_at_ns": str(time.time_ns()),
        })
    finally:
        out.close()
    report.seconds = time.monotonic() - started
    return report


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02x}"
