"""msgpack encoding, validated decoding and JSON Schemas of the bus messages."""

from __future__ import annotations

import json
import re
import sys
import types
import typing
from functools import lru_cache
from typing import Annotated, Callable, Literal, TypeVar, Union

import msgspec

from .messages import MESSAGE_TYPES, SCHEMA_VERSION, Message

M = TypeVar("M", bound=Message)

_encoder = msgspec.msgpack.Encoder()
_FIELD_RE = re.compile(r"at `\$\.?([^`]*)`")
_NAMED_RE = re.compile(r"field `([^`]+)`")


class MessageError(ValueError):
    """A bus message that cannot be decoded as its type.

    Attributes
    ----------
    type_name : str
        The expected message type.
    field : str or None
        The offending field (``accel_mps2[1]`` style path), when known.
    problem : str
        What was wrong.
    """

    def __init__(self, type_name: str, field: str | None, problem: str):
        self.type_name = type_name
        self.field = field
        self.problem = problem
        where = f" field `{field}`" if field else ""
        super().__init__(f"bad {type_name}{where}: {problem}")


class _Header(msgspec.Struct):
    v: object = None


_header_decoder = msgspec.msgpack.Decoder(_Header)


# Older schema versions still decode: (type name, version) -> function that
# turns the older message (a plain dict) into the current version's dict.
# A change to a type bumps SCHEMA_VERSION and registers its upgrader here.
UPGRADERS: dict[tuple[str, int], Callable[[dict], dict]] = {}


@lru_cache(maxsize=None)
def _decoder(cls: type[Message]) -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(cls)


def encode(msg: Message) -> bytes:
    """Encode a message to msgpack bytes (a map with string keys)."""
    return _encoder.encode(msg)


def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """Decode and validate msgpack ``data`` as message type ``cls``.

    Raises
    ------
    MessageError
        Naming the field and the problem: missing field, wrong type, wrong
        vector length, non-finite float, unknown schema version, or bytes that
        are not msgpack at all (nested too deep to decode among them: msgspec
        raises ``RecursionError`` there, which one garbled payload must not
        turn into a crash of whoever reads the bus).
    """
    try:
        return _decoder(cls).decode(data)
    except RecursionError:
        raise MessageError(cls.TYPE_NAME, None, "not a msgpack message (nested too deep)") from None
    except msgspec.ValidationError as exc:
        error = _explain(cls, data, exc)
        if error.field == "v":
            upgraded = _upgrade(cls, data)
            if upgraded is not None:
                return upgraded
        raise error from None
    except (msgspec.DecodeError, UnicodeDecodeError) as exc:
        raise MessageError(cls.TYPE_NAME, None, f"not a msgpack message ({exc})") from None


def decode_fast(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """:func:`decode` for hot loops (``fusion offline``): the same messages accepted, the same errors.

    The checks :class:`~bus_schema.messages.Message` makes in Python after
    msgspec has decoded a message (the schema version, every float finite) are
    made by msgspec itself, in C, on a subclass of ``cls`` derived from its one
    declaration (:func:`_checked_type`). What it rejects goes through
    :func:`decode`, which upgrades an older version or raises the
    :class:`MessageError` that names the field.

    The result is an instance of that subclass: ``isinstance(msg, cls)`` holds
    and it encodes to the same bytes, but it does not compare equal to a
    ``cls`` built directly (msgspec compares the exact type).
    """
    try:
        return _decoder(_checked_type(cls)).decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError, UnicodeDecodeError, RecursionError):
        return decode(cls, data)


# Finite floats as a msgspec constraint: NaN fails every comparison, the infinities these bounds.
_FINITE_LOW = msgspec.Meta(ge=-sys.float_info.max)
_FINITE_HIGH = msgspec.Meta(le=sys.float_info.max)


