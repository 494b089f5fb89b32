"""HIL infrastructure metrics: loop timing, tick jitter, CAN frame bits and bus load."""

from __future__ import annotations

import numpy as np
import pytest

from hil.analysis.metrics import analyze
from hil.analysis.timing import frame_bits, tick_jitter
from hil.messages import CanFrame, ForceReading, LoopTiming, MotorCommand, MotorReply, ReceiverStats
from tests.analysis_synth import NS, scenario, write_recording


def reference_bits(ident: int, extended: bool, dlc: int, data_hex: str) -> int:
    """Bit by bit from the CAN 2.0 specification: SOF..CRC, stuffing, then the fixed tail."""
    data = bytes.fromhex(data_hex)[:dlc]
    if extended:
        bits = [0] + [(ident >> (28 - i)) & 1 for i in range(11)] + [1, 1]
        bits += [(ident >> (17 - i)) & 1 for i in range(18)] + [0, 0, 0]
    else:
        bits = [0] + [(ident >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0]
    bits += [(dlc >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = 0
    for b in bits:  # CRC-15, x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1
        top = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= 0x4599
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    stuffed, last, run = 0, None, 0
    for b in bits:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            stuffed += 1
            last, run = 1 - b, 1
    # CRC delimiter, ACK slot and delimiter, EOF (7), interframe space (3)
    return len(bits) + 1 + 2 + 7 + 3 + stuffed


def test_all_zero_frame_by_hand():
    # 19 header zeros + a zero CRC: 34 equal bits get floor(34 / 5) = 6 stuff bits; 47 + 6
    assert frame_bits(np.array([0]), np.array([False]), np.array([0]), np.array([""], dtype=object))[0] == 53


def test_frame_bits_match_the_bitwise_reference():
    rng = np.random.default_rng(0)
    n = 2000
    ext = rng.random(n) < 0.3
    ids = np.where(ext, rng.integers(0, 2**29, n), rng.integers(0, 2**11, n))
    dlc = rng.integers(0, 9, n)
    data = np.array(
        [rng.bytes(8).hex() if rng.random() < 0.8 else rng.choice(["00" * 8, "ff" * 8]) for _ in range(n)],
        dtype=object,
    )
    got = frame_bits(ids, ext, dlc, data)
    want = [reference_bits(int(i), bool(e), int(d), s) for i, e, d, s in zip(ids, ext, dlc, data, strict=True)]
    assert got.tolist() == want
    nominal = np.where(ext, 67, 47) + 8 * dlc
    assert np.all(got >= nominal) and np.all(got <= nominal + (np.where(ext, 54, 34) + 8 * dlc - 1) // 4)


def test_tick_jitter_statistics():
    period = 2_000_000
    err = np.zeros(1000, dtype=np.int64)
    err[::100] = 1_500_000  # ten ticks 1.5 ms late (more than half a period)
    stamps = np.concatenate([[0], np.cumsum(period + err)])
    out, e = tick_jitter(stamps, 500.0)
    assert out["late_ticks"] == 10
    assert out["period_error_s"]["max"] == pytest.approx(1.5e-3)
    assert out["period_error_s"]["p50"] == pytest.approx(0.0)


def test_hil_recording_timing_and_can(tmp_path):
    scen = scenario(["duration=10s", "rate=500"])
    t0 = 1_700_000_000 * NS
    t = np.arange(0, 10.0, 2e-3)
    n = t.size
    timing = []
    for w in range(10):  # one window per second, 500 ticks each
        stamp = t0 + (w + 1) * NS
        timing.append(
            (
                stamp,
                LoopTiming(
                    stamp,
                    "master",
                    500.0,
                    500 * (w + 1),
                    500,
                    2.0e6,
                    2.0e6,
                    2.2e6 + w * 1e4,
                    3.0e6,
                    1.0e5,
                    w,
                    1,
                    2.0e5,
                    "SCHED_FIFO 50",
                    ReceiverStats(received=500 * (w + 1), accepted=500 * (w + 1), reordered=w, stale_events=1),
                ),
            )
        )
    frames, cmds, replies, forces = [], [], [], []
    for k in range(2000):  # 1000 frames/s for 2 s on the master bus
        stamp = t0 + k * 1_000_000
        frames.append((stamp, CanFrame(stamp, 0x001, False, 8, "7fff7ff000000800")))
        cmds.append((stamp, MotorCommand(stamp, 1, "command" if k > 1 else "enter")))
        replies.append((stamp, MotorReply(stamp, 0, 1, 0.0, 0.0, 0.0, 0.0, fault=3 if k == 7 else 0)))
        forces.append((stamp, ForceReading(stamp, 0x81, 0.1, k)))
    frames.append((t0 + 5, CanFrame(t0 + 5, 0, False, 0, "", is_error_frame=True)))
    extra = {
        "master/timing": timing,
        "can/master/raw": frames,
        "can/master/motor_command": cmds,
        "can/master/motor_reply": replies,
        "can/master/force": forces,
    }
    path = write_recording(
        tmp_path / "hil.mcap",
        scen=scen,
        t=t,
        master={"f_h": np.ones(n)},
        source="hil run",
        extra=extra,
        t0_ns=t0,
    )
    m = analyze(path, stability=False).metrics
    node = m["timing"]["nodes"]["master"]
    assert node["windows"] == 10 and node["ticks"] == 5000 and node["overruns"] == 9
    assert node["period_mean_s"] == pytest.approx(2e-3)
    assert node["period_p99_worst_s"] == pytest.approx(2.29e-3)
    assert node["period_max_s"] == pytest.approx(3e-3)
    assert m["network"]["receivers"]["master"]["counters"]["reordered"] == 9
    assert m["timing"]["tick_jitter"]["master"]["period_error_s"]["max"] == pytest.approx(0.0, abs=1e-9)
    # every missing HIL channel is named
    missing = set(m["recording"]["missing_channels"])
    assert {
        "slave/timing",
        "can/slave/raw",
        "run/start",
        "relay/events",
        "slave/telemetry",
    } <= missing
    assert any("'can/slave/raw'" in note for note in m["recording"]["notes"])
    bus = m["can"]["buses"]["master"]
    bits = reference_bits(1, False, 8, "7fff7ff000000800")
    assert bus["frames"] == 2001 and bus["error_frames"] == 1
    assert bus["bits_per_frame_mean"] == pytest.approx(bits)
    # 2000 frames over the 1.999 s between the first and the last stamp
    assert bus["bus_load"] == pytest.approx(2000 * bits / (1.999 * 1e6), rel=1e-6)
    dec = m["can"]["decoded"]["master"]
    assert dec["motor_commands"] == {"enter": 2, "command": 1998}
    assert dec["motor_replies_with_fault"] == 1 and dec["motor_fault_codes"] == [3]
    assert dec["force_frames"] == 2000 and dec["reply_ratio"] == pytest.approx(1.0)


def test_simulation_says_not_applicable(tmp_path):
    t = np.arange(0, 2.0, 1e-3)
    path = write_recording(tmp_path / "sim.mcap", scen=scenario(["duration=2s"]), t=t, master={"f_h": np.ones(t.size)})
    m = analyze(path, stability=False).metrics
    assert not m["timing"]["applicable"] and "not applicable for a simulation" in m["timing"]["reason"]
    assert not m["can"]["applicable"] and "not applicable for a simulation" in m["can"]["reason"]
