"""The live view (``hil live``, ``hil run --live``): decimation, what it serves and what it says it
lost, the Foxglove WebSocket protocol as a client sees it, the port carried out of the private
namespace, and on the running stack (``netns``) a client watching a ``hil run --live``.

The protocol is the one published as ``foxglove.websocket.v1`` (foxglove/ws-protocol,
docs/spec.md), which foxglove-sdk's server negotiates under its new name ``foxglove.sdk.v1``
(rust/foxglove/src/websocket/handshake.rs; a client offers both): a JSON ``serverInfo`` on
connect, ``advertise`` with each channel's topic, encoding, schema name, schema and schema
encoding, ``subscribe`` from the client, and binary message frames: opcode 0x01, uint32
subscription id, uint64 log time (little-endian), payload.
"""

from __future__ import annotations

import asyncio
import json
import random
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from hil.live import Decimator, LiveOptions, LiveView
from hil.messages import (
    CHANNELS,
    LoopTiming,
    MasterSample,
    MasterTelemetry,
    decode,
    encode,
    schema_bytes,
    schema_name,
)
from hil.observe import ObserverStream
from hil.transport import ZenohOptions
from tests.stackrun import judge_beside_the_control_path, timing_problems

ROOT = Path(__file__).resolve().parents[1]
# foxglove-sdk's server names the protocol foxglove.sdk.v1, the same protocol as ws-protocol's
# foxglove.websocket.v1 under a new name; current Foxglove (and Lichtblick) clients offer both
SUBPROTOCOL = "foxglove.sdk.v1"
OFFERED = [SUBPROTOCOL, "foxglove.websocket.v1"]
MS = 1_000_000


# --- decimation ---------------------------------------------------------------------------------


def test_a_1khz_channel_is_served_at_max_hz():
    d = Decimator(50)
    passed = [k for k in range(1000) if d.take("master/telemetry", k * MS)]
    assert passed == list(range(0, 1000, 20))  # every 20 ms: exactly 50 in the second


def test_jitter_keeps_the_average_rate():
    """Log times jittered by up to +-0.4 ms: the slots advance by whole intervals, so 10 s give
    500 messages give or take the one at the edge, never 10 % more as "first after the gap" would."""
    rng = random.Random(7)
    d = Decimator(50)
    times = sorted(k * MS + rng.randint(-400_000, 400_000) for k in range(10_000))
    passed = [t for t in times if d.take("x", t)]
    assert abs(len(passed) - 500) <= 1
    gaps = [b - a for a, b in zip(passed, passed[1:], strict=False)]
    # never two in one slot: a message passes at most one sample spacing after its slot opened
    spacing = max(b - a for a, b in zip(times, times[1:], strict=False))
    assert min(gaps) >= 20 * MS - spacing


def test_slow_channels_pass_whole_and_channels_are_independent():
    d = Decimator(50)
    assert all(d.take("timing", k * 1000 * MS) for k in range(5))  # 1 Hz: every message
    assert all(d.take("slow", k * 40 * MS) for k in range(20))  # 25 Hz < 50 Hz: every message
    assert d.take("a", 0) and d.take("b", 0) and not d.take("a", 5 * MS)


def test_a_clock_stepped_back_restarts_the_channel():
    d = Decimator(50)
    assert d.take("x", 10_000 * MS)
    assert not d.take("x", 10_000 * MS - 1 * MS)  # a little back: still inside the slot
    assert d.take("x", 10_000 * MS - 5_000 * MS)  # 5 s back: a new start


def test_max_hz_must_be_positive():
    with pytest.raises(ValueError):
        Decimator(0)


# --- what the live view serves (driven without Zenoh or a server) -------------------------------


def telemetry(k: int, t_ns: int) -> bytes:
    return encode(MasterTelemetry(stamp_ns=t_ns + 7, seq=k, f_h=0.1 * k, f_r=0.0, u_m=0.0, x_m=0.0, v_m=0.0,
                                  error=0.0))


def sample(k: int, t_ns: int) -> bytes:
    return encode(MasterSample(seq=k, stamp_ns=t_ns + 3, x_m=1e-3 * k, v_m=0.0))


def timing(t_ns: int) -> bytes:
    return encode(LoopTiming(stamp_ns=t_ns, node="master", rate_hz=1000, ticks=1000, window_ticks=1000,
                             period_mean_ns=1e6, period_p50_ns=1e6, period_p99_ns=1e6, period_max_ns=1e6,
                             lateness_p99_ns=0, overruns=0, overruns_window=0, compute_p99_ns=1e4))


