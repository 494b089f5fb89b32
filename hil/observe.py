"""Observer streams: what a process observed, sent in batches beside its control samples.

A process of the stack wakes once per control tick; on this project's 2-vCPU build machine each
Zenoh wake-up costs 85-340 us of CPU, and the cost is per wake-up, not per message (several puts
in one tick cost about what one does). So only the control samples travel at their own moment;
everything that only observers read -- telemetry, loop timing, the relay's ground truth, the link
payloads as the relay and the receivers saw them, the CAN frames of a site's bus -- is appended
to the process's :class:`ObserverStream` and leaves as one :class:`~hil.messages.ObserverBatch`
every ``interval`` (20 ms), put from the control thread right after a control sample, so the
batch rides in a wake-up that happens anyway.

A batch is published on ``<rig>/observe/<producer>`` with congestion control DROP at the lowest
data priority through a Zenoh *advanced publisher* that keeps the last ``cache`` seconds of
batches: a recorder (or a live view) that stalls can never back-pressure a control path through
the router, and when it resumes it fetches the batches it missed from that cache. What it cannot
fetch it reports exactly: each batch carries its sequence number and the producer's cumulative
count of messages per channel (:attr:`~hil.messages.ObserverBatch.totals`).

Every stream also answers ``<rig>/clock/<producer>`` queries with its wall clock, from which a
recorder on another host estimates that host's clock offset (:func:`clock_reply`).

A stream's last batch is the one a receiver cannot fetch later: the producer's cache goes with
its process. So :meth:`ObserverStream.close` asks ``<rig>/recorded/<producer>`` whether every
receiver that answers there (a recorder does) holds every batch, and waits until they all do: as
long as their receipts show them catching up (a recorder starved of CPU during the run may be
seconds behind, and catches up once the control loops stop), up to ``CLOSE_WAIT_MAX_S``, and
``CLOSE_WAIT_S`` once they stop advancing. With no such receiver the query comes back empty at
once and the process exits.
The query carries the producer's closing statement (:func:`statement`: its last sequence number
and final count per channel), so a receiver that never got the last batches still knows exactly
what they held and states it as lost: a tail is never lost silently.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

from hil.messages import (
    FRAME_ERROR,
    FRAME_EXTENDED,
    FRAME_FD,
    FRAME_REMOTE,
    OBSERVE_PREFIX,
    ObserverBatch,
    encode_batch,
)

log = logging.getLogger(__name__)

FLUSH_INTERVAL_S = 0.02
CACHE_S = 30.0  # seconds of batches a producer keeps for a receiver that fell behind
MAX_PENDING = 200_000  # observations held between flushes before the oldest are discarded
MAX_BATCH_BYTES = 48_000  # below Zenoh's 64 KiB transport batch: a fragmented message waits or drops whole
CLOCK_PREFIX = "clock"
RECEIPT_PREFIX = "recorded"  # <rig>/recorded/<producer>: a receiver's receipt for a producer's batches
CLOSE_WAIT_S = 3.0  # how long a closing stream waits for receipts that show no progress
CLOSE_WAIT_MAX_S = 15.0  # ... and at most, while a receiver that fell behind is catching up
RECEIPT_QUERY_S = 1.0  # a receipt query's timeout: a receiver that lets it expire is there, and busy


@cache
def host_id() -> str:
    """This host's clock domain: processes with the same id read the same ``CLOCK_REALTIME``.

    The kernel's boot id (shared by every container and network namespace on one kernel), else
    the host name.
    """
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()[:64]
    except OSError:
        return socket.gethostname()[:64]


def frame_flags(msg: Any) -> int:
    """The :data:`~hil.messages.ObservedFrame` flags of a python-can message."""
    return ((FRAME_EXTENDED if msg.is_extended_id else 0) | (FRAME_ERROR if msg.is_error_frame else 0)
            | (FRAME_REMOTE if msg.is_remote_frame else 0) | (FRAME_FD if getattr(msg, "is_fd", False) else 0))


def frame_stamp(msg: Any, log_ns: int) -> int:
    """A frame's own timestamp in ns when it is plausible (the bus set it), else ``log_ns``."""
    ts = getattr(msg, "timestamp", 0.0) or 0.0
    stamp = int(ts * 1e9) if ts == ts and 0 < ts < 1e10 else 0
    return stamp if 0 < stamp < log_ns + 3_600_000_000_000 else log_ns


