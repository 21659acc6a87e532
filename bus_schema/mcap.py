"""MCAP files of bus messages: one channel per key, msgpack messages, jsonschema schemas.

The one writer and reader used by the recorder, the simulator's batch mode,
``fusion offline`` and the GPX exporter, so that every file the product writes
follows DESIGN.md section 9 the same way.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from . import codec, keys
from .messages import MESSAGE_TYPES, Message

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "d2s2"


class BusMcapWriter:
    """Write bus messages to an MCAP file.

    Parameters
    ----------
    path : path-like or binary stream
        Output file (created, truncated) or an open binary stream.
    chunk_size : int
        Uncompressed bytes per chunk before a chunk is closed.
    compression : str
        "zstd" (default), "lz4" or "none".
    """

    def __init__(self, path, *, chunk_size: int = 256 * 1024, compression: str = "zstd"):
        if isinstance(path, (str, os.PathLike)):
            self.path = Path(path)
            self._stream: BinaryIO = open(self.path, "wb")
            self._owns = True
        else:
            self.path = None
            self._stream = path
            self._owns = False
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile=PROFILE, library="d2s2-nav")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.count = 0
        self.bytes = 0
        self._finished = False

    def schema_id(self, type_name: str, data: bytes | None = None, encoding: str = SCHEMA_ENCODING) -> int:
        sid = self._schemas.get(type_name)
        if sid is None:
            if data is None:
                data = codec.json_schema_bytes(MESSAGE_TYPES[type_name])
            sid = self._writer.register_schema(name=type_name, encoding=encoding, data=data)
            self._schemas[type_name] = sid
        return sid

    def channel_id(self, topic: str, type_name: str | None = None, *, message_encoding: str = MESSAGE_ENCODING,
                   metadata: dict[str, str] | None = None) -> int:
        """The channel of ``topic``, registered on first use with the type its key carries."""
        cid = self._channels.get(topic)
        if cid is None:
            if type_name is None:
                cls = keys.message_type(topic)
                if cls is None:
                    raise ValueError(f"key {topic!r} carries no message type")
                type_name = cls.TYPE_NAME
            sid = self.schema_id(type_name)
            cid = self._writer.register_channel(topic=topic, message_encoding=message_encoding,
                                                schema_id=sid, metadata=metadata or {})
            self._channels[topic] = cid
        return cid

    def write_bytes(self, topic: str, data: bytes, *, log_time_ns: int, publish_time_ns: int | None = None,
                    sequence: int = 0, type_name: str | None = None) -> None:
        """Write an already encoded message (as received from the bus)."""
        cid = self.channel_id(topic, type_name)
        self._writer.add_message(channel_id=cid, log_time=int(log_time_ns),
                                 publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                                 data=bytes(data), sequence=int(sequence) & 0xFFFFFFFF)
        self.count += 1
        self.bytes += len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema as it is (recover copies foreign schemas); not looked up by name."""
        return self._writer.register_schema(name=name, encoding=encoding, data=bytes(data))

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """Register a channel as it is; ``schema_id`` 0 means no schema.

        Unlike :meth:`channel_id`, several channels may share a topic (the
        recorder keeps undecodable messages on a second channel of their key).
        The first msgpack channel of a topic becomes the one :meth:`write_bytes`
        uses.
        """
        cid = self._writer.register_channel(topic=topic, message_encoding=message_encoding,
                                            schema_id=int(schema_id), metadata=dict(metadata or {}))
        if message_encoding == MESSAGE_ENCODING:
            self._channels.setdefault(topic, cid)
        return cid

    def write_channel(self, channel_id: int, data: bytes, *, log_time_ns: int, publish_time_ns: int,
                      sequence: int = 0) -> None:
        """Write one message on a channel id from :meth:`register_channel` or :meth:`channel_id`."""
        self._writer.add_message(channel_id=channel_id, log_time=int(log_time_ns), publish_time=int(publish_time_ns),
                                 data=bytes(data), sequence=int(sequence) & 0xFFFFFFFF)
        self.count += 1
        self.bytes += len(data)

    def add_attachment(self, name: str, media_type: str, data: bytes, *, log_time_ns: int = 0,
                       create_time_ns: int = 0) -> None:
        self._writer.add_attachment(create_time=int(create_time_ns), log_time=int(log_time_ns), name=name,
                                    media_type=media_type, data=bytes(data))

    @property
    def size_bytes(self) -> int:
        """Bytes written to the stream so far (the chunk in progress is not counted)."""
        return self._stream.tell()

    def write(self, topic: str, msg: Message, *, publish_time_ns: int | None = None) -> None:
        """Encode and write a message; log_time is its ``t_ns``, sequence its ``seq``."""
        self.write_bytes(topic, codec.encode(msg), log_time_ns=msg.t_ns, publish_time_ns=publish_time_ns,
                         sequence=msg.seq, type_name=msg.TYPE_NAME)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def flush(self, fsync: bool = False) -> None:
        """Close the chunk in progress and push everything to the file."""
        self._writer.flush()
        if fsync and self._owns:
            os.fsync(self._stream.fileno())

    def close(self) -> None:
        if self._finished:
            return
        self._finished = True
        self._writer.finish()
        if self._owns:
            self._stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass(frozen=True)
