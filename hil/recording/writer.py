"""A chunked, indexed MCAP writer with a fast message path: :class:`McapWriter` (its open chunk
and hot path are :mod:`hil.recording.chunking`, the records it writes and the threaded output
:mod:`hil.recording.output`) and :class:`WriterStats`.

Chunks close on size, on age (``flush_interval``), on :meth:`McapWriter.flush` and on
:meth:`McapWriter.finish`; the bytes written depend only on the messages and on where chunks
close, so ``flush_interval=None`` gives byte-identical output for identical input.

A writer is not thread-safe unless created with ``thread_safe=True`` (one lock around every
public method, for a recorder that writes from several callback threads).
"""

from __future__ import annotations

import os
import threading
import weakref
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import IO, Any

from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Metadata,
    MetadataIndex,
    Schema,
)

from hil import __version__
from hil import messages as _messages
from hil.errors import RecordingError
from hil.recording.chunking import _Chunking, _ticker
from hil.recording.output import MCAP_MAGIC, _compressor, _Output

__all__ = ["MCAP_MAGIC", "McapWriter", "WriterStats"]


class WriterStats:
    """Running totals of a writer (messages are counted when their chunk closes)."""

    __slots__ = ("chunks", "message_count", "message_start_time", "message_end_time")

    def __init__(self) -> None:
        self.chunks = 0
        self.message_count = 0
        self.message_start_time = 0
        self.message_end_time = 0