class ObserverStream:
    """Collects a process's observations and publishes them in batches (see the module doc).

    :meth:`message` and :meth:`frame` may be called from any thread (they only append to a
    deque); :meth:`flush` is called from the process's control thread once per tick and puts a
    batch when one is due. ``publish`` is the batch publisher's ``put`` (``None``: observations
    are counted and discarded, e.g. ``--no-observe``).

    Parameters
    ----------
    producer
        The process's name (``master``, ``relay``, ``device-slave`` ...): the key suffix.
    publish
        ``publish(encoded_batch)``.
    interval
        Seconds between batches.
    max_pending
        Observations held between two flushes; beyond it the oldest are discarded and counted
        in :attr:`~hil.messages.ObserverBatch.overflow` (only when nobody flushes).
    clock
        Wall clock in ns.
    max_batch_bytes
        What one flush puts is split into batches of about this many bytes at most, so that
        none is fragmented over several Zenoh batches (64 KiB; see :func:`split_batch`).
    receipts
        ``receipts(statement)`` sends the producer's closing :func:`statement` to every receiver
        and returns the payloads of their receipts (:func:`receipt`); :meth:`close` polls it until
        every receiver holds every batch (``None``: it does not wait).
    """

    def __init__(self, producer: str, publish: Callable[[bytes], Any] | None, *,
                 interval: float = FLUSH_INTERVAL_S, max_pending: int = MAX_PENDING,
                 clock: Callable[[], int] = time.time_ns,
                 receipts: Callable[[bytes], list[bytes]] | None = None,
                 max_batch_bytes: int = MAX_BATCH_BYTES):
        self.producer = producer
        self._publish = publish
        self._receipts = receipts
        self.interval_ns = int(interval * 1e9)
        self.clock = clock
        self.host = host_id()
        self._messages: deque[tuple[str, int, bytes]] = deque()
        self._frames: deque[tuple] = deque()
        self.max_pending = max_pending
        self.max_batch_bytes = max_batch_bytes
        self.totals: dict[str, int] = {}
        self.seq = 0
        self.overflow = 0
        self.batches = 0
        self.publish_failures = 0
        self.largest = 0
        self._next_flush = 0
        self._flush_lock = threading.Lock()
        # the first encode of a batch type costs milliseconds (msgspec prepares it): not in a tick
        encode_batch(ObserverBatch(producer=producer, host=self.host, seq=0, sent_ns=0,
                                   messages=[("warm/up", 0, b"{}")], frames=[("warm", 0, 0, 0, 0, b"")],
                                   totals={"warm/up": 1}))

    # -- observations (any thread) -------------------------------------------------------

    def message(self, topic: str, log_ns: int, payload: bytes) -> None:
        """Observe one message of channel ``topic``, logged at ``log_ns``."""
        if len(self._messages) < self.max_pending:
            self._messages.append((topic, log_ns, payload))
        else:
            self.overflow += 1

    def frame(self, site: str, log_ns: int, msg: Any) -> None:
        """Observe one python-can frame on ``site``'s bus, seen at ``log_ns``."""
        if len(self._frames) >= self.max_pending:
            self.overflow += 1
            return
        self._frames.append((site, log_ns, frame_stamp(msg, log_ns), msg.arbitration_id, frame_flags(msg),
                             bytes(msg.data)))

    # -- batches (the control thread) ----------------------------------------------------

    def due(self, now_ns: int) -> bool:
        return now_ns >= self._next_flush

    def flush(self, now_ns: int | None = None, *, force: bool = False) -> bool:
        """Publish a batch if one is due (or ``force``); True when one was put."""
        now = self.clock() if now_ns is None else now_ns
        if not force and now < self._next_flush:
            return False
        if not self._flush_lock.acquire(blocking=force):
            return False
        try:
            self._next_flush = now + self.interval_ns
            msgs, frames = self._drain(self._messages), self._drain(self._frames)
            if not msgs and not frames and not force and self.seq and now - self._last_sent < 1_000_000_000:
                return False  # nothing to say: still a batch a second, so receivers see the producer
            self._last_sent = now
            put = False
            for part_msgs, part_frames in split_batch(msgs, frames, self.max_batch_bytes):
                put = self._put(part_msgs, part_frames) or put
            return put
        finally:
            self._flush_lock.release()

    def _put(self, msgs: list, frames: list) -> bool:
        totals = self.totals
        for topic, _, _ in msgs:
            totals[topic] = totals.get(topic, 0) + 1
        for f in frames:
            topic = f"can/{f[0]}/raw"
            totals[topic] = totals.get(topic, 0) + 1
        batch = ObserverBatch(producer=self.producer, host=self.host, seq=self.seq, sent_ns=self.clock(),
                              messages=msgs, frames=frames, totals=dict(totals), overflow=self.overflow)
        self.seq += 1
        if self._publish is None:
            return False
        data = encode_batch(batch)
        self.largest = max(self.largest, len(data))
        try:
            self._publish(data)
        except Exception:
            self.publish_failures += 1
            if self.publish_failures in (1, 10, 100) or self.publish_failures % 1000 == 0:
                log.exception("%s: publishing an observer batch failed (%d so far)", self.producer,
                              self.publish_failures)
            return False
        self.batches += 1
        return True

    _last_sent = 0
    _overflow_logged = 0

    def _drain(self, dq: deque) -> list:
        n = len(dq)
        if self.overflow != self._overflow_logged:
            self._overflow_logged = self.overflow
            log.warning("%s: observer buffer was full: %d observations discarded so far", self.producer,
                        self.overflow)
        pop = dq.popleft
        return [pop() for _ in range(n)]

    def close(self, wait: float = CLOSE_WAIT_S, wait_max: float = CLOSE_WAIT_MAX_S) -> bool:
        """Put what is pending (one last batch) and wait for the receipts: up to ``wait`` seconds
        without progress (no receiver's next expected batch advanced), ``wait_max`` in all.

        Returns
        -------
        bool
            True when every receiver that answered holds every batch (or none answered).
        """
        self.flush(force=True)
        if self._receipts is None or self._publish is None or not self.seq:
            return True
        last = self.seq - 1
        said = statement(last, self.totals, self.overflow)
        start = time.monotonic()
        stall_end, end = start + wait, start + max(wait, wait_max)
        behind: list[dict] = []
        progress, was_busy = -1, False
        while True:
            asked = time.monotonic()
            try:
                found = [json.loads(r) for r in self._receipts(said)]
            except Exception:
                log.debug("%s: receipt query failed", self.producer, exc_info=True)
                return False
            now = time.monotonic()
            # no answer at once: no receiver; no answer within the query's timeout: a receiver
            # busy with the batches queued ahead of the query (it answers once it gets there)
            busy = not found and now - asked >= 0.8 * RECEIPT_QUERY_S
            behind = [r for r in found if r.get("next_seq", 0) <= last or r.get("missing", 0)]
            if not behind and not busy:
                return True
            held = sum(int(r.get("next_seq", 0)) for r in found)
            if busy:  # still working through what came before the query: not a stall
                stall_end, was_busy = end, True
            elif held > progress or was_busy:
                if progress >= 0 or was_busy:
                    stall_end = min(end, now + wait)
                progress, was_busy = max(progress, held), False
            if now >= stall_end:
                log.warning("%s: after %.1f s a receiver still lacks observer batches (last seq %d): %s",
                            self.producer, now - start, last, behind or "it does not answer in time")
                return False
            time.sleep(0.05)


