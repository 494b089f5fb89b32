"""Reading the contents of chunks: :class:`_Chunk` (where one chunk's data lies), the
:class:`_ChunkAccess` part of :class:`~hil.recording.reader.Recording` that decompresses and
verifies a chunk (skipping a damaged one unless ``strict``, see :class:`DamagedChunk`), indexes
its records, reads its Message Index records and gathers message headers with numpy.
"""

from __future__ import annotations

import io
import itertools
import struct
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Schema

from hil.errors import RecordingError
from hil.recording.records import (
    _MI_HEAD,
    _RECORD_HEAD,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_SCHEMA,
)

if TYPE_CHECKING:
    import mmap

# a Message record's 31 header bytes, unaligned
_HEAD_DTYPE = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
    ]
)
_HEAD_RANGE = np.arange(31, dtype=np.int64)

try:
    import zstandard as _zstd
except ImportError:  # pragma: no cover - a dependency
    _zstd = None
try:
    import lz4.frame as _lz4  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - optional
    _lz4 = None


@dataclass
class _Chunk:
    """A complete chunk of the file (or a run of messages outside chunks, ``loose``)."""

    offset: int  # file offset of the record (or of the first loose message)
    start: int
    end: int
    compression: str
    data_offset: int
    data_length: int
    uncompressed_size: int
    crc: int
    # channel id -> file offset of its Message Index record (trusted only if complete)
    index_offsets: dict[int, int] | None = None
    # channel id -> (n, 2) uint64 array of (log_time, offset in the uncompressed data)
    index: dict[int, np.ndarray] | None = None
    loose: bool = False
    damaged: bool = False  # its data failed to decompress or its CRC: skipped when reading


class DamagedChunk(NamedTuple):
    """A chunk whose data could not be read (it does not decompress, decompresses to the wrong
    size, or fails its CRC), skipped by a non-strict :class:`~hil.recording.reader.Recording`."""

    offset: int  # file offset of the Chunk record
    start_ns: int | None  # log time of its first message (the Chunk record's), None if unknown
    end_ns: int | None  # log time of its last message, None if unknown
    size_bytes: int  # length of the Chunk record
    messages: int | None  # messages in it according to its message index; None without one
    reason: str  # what failed, after "it": "fails its CRC-32 check", "does not decompress (zstd): ..."
    note: str  # the human-readable remark added to ``Recording.notes``


