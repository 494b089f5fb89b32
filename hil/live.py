"""The live view: the running rig over the Foxglove WebSocket protocol, off the control path.

``hil live`` (and ``hil run --live``) follows the stack as the recorder does -- the observer
batches every process publishes on ``<rig>/observe/<producer>`` (:mod:`hil.observe`): telemetry,
the link samples as the relay and the receivers saw them, the relay's ground truth, loop timing
and both sites' CAN frames -- and serves them to Foxglove (or any client of the protocol
``foxglove.websocket.v1``) through the WebSocket server of the ``foxglove-sdk`` package, which is
written in Rust. Channel names, schemas (``hil.<Type>``, ``jsonschema``) and message encoding
(``json``) are the recording's, so a Foxglove layout made for a recording shows a live run.

What a person watches is tens of frames a second, not the loop's thousand samples: every channel
is decimated to at most ``max_hz`` messages a second (50 by default) by the producer's log time,
before anything is validated or decoded, so the Python work per message that is not served is
one dictionary look-up and a comparison.

Off the control path, by construction:

* it subscribes to no control key and to no plain key (their publishers use congestion control
  BLOCK): only the batches, whose publishers use DROP at the lowest priority, so a live view that
  stalls delays nobody;
* the subscription is a plain one (it fetches nothing from the producers' caches, which would
  arrive as bursts) into a bounded ring that Zenoh fills on its own threads without the GIL; the
  live view wakes ``1 / poll_interval`` times a second (25) to drain it, whatever the loop rate,
  and when it falls behind the ring drops the oldest batches;
* it answers no receipt query (``<rig>/recorded/<producer>``), so a stopping process never waits
  for it;
* it runs with the normal scheduler, and the Foxglove server drops what a slow client cannot take.

So it may lose and lag, and says so: what it missed is counted exactly from the batches'
sequence numbers and the producers' running totals (:class:`hil.observed.ProducerState`), with
its lag behind the producers and its own CPU use, in its log (an episode of falling behind is
logged once) and in the summary it writes at the end (:meth:`LiveView.summary`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from hil.errors import DecodeError, TransportError
from hil.messages import (
    CHANNELS,
    FRAME_ERROR,
    FRAME_EXTENDED,
    FRAME_FD,
    FRAME_REMOTE,
    OBSERVE_PREFIX,
    CanFrame,
    decode_batch,
    decoder,
    encode,
    schema_bytes,
    schema_name,
)
from hil.observe import host_id
from hil.observed import ProducerState, summarize
from hil.transport import StopFlag, ZenohNode, ZenohOptions

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765
DEFAULT_MAX_HZ = 50.0
POLL_INTERVAL_S = 0.04  # the live view drains what arrived 25 times a second
RING_BATCHES = 1024  # batches held between two polls (about 3 s of a six-process stack) before the oldest go
LAG_LOG_NS = 250_000_000  # later than this behind a producer is logged, once per episode
STEP_BACK_NS = 1_000_000_000  # a log time this far before its channel's slot restarts the channel
MISS_LOG_S = 10.0  # missed batches are logged at most this often
LAGS_KEPT = 20_000  # lag samples kept per producer (a long-running live view stays bounded)


@dataclass
class LiveOptions:
    """What ``hil live`` serves and where (see :mod:`hil.live`)."""

    zenoh: ZenohOptions
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    max_hz: float = DEFAULT_MAX_HZ
    scenario: Any = None  # decodes the sites' CAN frames as the recorder does (without: raw frames only)
    duration: float | None = None
    summary: Path | None = None  # JSON summary written when the live view stops
    poll_interval: float = POLL_INTERVAL_S
    ring: int = RING_BATCHES


class Decimator:
    """At most ``max_hz`` messages a second per channel, chosen by their log time.

    A message passes when its log time has reached the channel's next slot; the slot then
    advances by one interval from where it was (so the average rate is ``max_hz`` whatever the
    jitter), or from the message when the channel had been silent for longer than an interval.
    A log time more than a second before the slot (a producer's clock stepped back) restarts the
    channel.

    Parameters
    ----------
    max_hz
        Messages per second per channel; positive.
    """

    def __init__(self, max_hz: float):
        if not max_hz > 0:
            raise ValueError(f"max_hz must be positive, got {max_hz}")
        self.interval_ns = int(round(1e9 / max_hz))
        self.slots: dict[str, int] = {}  # channel -> the log time its next message may have

    def take(self, key: str, log_ns: int) -> bool:
        """Whether the message of channel ``key`` logged at ``log_ns`` is served."""
        nxt = self.slots.get(key)
        step = self.interval_ns
        if nxt is not None:
            if log_ns < nxt:
                if nxt - log_ns <= STEP_BACK_NS:
                    return False
            elif log_ns - nxt < step:
                self.slots[key] = nxt + step
                return True
        self.slots[key] = log_ns + step
        return True


def can_topics(scenario: Any, site: str) -> dict[int, str]:
    """Arbitration id -> decoded channel of ``site``'s MIT-protocol frames (empty without a scenario)."""
    if scenario is None or site not in ("master", "slave"):
        return {}
    arm = scenario.master_arm if site == "master" else scenario.slave_arm
    motor, force = arm.device.motor, arm.device.force_sensor
    return {motor.can_id: f"can/{site}/motor_command", motor.reply_id: f"can/{site}/motor_reply",
            force.can_id: f"can/{site}/force"}


class LiveView:
    """Owns the Foxglove WebSocket server, the Zenoh subscription and the drain thread (a context manager).

    :meth:`handle_batch` does the work of one batch and can be driven without Zenoh or a server
    (``sink`` replaces the Foxglove channels: ``sink(topic, payload, log_ns)``).
    """

    def __init__(self, opts: LiveOptions, *, sink: Any = None):
        self.opts = opts
        self.decimator = Decimator(opts.max_hz)
        self.host = host_id()
        self.producers: dict[str, ProducerState] = {}
        self.served: dict[str, int] = {}
        self.malformed: dict[str, int] = {}
        self.malformed_batches = 0
        self.polls = 0
        self.subscriptions = 0
        self._next_miss_log = 0.0
        self._port = opts.port
        self._sink = sink
        self._channels: dict[str, Any] = {}
        self._validators = {topic: decoder(t) for topic, t in CHANNELS.items()}
        self._can_topics = {site: can_topics(opts.scenario, site) for site in ("master", "slave")}
        self._can_decode: dict[str, Any] = {}
        self._raw_topics: dict[str, str] = {}
        self._context: Any = None
        self._server: Any = None
        self._zn: ZenohNode | None = None
        self._sub: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self._cpu0 = time.process_time()
        self._wall0 = time.monotonic()
        self.started_ns = time.time_ns()

    # --- serving ------------------------------------------------------------------------------

    def _channel(self, topic: str) -> Any:
        import foxglove

        type_ = CHANNELS.get(topic)
        if type_ is not None:
            schema = foxglove.Schema(name=schema_name(type_), encoding="jsonschema", data=schema_bytes(type_))
            ch = foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._context)
        else:  # a key without a registered schema: schemaless JSON, as the recorder keeps it
            ch = foxglove.Channel(topic, message_encoding="json", context=self._context)
        self._channels[topic] = ch
        return ch

    def _watched(self, topic: str) -> bool:
        """Whether a client subscribes to ``topic`` (what nobody watches is neither validated nor
        encoded). A key without a registered schema gets its channel at its first message."""
        if self._sink is not None:
            return True
        ch = self._channels.get(topic) or self._channel(topic)
        return ch.has_sinks()

    def _serve(self, topic: str, payload: bytes, log_ns: int) -> None:
        self.served[topic] = self.served.get(topic, 0) + 1
        if self._sink is not None:
            self._sink(topic, payload, log_ns)
            return
        # the WebSocket protocol carries one time per message: the log time, as the recording's
        self._channels[topic].log(payload, log_time=log_ns)

    def _message(self, topic: str, log_ns: int, payload: bytes) -> None:
        if not self._watched(topic):
            return
        validate = self._validators.get(topic)
        if validate is not None:  # a key without a registered schema goes as it came (schemaless JSON)
            try:
                validate.decode(payload)
            except (msgspec.ValidationError, msgspec.DecodeError):
                self.malformed[topic] = self.malformed.get(topic, 0) + 1
                return
        self._serve(topic, payload, log_ns)

    def _frame_due(self, site: str, fid: int, log_ns: int, raw_topic: str) -> bool:
        """Whether the frame may be served on its raw channel or its decoded one (one look-up each)."""
        slots = self.decimator.slots
        nxt = slots.get(raw_topic)
        if nxt is None or not 0 < nxt - log_ns <= STEP_BACK_NS:
            return True
        topic = self._can_topics.get(site, {}).get(fid)
        if topic is None:
            return False
        nxt = slots.get(topic)
        return nxt is None or not 0 < nxt - log_ns <= STEP_BACK_NS

    def _frame(self, site: str, log_ns: int, stamp: int, fid: int, flags: int, data: bytes, raw_topic: str) -> None:
        take = self.decimator.take
        stamp = max(0, stamp)
        if take(raw_topic, log_ns) and self._watched(raw_topic):
            raw = CanFrame(stamp_ns=stamp, arbitration_id=fid, is_extended_id=bool(flags & FRAME_EXTENDED),
                           dlc=len(data), data=data.hex(), is_error_frame=bool(flags & FRAME_ERROR))
            self._serve(raw_topic, encode(raw), log_ns)
        if flags & (FRAME_ERROR | FRAME_EXTENDED | FRAME_FD | FRAME_REMOTE):
            return
        topic = self._can_topics.get(site, {}).get(fid)
        if topic is None or not take(topic, log_ns) or not self._watched(topic):
            return
        decode = self._can_decode.get(site)
        if decode is None:
            from hil.recorder import can_decoder

            decode = self._can_decode[site] = can_decoder(self.opts.scenario, site)
        decoded = decode(fid, data, stamp) if decode is not None else None
        if decoded is not None:
            self._serve(decoded[0], encode(decoded[1]), log_ns)

    def handle_batch(self, payload: bytes, recv_ns: int) -> None:
        """Account one observer batch and serve what the decimator lets through."""
        try:
            batch = decode_batch(payload)
        except DecodeError as exc:
            self.malformed_batches += 1
            if self.malformed_batches in (1, 10, 100) or self.malformed_batches % 1000 == 0:
                log.warning("skipped a malformed observer batch (%d so far): %s", self.malformed_batches, exc)
            return
        st = self.producers.get(batch.producer)
        if st is None:
            st = self.producers[batch.producer] = ProducerState.first(batch)
            log.info("observer batches from %s", batch.producer)
        missed = st.missed_batches
        lag = st.accept(batch, recv_ns)
        if len(st.lags) > LAGS_KEPT:
            del st.lags[:LAGS_KEPT // 2]
        # the hot loop (some 15 000 messages and frames a second at 1 kHz): most messages fall
        # inside their channel's current slot, which one look-up tells before any call
        received, slots, take, message = st.received, self.decimator.slots, self.decimator.take, self._message
        for topic, log_ns, data in batch.messages:
            received[topic] = received.get(topic, 0) + 1
            nxt = slots.get(topic)
            if nxt is not None and 0 < nxt - log_ns <= STEP_BACK_NS:
                continue
            if take(topic, log_ns):
                message(topic, log_ns, data)
        raw_topics = self._raw_topics
        for frame in batch.frames:
            site, log_ns = frame[0], frame[1]
            raw_topic = raw_topics.get(site) or raw_topics.setdefault(site, f"can/{site}/raw")
            received[raw_topic] = received.get(raw_topic, 0) + 1
            if self._frame_due(site, frame[3], log_ns, raw_topic):
                self._frame(*frame, raw_topic)
        if st.missed_batches > missed and time.monotonic() >= self._next_miss_log:
            self._next_miss_log = time.monotonic() + MISS_LOG_S
            log.warning("live view missed observer batches of %s (%d so far; a live view recovers nothing)",
                        batch.producer, st.missed_batches)
        st.log_lag(log, "live view", batch.producer, batch.seq, lag, LAG_LOG_NS, logging.WARNING)

    # --- the drain thread ---------------------------------------------------------------------

    def poll(self) -> int:
        """Drain the subscription's ring once; the number of batches handled."""
        sub = self._sub
        n = 0
        if sub is None:
            return 0
        while (sample := sub.try_recv()) is not None:
            try:
                self.handle_batch(sample.payload.to_bytes(), time.time_ns())
            except Exception:  # one bad batch must not end the live view
                log.exception("serving an observer batch failed")
            n += 1
        self.polls += 1
        return n

    def _drain_loop(self) -> None:
        while not self._stop.wait(self.opts.poll_interval):
            self.poll()

    # --- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        import zenoh

        import foxglove

        self._context = foxglove.Context()
        # Every registered channel exists before the server does, so a client finds them all in
        # the advertisement it gets on connecting. Created while a client subscribes to others,
        # a channel sometimes never gets the client's sink although the client was told it
        # subscribed (foxglove-sdk 0.30.3: about 1 channel in 1 500 created in bursts of 10;
        # a run creates some 20 in one burst at t0), and that channel stays blank all run.
        for topic in CHANNELS:
            self._channel(topic)
        view = self

        class Listener:  # foxglove.websocket.ServerListener: counts what clients subscribe to
            def on_subscribe(self, client: Any, channel: Any) -> None:
                view.subscriptions += 1

            def on_unsubscribe(self, client: Any, channel: Any) -> None:
                pass

        try:
            self._server = foxglove.start_server(name=f"hil {self.opts.zenoh.rig}", host=self.opts.host,
                                                 port=self.opts.port, context=self._context,
                                                 server_listener=Listener())
        except Exception as exc:  # the SDK raises its own error type with the OS's message
            raise TransportError(f"cannot serve the live view on ws://{self.opts.host}:{self.opts.port}: "
                                 f"{exc}") from None
        self._port = self._server.port
        self._zn = ZenohNode(self.opts.zenoh, "live")
        self._sub = self._zn.ring_subscriber(f"{OBSERVE_PREFIX}/*", zenoh.handlers.RingChannel(self.opts.ring))
        self._thread = threading.Thread(target=self._drain_loop, name="live-drain", daemon=True)
        self._thread.start()
        self._zn.declare_alive()
        log.info("live view of %s/%s/* on ws://%s:%d (Foxglove: Open connection -> Foxglove WebSocket), "
                 "at most %g messages/s per channel", self.opts.zenoh.rig, OBSERVE_PREFIX, self.opts.host,
                 self.port, self.opts.max_hz)

    @property
    def port(self) -> int:
        """The port the server listens on (the chosen one for ``port=0``)."""
        return self._port

    def summary(self) -> dict[str, Any]:
        """What the live view served, lost and lagged, and its CPU use (the summary it writes)."""
        obs = summarize(self.producers, self.host, {}, malformed_batches=self.malformed_batches, zenoh_misses=0)
        received: dict[str, int] = {}
        for st in self.producers.values():
            for topic, n in st.received.items():
                received[topic] = received.get(topic, 0) + n
        wall = time.monotonic() - self._wall0
        cpu = time.process_time() - self._cpu0
        served = sum(self.served.values())
        return {
            "url": f"ws://{self.opts.host}:{self.port}", "max_hz": self.opts.max_hz,
            "received_messages": sum(received.values()), "served_messages": served,
            "malformed": dict(self.malformed), "subscriptions": self.subscriptions,
            # a decoded CAN channel is served from its bus's raw frames: it receives nothing itself
            "channels": {t: {"received": received[t], "served": self.served.get(t, 0)} if t in received
                         else {"decoded_from": t.rsplit("/", 1)[0] + "/raw", "served": self.served[t]}
                         for t in sorted(set(received) | set(self.served))},
            "lost_messages": obs["lost_messages"], "lost_by_topic": obs["lost_by_topic"],
            "missed_batches": sum(p["missed_batches"] for p in obs["producers"].values()),
            "lag_p50_ns": obs["lag_p50_ns"], "lag_p99_ns": obs["lag_p99_ns"], "lag_max_ns": obs["lag_max_ns"],
            "producers": sorted(self.producers), "polls": self.polls,
            "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
            "cpu_percent": round(100 * cpu / wall, 2) if wall > 0 else None,
        }

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self._zn is not None:
            self._zn.close()
        if self._server is not None:
            try:
                self._server.stop()
            except Exception:
                log.debug("stopping the WebSocket server failed", exc_info=True)
        s = self.summary()
        if self.opts.summary is not None:
            try:
                self.opts.summary.write_text(json.dumps(s, indent=1) + "\n")
            except OSError as exc:
                log.warning("cannot write the live view's summary %s: %s", self.opts.summary, exc)
        log.info("live view finished: served %d of %d messages (at most %g/s per channel) on %d channels, "
                 "%d subscription(s); lost %d messages in %d missed batches (a live view recovers nothing); "
                 "lag p50 %.1f ms, p99 %.1f ms; cpu %.1f %% of a core", s["served_messages"],
                 s["received_messages"], s["max_hz"], len(self.served), s["subscriptions"], s["lost_messages"],
                 s["missed_batches"], s["lag_p50_ns"] / 1e6, s["lag_p99_ns"] / 1e6, s["cpu_percent"] or 0.0)

    def __enter__(self) -> LiveView:
        try:
            self.start()
        except BaseException:  # a session that cannot be opened: the server goes again
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(opts: LiveOptions, stop: StopFlag) -> int:
    """Serve the live view until ``stop`` (or ``opts.duration``); the exit status (0).

    It runs with the normal scheduler: it is an observer, nothing waits for it, and it must
    never take CPU from the SCHED_FIFO control loops.
    """
    deadline = time.monotonic() + opts.duration if opts.duration is not None else None
    with LiveView(opts):
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.2)
    return 0
