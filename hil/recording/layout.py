"""Finding the records of an MCAP file: the :class:`_Layout` part of
:class:`~hil.recording.reader.Recording` that checks the magic and the Header, loads schemas,
channels, statistics and chunk indexes from a valid summary, or else scans the data section record
by record up to the first incomplete record (a truncated file), and resolves each channel's
``hil.messages`` type.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.records import (
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Header,
    MetadataIndex,
    Schema,
    Statistics,
)

from hil.errors import RecordingError
from hil.recording.chunks import _Chunk
from hil.recording.records import (
    _CHUNK_HEAD,
    _FOOTER,
    _FOOTER_RECORD,
    _MAX_HEADER,
    _MI_HEAD,
    _RECORD_HEAD,
    _U64,
    MAGIC,
    OP_ATTACHMENT,
    OP_ATTACHMENT_INDEX,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    OP_SCHEMA,
    OP_STATISTICS,
)
from hil.recording.tables import _hil_types, _schema_bytes


class _Layout:
    """Opening a recording: a part of :class:`~hil.recording.reader.Recording`.

    Fills the recording's state (set up by ``Recording.__init__``): ``truncated``,
    ``lost_bytes``, ``notes``, ``profile``, ``library``, the schemas, channels, statistics,
    chunks, metadata and attachment offsets and the channel types. Chunks without a trusted
    message index are walked with :meth:`~hil.recording.chunks._ChunkAccess._walk`.
    """

    path: str
    truncated: bool
    lost_bytes: int
    notes: list[str]
    profile: str
    library: str
    _file: Any
    _mm: mmap.mmap | None
    _schemas: dict[int, Schema]
    _channels: dict[int, Channel]
    _chunks: list[_Chunk]
    _statistics: Statistics | None
    _metadata_offsets: list[int]
    _attachment_offsets: list[int]
    _types: dict[int, type | None]

    def _open(self) -> None:
        size = os.fstat(self._file.fileno()).st_size  # type: ignore[union-attr]
        self._size = size
        if size < len(MAGIC):
            raise RecordingError(
                f"{self.path}: not an MCAP file ({size} bytes, shorter than the MCAP magic)"
            )
        self._mm = mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)  # type: ignore[union-attr]
        if mm[: len(MAGIC)] != MAGIC:
            raise RecordingError(
                f"{self.path}: not an MCAP file (starts with {bytes(mm[:8])!r}, "
                f"expected the MCAP magic {MAGIC!r})"
            )
        self._read_header()
        if not self._try_summary():
            self._scan()
        self._finish_open()

    def _err(self, what: str) -> RecordingError:
        return RecordingError(f"{self.path}: corrupt MCAP file: {what}")

    def _record(self, pos: int, end_limit: int | None = None) -> tuple[int, int, int]:
        """(opcode, content start, record end) of a complete record at ``pos`` or raise."""
        limit = self._size if end_limit is None else end_limit
        if pos + 9 > limit:
            raise self._err(f"record header at offset {pos} runs past the end")
        op, length = _RECORD_HEAD.unpack_from(self._mm, pos)  # type: ignore[arg-type]
        end = pos + 9 + length
        if end > limit:
            raise self._err(f"record (opcode 0x{op:02x}) at offset {pos} runs past the end")
        return op, pos + 9, end

    def _parse(self, cls: Any, start: int, end: int) -> Any:
        """Parse a record body with the mcap package's reader, errors as RecordingError."""
        try:
            return cls.read(ReadDataStream(io.BytesIO(self._mm[start:end])))  # type: ignore[index]
        except Exception as exc:  # mcap raises several kinds (EndOfFile, struct.error, ...)
            raise self._err(f"bad {cls.__name__} record at offset {start - 9}: {exc!r}") from None

    def _read_header(self) -> None:
        """Parse the Header record after the magic (it may be cut in a truncated file)."""
        size = self._size
        self._header_end = len(MAGIC)  # until the Header record is known to be complete
        self._header_complete = False
        if size < 8 + 9:
            return
        op, length = _RECORD_HEAD.unpack_from(self._mm, 8)  # type: ignore[arg-type]
        if op != OP_HEADER:
            raise self._err(f"the first record is opcode 0x{op:02x}, expected a Header")
        if length > _MAX_HEADER:
            raise self._err(f"the Header record claims {length} bytes")
        end = 17 + length
        if end > size:
            return
        header = self._parse(Header, 17, end)
        self.profile, self.library = header.profile, header.library
        self._header_end = end
        self._header_complete = True

    def _try_summary(self) -> bool:
        """Load the summary section; False if there is none (scan instead)."""
        mm, size = self._mm, self._size
        assert mm is not None
        if (
            not self._header_complete
            or size < 8 + _FOOTER_RECORD + 8
            or mm[size - 8 : size] != MAGIC
        ):
            return False
        foot = size - 8 - _FOOTER_RECORD
        op, length = _RECORD_HEAD.unpack_from(mm, foot)
        if op != OP_FOOTER or length != 20:
            return False
        summary_start, summary_offset_start, summary_crc = _FOOTER.unpack_from(mm, foot + 9)
        if summary_start == 0:
            self.notes.append("the file has no summary section; read by scanning")
            return False
        if not (self._header_end <= summary_start <= foot):
            self.notes.append(
                f"the footer points to a summary at offset {summary_start}, outside the file; "
                "read by scanning"
            )
            return False
        if summary_crc:
            crc = zlib.crc32(mm[summary_start : foot + 1 + 8 + 16])
            if crc != summary_crc:
                self.notes.append("summary CRC mismatch: summary ignored, read by scanning")
                return False
        chunk_indexes: list[ChunkIndex] = []
        pos = summary_start
        while pos < foot:
            op, start, end = self._record(pos, foot)
            if op == OP_SCHEMA:
                s = self._parse(Schema, start, end)
                self._schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = self._parse(Channel, start, end)
                self._channels[c.id] = c
            elif op == OP_STATISTICS:
                self._statistics = self._parse(Statistics, start, end)
            elif op == OP_CHUNK_INDEX:
                chunk_indexes.append(self._parse(ChunkIndex, start, end))
            elif op == OP_METADATA_INDEX:
                self._metadata_offsets.append(self._parse(MetadataIndex, start, end).offset)
            elif op == OP_ATTACHMENT_INDEX:
                self._attachment_offsets.append(self._parse(AttachmentIndex, start, end).offset)
            pos = end
        stats = self._statistics
        if not chunk_indexes and (stats is None or stats.message_count > 0):
            # an unchunked file (messages outside chunks) or no chunk index: scan for data
            self._schemas.clear()
            self._channels.clear()
            self._statistics = None
            self._metadata_offsets.clear()
            self._attachment_offsets.clear()
            self.notes.append("the summary has no chunk indexes; read by scanning")
            return False
        for ci in sorted(chunk_indexes, key=lambda c: c.chunk_start_offset):
            self._chunks.append(self._chunk_at(ci.chunk_start_offset, ci.message_index_offsets))
        return True

    def _chunk_at(self, pos: int, index_offsets: dict[int, int] | None) -> _Chunk:
        op, start, end = self._record(pos)
        if op != OP_CHUNK:
            raise self._err(f"expected a Chunk record at offset {pos}, found opcode 0x{op:02x}")
        return self._chunk_record(pos, start, end, index_offsets)

    def _chunk_record(
        self, pos: int, start: int, end: int, index_offsets: dict[int, int] | None
    ) -> _Chunk:
        mm = self._mm
        if start + 32 > end:
            raise self._err(f"chunk at offset {pos} is too short")
        cstart, cend, usize, crc, clen = _CHUNK_HEAD.unpack_from(mm, start)  # type: ignore[arg-type]
        p = start + 32
        if p + clen + 8 > end:
            raise self._err(f"chunk at offset {pos} has a bad compression field")
        compression = bytes(mm[p : p + clen]).decode()  # type: ignore[index]
        p += clen
        (dlen,) = _U64.unpack_from(mm, p)  # type: ignore[arg-type]
        p += 8
        if p + dlen != end:
            raise self._err(
                f"chunk at offset {pos}: data length {dlen} does not match the record length"
            )
        if compression not in ("", "zstd", "lz4"):
            raise RecordingError(
                f"{self.path}: chunk at offset {pos} uses unsupported compression {compression!r}"
            )
        return _Chunk(
            offset=pos,
            start=cstart,
            end=cend,
            compression=compression,
            data_offset=p,
            data_length=dlen,
            uncompressed_size=usize,
            crc=crc,
            index_offsets=dict(index_offsets) if index_offsets else None,
        )

    def _zero_tail(self) -> int:
        """Where a run of at least 4 kB of zero bytes up to the end of the file starts.

        (After a crash some file systems leave unwritten blocks as zeros.) ``size`` if none.
        """
        mm, size = self._mm, self._size
        assert mm is not None
        if size <= 8 or mm[size - 1] != 0:
            return size
        pos = size
        while pos > 8:
            start = max(8, pos - (1 << 16))
            nonzero = np.flatnonzero(np.frombuffer(mm[start:pos], dtype=np.uint8))
            if len(nonzero):
                pos = start + int(nonzero[-1]) + 1
                break
            pos = start
        return pos if size - pos >= 4096 else size

    def _scan(self) -> None:
        """Read the data section record by record; stop at the first incomplete record."""
        mm = self._mm
        assert mm is not None
        size = self._zero_tail()
        if size < self._size:
            self.notes.append(
                f"the last {self._size - size} bytes are zeros (unwritten blocks after a crash?)"
            )
        self._schemas.clear()
        self._channels.clear()
        self._chunks.clear()
        pos = self._header_end
        last_complete = pos
        current: _Chunk | None = None  # chunk whose Message Index group is being read
        group: dict[int, int] = {}
        loose: dict[int, list[tuple[int, int]]] | None = None
        loose_start = loose_end = 0
        finished = data_end = False
        stop_reason = ""

        def end_group(complete: bool) -> None:
            nonlocal current, group
            if current is not None:
                current.index_offsets = dict(group) if complete and group else None
            current, group = None, {}

        def end_loose() -> None:
            nonlocal loose
            if loose:
                self._chunks.append(self._loose_chunk(loose_start, loose_end, loose))
            loose = None

        if not self._header_complete:
            stop_reason = "the Header record is incomplete"
        while not stop_reason:
            if pos == size:
                stop_reason = "the file ends without a footer"
                break
            if pos + 9 > size:
                stop_reason = f"{size - pos} bytes of an incomplete record header at the end"
                break
            op, length = _RECORD_HEAD.unpack_from(mm, pos)
            end = pos + 9 + length
            if op == 0:
                if not any(mm[pos : min(size, pos + 4096)]):
                    stop_reason = f"zero bytes from offset {pos} (unwritten file blocks)"
                    break
                raise self._err(f"invalid record opcode 0x00 at offset {pos}")
            if end > size:
                stop_reason = (
                    f"the record at offset {pos} (opcode 0x{op:02x}, {length} bytes) is incomplete"
                )
                break
            if data_end and op != OP_FOOTER:
                last_complete = pos = end  # summary records: already known from the data
                continue
            if op != OP_MESSAGE_INDEX:
                end_group(True)
            if op != OP_MESSAGE:
                end_loose()
            start = pos + 9
            if op == OP_CHUNK:
                current = self._chunk_record(pos, start, end, None)
                self._chunks.append(current)
            elif op == OP_MESSAGE_INDEX:
                if current is not None:
                    cid, _ = _MI_HEAD.unpack_from(mm, start)
                    group[cid] = pos
            elif op == OP_MESSAGE:
                if length < 22:
                    raise self._err(f"message record at offset {pos} is too short")
                cid, _seq, log_time = struct.unpack_from("<HIQ", mm, start)
                if loose is None:
                    loose, loose_start = {}, pos
                loose.setdefault(cid, []).append((log_time, pos - loose_start))
                loose_end = end
            elif op == OP_SCHEMA:
                s = self._parse(Schema, start, end)
                self._schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = self._parse(Channel, start, end)
                self._channels[c.id] = c
            elif op == OP_METADATA:
                self._metadata_offsets.append(pos)
            elif op == OP_ATTACHMENT:
                self._attachment_offsets.append(pos)
            elif op == OP_DATA_END:
                data_end = True
            elif op == OP_FOOTER:
                finished = True
                last_complete = end
                break
            elif op == OP_HEADER:
                raise self._err(f"a second Header record at offset {pos}")
            last_complete = pos = end
        # a Message Index group cut by the end of the file may be incomplete: trust it only if
        # the start of another kind of record follows it
        end_group(finished or data_end or (pos < size and mm[pos] != OP_MESSAGE_INDEX))
        end_loose()
        n_chunks = sum(not c.loose for c in self._chunks)
        if finished:
            if mm[last_complete : last_complete + len(MAGIC)] == MAGIC:
                return  # no (usable) summary, but a complete file
            self.truncated = True
            self.lost_bytes = self._size - last_complete
            self.notes.append(
                f"the file ends in the middle of its final magic; read {n_chunks} chunks by "
                "scanning, nothing else is missing"
            )
            return
        self.truncated = True
        self.lost_bytes = self._size - last_complete
        if data_end:
            self.notes.append(
                "the data section is complete but the summary and footer are missing or cut; "
                f"read {n_chunks} chunks by scanning ({self.lost_bytes} bytes after DataEnd "
                "ignored)"
            )
        else:
            self.notes.append(
                f"truncated recording (not closed: was the recorder killed?): {stop_reason}; "
                f"read {n_chunks} complete chunks by scanning, {self.lost_bytes} bytes after the "
                "last complete record ignored"
            )

    def _loose_chunk(self, start: int, end: int, index: dict[int, list[tuple[int, int]]]) -> _Chunk:
        arrays = {cid: np.array(v, dtype=np.uint64).reshape(-1, 2) for cid, v in index.items()}
        times = np.concatenate([a[:, 0] for a in arrays.values()])
        return _Chunk(
            offset=start,
            start=int(times.min()),
            end=int(times.max()),
            compression="",
            data_offset=start,
            data_length=end - start,
            uncompressed_size=end - start,
            crc=0,
            index=arrays,
            loose=True,
        )

    def _finish_open(self) -> None:
        # chunks without a trusted message index: walk them now (usually only the last one of a
        # truncated file); this also finds Schema/Channel records written inside chunks
        for ch in self._chunks:
            if ch.index is None and ch.index_offsets is None:
                self._walk(ch)
        referenced = {cid for ch in self._chunks for cid in (ch.index_offsets or ch.index or {})}
        missing = referenced - self._channels.keys()
        if missing:
            for ch in self._chunks:
                if ch.index_offsets is not None and not ch.loose:
                    self._walk(ch, keep_offsets=True)
                    if not referenced - self._channels.keys():
                        break
            missing = referenced - self._channels.keys()
            if missing:
                raise self._err(f"messages on channel ids {sorted(missing)} with no Channel record")
        for cid, ch in self._channels.items():
            if ch.schema_id and ch.schema_id not in self._schemas:
                raise self._err(f"channel {ch.topic!r} refers to missing schema {ch.schema_id}")
            self._types[cid] = self._resolve_type(ch)
        self._topic_ids: dict[str, list[int]] = {}
        for cid, ch in sorted(self._channels.items()):
            self._topic_ids.setdefault(ch.topic, []).append(cid)

    def _resolve_type(self, ch: Channel) -> type | None:
        if ch.message_encoding != "json" or not ch.schema_id:
            return None
        schema = self._schemas[ch.schema_id]
        type_ = _hil_types().get(schema.name)
        if type_ is None:
            return None
        if schema.encoding == "jsonschema" and schema.data != _schema_bytes(type_):
            note = (
                f"schema {schema.name} differs from this hil version's; its messages are "
                "decoded as plain JSON"
            )
            if note not in self.notes:
                self.notes.append(note)
            return None
        return type_
