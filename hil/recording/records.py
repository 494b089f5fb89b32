"""MCAP record layout as the reader sees it: the magic, the opcodes, the fixed-size record heads
packed with :mod:`struct`, and the tuples :class:`~hil.recording.reader.Recording` yields for
messages (:class:`RecordedMessage`, :class:`RawMessage`).
"""

from __future__ import annotations

import struct
from typing import Any, NamedTuple

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD = 1 + 8 + 20
_MAX_HEADER = 1 << 20  # a Header is two short strings; more than this is not a Header
_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
_U64 = struct.Struct("<Q")
_MI_HEAD = struct.Struct("<HI")  # channel id, records length
_FOOTER = struct.Struct("<QQI")

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT = 0x06, 0x07, 0x08, 0x09
OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX = 0x0A, 0x0B, 0x0C, 0x0D
OP_DATA_END = 0x0F


class RecordedMessage(NamedTuple):
    """One decoded message, as yielded by :meth:`Recording.messages`."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    message: Any


class RawMessage(NamedTuple):
    """One undecoded message, as yielded by :meth:`Recording.raw_messages`."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
