"""Filling and closing chunks for :class:`~hil.recording.writer.McapWriter`: the
:class:`_Chunking` part that holds the open chunk and the fast message path, and the ticker
thread that watches the chunk's age.

Message records are packed here: one precompiled :class:`struct.Struct` header per message,
appended with the payload to the open chunk's list of parts (joined once when the chunk closes:
cheaper than growing a ``bytearray``), and the per-channel message indexes of the open chunk are
flat ``[log_time, offset, ...]`` lists turned into Message Index records with numpy at close. The
hot path is a closure over cell variables (``McapWriter.write`` is an instance attribute), so a
``write()`` costs a fraction of :meth:`mcap.writer.Writer.add_message`; see
``benchmarks/bench_mcap_writer.py``.

Chunk closing: when the chunk exceeds ``chunk_size`` bytes (uncompressed), when it gets
``flush_interval`` seconds old (``time.monotonic`` since its first message), on
:meth:`McapWriter.flush` and on :meth:`McapWriter.finish`. Age is watched by a small daemon
ticker thread waking every ``flush_interval / 5``: it flags a chunk that will be due before its
next wake, and the next ``write()`` closes it (one flag test per write, no clock read); a
``thread_safe`` writer's ticker closes it itself, so data reach the file even when no messages
come. :meth:`McapWriter.flush_if_due` does the check for a caller's own timer. A closed chunk is
handed to :class:`~hil.recording.output._Output` to be compressed and written.
"""

from __future__ import annotations

import struct
import threading
import time
import weakref
from typing import TYPE_CHECKING

from mcap.opcode import Opcode
from mcap.records import Channel

from hil.errors import RecordingError

if TYPE_CHECKING:
    from hil.recording.writer import McapWriter, WriterStats

# opcode, record length, channel id, sequence, log time, publish time (then the payload)
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = int(Opcode.MESSAGE)
_MESSAGE_FIXED = 2 + 4 + 8 + 8  # record content before the payload


class _Chunking:
    """The open chunk: a part of :class:`~hil.recording.writer.McapWriter`.

    Uses the writer's state (``chunk_size``, ``_name``, ``_closed``, ``_channels``,
    ``_channel_counts``, ``stats``) and :meth:`~hil.recording.output._Output._submit` /
    :meth:`~hil.recording.output._Output._job_chunk` to hand a closed chunk on.
    """

    chunk_size: int
    stats: WriterStats
    _name: str
    _closed: bool
    _channels: dict[int, Channel]
    _channel_counts: dict[int, int]

    def _install_fast_path(self) -> None:
        """Bind ``self.write`` to a closure over the open chunk's state.

        Cell variables are much cheaper than instance attributes on CPython, and ``write`` is the
        one call made millions of times. ``self._take_chunk()`` swaps the open chunk out,
        ``self._chunk_age()`` tells how long ago its first message came (``None`` if empty).
        """
        pack = _MESSAGE_HEADER.pack
        chunk_size = self.chunk_size
        monotonic = time.monotonic
        close_chunk = self._close_chunk
        new_index = self._new_channel_index

        parts: list[bytes] = []  # message headers and payloads of the open chunk, joined on close
        append = parts.append
        size = 0  # bytes in ``parts``
        idx: dict[int, list[int]] = {}  # channel -> [log_time, offset, log_time, offset, ...]
        t_first = 0.0  # monotonic time of the open chunk's first message
        due = False  # set by the ticker thread when the open chunk is about flush_interval old

        def write(
            channel_id: int,
            log_time_ns: int,
            data: bytes | bytearray | memoryview,
            publish_time_ns: int | None = None,
            sequence: int = 0,
        ) -> None:
            nonlocal size, t_first
            off = size
            try:
                lst = idx[channel_id]
            except KeyError:
                lst = idx[channel_id] = new_index(channel_id)
            if type(data) is not bytes:
                data = bytes(data)  # the caller may reuse its buffer
            n = len(data)
            try:
                append(
                    pack(
                        5,
                        22 + n,
                        channel_id,
                        sequence,
                        log_time_ns,
                        log_time_ns if publish_time_ns is None else publish_time_ns,
                    )
                )
            except struct.error as exc:
                raise ValueError(
                    f"bad message fields (channel {channel_id}, log_time {log_time_ns}, "
                    f"publish_time {publish_time_ns}, sequence {sequence}): {exc}"
                ) from None
            append(data)
            size = off + 31 + n
            lst.append(log_time_ns)
            lst.append(off)
            if not off:
                t_first = monotonic()
            if size > chunk_size or due:
                close_chunk()

        def take_chunk() -> tuple[list[bytes], int, dict[int, list[int]]]:
            nonlocal parts, append, size, idx, due
            taken = parts, size, idx
            due = False
            parts = []
            append = parts.append
            size = 0
            idx = {}
            return taken

        def chunk_age() -> float | None:
            return monotonic() - t_first if size else None

        def mark_due() -> None:
            nonlocal due
            due = True

        self.write = write  # type: ignore[method-assign]
        self._take_chunk = take_chunk
        self._chunk_age = chunk_age
        self._mark_due = mark_due

    def _new_channel_index(self, channel_id: int) -> list[int]:
        if self._closed:
            raise RecordingError(f"{self._name}: write() after finish()")
        if channel_id not in self._channels:
            raise ValueError(f"channel id {channel_id!r} is not registered")
        return []

    def _close_chunk(self) -> None:
        """Hand the open chunk to the worker (or write it now); start a new one."""
        parts, size, idx = self._take_chunk()
        if not size:
            return
        start = end = -1
        counts = self._channel_counts
        n_messages = 0
        for cid, flat in idx.items():
            n = len(flat) >> 1
            if not n:
                continue
            counts[cid] += n
            n_messages += n
            times = flat[0::2]
            lo, hi = min(times), max(times)
            if start < 0 or lo < start:
                start = lo
            if hi > end:
                end = hi
        st = self.stats
        if st.message_count == 0:
            st.message_start_time, st.message_end_time = start, end
        else:
            st.message_start_time = min(st.message_start_time, start)
            st.message_end_time = max(st.message_end_time, end)
        st.message_count += n_messages
        st.chunks += 1
        self._submit(self._job_chunk, parts, idx, start, end)


def _ticker(ref: weakref.ref[McapWriter], stop: threading.Event, period: float) -> None:
    """Flag (or, for a thread-safe writer, close) the open chunk when it is due."""
    while not stop.wait(period):
        writer = ref()
        if writer is None:
            return
        age = writer._chunk_age()
        if age is not None and age + period >= writer.flush_interval:  # type: ignore[operator]
            if writer._lock is not None:
                try:
                    writer.flush_if_due(period)
                except Exception:  # recorded in _failed; raised to the caller's next call
                    return
            else:
                writer._mark_due()
        del writer
