"""The MIT "mini cheetah" motor protocol as CubeMars AK-series drivers speak it, and a force sensor.

Pure functions on ``bytes`` (no python-can import); they run at 1-2 kHz per site, so they use
integer arithmetic on one 64-bit word and no allocation beyond the result.

Fixed-point fields (the firmware's ``math_ops.cpp``)
----------------------------------------------------
``float_to_uint(x, lo, hi, bits) = (int)((x - lo) * (2^bits - 1) / (hi - lo))`` after clamping
``x`` into ``[lo, hi]`` (as the host side's ``fminf(fmaxf(...))`` does), i.e. truncation toward
zero, *not* rounding; ``uint_to_float(u) = u * (hi - lo) / (2^bits - 1) + lo``. Position maps
onto ``[-position_max, position_max]`` (16 bit), velocity and torque onto their symmetric ranges
(12 bit), Kp onto ``[0, kp_max]`` and Kd onto ``[0, kd_max]`` (12 bit). The ranges come from the
device file's ``motor`` section (:class:`hil.models.devices.MotorSpec`). The firmware computes in
float32, this module in float64: the two can differ only for values within about 1e-7 (relative)
of a code boundary.

Two consequences worth knowing: a symmetric 12-bit field has no code for exactly 0 (code 2047
decodes to ``-X_max / 4095``, -4.4 mN m for the AK80-9's 18 N m), and truncation biases every
field by half an LSB toward ``lo`` on average.

Frames (all standard 11-bit IDs, classic CAN, DLC 8)
----------------------------------------------------
* command, host -> motor, ID ``motor.can_id``: position 16 | velocity 12 | Kp 12 | Kd 12 |
  torque feed-forward 12, big-endian bit order (byte 0 = position[15:8], ..., byte 7 =
  torque[7:0]). Exactly what ``unpack_cmd`` in ``CAN_com.cpp`` reads.
* special frames on the same ID: ``FF FF FF FF FF FF FF FC`` enter motor mode, ``...FD`` exit,
  ``...FE`` set the current position to zero. They are recognised before a frame is read as a
  command, as the firmware does.
* reply, motor -> host, ID ``motor.reply_id`` (the firmware's ``CAN_MASTER``, default 0):
  byte 0 motor ID, position 16 | velocity 12 | torque 12 (bytes 1-5, as ``pack_reply``), byte 6
  temperature (uint8, degrees C + 40), byte 7 fault code (:data:`FAULTS`), as the newer AK
  firmware sends. The 12-bit field the AK manual calls "current" is what the mini-cheetah
  firmware sends as ``i_q * K_t * gear ratio``: the output torque in N m on
  ``[-torque_max, torque_max]``. :func:`unpack_reply` returns it as ``torque`` and also derives
  the q-axis current ``torque / (torque_constant * gear_ratio)`` in A as ``current``. A 6-byte reply
  (older firmware) decodes with temperature and fault 0.
* force sensor, sensor -> host, ID ``force_sensor.can_id`` (a hil design, little-endian): bytes
  0-3 int32 force in units of :data:`FORCE_SCALE` (1e-6 N m), bytes 4-5 uint16 sequence number
  (wraps), byte 6 status bits (:data:`FORCE_OVER_RANGE`, :data:`FORCE_INVALID`), byte 7 checksum
  ``(0xA5 + sum of bytes 0-6) mod 256``.

Non-finite inputs never make a frame that commands torque: a NaN/inf torque packs as 0 N m
(code 2047); a NaN/inf position or velocity packs as 0 *and* zeroes its gain (Kp resp. Kd), a
NaN/inf gain packs as 0. (C's ``fmaxf(NaN, lo)`` would have returned ``lo``: a NaN torque would
have become full negative torque.)
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from hil.errors import DecodeError

ENTER_MOTOR_MODE = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT_MOTOR_MODE = bytes.fromhex("FFFFFFFFFFFFFFFD")
SET_ZERO = bytes.fromhex("FFFFFFFFFFFFFFFE")
SPECIAL_FRAMES = {"enter": ENTER_MOTOR_MODE, "exit": EXIT_MOTOR_MODE, "zero": SET_ZERO}
_SPECIAL_BY_LAST = {0xFC: "enter", 0xFD: "exit", 0xFE: "zero"}
_SEVEN_FF = b"\xff" * 7

TEMPERATURE_OFFSET = 40  # byte 6 = degrees C + 40 (-40 .. 215 C)

# byte 7 of a reply: the AK firmware's fault codes, plus hil's command-timeout code
FAULT_NONE = 0
FAULT_OVER_TEMPERATURE = 1
FAULT_OVER_CURRENT = 2
FAULT_OVER_VOLTAGE = 3
FAULT_UNDER_VOLTAGE = 4
FAULT_ENCODER = 5
FAULT_MOSFET_OVER_TEMPERATURE = 6
FAULT_MOTOR_STALL = 7
FAULT_COMMAND_TIMEOUT = 0x80  # hil extension: no command for motor.command_timeout in motor mode
FAULTS = {
    FAULT_NONE: "none",
    FAULT_OVER_TEMPERATURE: "motor over-temperature",
    FAULT_OVER_CURRENT: "over-current",
    FAULT_OVER_VOLTAGE: "over-voltage",
    FAULT_UNDER_VOLTAGE: "under-voltage",
    FAULT_ENCODER: "encoder fault",
    FAULT_MOSFET_OVER_TEMPERATURE: "MOSFET over-temperature",
    FAULT_MOTOR_STALL: "motor stall",
    FAULT_COMMAND_TIMEOUT: "command timeout (zero torque until the next command)",
}

FORCE_SCALE = 1e-6  # N m per LSB of the force sensor's int32
FORCE_OVER_RANGE = 0x01  # |force| exceeded the sensor range; the value is clamped to +-range
FORCE_INVALID = 0x02  # the source value was not finite; the value is 0
FORCE_CHECKSUM_SEED = 0xA5
_INT32_MAX = 2**31 - 1

_M16 = 0xFFFF
_M12 = 0xFFF


class FrameError(DecodeError, ValueError):
    """A CAN frame has the wrong length or fails its checksum."""


class MitRanges(NamedTuple):
    """The per-model ranges of the fixed-point fields (a :class:`MotorSpec` works as well)."""

    position_max: float = 12.5
    velocity_max: float = 50.0
    kp_max: float = 500.0
    kd_max: float = 5.0
    torque_max: float = 18.0
    torque_constant: float = 0.091
    gear_ratio: float = 9.0
    can_id: int = 1
    reply_id: int = 0

    @classmethod
    def of(cls, motor: Any) -> MitRanges:
        """Ranges of a :class:`hil.models.devices.MotorSpec` (or anything with those attributes)."""
        return cls(
            float(motor.position_max),
            float(motor.velocity_max),
            float(motor.kp_max),
            float(motor.kd_max),
            float(motor.torque_max),
            float(motor.torque_constant),
            float(motor.gear_ratio),
            int(motor.can_id),
            int(getattr(motor, "reply_id", 0)),
        )


class Command(NamedTuple):
    """A decoded MIT command; the law is ``kp (position - p) + kd (velocity - v) + torque``."""

    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


class Reply(NamedTuple):
    """A decoded reply: ``torque`` is the 12-bit field (N m); ``current = torque / (K_t GR)``."""

    motor_id: int
    position: float
    velocity: float
    torque: float
    current: float
    temperature: float
    fault: int


class ForceFrame(NamedTuple):
    force: float
    seq: int
    status: int


ZERO_COMMAND = Command(0.0, 0.0, 0.0, 0.0, 0.0)


# --- fixed point -------------------------------------------------------------------------------


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """The firmware's mapping, with the host's clamp: clamp, scale, truncate toward zero.

    NaN maps to ``x_min`` (what ``fminf(fmaxf(NaN, lo), hi)`` gives); the pack functions never pass
    NaN here.
    """
    if not x >= x_min:  # also NaN
        x = x_min
    elif x > x_max:
        x = x_max
    return int((x - x_min) * ((1 << bits) - 1) / (x_max - x_min))


def uint_to_float(x_int: int, x_min: float, x_max: float, bits: int) -> float:
    """The firmware's inverse mapping."""
    return x_int * (x_max - x_min) / ((1 << bits) - 1) + x_min


