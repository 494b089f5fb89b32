"""The relay: a userspace ``tc netem`` between ``link/*/tx`` and ``link/*/rx``.

Every packet the master publishes on ``<rig>/link/m2s/tx`` is given a fate by the forward
profile's :class:`~hil.netem.NetemSampler` and republished, byte for byte, on
``<rig>/link/m2s/rx`` at ``t_in + delay`` (the backward direction likewise on ``link/s2m/*``).
Loss, duplication, corruption, reordering, rate, schedules and trace replay all come from the
sampler; the relay only executes the fates on time. For every packet and every delivered copy
it records one :class:`~hil.messages.RelayEvent` (channel ``relay/events``: the ground truth the
recorder stores and ``hil sim --delays-from`` replays) in its observer batches; with
``live_events`` (the ``oracle`` estimator reads them live) each is also put on its own.

Timing
------
``t_in`` is the relay's receive clock (``time.time_ns()`` when Zenoh hands the sample over),
``t_out`` the clock just before the copy is handed to Zenoh's ``put``; the *applied-delay
error* of a copy is ``t_out - t_in - delay_ns``. A copy that is already due on arrival (zero
delay, or netem's reorder "send at once") is published directly on Zenoh's receive thread;
every other copy goes into one heap shared by both directions, served by one scheduler thread
that sleeps (on a condition variable, with the thread's timer slack set to 1 ns) until
``spin_ns`` before the earliest due time (``hil relay --spin-us``, default 0: until the due time
itself) and busy-waits the rest (releasing the GIL with ``time.sleep(0)`` until the last 30 us,
so that Zenoh's receive threads are not held up). An event joins the observer stream when its
copy is sent (an append; the batch is put right after a copy when one is due). Only live events
are deferred: they are put one at a time when the next due time is more than
``spin_ns + 150 us`` away (or when more than 256 are pending), so that two packets due at the
same instant (master and slave tick together) are not separated by an event's ``put``.

Statistics (applied-delay error per direction, ``put`` duration, counts) are published about
once per second on ``<rig>/relay/timing`` as :class:`~hil.messages.LoopTiming` (one message
per direction, ``node`` = ``relay/m2s`` or ``relay/s2m``; see :meth:`Relay.timing` for how
the fields are used) and summarised at exit.
"""

from __future__ import annotations

import ctypes
import heapq
import logging
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec

from hil.messages import LoopTiming, MasterSample, ReceiverStats, RelayEvent, RunStart, SlaveSample, encode
from hil.messages import decoder as message_decoder

log = logging.getLogger(__name__)

DIRECTIONS = ("m2s", "s2m")
MESSAGE_TYPES = {"m2s": MasterSample, "s2m": SlaveSample}
SPIN_NS = 200_000  # sleep until this close to the due time, then spin
HARD_SPIN_NS = 30_000  # the last part of the spin keeps the GIL (before: time.sleep(0) in the loop)
EVENT_SLOT_NS = (
    150_000  # publish a pending event only if the next due time is this much beyond the spin
)
EVENT_MAX_PENDING = 256  # ... or when this many are pending (packets back to back)
LATE_NS = 1_000_000  # a copy published this much later than due counts as late
TRUTH_KEEP = 50_000  # master samples (50 s at 1 kHz) whose delays the s2m events' round trip may need
HIST_BIN_NS = 1_000  # cumulative error histogram: 1 us bins ...
HIST_BINS = 100_000  # ... up to 100 ms (beyond: the last bin; the exact max is kept)
_PR_SET_TIMERSLACK = 29
# the scheduler thread runs this many SCHED_FIFO levels above the process (the nodes' level): a
# copy that is due preempts a node's tick instead of waiting for a CPU behind it
SCHEDULER_BOOST = 10


Publish = Callable[[str, bytes], None]  # (direction, payload)
Emit = Callable[[bytes], None]  # an encoded RelayEvent


