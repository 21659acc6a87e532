"""MCAP files of bus messages: one channel per key, msgpack messages, jsonschema schemas.

The one writer and reader used by the recorder, the simulator's batch mode,
``fusion offline`` and the GPX exporter, so that every file the product writes
follows DESIGN.md section 9 the same way.
"""

from __future__ import annotations

import heapq
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator

from mcap.reader import make_reader
from mcap.summary import Summary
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
    exclusive : bool
        Refuse (FileExistsError) a path that exists instead of truncating it.
    """

    def __init__(self, path, *, chunk_size: int = 256 * 1024, compression: str = "zstd", exclusive: bool = False):
        if isinstance(path, (str, os.PathLike)):
            self.path = Path(path)
            # exclusive: FileExistsError rather than over a file that is there
            self._stream: BinaryIO = open(self.path, "xb" if exclusive else "wb")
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

    def abandon(self) -> None:
        """Close the file without writing anything more (after a write failed: the file ends
        where its last complete write did, which ``recorder recover`` reads back)."""
        self._finished = True
        if self._owns:
            try:
                self._stream.close()
            except OSError:     # what the failed write left in the buffer fails again: let it go
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RecordingError(ValueError):
    """A file that cannot be read as a bus recording; ``str()`` is the one-line reason.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    reason : str
        What is wrong with it, and what to do about it when something can be done.
    """

    def __init__(self, path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


MCAP_MAGIC = b"\x89MCAP0\r\n"


def open_recording(path) -> Summary:
    """The checked open of a recording: its summary, or a :class:`RecordingError` saying why not.

    Every command that reads a recording calls this first, so a missing,
    empty, foreign, damaged or unfinished file gets the same one-line message
    before any work is done.
    """
    path = Path(path)
    if not path.exists():
        raise RecordingError(path, "no such file")
    if not path.is_file():
        raise RecordingError(path, "not a file")
    try:
        with open(path, "rb") as stream:
            head = stream.read(len(MCAP_MAGIC))
            if not head:
                raise RecordingError(path, "empty file")
            if head != MCAP_MAGIC:
                raise RecordingError(path, "not an MCAP file (no MCAP magic at the start)")
            stream.seek(0)
            summary = make_reader(stream).get_summary()
    except OSError as exc:
        raise RecordingError(path, f"cannot read ({exc.strerror or exc})") from None
    except RecordingError:
        raise
    except Exception as exc:  # struct errors, truncated records: the library raises many kinds
        raise RecordingError(path, f"damaged MCAP file ({type(exc).__name__}: {exc}); `recorder recover` "
                                   "salvages an unfinished recording") from None
    if summary is None:
        raise RecordingError(path, "MCAP file without a summary (unfinished recording?); run `recorder recover` "
                                   "on it first")
    return summary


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


def bus_type_name(topic: str, message_encoding: str, schema_name: str | None) -> str | None:
    """The bus type a channel carries, or None for a channel that is not a bus channel.

    A msgpack channel whose schema is a bus type carries that type; one recorded
    under another publisher's schema name carries the type its key says.
    """
    if message_encoding != MESSAGE_ENCODING:
        return None
    if schema_name in MESSAGE_TYPES:
        return schema_name
    try:
        cls = keys.message_type(topic)
    except ValueError:
        return None
    return cls.TYPE_NAME if cls is not None else None


# A message as the reader passes it on: log time, position in the file (orders equal log
# times), channel id, publish time, sequence, data. Tuples, not objects: ``fusion offline``
# reads hundreds of thousands of them.
_Item = tuple[int, int, int, int, int, bytes]

_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")       # channel id, sequence, log time, publish time
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x03, 0x04, 0x05, 0x06


class _Channels:
    """Channel id -> (topic, bus type name or None), from the summary or from records met on the way."""

    def __init__(self):
        self.schemas: dict[int, str] = {}
        self.by_id: dict[int, tuple[str, str | None]] = {}

    @classmethod
    def of(cls, summary: Summary) -> "_Channels":
        out = cls()
        out.schemas = {sid: schema.name for sid, schema in summary.schemas.items()}
        for cid, ch in summary.channels.items():
            out.add(cid, ch.topic, ch.message_encoding, ch.schema_id)
        return out

    def add(self, cid: int, topic: str, encoding: str, schema_id: int) -> None:
        self.by_id[cid] = (topic, bus_type_name(topic, encoding, self.schemas.get(schema_id)))

    def wanted(self, topics: Iterable[str] | None) -> set[int]:
        """Ids of the bus channels on ``topics`` (every bus channel when None)."""
        chosen = None if topics is None else set(topics)
        return {cid for cid, (topic, type_name) in self.by_id.items()
                if type_name is not None and (chosen is None or topic in chosen)}


def _string(data: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(data, pos)
    return data[pos + 4:pos + 4 + n].decode(), pos + 4 + n


def _parse(data: bytes, base: int, channels: _Channels, topics: set[str] | None) -> list[_Item]:
    """The bus messages in ``data`` (records, e.g. a chunk's uncompressed content), in record order.

    Schema and Channel records met on the way are added to ``channels``;
    ``base`` + the record's offset in ``data`` is each message's position.
    Parsed with :mod:`struct`: the library builds a Python object per record.
    """
    out: list[_Item] = []
    append = out.append
    head = _MSG_HEAD.unpack_from
    unpack_length = _U64.unpack_from
    wanted = channels.wanted(topics)
    pos, end = 0, len(data)
    while pos + 9 <= end:
        op = data[pos]
        (length,) = unpack_length(data, pos + 1)
        body = pos + 9
        if op == _OP_MESSAGE:
            ch, seq, log_time, publish_time = head(data, body)
            if ch in wanted:
                append((log_time, base + pos, ch, publish_time, seq, data[body + 22:body + length]))
        elif op == _OP_CHANNEL:
            (cid,) = _U16.unpack_from(data, body)
            (sid,) = _U16.unpack_from(data, body + 2)
            topic, at = _string(data, body + 4)
            encoding, _ = _string(data, at)
            channels.add(cid, topic, encoding, sid)
            wanted = channels.wanted(topics)
        elif op == _OP_SCHEMA:
            (sid,) = _U16.unpack_from(data, body)
            channels.schemas[sid], _ = _string(data, body + 2)
        pos = body + length
    return out


class _DamagedChunk(Exception):
    """A chunk whose bytes do not decompress, or not to what its CRC says."""


def _chunk_data(stream: BinaryIO, offset: int) -> bytes:
    """The uncompressed records of the Chunk record at ``offset`` (checked against its CRC)."""
    try:
        stream.seek(offset + 9)
        (start, end, size, crc) = struct.unpack("<QQQI", stream.read(28))
        (n,) = _U32.unpack(stream.read(4))
        compression = stream.read(n).decode()
        (length,) = _U64.unpack(stream.read(8))
        return _checked(_decompress(compression, stream.read(length), size), crc)
    except _DamagedChunk:
        raise
    except Exception as exc:            # zstd, lz4, struct, unicode: all are damage here
        raise _DamagedChunk(f"{type(exc).__name__}: {exc}") from None


def _checked(data: bytes, crc: int) -> bytes:
    import zlib

    if crc and zlib.crc32(data) != crc:
        raise _DamagedChunk("CRC mismatch")
    return data


def _damaged(path, offset: int, reason: str, damaged: list | None) -> None:
    """Skip a damaged chunk into ``damaged`` (``(offset, reason)``), or refuse the file."""
    if damaged is None:
        raise RecordingError(Path(path), f"damaged chunk at byte {offset} ({reason}); `recorder recover` "
                                         "salvages the rest")
    damaged.append((offset, reason))


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.decompress(data, size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression:
        raise ValueError(f"unknown chunk compression {compression!r}")
    return data


def _items(path, topics: Iterable[str] | None, log_time_order: bool,
           damaged: list | None = None) -> Iterator[tuple[_Item, _Channels]]:
    """The one reader of bus messages: ``(item, channels)`` in log-time (then file) order or file order.

    An indexed file (every finished recording) is streamed chunk by chunk
    through its chunk index, in log-time order with a heap holding only the
    chunks whose times overlap, so an hour-long recording is never loaded
    whole. A file without a summary (a recording still being written) is read
    from the start; in log-time order it is then sorted in memory.
    """
    chosen = None if topics is None else set(topics)
    with open(path, "rb") as stream:
        try:
            summary = make_reader(stream).get_summary()
        except Exception:  # an unfinished file: no footer to find the summary from
            summary = None
        if summary is None or not summary.chunk_indexes:
            stream.seek(0)
            yield from _items_unindexed(stream, chosen, log_time_order)
            return
        channels = _Channels.of(summary)
        wanted = channels.wanted(chosen)
        chunks = [c for c in summary.chunk_indexes
                  if not c.message_index_offsets or wanted.intersection(c.message_index_offsets)]
        def chunk_items(chunk, base: int) -> list[_Item]:
            try:
                return _parse(_chunk_data(stream, chunk.chunk_start_offset), base, channels, chosen)
            except _DamagedChunk as exc:
                _damaged(path, chunk.chunk_start_offset, str(exc), damaged)
            except Exception as exc:        # records cut short inside a chunk that decompressed
                _damaged(path, chunk.chunk_start_offset, f"{type(exc).__name__}: {exc}", damaged)
            return []

        if not log_time_order:
            for chunk in sorted(chunks, key=lambda c: c.chunk_start_offset):
                for item in chunk_items(chunk, chunk.chunk_start_offset << 32):
                    yield item, channels
            return
        heap: list[_Item] = []
        pop, push = heapq.heappop, heapq.heappush
        for chunk in sorted(chunks, key=lambda c: (c.message_start_time, c.chunk_start_offset)):
            base = chunk.chunk_start_offset << 32      # file order: chunk offset, then offset in the chunk
            bound = (chunk.message_start_time, base)
            while heap and heap[0] < bound:
                yield pop(heap), channels
            for item in chunk_items(chunk, base):
                push(heap, item)
        while heap:
            yield pop(heap), channels


def _items_unindexed(stream: BinaryIO, topics: set[str] | None, log_time_order: bool):
    """:func:`_items` of a file without a chunk index: every record from the start, to the last complete one."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Chunk, Message as McapMessage, Schema
    from mcap.stream_reader import StreamReader

    channels = _Channels()
    found: list[_Item] = []
    position = 0
    records = StreamReader(stream, emit_chunks=True).records
    while True:
        try:
            record = next(records)
        except (StopIteration, EndOfFile):     # a file being written ends where its last flush did
            break
        position += 1
        if isinstance(record, Chunk):
            items = _parse(_decompress(record.compression, record.data, record.uncompressed_size),
                           position << 32, channels, topics)
        elif isinstance(record, Schema):
            channels.schemas[record.id] = record.name
            continue
        elif isinstance(record, Channel):
            channels.add(record.id, record.topic, record.message_encoding, record.schema_id)
            continue
        elif isinstance(record, McapMessage) and record.channel_id in channels.wanted(topics):
            items = [(record.log_time, position << 32, record.channel_id, record.publish_time, record.sequence,
                      record.data)]
        else:
            continue
        if log_time_order:
            found.extend(items)
        else:
            for item in items:
                yield item, channels
    found.sort()
    for item in found:
        yield item, channels


def iter_records(path, topics: Iterable[str] | None = None, *, log_time_order: bool = True,
                 damaged: list | None = None) -> Iterator[Record]:
    """Every bus message of an MCAP file, streamed in log-time (= ``t_ns``) order or in file order.

    Channels that are not bus channels (see :func:`bus_type_name`) are
    skipped. Equal log times keep their file order. A chunk of an indexed file
    that is damaged (does not decompress, or not to its CRC) raises
    :class:`RecordingError`, or, given a list ``damaged``, is skipped and noted
    there as ``(byte offset, reason)``: the rest of the file is read.
    """
    for (log_time, _, cid, publish_time, sequence, data), channels in _items(path, topics, log_time_order, damaged):
        topic, type_name = channels.by_id[cid]
        yield Record(topic, type_name, data, log_time, publish_time, sequence)


def _one_file(index: int, path, topics, damaged: list | None):
    """``(log_time, file index, file order, topic, type name, item)`` of one file, in log-time order."""
    for item, channels in _items(path, topics, True, damaged):
        topic, type_name = channels.by_id[item[2]]
        yield item[0], index, item[1], topic, type_name, item


def _merged(paths, topics, damaged: dict | None):
    """The messages of several files in one log-time order (then the order the files were given),
    each message once: the same topic, log time and bytes in two files is one message."""
    streams = [_one_file(i, path, topics, None if damaged is None else damaged.setdefault(path, []))
               for i, path in enumerate(paths)]
    last_time, seen = None, set()
    for entry in heapq.merge(*streams):
        if entry[0] != last_time:
            last_time = entry[0]
            seen.clear()
        key = (entry[3], entry[5][5])
        if key in seen:
            continue
        seen.add(key)
        yield entry


def iter_merged(paths, topics: Iterable[str] | None = None, *, damaged: dict | None = None) -> Iterator[Record]:
    """The bus messages of several recordings as one: in log-time order, each message once.

    For a recording's rotated segments, the recordings of the team's CIMs, or
    a re-run beside its input. A message found in more than one file (the same
    topic, log time and bytes: another unit's nav that crossed the radio into
    this CIM's recording as well as its own, or a file given twice) is given
    once; equal log times keep the order the files were given in. ``topics``:
    only these (a topic a file lacks is no error). ``damaged``: as for
    :func:`iter_records`, a dict that collects each file's skipped chunks
    under its path; without it a damaged chunk raises :class:`RecordingError`.
    """
    chosen = None if topics is None else set(topics)
    unique = list(dict.fromkeys(Path(p) for p in paths))     # a file named twice is read (and warned of) once
    for _, _, _, topic, type_name, item in _merged(unique, chosen, damaged):
        yield Record(topic, type_name, item[5], item[0], item[3], item[4])


def recorded_order(paths) -> list:
    """Files in the order a recorder wrote them: by folder and name, ``NAME-NNN.mcap`` by its number
    after ``NAME.mcap`` (a rotated or restarted recording), not as a shell glob sorts them."""
    def key(path):
        path = Path(path)
        match = re.fullmatch(r"(.*)-(\d{3,})", path.stem)
        base, index = (match.group(1), int(match.group(2))) if match else (path.stem, 0)
        return str(path.parent), base, index, path.name
    return sorted(paths, key=key)


def steps_back(paths, topic: str, min_step_ns: int) -> list:
    """The files (of ``paths``, read one after the other in the order given) in which ``topic``'s log
    times go back by ``min_step_ns`` or more from the newest before, in the order they were recorded:
    the publisher's clock stepped back (a recording then holds two stretches of the same time, which
    log-time order would mix), within a file or from one file to the next."""
    newest, found = None, []
    for path in [paths] if isinstance(paths, (str, os.PathLike)) else paths:
        for item, _ in _items(path, [topic], False, []):     # a damaged chunk: the reading proper says so
            t = item[0]
            if newest is not None and newest - t >= min_step_ns:
                if path not in found:
                    found.append(path)
                newest = t              # the clock has stepped: go on from where it is now
            elif newest is None or t > newest:
                newest = t
    return found


def _recorded(paths, topics, damaged: dict | None):
    """``(topic, type name, item)`` of the files in the order given, each in its own order, a message
    already given (the same topic, log time and bytes) left out."""
    seen: set = set()
    for path in paths:
        for item, channels in _items(path, topics, False, None if damaged is None else damaged.setdefault(path, [])):
            topic, type_name = channels.by_id[item[2]]
            key = (topic, item[0], hash(item[5]))
            if key in seen:
                continue
            seen.add(key)
            yield topic, type_name, item


def iter_recorded_order(paths, topics: Iterable[str]) -> Iterator[tuple[str, bytes]]:
    """``(topic, data)`` of the files in the order they were recorded: the files in the order
    given (:func:`recorded_order` sorts a recorder's), each in its own order; a message already
    given (the same topic, log time and bytes) is left out. For a recording across a step back of
    the clock, which log-time order mixes."""
    for topic, _, item in _recorded(paths, set(topics), None):
        yield topic, item[5]


def read_recording(paths, topics: Iterable[str] | None = None, *, clock_topics: Iterable[str] = (),
                   min_step_ns: int = 2_000_000_000, damaged: dict | None = None) -> tuple[list, Iterator[Record]]:
    """The messages of a recording (one or several files) as :func:`iter_merged` gives them, or,
    when one of ``clock_topics`` goes back in time by ``min_step_ns`` as recorded (the CIM's clock
    stepped back: log-time order would mix the two stretches of the same time), in the order
    recorded. Returns (the files where a step was seen, the records)."""
    chosen = None if topics is None else set(topics)
    ordered = recorded_order(list(paths))
    stepped: list = []
    for topic in clock_topics:
        stepped += [p for p in steps_back(ordered, topic, min_step_ns) if p not in stepped]
    if not stepped:
        return [], iter_merged(list(paths), chosen, damaged=damaged)
    return stepped, (Record(topic, type_name, item[5], item[0], item[3], item[4])
                     for topic, type_name, item in _recorded(ordered, chosen, damaged))


def iter_message_data(paths, topics: Iterable[str]) -> Iterator[tuple[str, bytes]]:
    """The fast path for ``fusion offline``: ``(topic, data)`` of the bus messages on ``topics``.

    The messages of :func:`iter_records` (one path) or of :func:`iter_merged`
    (a list of paths) in the same order, without building a record object per
    message.
    """
    if isinstance(paths, (str, os.PathLike)):
        for item, channels in _items(paths, topics, True):
            yield channels.by_id[item[2]][0], item[5]
        return
    for entry in _merged(list(paths), set(topics), None):
        yield entry[3], entry[5][5]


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