def _u(x: float, lo: float, hi: float, maxint: int) -> int:
    # float_to_uint inlined for the pack functions (x is finite here)
    if x <= lo:
        return 0
    if x >= hi:
        return maxint
    return int((x - lo) * maxint / (hi - lo))


def lsb(motor: Any) -> MitRanges:
    """One LSB of every field (same field names as :class:`MitRanges`, gains and ids unused)."""
    m = motor
    return MitRanges(
        2 * m.position_max / _M16,
        2 * m.velocity_max / _M12,
        m.kp_max / _M12,
        m.kd_max / _M12,
        2 * m.torque_max / _M12,
    )


# --- command -----------------------------------------------------------------------------------


def pack_command(
    motor: Any, position: float, velocity: float, kp: float, kd: float, torque: float
) -> bytes:
    """The 8-byte MIT command for ``motor``'s ranges (module doc: non-finite inputs)."""
    isfinite = math.isfinite
    if not isfinite(position):
        position = 0.0
        kp = 0.0
    if not isfinite(velocity):
        velocity = 0.0
        kd = 0.0
    if not isfinite(kp):
        kp = 0.0
    if not isfinite(kd):
        kd = 0.0
    if not isfinite(torque):
        torque = 0.0
    pm, vm, tm = motor.position_max, motor.velocity_max, motor.torque_max
    word = (
        _u(position, -pm, pm, _M16) << 48
        | _u(velocity, -vm, vm, _M12) << 36
        | _u(kp, 0.0, motor.kp_max, _M12) << 24
        | _u(kd, 0.0, motor.kd_max, _M12) << 12
        | _u(torque, -tm, tm, _M12)
    )
    return word.to_bytes(8, "big")