class Sink:
    def __init__(self):
        self.got: dict[str, list[tuple[bytes, int]]] = {}

    def __call__(self, topic: str, payload: bytes, log_ns: int) -> None:
        self.got.setdefault(topic, []).append((payload, log_ns))


def one_second_of_batches(t0: int, *, bad_at: int | None = None) -> tuple[list[bytes], dict]:
    """What a master's observer stream sends over 1 s at 1 kHz: telemetry and the link sample each
    tick, one timing message, a batch every 20 ms."""
    batches: list[bytes] = []
    stream = ObserverStream("master", batches.append, clock=lambda: t0)
    sent: dict[str, list[bytes]] = {"master/telemetry": [], "link/m2s/rx": [], "master/timing": []}
    for k in range(1000):
        t = t0 + k * MS
        payload = b'{"stamp_ns": "garbage"}' if k == bad_at else telemetry(k, t)
        stream.message("master/telemetry", t, payload)
        stream.message("link/m2s/rx", t, sample(k, t))
        sent["master/telemetry"].append(payload)
        sent["link/m2s/rx"].append(sample(k, t))
        if k == 500:
            stream.message("master/timing", t, timing(t))
            sent["master/timing"].append(timing(t))
        if k % 20 == 19:
            stream.flush(force=True)
    return batches, sent