class Record:
    """One message read back from an MCAP file."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int

    def decode(self) -> Message:
        return codec.decode_any(self.type_name, self.data)


def iter_records(path, topics: Iterable[str] | None = None, *, log_time_order: bool = True) -> Iterator[Record]:
    """Every message of a bus MCAP file, in log-time (= ``t_ns``) order.

    Channels whose schema is not a bus type are skipped (other publishers'
    extra channels). A channel recorded under another publisher's schema name
    is accepted when its key says which bus type it carries.
    """
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None,
                                                             log_time_order=log_time_order):
            if channel.message_encoding != MESSAGE_ENCODING:
                continue
            type_name = schema.name if schema is not None and schema.name in MESSAGE_TYPES else None
            if type_name is None:
                try:
                    cls = keys.message_type(channel.topic)
                except ValueError:
                    continue
                if cls is None:
                    continue
                type_name = cls.TYPE_NAME
            yield Record(channel.topic, type_name, message.data, message.log_time, message.publish_time,
                         message.sequence)


_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")       # channel id, sequence, log time, publish time
_OP_CHANNEL, _OP_MESSAGE = 0x04, 0x05


def _chunk_records(data: bytes, channels: dict[int, str]) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log time, data) of the Message records in a chunk's uncompressed bytes;
    Channel records met on the way are added to ``channels`` (id -> topic)."""
    pos, end = 0, len(data)
    unpack_op = _U64.unpack_from
    while pos + 9 <= end:
        op = data[pos]
        (length,) = unpack_op(data, pos + 1)
        body = pos + 9
        pos = body + length
        if op == _OP_MESSAGE:
            ch, _, log_time, _ = _MSG_HEAD.unpack_from(data, body)
            yield ch, log_time, data[body + 22:pos]
        elif op == _OP_CHANNEL:
            (ch,) = _U16.unpack_from(data, body)
            (n,) = _U32.unpack_from(data, body + 4)
            topic = data[body + 8:body + 8 + n].decode()
            (m,) = _U32.unpack_from(data, body + 8 + n)
            encoding = data[body + 12 + n:body + 12 + n + m].decode()
            channels[ch] = topic if encoding == MESSAGE_ENCODING else ""


def iter_message_data(path, topics: Iterable[str]) -> list[tuple[int, int, str, bytes]]:
    """The fast path for ``fusion offline``: ``(log_time, file_index, topic, data)`` of the
    msgpack messages on ``topics``, sorted by log time (then file order).

    The same messages as :func:`iter_records` in the same order, without building a record
    object per message: the file is read sequentially, each chunk decompressed and its
    records parsed with :mod:`struct` (the library parses them one Python object at a time).
    """
    from mcap.records import Channel, Chunk, Message as McapMessage
    from mcap.stream_reader import StreamReader, get_chunk_data_stream

    wanted = set(topics)
    channels: dict[int, str] = {}
    out: list[tuple[int, int, str, bytes]] = []
    with open(path, "rb") as stream:
        for record in StreamReader(stream, emit_chunks=True).records:
            if isinstance(record, Chunk):
                data_stream, length = get_chunk_data_stream(record)
                data = data_stream.read(length)
                for ch, log_time, payload in _chunk_records(data, channels):
                    topic = channels.get(ch)
                    if topic in wanted:
                        out.append((log_time, len(out), topic, payload))
            elif isinstance(record, Channel):
                channels[record.id] = record.topic if record.message_encoding == MESSAGE_ENCODING else ""
            elif isinstance(record, McapMessage):
                topic = channels.get(record.channel_id)
                if topic in wanted:
                    out.append((record.log_time, len(out), topic, record.data))
    out.sort()
    return out


def read_metadata(path) -> dict[str, list[dict[str, str]]]:
    """Metadata records of a file, by name (a name can occur more than once)."""
    out: dict[str, list[dict[str, str]]] = {}
    with open(path, "rb") as stream:
        for meta in make_reader(stream).iter_metadata():
            out.setdefault(meta.name, []).append(dict(meta.metadata))
    return out


def topics(path) -> dict[str, str]:
    """Map of topic -> schema name of a file (from its summary)."""
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    if summary is None:
        return {}
    out: dict[str, str] = {}
    # A topic can have a second, non-msgpack channel (the recorder keeps undecodable
    # payloads there): the msgpack channel's schema is the one that names the type.
    for ch in sorted(summary.channels.values(), key=lambda c: c.message_encoding != MESSAGE_ENCODING):
        out.setdefault(ch.topic, summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "")
    return out