def pack_torque(motor: Any, torque: float) -> bytes:
    """A pure torque command (``p = v = kp = kd = 0``): what the teleoperation nodes send."""
    if not math.isfinite(torque):
        torque = 0.0
    pm, vm, tm = motor.position_max, motor.velocity_max, motor.torque_max
    word = _u(0.0, -pm, pm, _M16) << 48 | _u(0.0, -vm, vm, _M12) << 36 | _u(torque, -tm, tm, _M12)
    return word.to_bytes(8, "big")


def unpack_command(data: bytes | bytearray, motor: Any) -> Command:
    """Decode a command frame (8 bytes; a special frame decodes too, as the firmware would not)."""
    if len(data) != 8:
        raise FrameError(f"expected an 8-byte MIT command, found {len(data)} bytes")
    w = int.from_bytes(data, "big")
    pm, vm, tm = motor.position_max, motor.velocity_max, motor.torque_max
    return Command(
        (w >> 48) * (2 * pm) / _M16 - pm,
        (w >> 36 & _M12) * (2 * vm) / _M12 - vm,
        (w >> 24 & _M12) * motor.kp_max / _M12,
        (w >> 12 & _M12) * motor.kd_max / _M12,
        (w & _M12) * (2 * tm) / _M12 - tm,
    )


def special_kind(data: bytes | bytearray) -> str | None:
    """``"enter"``, ``"exit"`` or ``"zero"`` for the special frames, else ``None``."""
    if len(data) != 8 or data[:7] != _SEVEN_FF:
        return None
    return _SPECIAL_BY_LAST.get(data[7])


def is_special(data: bytes | bytearray) -> bool:
    """True for the enter/exit/zero frames."""
    return special_kind(data) is not None


# --- reply -------------------------------------------------------------------------------------