def split_batch(msgs: list, frames: list, limit: int) -> list[tuple[list, list]]:
    """``(messages, frames)`` parts of one flush, each about ``limit`` bytes at most once encoded
    (a single larger observation gets a part of its own), in order: messages first, then frames.

    Normally the whole flush is one part (a 20 ms batch of the master at 1 kHz is about 40 KB);
    after a loop stall it can be twice that, and Zenoh fragments a message above its 64 KiB
    transport batch: a fragmented message dropped in part is lost whole.
    """
    m_sizes = [len(m[0]) + len(m[2]) + 16 for m in msgs]  # topic, payload, framing
    f_sizes = [len(f[0]) + len(f[5]) + 40 for f in frames]  # site, data, the fixed fields
    if sum(m_sizes) + sum(f_sizes) <= limit:
        return [(msgs, frames)]
    parts: list[tuple[list, list]] = []
    part_m: list = []
    part_f: list = []
    size = 0
    for m, n in zip(msgs, m_sizes, strict=True):
        if part_m and size + n > limit:
            parts.append((part_m, []))
            part_m, size = [], 0
        part_m.append(m)
        size += n
    for f, n in zip(frames, f_sizes, strict=True):
        if (part_m or part_f) and size + n > limit:
            parts.append((part_m, part_f))
            part_m, part_f, size = [], [], 0
        part_f.append(f)
        size += n
    parts.append((part_m, part_f))
    return parts


