"""The d2s2 bus contract: keys, message types (schema v1), codec, MCAP files.

See docs/bus.md for the public description with an example of each message.
"""

from . import keys
from .codec import MessageError, decode, decode_any, encode, json_schema, to_dict
from .messages import (
    MESSAGE_TYPES,
    OFFLINE_INS_SRC,
    OFFLINE_SRC,
    RERUN_SRCS,
    SCHEMA_VERSION,
    SMOOTHER_SRC,
    AidReport,
    Alert,
    AlertCommand,
    CompassSample,
    DeviceInfo,
    GpsFix,
    Health,
    ImuSample,
    Message,
    NavState,
    RawChunk,
    Truth,
)

__all__ = [
    "keys", "MessageError", "decode", "decode_any", "encode", "json_schema", "to_dict",
    "MESSAGE_TYPES", "OFFLINE_INS_SRC", "OFFLINE_SRC", "RERUN_SRCS", "SCHEMA_VERSION", "SMOOTHER_SRC", "AidReport", "Alert", "AlertCommand", "CompassSample", "DeviceInfo", "GpsFix",
    "Health", "ImuSample", "Message", "NavState", "RawChunk", "Truth",
]