def test_it_serves_max_hz_per_channel_unchanged_at_their_log_times():
    t0 = 1_700_000_000 * 10**9
    sink = Sink()
    view = LiveView(LiveOptions(zenoh=ZenohOptions(), max_hz=50), sink=sink)
    batches, sent = one_second_of_batches(t0)
    for b in batches:
        view.handle_batch(b, t0 + 2 * 10**9)
    assert len(batches) == 50
    assert {t: len(v) for t, v in sink.got.items()} == {"master/telemetry": 50, "link/m2s/rx": 50,
                                                        "master/timing": 1}
    for topic, served in sink.got.items():
        for payload, log_ns in served:
            k = (log_ns - t0) // MS
            assert payload == (sent[topic][k] if topic != "master/timing" else sent[topic][0])
    assert [(lg - t0) // MS for _, lg in sink.got["master/telemetry"]] == list(range(0, 1000, 20))
    s = view.summary()
    assert s["received_messages"] == 2001 and s["served_messages"] == 101
    assert s["lost_messages"] == 0 and s["missed_batches"] == 0


def test_a_malformed_payload_is_not_served_and_is_counted():
    t0 = 1_700_000_000 * 10**9
    sink = Sink()
    view = LiveView(LiveOptions(zenoh=ZenohOptions(), max_hz=50), sink=sink)
    batches, _ = one_second_of_batches(t0, bad_at=40)  # a tick the decimator serves
    for b in batches:
        view.handle_batch(b, t0)
    assert len(sink.got["master/telemetry"]) == 49
    assert view.malformed == {"master/telemetry": 1}
    view.handle_batch(b"\x93garbage", t0)
    assert view.malformed_batches == 1


def test_missed_batches_are_counted_exactly_as_lost_messages():
    """Batch 10 never arrives: its 20 telemetry and 20 link messages are what the producer's totals
    in batch 11 say the view lost."""
    t0 = 1_700_000_000 * 10**9
    view = LiveView(LiveOptions(zenoh=ZenohOptions(), max_hz=50), sink=Sink())
    batches, _ = one_second_of_batches(t0)
    for i, b in enumerate(batches):
        if i != 10:
            view.handle_batch(b, t0 + i * 20 * MS + 150 * MS)
    s = view.summary()
    assert s["missed_batches"] == 1
    assert s["lost_by_topic"] == {"master/telemetry": 20, "link/m2s/rx": 20}
    assert s["lost_messages"] == 40
    # lag: batch i arrived i * 20 ms + 150 ms after its send stamp (the stream's clock says t0)
    assert s["lag_max_ns"] == pytest.approx(150 * MS + 49 * 20 * MS, abs=1)


def test_can_frames_are_served_raw_and_decoded_as_the_recorder_decodes_them():
    from hil.can import mit
    from hil.scenario import load_scenario

    scen = load_scenario(ROOT / "scenarios" / "paper_case2.yaml")
    motor, sensor = scen.master_arm.device.motor, scen.master_arm.device.force_sensor
    t0 = 1_700_000_000 * 10**9
    batches: list[bytes] = []
    stream = ObserverStream("master", batches.append, clock=lambda: t0)

    class Frame:
        is_extended_id = is_error_frame = is_remote_frame = is_fd = False

        def __init__(self, fid, data, ts):
            self.arbitration_id, self.data, self.timestamp = fid, data, ts

    for k in range(1000):
        t = t0 + k * MS
        ts = t / 1e9
        stream.frame("master", t, Frame(motor.can_id, mit.pack_torque(motor, 0.5), ts))
        stream.frame("master", t, Frame(sensor.can_id, mit.pack_force(sensor, 1.25, k), ts))
        if k % 20 == 19:
            stream.flush(force=True)
    sink = Sink()
    view = LiveView(LiveOptions(zenoh=ZenohOptions(), max_hz=50, scenario=scen), sink=sink)
    for b in batches:
        view.handle_batch(b, t0)
    counts = {t: len(v) for t, v in sink.got.items()}
    assert counts == {"can/master/raw": 50, "can/master/motor_command": 50, "can/master/force": 50}
    channels = view.summary()["channels"]
    assert channels["can/master/raw"] == {"received": 2000, "served": 50}
    assert channels["can/master/force"] == {"decoded_from": "can/master/raw", "served": 50}
    torque_lsb = mit.lsb(motor).torque_max  # one LSB of the 12-bit torque field
    for payload, _ in sink.got["can/master/motor_command"]:
        assert abs(decode(CHANNELS["can/master/motor_command"], payload).torque - 0.5) <= torque_lsb
    forces = [decode(CHANNELS["can/master/force"], p).force for p, _ in sink.got["can/master/force"]]
    assert forces and all(abs(f - 1.25) <= mit.FORCE_SCALE for f in forces)


# --- the Foxglove WebSocket server, through Zenoh ------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _watch(port: int, topic: str, frames: int, seconds: float) -> dict:
    """Connect, subscribe to ``topic`` once it is advertised, and collect ``frames`` message frames
    (or what ``seconds`` give)."""
    from websockets.asyncio.client import connect

    out: dict = {"advertised": {}, "frames": []}
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=OFFERED, max_size=None) as ws:
        out["subprotocol"] = ws.subprotocol
        out["server_info"] = json.loads(await ws.recv())
        end = time.monotonic() + seconds
        subscribed = False
        while time.monotonic() < end and len(out["frames"]) < frames:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                op = json.loads(msg)
                if op.get("op") == "advertise":
                    for ch in op["channels"]:
                        out["advertised"][ch["topic"]] = ch
                    if not subscribed and topic in out["advertised"]:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": 7, "channelId": out["advertised"][topic]["id"]}]}))
                        subscribed = True
            else:
                opcode, sub_id, log_ns = struct.unpack_from("<BIQ", msg)
                out["frames"].append((opcode, sub_id, log_ns, bytes(msg[13:])))
    return out


def test_a_websocket_client_sees_the_handshake_the_channels_and_the_messages():
    from hil.observe import open_stream
    from hil.transport import ZenohNode

    zport, wport = free_port(), free_port()
    rig = "test/live"
    producer = ZenohOptions(mode="peer", listen=[f"tcp/127.0.0.1:{zport}"], connect=[], rig=rig)
    watcher = ZenohOptions(mode="peer", connect=[f"tcp/127.0.0.1:{zport}"], rig=rig)
    with ZenohNode(producer, "master") as zn:
        stream = open_stream(zn, "master")
        with LiveView(LiveOptions(zenoh=watcher, port=wport, max_hz=50)) as view:
            assert view.port == wport
            stop = threading.Event()

            def produce():  # the master's 1 kHz telemetry, a batch every 20 ms
                k = 0
                next_t = time.monotonic()
                while not stop.is_set():
                    now = time.time_ns()
                    stream.message("master/telemetry", now, telemetry(k, now))
                    stream.flush(now)
                    k += 1
                    next_t += 0.001
                    time.sleep(max(0.0, next_t - time.monotonic()))

            th = threading.Thread(target=produce, daemon=True)
            th.start()
            try:
                seen = asyncio.run(_watch(wport, "master/telemetry", 60, 20.0))
            finally:
                stop.set()
                th.join()
            summary = view.summary()
        stream.close(wait=0.5)
    assert seen["subprotocol"] == SUBPROTOCOL
    info = seen["server_info"]
    assert info["op"] == "serverInfo" and info["name"] == f"hil {rig}"
    ch = seen["advertised"]["master/telemetry"]
    assert ch["encoding"] == "json" and ch["schemaName"] == schema_name(MasterTelemetry)
    assert ch["schemaEncoding"] == "jsonschema"
    assert json.loads(ch["schema"]) == json.loads(schema_bytes(MasterTelemetry))
    frames = seen["frames"]
    assert len(frames) == 60, summary
    assert {(f[0], f[1]) for f in frames} == {(1, 7)}
    for _, _, log_ns, payload in frames:
        msg = decode(MasterTelemetry, payload)
        assert 0 < msg.stamp_ns - log_ns < 10 * MS  # the payload's own stamp beside its log time
    # at most 50 a second by log time (the decimator's slots), and at least half of it arrived
    span = (frames[-1][2] - frames[0][2]) / 1e9
    rate = (len(frames) - 1) / span
    assert 25 <= rate <= 50 * 1.02, rate
    assert summary["subscriptions"] >= 1


