"""MIT-mode frames: firmware vectors, truncation, clamping, NaN, round trips, DBC agreement."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.can import dbc, mit
from hil.models.devices import ForceSensorSpec, MotorSpec, load_device

ROOT = Path(__file__).resolve().parents[1]
MOTOR = MotorSpec()  # AK80-9: +-12.5 rad, +-50 rad/s, Kp 0..500, Kd 0..5, +-18 N m
SENSOR = ForceSensorSpec(can_id=0x81, range=100.0)
LSB = mit.lsb(MOTOR)
DBC_PATH = ROOT / "devices" / "paper_rig.dbc"


def paper_devices():
    return [
        load_device(ROOT / "devices" / "paper_master.yaml"),
        load_device(ROOT / "devices" / "paper_slave.yaml"),
    ]


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC_PATH))


# --- known firmware vectors (derived by hand) --------------------------------------------------


def test_zero_command_vector():
    # p: (0 + 12.5) * 65535 / 25 = 32767.5 -> 32767 = 0x7FFF;  v: 50 * 4095 / 100 = 2047.5 -> 0x7FF
    # kp = kd = 0 -> 0;  t: 18 * 4095 / 36 = 2047.5 -> 0x7FF
    # bytes: 7F FF | 7F (F0|0) 00 | 00 (0|7) FF
    assert mit.pack_command(MOTOR, 0.0, 0.0, 0.0, 0.0, 0.0) == bytes.fromhex("7FFF7FF0000007FF")
    assert mit.pack_torque(MOTOR, 0.0) == bytes.fromhex("7FFF7FF0000007FF")


def test_full_scale_vectors():
    assert mit.pack_command(MOTOR, 12.5, 50.0, 500.0, 5.0, 18.0) == bytes.fromhex(
        "FFFFFFFFFFFFFFFF"
    )
    assert mit.pack_command(MOTOR, -12.5, -50.0, 0.0, 0.0, -18.0) == bytes(8)
    # kp = 250 -> 250 * 4095 / 500 = 2047.5 -> 0x7FF sits in byte 3 (low nibble) and byte 4
    assert mit.pack_command(MOTOR, -12.5, -50.0, 250.0, 0.0, -18.0) == bytes.fromhex(
        "00000007FF000000"
    )
    # kd = 5 -> 0xFFF in byte 5 and the high nibble of byte 6
    assert mit.pack_command(MOTOR, -12.5, -50.0, 0.0, 5.0, -18.0) == bytes.fromhex(
        "0000000000FFF000"
    )


def test_reply_vector():
    # id 1, p = 0 -> 0x7FFF, v = 0 -> 0x7FF, torque = 0 -> 0x7FF, 25 C -> 65 = 0x41, no fault
    assert mit.pack_reply(MOTOR, 0.0, 0.0, 0.0) == bytes.fromhex("017FFF7FF7FF4100")
    r = mit.unpack_reply(bytes.fromhex("017FFF7FF7FF4180"), MOTOR)
    assert r.motor_id == 1 and r.fault == mit.FAULT_COMMAND_TIMEOUT and r.temperature == 25.0
    assert r.position == pytest.approx(-12.5 + 32767 * 25 / 65535)
    assert r.torque == pytest.approx(-18.0 / 4095)
    assert r.current == pytest.approx(r.torque / (0.091 * 9.0))


def test_six_byte_reply_of_older_firmware():
    r = mit.unpack_reply(bytes.fromhex("027FFF7FF7FF"), MOTOR)
    assert r.motor_id == 2 and r.temperature == 0.0 and r.fault == 0
    assert abs(r.position) < LSB.position_max


def test_zero_is_not_representable_in_a_symmetric_12_bit_field():
    c = mit.unpack_command(mit.pack_torque(MOTOR, 0.0), MOTOR)
    assert c.torque == pytest.approx(-18.0 / 4095)  # code 2047 of 0..4095


# --- truncation, clamping, non-finite -------------------------------------------------------------


def test_float_to_uint_truncates_toward_zero():
    # 0.9 LSB above the bottom stays 0; 1.999 LSB is 1 (no rounding)
    step = 36.0 / 4095
    assert mit.float_to_uint(-18.0 + 0.9 * step, -18.0, 18.0, 12) == 0
    assert mit.float_to_uint(-18.0 + 1.999 * step, -18.0, 18.0, 12) == 1
    assert mit.float_to_uint(0.0, -18.0, 18.0, 12) == 2047  # 2047.5 truncated
    assert mit.uint_to_float(2047, -18.0, 18.0, 12) == pytest.approx(-18.0 / 4095)


def test_clamping():
    big = mit.unpack_command(mit.pack_command(MOTOR, 100.0, 1e9, 1e6, 50.0, 1e3), MOTOR)
    assert big == (12.5, 50.0, 500.0, 5.0, 18.0)
    small = mit.unpack_command(mit.pack_command(MOTOR, -100.0, -1e9, -5.0, -1.0, -1e3), MOTOR)
    assert small == (-12.5, -50.0, 0.0, 0.0, -18.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_torque_packs_as_zero_torque(bad):
    assert mit.pack_torque(MOTOR, bad) == mit.pack_torque(MOTOR, 0.0)
    frame = mit.pack_command(MOTOR, 0.1, 0.2, 10.0, 1.0, bad)
    assert mit.unpack_command(frame, MOTOR).torque == pytest.approx(0.0, abs=LSB.torque_max)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_setpoints_zero_their_gain(bad):
    c = mit.unpack_command(mit.pack_command(MOTOR, bad, 1.0, 100.0, 2.0, 0.0), MOTOR)
    assert (
        c.kp == 0.0
        and abs(c.position) <= LSB.position_max
        and c.kd == pytest.approx(2.0, abs=LSB.kd_max)
    )
    c = mit.unpack_command(mit.pack_command(MOTOR, 1.0, bad, 100.0, 2.0, 0.0), MOTOR)
    assert (
        c.kd == 0.0
        and abs(c.velocity) <= LSB.velocity_max
        and c.kp == pytest.approx(100.0, abs=LSB.kp_max)
    )
    c = mit.unpack_command(mit.pack_command(MOTOR, 1.0, 1.0, bad, bad, 0.0), MOTOR)
    assert c.kp == 0.0 and c.kd == 0.0


def test_special_frames():
    assert mit.special_kind(mit.ENTER_MOTOR_MODE) == "enter"
    assert mit.special_kind(bytearray(mit.EXIT_MOTOR_MODE)) == "exit"
    assert mit.special_kind(mit.SET_ZERO) == "zero"
    assert mit.is_special(mit.SET_ZERO)
    assert not mit.is_special(bytes.fromhex("FFFFFFFFFFFFFFFF"))
    assert not mit.is_special(bytes.fromhex("FFFFFFFFFFFFFFFB"))
    assert not mit.is_special(mit.ENTER_MOTOR_MODE[:7])
    assert not mit.is_special(mit.pack_torque(MOTOR, 1.0))


def test_wrong_lengths_raise_frame_error():
    for bad in (b"", bytes(7), bytes(9)):
        with pytest.raises(mit.FrameError):
            mit.unpack_command(bad, MOTOR)
        with pytest.raises(ValueError):  # FrameError is a ValueError too
            mit.unpack_force(bad)
    with pytest.raises(mit.FrameError):
        mit.unpack_reply(bytes(7), MOTOR)


# --- force sensor ------------------------------------------------------------------------------


def test_force_frame_layout_and_checksum():
    f = mit.pack_force(SENSOR, 1.5, 0x1234)
    assert f[:4] == (1_500_000).to_bytes(4, "little", signed=True)
    assert f[4:6] == bytes((0x34, 0x12)) and f[6] == 0
    assert f[7] == (0xA5 + sum(f[:7])) & 0xFF
    assert mit.unpack_force(f) == (1.5, 0x1234, 0)
    corrupt = bytes((f[0] ^ 1,)) + f[1:]
    with pytest.raises(mit.FrameError):
        mit.unpack_force(corrupt)
    with pytest.raises(mit.FrameError):
        mit.unpack_force(bytes(8))  # all-zero garbage fails the seeded checksum


def test_force_over_range_invalid_and_seq_wrap():
    over = mit.unpack_force(mit.pack_force(SENSOR, -250.0, 70000))
    assert (
        over.force == -100.0 and over.status & mit.FORCE_OVER_RANGE and over.seq == 70000 & 0xFFFF
    )
    bad = mit.unpack_force(mit.pack_force(SENSOR, math.nan, 1))
    assert bad.force == 0.0 and bad.status & mit.FORCE_INVALID
    huge = mit.unpack_force(mit.pack_force(None, 1e12, 1))
    assert huge.force == pytest.approx((2**31 - 1) * 1e-6) and huge.status & mit.FORCE_OVER_RANGE


@given(st.floats(-100, 100), st.integers(0, 2**20))
def test_force_round_trip(force, seq):
    r = mit.unpack_force(mit.pack_force(SENSOR, force, seq))
    assert abs(r.force - force) <= 0.5e-6 + 1e-12 and r.seq == seq & 0xFFFF and r.status == 0


# --- round trips and DBC agreement -------------------------------------------------------------

positions = st.floats(-12.5, 12.5)
velocities = st.floats(-50, 50)
kps = st.floats(0, 500)
kds = st.floats(0, 5)
torques = st.floats(-18, 18)


@settings(max_examples=300)
@given(positions, velocities, kps, kds, torques)
def test_command_round_trip_within_one_lsb_and_never_above(p, v, kp, kd, t):
    c = mit.unpack_command(mit.pack_command(MOTOR, p, v, kp, kd, t), MOTOR)
    eps = 1e-9
    # truncation: the decoded value is at most one LSB below the input, never above it
    for got, want, step in (
        (c.position, p, LSB.position_max),
        (c.velocity, v, LSB.velocity_max),
        (c.kp, kp, LSB.kp_max),
        (c.kd, kd, LSB.kd_max),
        (c.torque, t, LSB.torque_max),
    ):
        assert want - step - eps <= got <= want + eps


@settings(max_examples=300)
@given(positions, velocities, torques, st.integers(0, 255), st.floats(-40, 215))
def test_reply_round_trip(p, v, t, fault, temp):
    r = mit.unpack_reply(mit.pack_reply(MOTOR, p, v, t, fault=fault, temperature=temp), MOTOR)
    assert p - LSB.position_max - 1e-9 <= r.position <= p + 1e-9
    assert v - LSB.velocity_max - 1e-9 <= r.velocity <= v + 1e-9
    assert t - LSB.torque_max - 1e-9 <= r.torque <= t + 1e-9
    assert r.fault == fault and abs(r.temperature - temp) <= 0.5 and r.motor_id == MOTOR.can_id


@settings(max_examples=300)
@given(positions, velocities, kps, kds, torques, st.sampled_from([1, 2]))
def test_dbc_decodes_commands_like_the_firmware(db, p, v, kp, kd, t, motor_id):
    frame = mit.pack_command(MOTOR, p, v, kp, kd, t)
    ours = mit.unpack_command(frame, MOTOR)
    theirs = db.decode_message(motor_id, frame, decode_choices=False)
    for name, value, step in (
        ("Position", ours.position, LSB.position_max),
        ("Velocity", ours.velocity, LSB.velocity_max),
        ("Kp", ours.kp, LSB.kp_max),
        ("Kd", ours.kd, LSB.kd_max),
        ("Torque", ours.torque, LSB.torque_max),
    ):
        assert theirs[name] == pytest.approx(value, abs=step * 1e-6)
    # the DBC tools encode by rounding, the firmware truncates: at most one code apart
    enc = db.encode_message(
        motor_id, {"Position": p, "Velocity": v, "Kp": kp, "Kd": kd, "Torque": t}
    )
    back = mit.unpack_command(enc, MOTOR)
    for got, want, step in zip(
        back,
        (p, v, kp, kd, t),
        (LSB.position_max, LSB.velocity_max, LSB.kp_max, LSB.kd_max, LSB.torque_max),
        strict=True,
    ):
        assert abs(got - want) <= step * 0.5 + 1e-9
    assert all(
        abs(a - b) <= s * 1.000001
        for a, b, s in zip(
            back,
            ours,
            (LSB.position_max, LSB.velocity_max, LSB.kp_max, LSB.kd_max, LSB.torque_max),
            strict=True,
        )
    )


@settings(max_examples=200)
@given(positions, velocities, torques, st.integers(0, 255), st.sampled_from([1, 2]))
def test_dbc_decodes_replies_like_the_client(db, p, v, t, fault, motor_id):
    frame = mit.pack_reply(MOTOR, p, v, t, fault=fault, motor_id=motor_id)
    ours = mit.unpack_reply(frame, MOTOR)
    theirs = db.decode_message(0, frame, decode_choices=False)
    assert (
        theirs["MotorId"] == motor_id and theirs["Fault"] == fault and theirs["Temperature"] == 25
    )
    assert theirs[f"Position_{motor_id}"] == pytest.approx(ours.position, abs=1e-9)
    assert theirs[f"Velocity_{motor_id}"] == pytest.approx(ours.velocity, abs=1e-9)
    assert theirs[f"Torque_{motor_id}"] == pytest.approx(ours.torque, abs=1e-9)


@settings(max_examples=200)
@given(st.floats(-100, 100), st.integers(0, 65535), st.sampled_from([0x81, 0x82]))
def test_dbc_decodes_force_frames(db, force, seq, fid):
    frame = mit.pack_force(SENSOR, force, seq)
    theirs = db.decode_message(fid, frame, decode_choices=False)
    assert theirs["Force"] == pytest.approx(mit.unpack_force(frame).force, abs=1e-9)
    assert theirs["Seq"] == seq and theirs["OverRange"] == 0 and theirs["Invalid"] == 0


def test_shipped_dbc_is_the_generated_one():
    assert DBC_PATH.read_text() == dbc.dbc_text(paper_devices()), (
        "devices/paper_rig.dbc is stale: regenerate it with "
        "python -m hil.can.dbc devices/paper_master.yaml devices/paper_slave.yaml "
        "-o devices/paper_rig.dbc"
    )


def test_dbc_generator_rejects_clashing_ids():
    a, b = paper_devices()
    import msgspec

    clash = msgspec.structs.replace(
        b, force_sensor=msgspec.structs.replace(b.force_sensor, can_id=a.motor.can_id)
    )
    with pytest.raises(ValueError, match="used twice"):
        dbc.dbc_text([a, clash])
    other = msgspec.structs.replace(
        b, motor=msgspec.structs.replace(b.motor, can_id=1, torque_max=25.0)
    )
    with pytest.raises(ValueError, match="different ranges"):
        dbc.dbc_text([a, other])


def test_the_dbc_clash_is_a_hil_config_error():
    from hil.errors import ConfigError

    a, b = paper_devices()
    import msgspec

    clash = msgspec.structs.replace(b, force_sensor=msgspec.structs.replace(b.force_sensor, can_id=a.motor.can_id))
    with pytest.raises(ConfigError) as info:
        dbc.dbc_text([a, clash])
    assert isinstance(info.value, dbc.CanIdError) and isinstance(info.value, ValueError)
    assert str(info.value) == f"CAN IDs used twice: [{a.motor.can_id}]"


def test_the_dbc_command_writes_the_shipped_dbc_and_reports_bad_input_in_one_line(tmp_path, capsys):
    devices = [str(ROOT / "devices" / "paper_master.yaml"), str(ROOT / "devices" / "paper_slave.yaml")]
    out = tmp_path / "new" / "rig.dbc"
    assert dbc.main([*devices, "-o", str(out)]) == 0
    assert out.read_text() == DBC_PATH.read_text()
    assert dbc.main(devices) == 0
    assert capsys.readouterr().out == DBC_PATH.read_text()
    blocker = tmp_path / "notes.txt"
    blocker.write_text("x\n")
    missing = tmp_path / "nowhere.yaml"
    for argv, line in [
        ([str(missing)], f"error: {missing}: file not found"),
        ([*devices, "-o", f"{blocker}/rig.dbc"],
         f"error: --output {blocker}/rig.dbc: expected {blocker} to be a directory (a parent of the output "
         "file), found a file"),
        ([*devices, "-o", str(tmp_path)], f"error: --output {tmp_path}: expected a file to write, found a directory"),
    ]:
        assert dbc.main(argv) == 2
        captured = capsys.readouterr()
        assert captured.out == "" and captured.err.splitlines() == [line]
    assert not (blocker.parent / "rig.dbc").exists()


def test_pack_is_fast_enough_for_two_kilohertz():
    import time

    n = 20000
    t0 = time.perf_counter()
    for i in range(n):
        mit.pack_torque(MOTOR, i * 1e-4)
        mit.unpack_reply(b"\x01\x7f\xff\x7f\xf7\xff\x41\x00", MOTOR)
    per = (time.perf_counter() - t0) / n
    assert per < 100e-6, f"pack + unpack took {per * 1e6:.1f} us"
