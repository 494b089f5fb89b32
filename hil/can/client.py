"""The node side of a site's bus: :class:`MotorClient` speaks MIT mode, reads the force sensor.

Frames are decoded either by a reader thread (``start=True``) or, as the real-time nodes do, by
:meth:`MotorClient.poll` at the start of each control tick: the frames that arrived since the
last tick are read in the tick's own wake-up, so a site's bus costs the node no thread wake-ups
of its own. The newest reply and the newest force reading are each kept as one immutable tuple,
replaced by a single reference store, so the node's loop reads them without a lock
(:attr:`MotorClient.latest_reply`, :attr:`MotorClient.latest_force`). Frames that do not decode
are counted, never raised.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, NamedTuple

from hil.can import mit
from hil.can.bus import bus_closed

log = logging.getLogger(__name__)

RECV_TIMEOUT = 0.05


class MotorState(NamedTuple):
    """The newest reply (SI); ``current`` derives from the torque field; ``count``: replies."""

    position: float
    velocity: float
    torque: float
    current: float
    temperature: float
    fault: int
    recv_ns: int
    count: int


class ForceSample(NamedTuple):
    """The newest force-sensor frame; ``count`` frames so far."""

    force: float
    seq: int
    status: int
    recv_ns: int
    count: int


class MotorClient:
    """MIT-mode host for one motor and its force sensor on ``bus``; a context manager.

    Parameters
    ----------
    bus
        An open python-can bus (the caller owns it).
    motor, force
        :class:`hil.models.devices.MotorSpec` and :class:`~hil.models.devices.ForceSensorSpec`.
    start
        Start the reader thread now (otherwise call :meth:`start`, or feed :meth:`handle`).
    on_frame
        ``on_frame(log_ns, msg)`` for every frame on the bus: each one received, and each one
        this client sends unless the bus hands a sender's own frames back (``echoes_own``):
        the site's bus as a capture sees it, for the node's observer stream.
    echoes_own
        True when the bus delivers this client's own frames to its reader (python-can's
        ``udp_multicast`` does; SocketCAN and ``virtual`` do not by default).
    """

    def __init__(self, bus: Any, motor: Any, force: Any, *, start: bool = True,
                 on_frame: Any = None, echoes_own: bool = False):
        import can

        self.bus = bus
        self.motor = motor
        self.sensor = force
        self._message = can.Message
        self._can_error = can.CanError
        self._reply: MotorState | None = None
        self._force: ForceSample | None = None
        self.frames = 0
        self.replies = 0
        self.force_frames = 0
        self.malformed = 0
        self.unknown_id = 0
        self.other_motor = 0  # replies from another motor ID on the same reply ID
        self.echoes = 0  # this client's own command frames heard back (udp_multicast)
        self.faults = 0  # replies with a non-zero fault code
        self.error_frames = 0
        self.send_errors = 0
        self.last_send_ns = 0
        self._on_frame = on_frame
        self._capture_sends = on_frame is not None and not echoes_own
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._waiting = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        if start:
            self.start()

    # --- reading -------------------------------------------------------------------------------

    @property
    def latest_reply(self) -> MotorState | None:
        """The newest reply, or ``None`` before the first."""
        return self._reply

    @property
    def latest_force(self) -> ForceSample | None:
        """The newest force reading, or ``None`` before the first."""
        return self._force

    @property
    def counters(self) -> dict[str, int]:
        return {
            k: getattr(self, k)
            for k in (
                "frames",
                "replies",
                "force_frames",
                "malformed",
                "unknown_id",
                "other_motor",
                "echoes",
                "faults",
                "error_frames",
                "send_errors",
            )
        }

    def poll(self, timeout: float = 0.0) -> int:
        """Read and decode every frame already received (waiting up to ``timeout`` for the
        first); returns how many. For a client without a reader thread."""
        bus, handle = self.bus, self.handle
        n = 0
        wait = timeout
        while True:
            try:
                msg = bus.recv(wait)
            except Exception as exc:
                if bus_closed(bus, exc):
                    return n
                if isinstance(exc, self._can_error) and not isinstance(exc.__cause__, OSError):
                    self.malformed += 1  # e.g. an undecodable udp_multicast datagram
                    wait = 0.0
                    continue
                log.warning("CAN receive failed: %s", exc)
                return n
            if msg is None:
                return n
            wait = 0.0
            n += 1
            try:
                handle(msg)
            except Exception:  # never let one frame end the loop
                self.malformed += 1
                log.exception("frame %r could not be handled", msg)

    def wait_reply(self, after: int = -1, timeout: float = 0.1) -> MotorState | None:
        """Wait for a reply with ``count > after`` (``after=-1``: any); ``None`` on timeout.

        Without a reader thread it polls the bus meanwhile.
        """
        if self._thread is None:
            end = time.monotonic() + timeout
            while True:
                r = self._reply
                if r is not None and r.count > after:
                    return r
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.poll(min(left, 0.01))
        with self._cond:
            self._waiting += 1
            try:
                ok = self._cond.wait_for(
                    lambda: (r := self._reply) is not None and r.count > after, timeout
                )
            finally:
                self._waiting -= 1
        return self._reply if ok else None

    def handle(self, msg: Any) -> None:
        """Decode one received frame (the reader thread calls this)."""
        self.frames += 1
        if self._on_frame is not None:
            self._on_frame(time.time_ns(), msg)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        fid = msg.arbitration_id
        m, s = self.motor, self.sensor
        if msg.is_extended_id:
            self.unknown_id += 1
            return
        data = msg.data
        if fid == m.reply_id:
            if msg.is_remote_frame:
                self.malformed += 1
                return
            try:
                r = mit.unpack_reply(data, m)
            except mit.FrameError:
                self.malformed += 1
                return
            if r.motor_id != m.can_id:
                self.other_motor += 1
                return
            if r.fault:
                self.faults += 1
            n = self.replies + 1
            self.replies = n
            self._reply = MotorState(
                r.position,
                r.velocity,
                r.torque,
                r.current,
                r.temperature,
                r.fault,
                time.time_ns(),
                n,
            )
            if self._waiting:
                with self._cond:
                    self._cond.notify_all()
        elif fid == s.can_id:
            if msg.is_remote_frame:
                self.malformed += 1
                return
            try:
                f = mit.unpack_force(data, s)
            except mit.FrameError:
                self.malformed += 1
                return
            n = self.force_frames + 1
            self.force_frames = n
            self._force = ForceSample(f.force, f.seq, f.status, time.time_ns(), n)
        elif fid == m.can_id:
            self.echoes += 1
        else:
            self.unknown_id += 1

    def _read(self) -> None:
        bus, handle, stop = self.bus, self.handle, self._stop
        while not stop.is_set():
            try:
                msg = bus.recv(RECV_TIMEOUT)
            except Exception as exc:
                if stop.is_set() or bus_closed(bus, exc):
                    return
                if isinstance(exc, self._can_error) and not isinstance(exc.__cause__, OSError):
                    self.malformed += 1  # e.g. an undecodable udp_multicast datagram
                    log.debug("undecodable frame: %s", exc)
                    continue
                log.warning("CAN receive failed: %s", exc)
                stop.wait(RECV_TIMEOUT)
                continue
            if msg is None:
                continue
            try:
                handle(msg)
            except Exception:  # never let one frame end the reader
                self.malformed += 1
                log.exception("frame %r could not be handled", msg)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._read, name="motor-client-can", daemon=True)
            self._thread.start()

    # --- commands ------------------------------------------------------------------------------

    def send_frame(self, data: bytes) -> bool:
        """Send 8 bytes on the motor's ID; False (counted) when the bus refuses."""
        msg = self._message(arbitration_id=self.motor.can_id, data=data, is_extended_id=False)
        try:
            with self._send_lock:
                self.last_send_ns = now = time.time_ns()
                self.bus.send(msg)
            if self._capture_sends:
                self._on_frame(now, msg)
        except (self._can_error, OSError) as exc:
            self.send_errors += 1
            log.debug("send failed: %s", exc)
            return False
        return True

    def enter_motor_mode(self) -> bool:
        return self.send_frame(mit.ENTER_MOTOR_MODE)

    def exit_motor_mode(self) -> bool:
        return self.send_frame(mit.EXIT_MOTOR_MODE)

    def set_zero(self) -> bool:
        return self.send_frame(mit.SET_ZERO)

    def command(
        self, position: float, velocity: float, kp: float, kd: float, torque: float
    ) -> bool:
        """A full MIT command (non-finite values never command torque: see :mod:`hil.can.mit`)."""
        return self.send_frame(mit.pack_command(self.motor, position, velocity, kp, kd, torque))

    def command_torque(self, torque: float) -> bool:
        """Torque feed-forward only (``p = v = kp = kd = 0``); NaN/inf sends zero torque."""
        return self.send_frame(mit.pack_torque(self.motor, torque))

    # --- lifecycle -----------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the reader thread (the bus stays open: its owner shuts it down)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> MotorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