def test_every_registered_channel_is_advertised_before_any_message():
    """A client that connects before the run finds every registered channel in what it is told on
    connecting: no channel is created while a client subscribes (foxglove-sdk 0.30.3 sometimes
    never gives such a channel the client's sink, and it stays blank all run)."""
    from websockets.asyncio.client import connect

    zport, wport = free_port(), free_port()
    watcher = ZenohOptions(mode="peer", listen=[f"tcp/127.0.0.1:{zport}"], connect=[], rig="test/live")

    async def advertised() -> set[str]:
        topics: set[str] = set()
        async with connect(f"ws://127.0.0.1:{wport}", subprotocols=OFFERED, max_size=None) as ws:
            await ws.recv()  # serverInfo
            end = time.monotonic() + 5.0
            while time.monotonic() < end and not set(CHANNELS) <= topics:
                try:
                    op = json.loads(await asyncio.wait_for(ws.recv(), timeout=0.2))
                except TimeoutError:
                    continue
                if op.get("op") == "advertise":
                    topics |= {ch["topic"] for ch in op["channels"]}
        return topics

    with LiveView(LiveOptions(zenoh=watcher, port=wport, max_hz=50)) as view:
        topics = asyncio.run(advertised())
        assert view.summary()["received_messages"] == 0  # nothing was produced
    assert set(CHANNELS) <= topics, set(CHANNELS) - topics


def test_a_stalled_live_view_delays_no_producer_and_counts_what_its_ring_dropped():
    """The view stops draining: the producer's puts and its close do not wait for it (DROP
    publishers, no receipt), the ring keeps the newest ``ring`` batches, and the view counts the
    others as missed, exactly."""
    from hil.observe import open_stream
    from hil.transport import ZenohNode

    zport = free_port()
    rig = "test/live-stall"
    producer = ZenohOptions(mode="peer", listen=[f"tcp/127.0.0.1:{zport}"], connect=[], rig=rig)
    watcher = ZenohOptions(mode="peer", connect=[f"tcp/127.0.0.1:{zport}"], rig=rig)
    ring = 8
    with ZenohNode(producer, "master") as zn:
        stream = open_stream(zn, "master")
        view = LiveView(LiveOptions(zenoh=watcher, port=0, ring=ring, poll_interval=3600.0), sink=Sink())
        with view:
            deadline = time.monotonic() + 10
            while "master" not in view.producers:  # the first batch: the view knows the producer
                assert time.monotonic() < deadline
                stream.message("master/telemetry", time.time_ns(), telemetry(0, time.time_ns()))
                stream.flush(force=True)
                time.sleep(0.05)
                view.poll()
            first = view.producers["master"].next_seq
            n = 40
            puts = []
            for k in range(n):  # the view does not drain meanwhile
                t = time.time_ns()
                stream.message("master/telemetry", t, telemetry(k, t))
                t1 = time.perf_counter()
                stream.flush(force=True)
                puts.append(time.perf_counter() - t1)
            time.sleep(1.0)  # all of them reached the view's ring
            view.poll()
            st = view.producers["master"]
            assert st.next_seq == first + n
            assert st.missed_batches == n - ring
            assert view.summary()["lost_by_topic"] == {"master/telemetry": n - ring}
            t1 = time.monotonic()
            assert stream.close(wait=3.0)  # nobody it must wait for: the view answers no receipt
            assert time.monotonic() - t1 < 1.0
    assert max(puts) < 0.05, puts  # a put never waited for the stalled view (DROP, no back-pressure)