class _ChunkDamaged(RecordingError):
    """A chunk's data is damaged; ``reason`` says how (the message is the strict-mode error)."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class _ChunkAccess:
    """Chunk data and message headers: a part of :class:`~hil.recording.reader.Recording`.

    Uses the recording's state (``path``, ``validate_crcs``, ``strict``, ``notes``,
    ``damaged_chunks``, ``_mm``, ``_dctx``, ``_chunks``, ``_schemas``, ``_channels``),
    :meth:`_err` / :meth:`_record` of :class:`~hil.recording.layout._Layout` and
    ``Recording.time_range``.
    """

    path: str
    validate_crcs: bool
    strict: bool
    notes: list[str]
    damaged_chunks: list[DamagedChunk]
    _mm: mmap.mmap | None
    _dctx: Any
    _chunks: list[_Chunk]
    _schemas: dict[int, Schema]
    _channels: dict[int, Channel]

    def _chunk_data(self, ch: _Chunk) -> bytes:
        mm = self._mm
        if mm is None:
            raise RecordingError(f"{self.path}: the recording is closed")
        raw = mm[ch.data_offset : ch.data_offset + ch.data_length]
        where = f"chunk at offset {ch.offset}"
        verified = False
        try:
            if ch.compression == "zstd":
                if self._dctx is None:  # pragma: no cover
                    raise RecordingError(f"{self.path}: zstd chunks need the 'zstandard' package")
                # a frame with a content checksum is verified by decompress() itself
                verified = _zstd.get_frame_parameters(raw).has_checksum
                data = self._dctx.decompress(raw, max_output_size=ch.uncompressed_size)
            elif ch.compression == "lz4":
                if _lz4 is None:
                    raise RecordingError(f"{self.path}: lz4 chunks need the 'lz4' package")
                data = _lz4.decompress(raw)
            else:
                data = raw
        except RecordingError:
            raise
        except Exception as exc:
            reason = f"does not decompress ({ch.compression}): {exc}"
            raise self._damage(f"{where} {reason}", reason) from None
        if len(data) != ch.uncompressed_size:
            reason = f"decompresses to {len(data)} bytes, expected {ch.uncompressed_size}"
            raise self._damage(f"{where} {reason}", reason)
        if self.validate_crcs and ch.crc and not verified and zlib.crc32(data) != ch.crc:
            raise self._damage(f"{where}: CRC mismatch (the data is damaged)", "fails its CRC-32 check")
        return data

    def _damage(self, what: str, reason: str) -> _ChunkDamaged:
        return _ChunkDamaged(str(self._err(what)), reason)

    def _usable(self, ch: _Chunk, get: Callable[[], bytes]) -> bytes | None:
        """``get()`` (the chunk's data), or None for a damaged chunk, skipped unless ``strict``."""
        try:
            return get()
        except _ChunkDamaged as exc:
            if self.strict:
                raise
            self._skip_damaged(ch, exc.reason)
            return None

    def _skip_damaged(self, ch: _Chunk, reason: str) -> None:
        """Mark ``ch`` damaged; record what is lost in ``damaged_chunks`` and ``notes``."""
        ch.damaged = True
        messages: int | None = None
        try:
            if ch.index is not None:
                messages = sum(len(a) for a in ch.index.values())
            elif ch.index_offsets is not None:
                parts = [self._chunk_index(ch, cid) for cid in ch.index_offsets]
                messages = sum(len(a) for a in parts if a is not None)
        except RecordingError:  # a damaged message index too: the count is unknown
            messages = None
        nbytes = ch.data_offset + ch.data_length - ch.offset
        known = ch.end >= ch.start and ch.end > 0
        start, end = (ch.start, ch.end) if known else (None, None)
        if known:
            first = self.time_range()  # type: ignore[attr-defined]
            t0 = first[0] if first is not None else ch.start
            span = (
                f"log times {ch.start} to {ch.end} ns, {(ch.start - t0) * 1e-9:.3f} s to "
                f"{(ch.end - t0) * 1e-9:.3f} s after the first message"
            )
        else:
            span = "time range unknown"
        lost = (
            f"{messages} messages"
            if messages is not None
            else "an unknown number of messages (the chunk has no message index)"
        )
        note = f"damaged chunk at offset {ch.offset} skipped: {lost} and {nbytes} bytes lost ({span}); it {reason}"
        self.damaged_chunks.append(DamagedChunk(ch.offset, start, end, nbytes, messages, reason, note))
        self.notes.append(note)

    def _walk(self, ch: _Chunk, keep_offsets: bool = False) -> None:
        """Index a chunk by reading its records; collect Schema/Channel records inside it.

        A damaged chunk is skipped unless ``strict`` (one with no message index is then empty).
        """
        data = self._usable(ch, lambda: self._chunk_data(ch))
        if data is None:
            if ch.index is None and ch.index_offsets is None:
                ch.index = {}
            return
        n = len(data)
        pos = 0
        index: dict[int, list[int]] = {}
        unpack = _RECORD_HEAD.unpack_from
        head = struct.Struct("<HIQ").unpack_from
        while pos < n:
            if pos + 9 > n:
                raise self._err(f"chunk at offset {ch.offset}: record header past its end")
            op, length = unpack(data, pos)
            end = pos + 9 + length
            if end > n:
                raise self._err(f"chunk at offset {ch.offset}: record at {pos} runs past its end")
            if op == OP_MESSAGE:
                if length < 22:
                    raise self._err(f"chunk at offset {ch.offset}: short message record")
                cid, _seq, log_time = head(data, pos + 9)
                lst = index.get(cid)
                if lst is None:
                    lst = index[cid] = []
                lst.append(log_time)
                lst.append(pos)
            elif op in (OP_SCHEMA, OP_CHANNEL):
                body = ReadDataStream(io.BytesIO(data[pos + 9 : end]))
                try:
                    rec = (Schema if op == OP_SCHEMA else Channel).read(body)
                except Exception as exc:
                    raise self._err(f"chunk at offset {ch.offset}: bad record: {exc!r}") from None
                (self._schemas if op == OP_SCHEMA else self._channels).setdefault(rec.id, rec)
            pos = end
        if not keep_offsets or ch.index_offsets is None:
            ch.index = {
                cid: np.array(v, dtype=np.uint64).reshape(-1, 2) for cid, v in index.items()
            }
            ch.index_offsets = None

    def _chunk_index(self, ch: _Chunk, cid: int) -> np.ndarray | None:
        """(n, 2) uint64 (log_time, offset) of channel ``cid`` in chunk ``ch``, or None."""
        if ch.index is not None:
            return ch.index.get(cid)
        offsets = ch.index_offsets or {}
        pos = offsets.get(cid)
        if pos is None:
            return None
        op, start, end = self._record(pos)
        if op != OP_MESSAGE_INDEX:
            raise self._err(f"expected a Message Index record at offset {pos}")
        got, length = _MI_HEAD.unpack_from(self._mm, start)  # type: ignore[arg-type]
        if got != cid or length % 16 or start + 6 + length != end:
            raise self._err(f"bad Message Index record at offset {pos}")
        arr = np.frombuffer(self._mm, dtype="<u8", count=length // 8, offset=start + 6)  # type: ignore[arg-type]
        return arr.reshape(-1, 2).astype(np.uint64)  # a copy: keeps the mmap closable

    def _chunks_for(self, cids: Iterable[int]) -> Iterator[tuple[_Chunk, np.ndarray]]:
        """Chunks holding any of ``cids`` with the (log_time, offset) rows of those, file order."""
        cids = list(cids)
        for ch in self._chunks:
            keys = ch.index if ch.index is not None else (ch.index_offsets or {})
            parts = [
                a for cid in cids if cid in keys and (a := self._chunk_index(ch, cid)) is not None
            ]
            if not parts:
                continue
            rows = parts[0] if len(parts) == 1 else np.concatenate(parts)
            offsets = rows[:, 1]
            if len(offsets) > 1 and (offsets[1:] < offsets[:-1]).any():
                rows = rows[np.argsort(offsets, kind="stable")]  # file order
            yield ch, rows

    def _gather(
        self, ch: _Chunk, data: bytes, rows: np.ndarray, cids: list[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised header fields of the messages at ``rows``: check them, return columns.

        Returns (channel ids, sequences, log times, publish times, payload starts, payload ends).
        """
        offs = rows[:, 1].astype(np.int64)
        n = len(data)
        if len(offs) and (offs.min() < 0 or offs.max() + 31 > n):
            raise self._err(f"chunk at offset {ch.offset}: message index points outside the chunk")
        raw = np.frombuffer(data, dtype=np.uint8)
        head = raw[offs[:, None] + _HEAD_RANGE].view(_HEAD_DTYPE).reshape(-1)
        ends = offs + 9 + head["length"].astype(np.int64)
        cid = head["channel"]
        bad_channel = cid != cids[0]
        for other in cids[1:]:
            bad_channel &= cid != other
        if (
            (head["opcode"] != OP_MESSAGE).any()
            or (head["length"] < 22).any()
            or (ends > n).any()
            or bad_channel.any()
            or (head["log_time"] != rows[:, 0]).any()
        ):
            raise self._err(f"chunk at offset {ch.offset}: message index does not match the data")
        return cid, head["sequence"], head["log_time"], head["publish_time"], offs + 31, ends

    def _with_data(self, cids: Iterable[int]) -> Iterator[tuple[_Chunk, np.ndarray, bytes]]:
        """:meth:`_chunks_for` plus each chunk's uncompressed data.

        The next chunks are decompressed (and CRC-checked) on a helper thread while the caller
        decodes the current one: zstd and zlib release the GIL. A damaged chunk is skipped (and
        reported, once) unless ``strict``.
        """
        work = [(ch, rows) for ch, rows in self._chunks_for(cids) if not ch.damaged]
        if len(work) < 16:  # not worth a thread
            for ch, rows in work:
                data = self._usable(ch, lambda ch=ch: self._chunk_data(ch))
                if data is not None:
                    yield ch, rows, data
            return
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-read") as pool:
            pending: deque[tuple[_Chunk, np.ndarray, Future[bytes]]] = deque()
            todo = iter(work)
            try:
                for ch, rows in itertools.islice(todo, 2):
                    pending.append((ch, rows, pool.submit(self._chunk_data, ch)))
                while pending:
                    ch, rows, fut = pending.popleft()
                    nxt = next(todo, None)
                    if nxt is not None:
                        pending.append((nxt[0], nxt[1], pool.submit(self._chunk_data, nxt[0])))
                    data = self._usable(ch, fut.result)
                    if data is not None:
                        yield ch, rows, data
            finally:
                for *_, fut in pending:
                    fut.cancel()

    def _iter_raw(self, cids: list[int]) -> Iterator[tuple[int, int, int, int, bytes]]:
        for ch, rows, data in self._with_data(cids):
            cid, seq, lt, pt, starts, ends = self._gather(ch, data, rows, cids)
            for c, s, a, b, i, j in zip(
                cid.tolist(),
                seq.tolist(),
                lt.tolist(),
                pt.tolist(),
                starts.tolist(),
                ends.tolist(),
                strict=True,
            ):
                yield c, s, a, b, data[i:j]