def pack_reply(
    motor: Any,
    position: float,
    velocity: float,
    torque: float,
    *,
    temperature: float = 25.0,
    fault: int = FAULT_NONE,
    motor_id: int | None = None,
) -> bytes:
    """The 8-byte reply; values outside the ranges clamp, non-finite values report as 0."""
    isfinite = math.isfinite
    if not isfinite(position):
        position = 0.0
    if not isfinite(velocity):
        velocity = 0.0
    if not isfinite(torque):
        torque = 0.0
    temp = int(round(temperature)) + TEMPERATURE_OFFSET if isfinite(temperature) else 0
    temp = 0 if temp < 0 else 255 if temp > 255 else temp
    pm, vm, tm = motor.position_max, motor.velocity_max, motor.torque_max
    word = (
        ((motor.can_id if motor_id is None else motor_id) & 0xFF) << 56
        | _u(position, -pm, pm, _M16) << 40
        | _u(velocity, -vm, vm, _M12) << 28
        | _u(torque, -tm, tm, _M12) << 16
        | temp << 8
        | (fault & 0xFF)
    )
    return word.to_bytes(8, "big")


def unpack_reply(data: bytes | bytearray, motor: Any) -> Reply:
    """Decode a reply (8 bytes, or 6 from older firmware without temperature and fault)."""
    n = len(data)
    if n == 8:
        w = int.from_bytes(data, "big")
    elif n == 6:
        w = int.from_bytes(data, "big") << 16
    else:
        raise FrameError(f"expected an 8-byte (or 6-byte) MIT reply, found {n} bytes")
    pm, vm, tm = motor.position_max, motor.velocity_max, motor.torque_max
    torque = (w >> 16 & _M12) * (2 * tm) / _M12 - tm
    temp = w >> 8 & 0xFF
    return Reply(
        w >> 56,
        (w >> 40 & _M16) * (2 * pm) / _M16 - pm,
        (w >> 28 & _M12) * (2 * vm) / _M12 - vm,
        torque,
        torque / (motor.torque_constant * motor.gear_ratio),
        float(temp - TEMPERATURE_OFFSET) if n == 8 else 0.0,
        w & 0xFF,
    )


# --- force sensor ------------------------------------------------------------------------------


def pack_force(sensor: Any, force: float, seq: int, status: int = 0) -> bytes:
    """A force-sensor frame; clamps to ``+-sensor.range`` (sets :data:`FORCE_OVER_RANGE`).

    A non-finite ``force`` reports 0 with :data:`FORCE_INVALID` set. ``sensor`` may be ``None``
    (no range clamp beyond the int32 limits).
    """
    if not math.isfinite(force):
        force = 0.0
        status |= FORCE_INVALID
    rng = sensor.range if sensor is not None else None
    if rng is not None and (force > rng or force < -rng):
        force = rng if force > 0 else -rng
        status |= FORCE_OVER_RANGE
    raw = round(force / FORCE_SCALE)
    if raw > _INT32_MAX or raw < -_INT32_MAX:
        raw = _INT32_MAX if raw > 0 else -_INT32_MAX
        status |= FORCE_OVER_RANGE
    body = (
        raw.to_bytes(4, "little", signed=True)
        + (seq & 0xFFFF).to_bytes(2, "little")
        + bytes((status & 0xFF,))
    )
    return body + bytes(((FORCE_CHECKSUM_SEED + sum(body)) & 0xFF,))


def unpack_force(data: bytes | bytearray, sensor: Any = None) -> ForceFrame:
    """Decode a force-sensor frame; a wrong length or checksum raises :class:`FrameError`."""
    if len(data) != 8:
        raise FrameError(f"expected an 8-byte force-sensor frame, found {len(data)} bytes")
    if (FORCE_CHECKSUM_SEED + sum(data[:7])) & 0xFF != data[7]:
        raise FrameError("force-sensor frame fails its checksum")
    return ForceFrame(
        int.from_bytes(data[0:4], "little", signed=True) * FORCE_SCALE,
        data[4] | data[5] << 8,
        data[6],
    )