class McapWriter(_Chunking, _Output):
    """Write an indexed, chunked MCAP file; see :mod:`hil.recording.output` for the layout.

    Parameters
    ----------
    path_or_stream
        A path (the file is created, truncated, and closed by :meth:`finish`) or a binary stream
        (written sequentially, never seeked, flushed but not closed).
    profile, library
        Header record fields.
    chunk_size
        Uncompressed chunk size, in bytes, at which a chunk is closed.
    flush_interval
        Close the open chunk once its first message is this many seconds old (wall clock,
        ``time.monotonic``); ``None`` closes chunks on size only (deterministic output).
    compression
        ``"zstd"`` (default), ``"lz4"`` (if the ``lz4`` package is installed) or ``"none"``.
    compression_level
        zstd level; 1 is the fast default (about 7x on hil telemetry).
    threaded
        Compress and write closed chunks on a worker thread: for a caller that mostly waits,
        such as the recorder; a CPU-bound caller is faster without (see
        :mod:`hil.recording.output`).
    thread_safe
        Guard every public method with a lock.
    max_pending_chunks
        With ``threaded``, how many closed chunks may wait for the worker before ``write``
        blocks (bounds memory if the disk or the compressor cannot keep up).
    """

    def __init__(
        self,
        path_or_stream: str | os.PathLike[str] | IO[bytes],
        *,
        profile: str = "hil",
        chunk_size: int = 1 << 20,
        flush_interval: float | None = 0.1,
        compression: str = "zstd",
        compression_level: int = 1,
        library: str = f"hil {__version__}",
        threaded: bool = False,
        thread_safe: bool = False,
        max_pending_chunks: int = 4,
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        if flush_interval is not None and not flush_interval > 0:
            raise ValueError(f"flush_interval must be positive or None, got {flush_interval}")
        self._compression, self._compress = _compressor(compression, compression_level)

        if isinstance(path_or_stream, str | os.PathLike):
            self.path: str | None = os.fspath(path_or_stream)
            self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed by finish()
            self._owns_stream = True
        else:
            self.path = getattr(path_or_stream, "name", None)
            if not isinstance(self.path, str):
                self.path = None
            self._stream = path_or_stream
            self._owns_stream = False
        self._name = self.path or "<stream>"

        self.chunk_size = chunk_size
        self.flush_interval = flush_interval
        self._pos = 0  # bytes written to the stream so far (no tell(): pipes work too)
        self._data_crc = 0
        self._failed: BaseException | None = None
        self._closed = False

        # registrations
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._topic_channels: dict[str, int] = {}
        self._type_schema: dict[type, int] = {}
        self._channel_counts: dict[int, int] = {}

        # summary material (appended by the worker, read after it has drained)
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._metadata_count = 0
        self.stats = WriterStats()

        # the open chunk lives in the closures of the fast path (see _install_fast_path)
        self._install_fast_path()

        self._executor: ThreadPoolExecutor | None = None
        self._pending: list[Future[None]] = []
        self._max_pending = max(1, int(max_pending_chunks))
        if threaded:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-writer")

        self._lock: threading.RLock | None = None
        if thread_safe:
            self._lock = threading.RLock()
            for name in (
                "write",
                "write_message",
                "register",
                "register_raw",
                "add_metadata",
                "add_attachment",
                "flush",
                "flush_if_due",
                "finish",
            ):
                setattr(self, name, _locked(getattr(self, name), self._lock))

        self._submit(self._job_start, profile, library)

        self._ticker_stop = threading.Event()
        if flush_interval is not None:
            threading.Thread(
                target=_ticker,
                args=(weakref.ref(self), self._ticker_stop, flush_interval / 5),
                name="mcap-writer-ticker",
                daemon=True,
            ).start()

    # ----------------------------------------------------------------------------------------
    # registration
    # ----------------------------------------------------------------------------------------

    def register(
        self,
        topic: str,
        type_: type[_messages.Message],
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Register ``topic`` carrying JSON messages of ``type_``; returns the channel id.

        The JSON Schema (``hil.messages.schema_bytes``, ``encoding="jsonschema"``, named
        ``hil.messages.schema_name``) is written once per type, the channel once per topic;
        registering the same topic again with the same type returns the same id.
        """
        schema_id = self._type_schema.get(type_)
        if schema_id is None:
            if topic in self._topic_channels:
                self._conflict(topic)
            schema_id = self._register_schema(
                _messages.schema_name(type_), "jsonschema", _messages.schema_bytes(type_)
            )
            self._type_schema[type_] = schema_id
        return self._register_channel(topic, schema_id, "json", metadata or {})

    def register_raw(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Register a channel with an arbitrary schema; returns the channel id.

        Identical schemas (name, encoding, data) are written once. An empty ``schema_name``,
        ``schema_encoding`` and ``schema_data`` registers a schemaless channel (schema id 0).
        """
        if not schema_name and not schema_encoding and not schema_data:
            schema_id = 0
        else:
            key = (schema_name, schema_encoding, bytes(schema_data))
            if key not in self._schema_ids and topic in self._topic_channels:
                self._conflict(topic)
            schema_id = self._register_schema(*key)
        return self._register_channel(topic, schema_id, message_encoding, metadata or {})

    def _register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self._check_open()
        key = (name, encoding, data)
        schema_id = self._schema_ids.get(key)
        if schema_id is not None:
            return schema_id
        schema_id = len(self._schemas) + 1
        if schema_id > 0xFFFF:
            raise RecordingError(f"{self._name}: more than 65535 schemas")
        schema = Schema(id=schema_id, data=data, encoding=encoding, name=name)
        self._schemas[schema_id] = schema
        self._schema_ids[key] = schema_id
        self._submit(self._job_record, schema, False)
        return schema_id

    def _register_channel(
        self, topic: str, schema_id: int, message_encoding: str, metadata: dict[str, str]
    ) -> int:
        self._check_open()
        existing = self._topic_channels.get(topic)
        if existing is not None:
            ch = self._channels[existing]
            if (ch.schema_id, ch.message_encoding, ch.metadata) != (
                schema_id,
                message_encoding,
                metadata,
            ):
                self._conflict(topic)
            return existing
        channel_id = len(self._channels) + 1
        if channel_id > 0xFFFF:
            raise RecordingError(f"{self._name}: more than 65535 channels")
        channel = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=message_encoding,
            metadata=dict(metadata),
            schema_id=schema_id,
        )
        self._channels[channel_id] = channel
        self._topic_channels[topic] = channel_id
        self._channel_counts[channel_id] = 0
        self._submit(self._job_record, channel, False)
        return channel_id

    def _conflict(self, topic: str) -> None:
        ch = self._channels[self._topic_channels[topic]]
        have = self._schemas[ch.schema_id].name if ch.schema_id else "no schema"
        raise ValueError(
            f"topic {topic!r} is already registered with {have} ({ch.message_encoding}, "
            f"metadata {ch.metadata}); one schema per topic"
        )

    def channel_id(self, topic: str) -> int | None:
        """The id of a registered topic, or ``None``."""
        return self._topic_channels.get(topic)

    # ----------------------------------------------------------------------------------------
    # messages (hot path)
    # ----------------------------------------------------------------------------------------

    def write(
        self,
        channel_id: int,
        log_time_ns: int,
        data: bytes | bytearray | memoryview,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Append one message (``data`` already encoded) to the open chunk.

        ``publish_time_ns`` defaults to ``log_time_ns``. Times are unsigned 64-bit nanoseconds,
        ``sequence`` unsigned 32-bit. (The instance attribute installed by
        ``_install_fast_path`` shadows this method; this body is its reference.)
        """
        self.write(channel_id, log_time_ns, data, publish_time_ns, sequence)  # pragma: no cover

    def write_message(
        self,
        channel_id: int,
        log_time_ns: int,
        msg: _messages.Message,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Encode ``msg`` with :func:`hil.messages.encode` and :meth:`write` it."""
        self.write(channel_id, log_time_ns, _messages.encode(msg), publish_time_ns, sequence)

    def flush_if_due(self, margin: float = 0.0) -> bool:
        """Close the open chunk if it is at least ``flush_interval - margin`` seconds old.

        For a caller's own timer; returns True if a chunk was closed. (The writer's ticker thread
        already does this when ``thread_safe``, and flags the chunk for the next ``write``
        otherwise.)
        """
        if self.flush_interval is None or self._closed:
            return False
        age = self._chunk_age()
        if age is not None and age + margin >= self.flush_interval:
            self._close_chunk()
            return True
        return False

    # ----------------------------------------------------------------------------------------
    # other records
    # ----------------------------------------------------------------------------------------

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a Metadata record (string to string map), indexed in the summary."""
        self._check_open()
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise ValueError(f"metadata {name!r}: keys and values must be str (bad: {bad[:3]})")
        self._metadata_count += 1
        self._submit(self._job_record, Metadata(name=name, metadata=dict(data)), True)

    def add_attachment(
        self, name: str, media_type: str, data: bytes, log_time_ns: int = 0, create_time_ns: int = 0
    ) -> None:
        """Write an Attachment record (for example the scenario file), indexed in the summary."""
        self._check_open()
        att = Attachment(
            create_time=create_time_ns,
            log_time=log_time_ns,
            name=name,
            media_type=media_type,
            data=bytes(data),
        )
        self._submit(self._job_record, att, True)

    # ----------------------------------------------------------------------------------------
    # flushing and finishing
    # ----------------------------------------------------------------------------------------

    def flush(self) -> None:
        """Close the open chunk, write everything and flush the file object (no fsync)."""
        if self._closed:
            return
        self._close_chunk()
        self._drain()

    def finish(self) -> None:
        """Close the last chunk and write DataEnd, the summary section, the footer and the magic.

        Idempotent; closes the file if the writer opened it.
        """
        if self._closed:
            return
        self._ticker_stop.set()
        try:
            self._close_chunk()
            self._submit(self._job_data_end)
            self._drain()
            self._write_summary()
            self._stream.flush()
        finally:
            self._closed = True
            self.write = self._write_closed  # type: ignore[method-assign]
            if self._executor is not None:
                self._executor.shutdown(wait=True)
            if self._owns_stream:
                self._stream.close()

    close = finish

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    def _write_closed(self, *args: object, **kwargs: object) -> None:
        raise RecordingError(f"{self._name}: write() after finish()")

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"{self._name}: the writer is finished")
        if self._failed is not None:
            self._raise_failed()

    def __repr__(self) -> str:
        state = "finished" if self._closed else "open"
        return f"<McapWriter {self._name} {state}, {len(self._channels)} channels>"


def _locked(fn: Callable[..., Any], lock: threading.RLock) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with lock:
            return fn(*args, **kwargs)

    wrapper.__name__ = getattr(fn, "__name__", "locked")
    wrapper.__doc__ = fn.__doc__
    return wrapper
