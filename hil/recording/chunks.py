"""Reading the contents of chunks: :class:`_Chunk` (where one chunk's data lies) and the
:class:`_ChunkAccess` part of :class:`~hil.recording.reader.Recording` that decompresses and
verifies a chunk, indexes its records, reads its Message Index records and gathers message
headers with numpy.
"""

from __future__ import annotations

import io
import itertools
import struct
import zlib
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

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


class _ChunkAccess:
    """Chunk data and message headers: a part of :class:`~hil.recording.reader.Recording`.

    Uses the recording's state (``path``, ``validate_crcs``, ``_mm``, ``_dctx``, ``_chunks``,
    ``_schemas``, ``_channels``) and :meth:`_err` / :meth:`_record` of
    :class:`~hil.recording.layout._Layout`.
    """

    path: str
    validate_crcs: bool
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
            raise self._err(f"{where} does not decompress ({ch.compression}): {exc}") from None
        if len(data) != ch.uncompressed_size:
            raise self._err(
                f"{where} decompresses to {len(data)} bytes, expected {ch.uncompressed_size}"
            )
        if self.validate_crcs and ch.crc and not verified and zlib.crc32(data) != ch.crc:
            raise self._err(f"{where}: CRC mismatch (the data is damaged)")
        return data

    def _walk(self, ch: _Chunk, keep_offsets: bool = False) -> None:
        """Index a chunk by reading its records; collect Schema/Channel records inside it."""
        data = self._chunk_data(ch)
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
        decodes the current one: zstd and zlib release the GIL.
        """
        work = list(self._chunks_for(cids))
        if len(work) < 16:  # not worth a thread
            for ch, rows in work:
                yield ch, rows, self._chunk_data(ch)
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
                    yield ch, rows, fut.result()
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