def test_a_busy_port_is_a_transport_error():
    from hil.errors import TransportError

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        view = LiveView(LiveOptions(zenoh=ZenohOptions(mode="peer", connect=[]), port=port))
        with pytest.raises(TransportError, match=f"127.0.0.1:{port}"):
            view.start()
        view.close()


# --- the port carried out of the private namespace -----------------------------------------------


def test_the_port_forward_carries_bytes_both_ways(tmp_path):
    """host 127.0.0.1:A -> Unix socket -> 127.0.0.1:B (an echo server): what the host side sends
    comes back unchanged, several connections at once, and each end sees the other close."""
    from hil import portfwd

    echo = socket.socket()
    echo.bind(("127.0.0.1", 0))
    echo.listen()
    inner = echo.getsockname()[1]

    def serve_echo():
        while True:
            try:
                c, _ = echo.accept()
            except OSError:
                return

            def pump(c=c):
                with c:
                    while data := c.recv(4096):
                        c.sendall(data)

            threading.Thread(target=pump, daemon=True).start()

    threading.Thread(target=serve_echo, daemon=True).start()
    path = str(tmp_path / "live.sock")
    outer = free_port()
    with portfwd.unix_to_namespace(path, inner), portfwd.host_to_unix("127.0.0.1", outer, path) as fwd:
        blobs = [bytes(random.Random(i).randbytes(200_000)) for i in range(3)]
        conns = [socket.create_connection(("127.0.0.1", outer), timeout=5) for _ in blobs]
        for c, blob in zip(conns, blobs, strict=True):
            c.sendall(blob)
            c.shutdown(socket.SHUT_WR)
        for c, blob in zip(conns, blobs, strict=True):
            got = b""
            while data := c.recv(65536):
                got += data
            assert got == blob
            c.close()
        assert fwd.connections == 3
    echo.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", outer), timeout=1)


def test_a_port_forward_on_a_busy_port_is_a_transport_error(tmp_path):
    from hil import portfwd
    from hil.errors import TransportError

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(TransportError, match="cannot listen on 127.0.0.1"):
            portfwd.host_to_unix("127.0.0.1", s.getsockname()[1], str(tmp_path / "x.sock"))


# --- the command line ------------------------------------------------------------------------------


@pytest.mark.parametrize(("args", "message"), [
    (["--port", "70000"], "error: --port: expected a TCP port from 0 to 65535, found 70000"),
    (["--max-hz", "0"], "error: --max-hz: expected 1 to 1000 messages a second, found 0"),
    (["--duration", "-1"], "error: --duration: expected a positive duration, found -1"),
])
def test_bad_live_options_are_bad_input(capsys, args, message):
    from hil.cli import main

    assert main(["live", *args]) == 2
    assert capsys.readouterr().err.strip() == message


def test_hil_run_live_plans_the_live_view_as_an_observer(capsys):
    from hil import launcher
    from hil.cli import main

    assert main(["run", str(ROOT / "scenarios" / "paper_case2.yaml"), "--print-commands", "--can-master", "virtual:m",
                 "--can-slave", "virtual:s", "--live", "--live-port", "9876", "--live-hz", "80"]) == 0
    lines = [ln.rstrip(" &") for ln in capsys.readouterr().out.splitlines() if ln.startswith("hil ")]
    live = [ln.split() for ln in lines if ln.split()[1] == "live"]
    assert len(live) == 1
    argv = live[0]
    assert argv[argv.index("--port") + 1] == "9876" and argv[argv.index("--max-hz") + 1] == "80"
    assert "--scenario" in argv and "--summary" in argv
    # it starts with the recorder, before t0, and stops with it, after everything it observes
    assert "live" in launcher.START_STAGES[0]
    stage = next(i for i, s in enumerate(launcher.STOP_STAGES) if "live" in s)
    assert launcher.STOP_STAGES[stage] == ("recorder", "live") and launcher.STOP_STAGES[-1] == ("router",)
    from hil.cli.live import build

    build().parse_args(argv[2:])  # what hil run passes it, hil live takes