def _finite_type(tp):
    """``tp`` with every float in it bounded to finite values (lists, dicts, unions, constraints kept)."""
    if tp is float:
        return Annotated[float, _FINITE_LOW, _FINITE_HIGH]
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Annotated:
        base, metas = args[0], args[1:]
        if base is not float:
            return Annotated[(_finite_type(base), *metas)]
        low = any(m.ge is not None or m.gt is not None for m in metas if isinstance(m, msgspec.Meta))
        high = any(m.le is not None or m.lt is not None for m in metas if isinstance(m, msgspec.Meta))
        extra = (() if low else (_FINITE_LOW,)) + (() if high else (_FINITE_HIGH,))
        return Annotated[(float, *metas, *extra)]
    if origin is list:
        return list[_finite_type(args[0])]
    if origin is dict:
        return dict[args[0], _finite_type(args[1])]
    if origin in (Union, types.UnionType):
        return Union[tuple(_finite_type(a) for a in args)]
    return tp


@lru_cache(maxsize=None)
def _checked_type(cls: type[M]) -> type[M]:
    """A subclass of ``cls`` with the same fields, whose types make msgspec check what
    ``Message.__post_init__`` checks (``v`` is the schema version, floats are finite)."""
    annotations, namespace = {}, {}
    for field in msgspec.structs.fields(cls):
        checked = Literal[SCHEMA_VERSION] if field.name == "v" else _finite_type(field.type)
        if checked == field.type:
            continue
        annotations[field.name] = checked
        if field.default is not msgspec.NODEFAULT:
            namespace[field.name] = field.default
        elif field.default_factory is not msgspec.NODEFAULT:
            namespace[field.name] = msgspec.field(default_factory=field.default_factory)

    def body(ns: dict) -> None:
        ns.update(namespace, __annotations__=annotations, __module__=cls.__module__,
                  __post_init__=lambda self: None, __doc__=f"{cls.__name__}, checked by msgspec (decode_fast).")

    return types.new_class(cls.__name__, (cls,), {"kw_only": True}, body)


def _explain(cls: type[Message], data, exc: msgspec.ValidationError) -> MessageError:
    try:
        version = _header_decoder.decode(data).v
    except (msgspec.ValidationError, msgspec.DecodeError, UnicodeDecodeError, RecursionError):
        version = None
    if version is None:
        return MessageError(cls.TYPE_NAME, "v", "missing schema version")
    if version != SCHEMA_VERSION:
        return MessageError(cls.TYPE_NAME, "v", f"unknown schema version {version!r}")
    text = str(exc)
    match = _FIELD_RE.search(text)
    field = match.group(1) if match else None
    if field is None:
        named = _NAMED_RE.search(text)
        field = named.group(1) if named else None
    problem = _FIELD_RE.sub("", text).strip(" -")
    return MessageError(cls.TYPE_NAME, field or None, problem)


def _upgrade(cls: type[M], data) -> M | None:
    try:
        plain = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, UnicodeDecodeError, RecursionError):
        return None
    if not isinstance(plain, dict):
        return None
    upgrader = UPGRADERS.get((cls.TYPE_NAME, plain.get("v")))
    if upgrader is None:
        return None
    return decode(cls, _encoder.encode(upgrader(plain)))


def decode_any(type_name: str, data: bytes) -> Message:
    """Decode ``data`` as the message type called ``type_name``."""
    try:
        cls = MESSAGE_TYPES[type_name]
    except KeyError:
        raise MessageError(type_name, None, "unknown message type") from None
    return decode(cls, data)


def to_dict(msg: Message) -> dict:
    """The message as plain Python builtins (what a msgpack map holds)."""
    return msgspec.to_builtins(msg)


@lru_cache(maxsize=None)
def json_schema(cls: type[Message]) -> dict:
    """JSON Schema (draft 2020-12) of a message type, from its one declaration."""
    schema = msgspec.json.schema(cls)
    defs = schema.get("$defs", {})
    body = dict(defs.pop(cls.__name__, schema))
    body["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    body["$id"] = f"d2s2/{cls.TYPE_NAME}/v{SCHEMA_VERSION}"
    if defs:
        body["$defs"] = defs
    return body


def json_schema_bytes(cls: type[Message]) -> bytes:
    return json.dumps(json_schema(cls), sort_keys=True).encode()