def set_timer_slack(ns: int = 1) -> bool:
    """Set the calling thread's timer slack (Linux ``prctl``); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def boost_thread(levels: int) -> int | None:
    """Raise the calling thread's SCHED_FIFO priority by ``levels`` (when it is SCHED_FIFO and
    permitted); returns the new priority, or None."""
    import os

    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return None
        prio = min(os.sched_get_priority_max(os.SCHED_FIFO), os.sched_getparam(0).sched_priority + levels)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return prio
    except (AttributeError, OSError):
        return None


def corrupt_payload(
    payload: bytes, rng: random.Random, still_valid: Callable[[bytes], bool] | None = None
) -> bytes:
    """Flip one bit of ``payload``, as netem's ``corrupt`` does.

    The byte and bit are drawn from ``rng``. When ``still_valid`` is given (the payload was a
    valid message) and a flip happens to leave a valid message (a digit changed into another
    digit), up to seven other positions are tried, then a bit of the first byte is flipped:
    the opening ``{`` of a JSON object never survives a bit flip. A corrupted copy therefore
    always reaches its receiver as a malformed message, which it counts and discards -- the
    behaviour the reference simulator assumes.
    """
    if not payload:
        return payload
    buf = bytearray(payload)
    n = len(buf)
    for _ in range(8):
        i, bit = rng.randrange(n), 1 << rng.randrange(8)
        buf[i] ^= bit
        out = bytes(buf)
        if still_valid is None or not still_valid(out):
            return out
        buf[i] ^= bit
    buf[0] ^= 1 << rng.randrange(8)
    return bytes(buf)


@dataclass
class ErrorHistogram:
    """Cumulative applied-delay errors: 1 us bins, exact count, min, max and sum."""

    bins: list[int] = field(default_factory=lambda: [0] * (HIST_BINS + 1))
    count: int = 0
    total: int = 0
    min: int = 0
    max: int = 0

    def add(self, err: int) -> None:
        if not self.count or err > self.max:
            self.max = err
        if not self.count or err < self.min:
            self.min = err
        self.count += 1
        self.total += err
        i = err // HIST_BIN_NS
        self.bins[0 if i < 0 else HIST_BINS if i > HIST_BINS else i] += 1

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0-100) in ns, to the bin (upper edge; the max at the top)."""
        if not self.count:
            return 0.0
        rank = max(1, int(round(q / 100.0 * self.count + 0.5 - 1e-9))) if q < 100 else self.count
        acc = 0
        for i, c in enumerate(self.bins):
            acc += c
            if acc >= rank:
                return (
                    float(min((i + 1) * HIST_BIN_NS, self.max))
                    if i < HIST_BINS
                    else float(self.max)
                )
        return float(self.max)

    def summary(self) -> dict[str, float]:
        return {
            "count": self.count,
            "mean_ns": self.total / self.count if self.count else 0.0,
            "p50_ns": self.percentile(50),
            "p99_ns": self.percentile(99),
            "p999_ns": self.percentile(99.9),
            "max_ns": float(self.max),
            "min_ns": float(self.min),
        }


def _pct(sorted_vals: list[int], q: float) -> float:
    """Nearest-rank percentile of an already sorted, non-empty list."""
    k = max(0, min(len(sorted_vals) - 1, int(round(q / 100.0 * len(sorted_vals) + 0.5)) - 1))
    return float(sorted_vals[k])


class Direction:
    """One direction of the link: its sampler, counters and statistics."""

    def __init__(self, name: str, sampler: Any, corrupt_seed: int):
        self.name = name
        self.index = DIRECTIONS.index(name)
        self.tx = f"link/{name}/tx"
        self.rx = f"link/{name}/rx"
        self.sampler = sampler
        self._decode = message_decoder(MESSAGE_TYPES[name]).decode
        self.rng = random.Random(f"hil.relay:{corrupt_seed}:{name}:corrupt")
        self.lock = threading.Lock()
        self.last_t_in = 0
        # cumulative counters
        self.received = 0
        self.malformed = 0
        self.dropped = 0
        self.duplicated = 0
        self.corrupted = 0
        self.delivered = 0  # copies published
        self.late = 0
        self.hist = ErrorHistogram()
        # window since the last timing report
        self.win_errors: list[int] = []
        self.win_put: list[int] = []
        self.win_received = 0
        self.win_start = 0
        self.late_reported = 0

    def seq_of(self, payload: bytes) -> int | None:
        """The payload's sequence number, or None when it is not a valid message."""
        msg = self.message_of(payload)
        return None if msg is None else msg.seq

    def message_of(self, payload: bytes) -> Any:
        """The decoded payload, or None when it is not a valid message."""
        try:
            return self._decode(payload)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return None

    def valid(self, payload: bytes) -> bool:
        return self.seq_of(payload) is not None


class Relay:
    """Execute per-packet netem fates between ``link/*/tx`` and ``link/*/rx``.

    Parameters
    ----------
    forward, backward
        The samplers of the two directions (``send(t_in_ns, size) -> PacketFate``).
    publish
        ``publish(direction, payload)``: send a copy on the direction's ``rx`` key.
    emit
        ``emit(encoded_event)``: publish one encoded :class:`~hil.messages.RelayEvent` on its
        own (live events, for the ``oracle`` estimator); ``None``: events go to the observer only.
    spin_ns
        Busy-wait window before a due time.
    late_ns
        A copy published more than this after its due time is counted as late.
    corrupt_seed
        Seed of the bit positions chosen for corrupted copies.
    clock
        Wall clock in ns (``time.time_ns``), the clock of ``t_in``/``t_out``.
    observer
        A :class:`hil.observe.ObserverStream`: every received ``link/*/tx`` payload (logged at
        ``t_in``) and every event (logged at ``t_out``, or ``t_in`` when dropped) is appended to
        it, and it is flushed right after a copy is sent, in the same wake-up.
    """

    def __init__(
        self,
        forward: Any,
        backward: Any,
        publish: Publish,
        emit: Emit | None = None,
        *,
        spin_ns: int = SPIN_NS,
        late_ns: int = LATE_NS,
        corrupt_seed: int = 0,
        clock: Callable[[], int] = time.time_ns,
        realtime_note: str = "none",
        observer: Any = None,
    ):
        self.observer = observer
        self.dirs = (
            Direction("m2s", forward, corrupt_seed),
            Direction("s2m", backward, corrupt_seed + 1),
        )
        self._publish = publish
        self._emit = emit
        self.spin_ns = int(spin_ns)
        self.late_ns = int(late_ns)
        self.clock = clock
        self.realtime = realtime_note
        self._heap: list[tuple] = []
        self._order = 0
        self._cond = threading.Condition(threading.Lock())
        self._stop = False
        self._thread: threading.Thread | None = None
        self._pending: deque[RelayEvent] = deque()
        self._emit_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        # for the s2m events' true round trip: the delay assigned to each master sample (its first
        # copy that is not corrupted) and the master sample each slave sample echoes, by seq
        self._truth_lock = threading.Lock()
        self._m2s_delays: dict[int, int] = {}
        self._echoes: dict[int, int] = {}
        self.started_ns = clock()
        self.events_published = 0
        self.emit_failures = 0
        self.publish_failures = 0
        self.discarded = 0
        self.timer_slack = False
        self.boosted: int | None = None
        self.t0_ns: int | None = None  # the profiles' time zero, once set by set_t0

    def set_t0(self, t0_ns: int) -> None:
        """Put both profiles' schedules and traces on the run's clock: time zero at ``t0_ns``.

        Without it a sampler counts from its first packet, which in ``hil run`` arrives seconds
        before the scenario start (the nodes talk while the devices settle).
        """
        for d in self.dirs:
            with d.lock:
                if d.sampler.t0_ns != t0_ns and hasattr(d.sampler, "set_t0"):
                    d.sampler.set_t0(t0_ns)
        self.t0_ns = int(t0_ns)

    # -- ingress (Zenoh's thread) ----------------------------------------------------------

    def on_packet(self, direction: str, payload: bytes, recv_ns: int) -> None:
        """A packet arrived on ``link/<direction>/tx`` at ``recv_ns`` (relay clock).

        The fate is drawn first and a copy that is due at once is published before the
        payload is decoded for its ``seq`` (which only the event needs).
        """
        d = self.dirs[0] if direction == "m2s" else self.dirs[1]
        with d.lock:
            # the sampler wants non-decreasing times; two Zenoh threads could hand over
            # samples of one key out of order by a few us
            t_in = recv_ns if recv_ns > d.last_t_in else d.last_t_in
            d.last_t_in = t_in
            d.received += 1
            d.win_received += 1
            fate = d.sampler.send(t_in, len(payload))
        obs = self.observer
        if obs is not None:
            obs.message(d.tx, t_in, payload)
        if fate.dropped:
            d.dropped += 1
            seq, _ = self._parse(d, payload)
            event = RelayEvent(
                direction=d.name, seq=seq, t_in_ns=t_in, t_out_ns=None, delay_ns=0, dropped=True
            )
            self._emit_now((event,))
            return
        if len(fate.deliveries) > 1:
            d.duplicated += 1
        seq = -1  # not parsed yet
        valid = False
        inline: list[tuple] = []
        cond, heap = self._cond, self._heap
        for copy, delay_ns, corrupted in fate.deliveries:
            data = payload
            if corrupted:
                if seq < 0:
                    seq, valid = self._parse(d, payload)
                d.corrupted += 1
                data = corrupt_payload(payload, d.rng, d.valid if valid else None)
            due = t_in + delay_ns
            if delay_ns <= 0 or due <= self.clock():
                with cond:
                    now_ok = not heap or heap[0][0] > due
                if now_ok:  # due already and nothing due before it: send now
                    inline.append(
                        (due, 0, d.index, data, t_in, delay_ns, copy, copy > 0, corrupted, 0)
                    )
                    continue
            if seq < 0:
                seq, valid = self._parse(d, payload)
            with cond:
                self._order += 1
                item = (
                    due,
                    self._order,
                    d.index,
                    data,
                    t_in,
                    delay_ns,
                    copy,
                    copy > 0,
                    corrupted,
                    seq,
                )
                heapq.heappush(heap, item)
                if heap[0] is item:
                    cond.notify()
        if inline:
            events = [self._send(item) for item in inline]
            if seq < 0:
                seq, valid = self._parse(d, payload)
            for ev in events:
                ev.seq = seq
            if d.index == 0 and valid:
                self._note_m2s(seq, fate.deliveries)
            self._emit_now(events)
            if obs is not None:
                obs.flush(events[-1].t_out_ns)
        elif d.index == 0 and valid:
            self._note_m2s(seq, fate.deliveries)

    def _note_m2s(self, seq: int, deliveries: Any) -> None:
        for _, delay_ns, corrupted in deliveries:
            if not corrupted:
                with self._truth_lock:
                    table = self._m2s_delays
                    if seq not in table:
                        table[seq] = delay_ns
                        if len(table) > TRUTH_KEEP:
                            del table[next(iter(table))]
                return

    def _round_trip(self, ev: RelayEvent) -> float | None:
        """The true round trip of an s2m copy (see :class:`~hil.messages.RelayEvent`), s."""
        with self._truth_lock:
            echo = self._echoes.get(ev.seq)
            forward = self._m2s_delays.get(echo) if echo is not None else None
        return None if forward is None else (ev.delay_ns + forward) * 1e-9

    def _parse(self, d: Direction, payload: bytes) -> tuple[int, bool]:
        """``(seq, True)`` for a valid message, ``(0, False)`` (counted, logged) otherwise."""
        msg = d.message_of(payload)
        if msg is not None:
            if d.index == 1 and msg.echo_seq >= 0:
                with self._truth_lock:
                    echoes = self._echoes
                    echoes[msg.seq] = msg.echo_seq
                    if len(echoes) > TRUTH_KEEP:
                        del echoes[next(iter(echoes))]
            return msg.seq, True
        d.malformed += 1
        if d.malformed in (1, 10, 100, 1000) or d.malformed % 10000 == 0:
            log.warning(
                "%s: %d payload(s) that are not valid %s messages (relayed anyway)",
                d.tx,
                d.malformed,
                MESSAGE_TYPES[d.name].__name__,
            )
        return 0, False

    # -- egress ----------------------------------------------------------------------------

    def _send(self, item: tuple) -> RelayEvent:
        due, _, index, data, t_in, delay_ns, copy, duplicated, corrupted, seq = item
        d = self.dirs[index]
        clock = self.clock
        t_out = clock()
        try:
            self._publish(d.name, data)
        except Exception:
            self.publish_failures += 1
            log.exception("publishing on %s failed", d.rx)
        put = clock() - t_out
        err = t_out - due
        with self._stats_lock:  # the scheduler and Zenoh's thread both send
            d.delivered += 1
            d.hist.add(err)
            d.win_errors.append(err)
            d.win_put.append(put)
            if err > self.late_ns:
                d.late += 1
        return RelayEvent(
            direction=d.name,
            seq=seq,
            t_in_ns=t_in,
            t_out_ns=t_out,
            delay_ns=delay_ns,
            duplicated=duplicated,
            corrupted=corrupted,
            copy=copy,
        )

    def _emit_now(self, events: Any) -> None:
        obs, emit = self.observer, self._emit
        if obs is None and emit is None:
            return
        with self._emit_lock:
            for ev in events:
                try:
                    if ev.direction == "s2m" and not ev.dropped and not ev.corrupted:
                        ev.round_trip = self._round_trip(ev)
                    data = encode(ev)
                    if obs is not None:
                        obs.message(RelayEvent.KEY, ev.t_out_ns if ev.t_out_ns is not None else ev.t_in_ns, data)
                    if emit is not None:
                        emit(data)
                    self.events_published += 1
                except Exception:
                    self.emit_failures += 1
                    if self.emit_failures in (1, 10, 100) or self.emit_failures % 1000 == 0:
                        log.exception(
                            "publishing a relay event failed (%d so far)", self.emit_failures
                        )

    def _run(self) -> None:
        self.timer_slack = set_timer_slack(1)
        self.boosted = boost_thread(SCHEDULER_BOOST)
        clock = self.clock
        cond = self._cond
        heap = self._heap
        heappop = heapq.heappop
        spin = self.spin_ns
        slot = spin + EVENT_SLOT_NS
        sleep = time.sleep
        pending = self._pending
        obs = self.observer
        live = self._emit is not None
        while True:
            item = None
            with cond:
                if self._stop:
                    break
                now = clock()
                nxt = heap[0][0] if heap else None
                if nxt is not None and nxt - now <= spin:
                    item = heappop(heap)
            if item is not None:
                due = item[0]
                hard = due - HARD_SPIN_NS
                while clock() < hard:
                    sleep(0)  # releases the GIL: Zenoh's threads can hand over packets meanwhile
                    if heap and heap[0][0] < due:  # one that arrived meanwhile is due earlier
                        with cond:
                            heapq.heappush(heap, item)
                        item = None
                        break
                if item is None:
                    continue
                while clock() < due:
                    pass
                ev = self._send(item)
                if not live:  # an append to the observer stream: nothing to defer
                    self._emit_now((ev,))
                    if obs is not None and obs.due(ev.t_out_ns):
                        obs.flush(ev.t_out_ns)
                    continue
                pending.append(ev)
                if obs is not None and obs.due(ev.t_out_ns):
                    # the batch leaves in this wake-up, right after the copy, with every
                    # event still pending
                    self._emit_now(list(pending))
                    pending.clear()
                    obs.flush(ev.t_out_ns)
                continue
            # nothing due within the spin window: publish one event if there is time for it
            if pending and (nxt is None or nxt - now > slot or len(pending) > EVENT_MAX_PENDING):
                self._emit_now((pending.popleft(),))
                continue
            with cond:
                if self._stop:
                    break
                if heap:
                    timeout = (heap[0][0] - clock() - spin) * 1e-9
                    if timeout <= 0:
                        continue  # an earlier packet arrived while the lock was released
                else:
                    timeout = 0.5
                cond.wait(min(timeout, 0.5))
        while pending:
            self._emit_now((pending.popleft(),))

    # -- control ---------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="relay-scheduler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the scheduler; queued packets are discarded (``tc qdisc del`` drops them too)."""
        with self._cond:
            self._stop = True
            self.discarded = len(self._heap)
            self._heap.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    @property
    def queued(self) -> int:
        return len(self._heap)

    # -- statistics ------------------------------------------------------------------------

    def timing(self, stamp_ns: int | None = None) -> list[LoopTiming]:
        """One :class:`LoopTiming` per direction for the window since the previous call.

        Fields as the relay uses them: ``rate_hz`` packets received per second in the window;
        ``ticks`` packets received since start; ``window_ticks`` copies published in the
        window; ``period_mean/p50/p99/max_ns`` the applied-delay error ``t_out - t_in -
        delay_ns`` of those copies; ``lateness_p99_ns`` the same p99; ``overruns`` copies later
        than the late threshold since start (``overruns_window`` in the window);
        ``compute_p99_ns`` the p99 duration of Zenoh's ``put`` of a copy; ``rx`` counts
        ``received``, ``accepted`` (valid messages), ``malformed`` (relayed anyway),
        ``duplicate`` (netem duplicates made) and, in ``stale_events``, dropped packets.
        """
        now = self.clock() if stamp_ns is None else stamp_ns
        out = []
        for d in self.dirs:
            with self._stats_lock:
                errors, d.win_errors = d.win_errors, []
                puts, d.win_put = d.win_put, []
            with d.lock:
                received, d.win_received = d.win_received, 0
            elapsed = max(1, now - (d.win_start or self.started_ns))
            d.win_start = now
            errors.sort()
            puts.sort()
            e = errors or [0]
            late_window = d.late - d.late_reported
            d.late_reported = d.late
            out.append(
                LoopTiming(
                    stamp_ns=now,
                    node=f"relay/{d.name}",
                    rate_hz=received * 1e9 / elapsed,
                    ticks=d.received,
                    window_ticks=len(errors),
                    period_mean_ns=float(sum(e) / len(e)),
                    period_p50_ns=_pct(e, 50),
                    period_p99_ns=_pct(e, 99),
                    period_max_ns=float(e[-1]),
                    lateness_p99_ns=_pct(e, 99),
                    overruns=d.late,
                    overruns_window=late_window,
                    compute_p99_ns=_pct(puts, 99) if puts else 0.0,
                    realtime=self.realtime,
                    rx=ReceiverStats(
                        received=d.received,
                        accepted=d.received - d.malformed,
                        duplicate=d.duplicated,
                        malformed=d.malformed,
                        stale_events=d.dropped,
                    ),
                )
            )
        return out

    def summary(self) -> dict[str, Any]:
        """Cumulative counts and applied-delay error statistics per direction."""
        out: dict[str, Any] = {}
        for d in self.dirs:
            out[d.name] = {
                "received": d.received,
                "malformed": d.malformed,
                "dropped": d.dropped,
                "duplicated": d.duplicated,
                "corrupted": d.corrupted,
                "delivered": d.delivered,
                "late": d.late,
                "error": d.hist.summary(),
            }
        out["events_published"] = self.events_published
        out["event_failures"] = self.emit_failures
        return out


def format_summary(summary: dict[str, Any]) -> str:
    lines = []
    for name in DIRECTIONS:
        s = summary[name]
        e = s["error"]
        lines.append(
            f"{name}: {s['received']} in, {s['delivered']} out, {s['dropped']} dropped, "
            f"{s['duplicated']} duplicated, {s['corrupted']} corrupted, "
            f"{s['malformed']} malformed; "
            f"applied-delay error p50 {e['p50_ns'] / 1e3:.0f} us, p99 {e['p99_ns'] / 1e3:.0f} us, "
            f"p99.9 {e['p999_ns'] / 1e3:.0f} us, max {e['max_ns'] / 1e3:.0f} us, "
            f"{s['late']} late"
        )
    lines.append(
        f"events published: {summary['events_published']} ({summary['event_failures']} failed)"
    )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Profiles and seeds
# ---------------------------------------------------------------------------------------------


def samplers_from_profiles(forward: str, backward: str, seed: int | None = None) -> tuple[Any, Any]:
    """Samplers for two profile references (names or paths; ``hil relay --forward/--backward``).

    Without ``seed`` each sampler uses its profile's seed (or one derived from its name);
    ``seed`` overrides both: forward ``seed``, backward ``seed + 1``.
    """
    from hil.netem import NetemSampler, load_profile, resolve_profile_path

    fwd = load_profile(resolve_profile_path(forward, option="--forward"))
    bwd = load_profile(resolve_profile_path(backward, option="--backward"))
    return (
        NetemSampler(fwd, seed=seed),
        NetemSampler(bwd, seed=None if seed is None else seed + 1),
    )


def samplers_from_scenario(
    path: str, overrides: list[str] | tuple[str, ...] = (), seed: int | None = None
) -> tuple[Any, Any]:
    """The scenario's samplers, seeded exactly as the reference simulator seeds them.

    ``seed`` is the scenario seed override (``--set seed=N``), as ``hil sim --seed`` does.
    """
    from hil.scenario import load_scenario
    from hil.simulator import _netem_samplers

    overrides = list(overrides)
    if seed is not None:
        overrides.append(f"seed={seed}")
    return _netem_samplers(load_scenario(path, overrides))


def run_relay(
    node: Any,
    forward: Any,
    backward: Any,
    *,
    stop: Any,
    events: bool = True,
    live_events: bool = False,
    spin_ns: int = SPIN_NS,
    late_ns: int = LATE_NS,
    stats_interval: float = 1.0,
    realtime_note: str = "none",
    corrupt_seed: int = 0,
    on_ready: Callable[[], None] | None = None,
    t0_ns: int | None = None,
) -> dict[str, Any]:
    """Run a relay on ``node`` (a :class:`~hil.transport.ZenohNode`) until ``stop`` is set.

    Declares the rx publishers, the observer stream ``observe/relay`` (received payloads,
    events, timing; ``events=False`` leaves the events out), the tx subscribers and the
    liveliness token ``relay``; with ``live_events`` every event is also published on its own on
    ``relay/events`` (for the ``oracle`` estimator: two Zenoh messages per tick). Timing goes
    out every ``stats_interval`` s; returns the summary. The profiles' time zero is ``t0_ns``
    when given, else the ``t0_ns`` of the first ``run/start`` the launcher or conductor
    publishes, else the first packet's arrival.
    """
    from hil.observe import open_stream

    pubs = {name: node.publisher(f"link/{name}/rx", control=True) for name in DIRECTIONS}
    pub_m2s, pub_s2m = pubs["m2s"].put, pubs["s2m"].put

    def publish(direction: str, payload: bytes) -> None:
        (pub_m2s if direction == "m2s" else pub_s2m)(payload)

    emit = node.publisher(RelayEvent.KEY, control=False).put if live_events else None
    obs = open_stream(node, "relay")
    relay = Relay(
        forward,
        backward,
        publish,
        emit,
        spin_ns=spin_ns,
        late_ns=late_ns,
        corrupt_seed=corrupt_seed,
        realtime_note=realtime_note,
        observer=obs,
    )
    if not events:
        relay._emit_now = lambda _events: None  # measurement only: no ground truth at all
    if t0_ns is not None:
        relay.set_t0(t0_ns)
    else:
        decode_start = message_decoder(RunStart).decode

        def on_start(_suffix: str, payload: bytes, _recv_ns: int) -> None:
            try:
                start = decode_start(payload)
            except Exception:
                log.warning("ignored a malformed run/start (%d bytes)", len(payload))
                return
            if relay.t0_ns is None:
                relay.set_t0(start.t0_ns)
                log.info("profile time zero: the run's start t0 = %d ns (run/start)", start.t0_ns)
            elif start.t0_ns != relay.t0_ns:
                log.warning("ignored a run/start with another t0 (%d ns, keeping %d ns)", start.t0_ns,
                            relay.t0_ns)

        node.subscribe("run/start", on_start)
    relay.start()
    for d in relay.dirs:
        node.subscribe(
            d.tx, lambda _suffix, payload, recv_ns, _n=d.name: relay.on_packet(_n, payload, recv_ns)
        )
    node.declare_alive("relay")
    log.info(
        "relaying %s -> %s (%s) and %s -> %s (%s)",
        node.key("link/m2s/tx"),
        node.key("link/m2s/rx"),
        forward.profile.name,
        node.key("link/s2m/tx"),
        node.key("link/s2m/rx"),
        backward.profile.name,
    )
    if not relay.timer_slack:
        time.sleep(0.01)  # let the scheduler thread start and set its timer slack
    if on_ready is not None:
        on_ready()
    try:
        while not stop.wait(stats_interval):
            for t in relay.timing():
                obs.message("relay/timing", t.stamp_ns, encode(t))
            if not relay.queued:  # no traffic to ride with: a batch from here (once a second)
                obs.flush()
    finally:
        relay.stop()
        for t in relay.timing():
            obs.message("relay/timing", t.stamp_ns, encode(t))
        obs.close()
    summary = relay.summary()
    summary["discarded_at_exit"] = relay.discarded
    summary["timer_slack"] = relay.timer_slack
    summary["t0_ns"] = relay.t0_ns
    summary["observer_batches"] = obs.batches
    return summary