def statement(last_seq: int, totals: dict[str, int], overflow: int = 0) -> bytes:
    """A closing producer's account of its stream: its last batch's sequence number and its
    final count of messages per channel (what a receiver compares with what it holds)."""
    return json.dumps({"last_seq": last_seq, "totals": totals, "overflow": overflow}).encode()


def receipt(next_seq: int, missing: int) -> bytes:
    """A receiver's receipt for one producer: the next batch it expects and how many it lacks."""
    return json.dumps({"next_seq": next_seq, "missing": missing}).encode()


def clock_reply(producer: str) -> Callable[[str], bytes]:
    """The payload a stream's clock queryable answers with: producer, host and wall clock."""
    host = host_id()

    def reply(_key: str) -> bytes:
        return json.dumps({"producer": producer, "host": host, "now_ns": time.time_ns()}).encode()

    return reply


def open_stream(zn: Any, producer: str, *, interval: float = FLUSH_INTERVAL_S, cache_s: float = CACHE_S,
                enabled: bool = True) -> ObserverStream:
    """An :class:`ObserverStream` publishing on ``zn`` (a :class:`hil.transport.ZenohNode`).

    Declares the advanced batch publisher with a cache of ``cache_s`` seconds of batches and the
    clock queryable; both are undeclared with the session.
    """
    if not enabled:
        return ObserverStream(producer, None, interval=interval)
    samples = max(16, int(round(cache_s / interval)))
    pub = zn.batch_publisher(f"{OBSERVE_PREFIX}/{producer}", cache_samples=samples)
    zn.queryable(f"{CLOCK_PREFIX}/{producer}", clock_reply(producer))

    def receipts(said: bytes) -> list[bytes]:
        return [payload for _, payload in zn.query(f"{RECEIPT_PREFIX}/{producer}", timeout=RECEIPT_QUERY_S,
                                                    payload=said)]

    stream = ObserverStream(producer, pub.put, interval=interval, receipts=receipts)
    # the first two puts of an advanced publisher cost milliseconds (measured: the second one
    # about 8 ms): here, not in a control tick
    stream.flush(force=True)
    stream.flush(force=True)
    return stream


def subscribe_observed(zn: Any, callbacks: dict[str, Callable[[str, bytes, int], None]],
                       producer: str = "*") -> Any:
    """Follow observed channels live: ``callbacks[topic](topic, payload, log_ns)`` for every
    message of those topics in the batches of ``producer`` (``*``: every process).

    A plain subscription (no recovery): what a live view or a test needs. A batch that does not
    decode is logged and skipped.
    """
    from hil.errors import DecodeError
    from hil.messages import decode_batch

    def on_batch(suffix: str, payload: bytes, _recv_ns: int) -> None:
        try:
            batch = decode_batch(payload)
        except DecodeError as exc:
            log.warning("%s: skipped a malformed observer batch: %s", suffix, exc)
            return
        for topic, log_ns, data in batch.messages:
            cb = callbacks.get(topic)
            if cb is not None:
                cb(topic, data, log_ns)

    return zn.subscribe(f"{OBSERVE_PREFIX}/{producer}", on_batch)


class NullObserver:
    """An observer stream that keeps nothing (a node before :meth:`hil.node.Node.run` opens its own)."""

    def message(self, topic: str, log_ns: int, payload: bytes) -> None:
        pass

    def frame(self, site: str, log_ns: int, msg: Any) -> None:
        pass

    def flush(self, now_ns: int | None = None, *, force: bool = False) -> bool:
        return False