def test_a_busy_live_port_is_bad_input_before_anything_starts(capsys, monkeypatch):
    import hil.launcher
    from hil.cli import main

    monkeypatch.setattr(hil.launcher, "reexec_in_netns", lambda *a, **k: pytest.fail("the stack started"))
    monkeypatch.setattr(hil.launcher, "execute", lambda *a, **k: pytest.fail("the stack started"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["run", str(ROOT / "scenarios" / "paper_case2.yaml"), "--live", "--live-port", str(port)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --live-port: cannot listen on 127.0.0.1:{port}: "), err


def test_the_summary_line_says_what_the_live_view_lost(tmp_path):
    from hil.cli.run import format_live, live_summary

    live = {"url": "ws://127.0.0.1:8765", "max_hz": 50.0, "served_messages": 24631, "received_messages": 458098,
            "lost_messages": 12, "missed_batches": 1, "lag_p99_ns": 47.9e6, "cpu_percent": 5.11}
    assert format_live(live) == ("live  ws://127.0.0.1:8765: served 24631 of 458098 messages (at most 50/s per "
                                 "channel), lost 12 in 1 missed batches, lag p99 48 ms, cpu 5.11 % of a core")
    missing = live_summary(tmp_path / "live.json")  # a live view that was killed wrote none
    assert missing["error"].startswith(f"no summary from the live view ({tmp_path / 'live.json'}: ")
    assert format_live(missing) == f"live  {missing['error']}"


def test_a_fault_for_the_live_view_needs_live(capsys):
    from hil.cli import main

    assert main(["run", str(ROOT / "scenarios" / "paper_case2.yaml"), "--print-commands", "--fault",
                 "kill:live@2"]) == 2
    assert "--fault: a fault for the live view needs --live" in capsys.readouterr().err


# --- on the running stack ------------------------------------------------------------------------

STACK_SCRIPT = textwrap.dedent(r"""
    import asyncio, json, struct, subprocess, sys, time
    from websockets.asyncio.client import connect

    root, hil_run, port = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
    CHECKED, ENOUGH = ("master/telemetry", "slave/telemetry", "link/s2m/rx"), 60
    run = subprocess.Popen(hil_run, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    result = {"advertised": {}, "frames": {}, "first": {}, "client": {}}
    began = time.monotonic()

    def mark(what):  # the client's timeline, for a failure's message
        result["client"].setdefault(what, round(time.monotonic() - began, 3))

    async def watch():
        deadline = time.monotonic() + 90
        while True:  # the stack takes a while to come up
            try:
                ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                   max_size=None, close_timeout=2)
                break
            except OSError:
                if time.monotonic() > deadline or run.poll() is not None:
                    result["error"] = "no live view to connect to"
                    return
                await asyncio.sleep(0.3)
        mark("connected")
        async with ws:
            result["subprotocol"] = ws.subprotocol
            result["server_info"] = json.loads(await ws.recv())
            subs, frames = {}, result["frames"]
            while run.poll() is None:  # until each checked channel has sent enough, or the run ends
                if all(len(frames.get(t, ())) >= ENOUGH for t in CHECKED):
                    break
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=0.5)
                except TimeoutError:
                    continue
                except Exception as exc:
                    result["closed"] = repr(exc)
                    break
                if isinstance(msg, str):
                    op = json.loads(msg)
                    if op.get("op") == "status":  # the server's complaints, for a failure's message
                        result.setdefault("status", []).append(op)
                    if op.get("op") != "advertise":
                        continue
                    new = []
                    for ch in op["channels"]:
                        mark(f"advertised {ch['topic']}")
                        result["advertised"][ch["topic"]] = ch
                        sid = len(subs) + 1
                        subs[sid] = ch["topic"]
                        new.append({"id": sid, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    mark("subscribed")
                else:
                    _, sid, log_ns = struct.unpack_from("<BIQ", msg)
                    topic = subs.get(sid, "?")
                    mark(f"first {topic}")
                    frames.setdefault(topic, []).append(log_ns)
                    result["first"].setdefault(topic, bytes(msg[13:]).decode(errors="replace"))

    asyncio.run(watch())
    mark("watched until")
    out, err = run.communicate(timeout=180)
    result.update(rc=run.returncode, stdout=out, stderr=err[-4000:])
    print(json.dumps(result))
""")


@pytest.mark.netns
def test_a_client_watches_a_live_run(tmp_path):
    """A Foxglove client watches a short ``hil run --live``. The protocol checks hold on every
    attempt; the timing claim (the rig valid, or invalid only by a slow host's few overruns) needs
    a host that could run the rig at all: a run invalid beyond that is run once more (this VM has
    spells in which most of its CPU is stolen); after two, the same run without the live view
    decides: valid, the live view is to blame (fail); invalid too, the claim is undecided (skip)."""
    from hil import netns

    ok, why = netns.available()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    pytest.importorskip("websockets", reason="the websockets package (test extra) is not installed")
    script = tmp_path / "watch.py"
    script.write_text(STACK_SCRIPT)
    for attempt in range(2):
        out_dir = tmp_path / f"run{attempt}"
        live = hil_run(out_dir, ("--live", "--live-port", str(LIVE_PORT)))
        proc = subprocess.run(netns.wrap([sys.executable, str(script), str(ROOT), json.dumps(live), str(LIVE_PORT)]),
                              capture_output=True, text=True, timeout=240, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr[-4000:]
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        assert "error" not in r, r["stderr"]
        assert r["rc"] in (0, 3), r["stderr"]  # 3: an invalid rig, judged below
        summary = json.loads(r["stdout"])
        assert set(summary["exit_codes"].values()) == {0} and "live" in summary["exit_codes"]
        assert_the_client_saw_the_run(r, summary)
        problems = timing_problems(summary)  # a slow host overran 0.7 % of the master's ticks in CI
        if not problems:
            return
        print(f"attempt {attempt + 1}: the rig was invalid beyond a slow host's overruns: {problems}")
    judge_beside_the_control_path(problems, lambda: subprocess.run(
        netns.wrap(hil_run(tmp_path / "control")), capture_output=True, text=True, timeout=240, cwd=ROOT),
        "the live view")


LIVE_PORT = 8765  # inside the test's private namespace


def hil_run(out_dir: Path, extra: tuple[str, ...] = ()) -> list[str]:
    """The short ``hil run`` the client watches (with ``--live ...`` in ``extra``), and its control."""
    return [sys.executable, "-m", "hil", "run", "scenarios/paper_case2.yaml", "--duration", "6", "--rate", "500",
            *extra, "--out", str(out_dir), "--json", "--no-progress"]


def assert_the_client_saw_the_run(r: dict, summary: dict) -> None:
    assert r["subprotocol"] == SUBPROTOCOL
    assert r["server_info"]["op"] == "serverInfo"
    adv = r["advertised"]
    expected = {"master/telemetry", "slave/telemetry", "link/m2s/tx", "link/m2s/rx", "link/s2m/tx", "link/s2m/rx",
                "relay/events", "master/timing", "slave/timing", "can/master/raw", "can/slave/raw",
                "can/master/motor_command", "can/slave/force"}
    assert expected <= set(adv), expected - set(adv)
    for topic in expected:  # the recording's channels: same names, schemas and encodings
        type_ = CHANNELS[topic]
        assert adv[topic]["encoding"] == "json" and adv[topic]["schemaEncoding"] == "jsonschema", adv[topic]
        assert adv[topic]["schemaName"] == schema_name(type_)
        assert json.loads(adv[topic]["schema"]) == json.loads(schema_bytes(type_))
    seen = {"frames": {t: len(v) for t, v in r["frames"].items()}, "closed": r.get("closed"),
            "live": summary.get("live"), "client": r.get("client"),
            "status": r.get("status")}
    for topic in ("master/telemetry", "slave/telemetry", "link/s2m/rx"):
        assert topic in r["frames"], (topic, seen)
        stamps = r["frames"][topic]
        assert len(stamps) >= 60, (topic, len(stamps))  # 1.2 s at 50/s
        decode(CHANNELS[topic], r["first"][topic].encode())
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)  # by log time: the decimator's slots
        assert rate <= 50 * 1.02, (topic, rate)
    live = summary["live"]
    assert live["served_messages"] > 0 and live["subscriptions"] >= len(expected)
    assert live["lost_messages"] >= 0 and "lag_p99_ns" in live
    # off the control path: a few % of a core (the launcher's measure over the scenario)
    cpu = summary["rig"]["processes"]["live"]["cpu_percent"]
    print("live view:", json.dumps({k: live[k] for k in ("served_messages", "received_messages", "lost_messages",
                                                          "lag_p99_ns", "cpu_percent")}),
          "launcher cpu", cpu, "client", r["client"])
    assert cpu < 10.0, cpu
