"""Fuzzing the live stack: garbage on the nodes' receive keys while ``hil run`` runs.

One script runs inside a private network namespace (``hil.netns.wrap``): it starts
``hil run scenarios/paper_case2.yaml --duration 12`` in the background, connects a second Zenoh
client to the run's router, waits until both nodes are up, and then publishes, at the loop
rate (1 kHz) on each of ``<rig>/link/m2s/rx`` and ``<rig>/link/s2m/rx`` for up to 6 s
(at most 5000 each), random bytes, NaN and
infinite values (JSON ``NaN``, ``Infinity``, ``1e999``), wrong schemas, missing and extra
fields, negative and overflowing sequence numbers, and replays of samples the nodes already
received. It prints what it sent as one JSON object.

The run must end normally (every process exit code 0), the nodes' ``*/timing`` receive counters
in the recording must count exactly the malformed payloads that were sent (and the replays as
reordered/duplicate), the recorder must have kept them apart on ``_malformed/...``, the recorded
torques must stay finite and within the limits, and the CAN side must never have seen a bad
frame or a torque beyond the limit.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from hil import netns
from hil.can.bus import udp_multicast_supported
from hil.launcher import host_rate
from tests.stackrun import assert_not_unstable, judge_beside_the_control_path, timing_problems

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.netns
LIMIT = 8.0  # N m, both motors (below the drivers' 18 N m, so it is the controllers' limit that binds)
# garbage per key per second: one per loop tick. The run is at 500 Hz, as the deployment tests:
# this tests how the stack handles garbage, not the 1 kHz budget (e2e and bench_run do); at 1 kHz
# plus a fuzzer on a slow hour the rig itself fails and the run is invalid.
PACE = host_rate(500.0, None, quiet=True)
FUZZ_S = 6.0  # seconds of fuzzing (the script's loop)

SCRIPT = textwrap.dedent(r"""
    import json, os, random, signal, subprocess, sys, threading, time
    from hil.errors import TransportError
    from hil.messages import MasterSample, SlaveSample, decode, encode
    from hil.transport import ZenohNode, ZenohOptions

    def die_with_parent():
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    root, hil_run, pace = sys.argv[1], json.loads(sys.argv[2]), float(sys.argv[3])
    launched = time.monotonic()
    run = subprocess.Popen(hil_run, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           preexec_fn=die_with_parent)
    result = {"sent": {}, "malformed": {}, "replayed": {}}
    try:  # the stack's nodes run SCHED_FIFO; without it the fuzzer would get the CPU last
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(30))  # (Zenoh's threads inherit it)
        result["sched"] = "SCHED_FIFO 30"
    except (PermissionError, OSError, AttributeError):
        result["sched"] = "normal"
    zn = None
    try:
        t_end = time.monotonic() + 60
        while zn is None:
            if run.poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"hil run ended before its router was up: {run.poll()}")
            try:
                zn = ZenohNode(ZenohOptions(mode="client", connect=["tcp/127.0.0.1:7447"]), "fuzzer")
            except TransportError:
                time.sleep(0.3)
        alive = set()
        zn.watch_alive(lambda name, up: alive.add(name) if up else alive.discard(name))
        seen = {"link/m2s/rx": [], "link/s2m/rx": []}  # samples the nodes already received, to replay
        lock = threading.Lock()

        types = {"link/m2s/rx": MasterSample, "link/s2m/rx": SlaveSample}

        def keep(key, payload, _ns):
            try:
                decode(types[key], payload)
            except Exception:
                return
            with lock:
                seen[key].append(payload)

        # the nodes are live before their drivers; the samples flow once the devices are up too
        while not {"master", "slave", "device-master", "device-slave"} <= alive:
            if run.poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"the nodes did not come up: rc {run.poll()}")
            time.sleep(0.1)
        result["nodes_up_after_s"] = time.monotonic() - launched  # the run lasts 12 s from about 4 s on
        subs = [zn.subscribe(key, keep) for key in seen]
        # keep what the nodes receive, to replay it: 1.5 s of it once both links carry samples
        t_keep = time.monotonic() + 10
        while time.monotonic() < t_keep and not all(seen.values()):
            time.sleep(0.05)
        time.sleep(1.5)
        for sub in subs:  # then stop listening: the fuzzer needs the CPU
            sub.undeclare()
        result["kept"] = {key: len(v) for key, v in seen.items()}
        pubs = {key: zn.publisher(key, control=True) for key in seen}
        rng = random.Random(6)
        seq0 = 10**6

        def garbage(key, k):
            fields = {"seq": seq0 + k, "stamp_ns": time.time_ns(), "x_m": 0.1, "v_m": 0.0} \
                if key == "link/m2s/rx" else \
                {"seq": seq0 + k, "stamp_ns": time.time_ns(), "f_e": 0.1, "x_s": 0.0, "v_s": 0.0, "echo_seq": 1,
                 "echo_stamp_ns": 1, "hold_ns": 0}
            value_key = "x_m" if key == "link/m2s/rx" else "f_e"
            kind = k % 12
            if kind == 0:
                return rng.randbytes(rng.randrange(1, 80)), "bytes"
            if kind in (1, 2, 3):
                token = ["NaN", "Infinity", "1e999"][kind - 1]
                body = ",".join(f'"{n}":{token if n == value_key else json.dumps(v)}' for n, v in fields.items())
                return ("{" + body + "}").encode(), "non-finite"
            if kind == 4:
                return json.dumps({"hello": "world", "seq": [1, 2]}).encode(), "wrong schema"
            if kind == 5:
                return json.dumps({**fields, "extra": 1}).encode(), "extra field"
            if kind == 6:
                return json.dumps({n: v for n, v in fields.items() if n != "stamp_ns"}).encode(), "missing field"
            if kind == 7:
                return json.dumps({**fields, "seq": -5}).encode(), "negative seq"
            if kind == 8:
                return json.dumps({**fields, "seq": 2**64 + 3}).encode(), "overflowing seq"
            if kind == 9:
                return json.dumps({**fields, value_key: 5e9}).encode(), "out of bounds"
            ring = seen[key]  # kinds 10, 11: a sample the node received before the fuzzing began
            if not ring:
                return b"{", "truncated"
            return ring[rng.randrange(len(ring))], "replay"

        planned = 5000  # per key, made before the clock starts so that the loop only publishes
        plan = {}
        for key in seen:
            items = []
            for i in range(planned):
                payload, kind = garbage(key, i)
                try:
                    decode(types[key], payload)
                    bad = False
                except Exception:
                    bad = True
                items.append((payload, kind, bad))
            plan[key] = items
        counts = {key: {} for key in seen}
        burst = 5  # payloads per key per wake-up: pace per key (10 ms apart at 500 Hz)
        t0 = time.perf_counter()
        k = 0
        while k < planned and time.perf_counter() - t0 < 6.0:
            for _ in range(burst):
                for key, pub in pubs.items():
                    payload, kind, bad = plan[key][k]
                    pub.put(payload)
                    counts[key][kind] = counts[key].get(kind, 0) + 1
                    result["sent"][key] = result["sent"].get(key, 0) + 1
                    result["malformed"][key] = result["malformed"].get(key, 0) + bad
                    result["replayed"][key] = result["replayed"].get(key, 0) + (kind == "replay")
                k += 1
            time.sleep(max(0.0, t0 + k / pace - time.perf_counter()))
        result["fuzz_rate_hz"] = k / (time.perf_counter() - t0)
        result["kinds"] = counts
    finally:
        if zn is not None:
            zn.close()
        try:
            out, err = run.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            run.kill()
            out, err = run.communicate()
    result["rc"] = run.returncode
    result["stdout"] = out
    result["stderr"] = err[-4000:]
    print(json.dumps(result))
""")


@pytest.fixture(scope="module")
def fuzzed_run(tmp_path_factory):
    ok, why = netns.available()
    if not ok:
        pytest.skip(f"no private network namespace here (udp_multicast must not run in the host's): {why}")
    if not udp_multicast_supported():
        pytest.skip("python-can's udp_multicast needs msgpack (pip install 'python-can[multicast]')")
    tmp = tmp_path_factory.mktemp("fuzz_live")
    script = tmp / "fuzz_live.py"
    script.write_text(SCRIPT)
    for attempt in range(2):  # a rig invalid beyond a slow host's overruns runs once more
        out_dir = tmp / f"run{attempt}"
        proc = subprocess.run(netns.wrap([sys.executable, str(script), str(ROOT), json.dumps(hil_run(out_dir)),
                                          str(PACE)]), capture_output=True, text=True, timeout=150, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr[-4000:]
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        print(json.dumps({k: v for k, v in result.items() if k not in ("stdout", "stderr")}))
        result["timing_problems"] = timing_problems(json.loads(result["stdout"])) if result["rc"] in (0, 3) else []
        if not result["timing_problems"]:
            break
        print(f"attempt {attempt + 1}: the rig was invalid beyond a slow host's overruns: {result['timing_problems']}")
    return out_dir, result


def hil_run(out_dir: Path) -> list[str]:
    """The ``hil run`` the fuzzer attacks (and the control run, without the fuzzer)."""
    return [sys.executable, "-m", "hil", "run", "scenarios/paper_case2.yaml", "--duration", "12", "--out",
            str(out_dir), "--json", "--no-progress", "--rate", f"{PACE:g}",
            "--set", f"master.torque_limit={LIMIT}", "--set", f"slave.torque_limit={LIMIT}"]


def control_run(out_dir: Path) -> subprocess.CompletedProcess:
    """The fuzzed run's ``hil run`` without the fuzzer."""
    return subprocess.run(netns.wrap(hil_run(out_dir)), capture_output=True, text=True, timeout=150, cwd=ROOT)


def test_the_run_completes_normally(fuzzed_run):
    out_dir, r = fuzzed_run
    assert r["rc"] in (0, 3), r["stderr"]  # 3: an invalid rig, allowed only as below
    summary = json.loads(r["stdout"])
    # a slow host overran 0.55-0.65 % of the nodes' ticks under the fuzzing in CI: allowed (and
    # decided at the end when both attempts were invalid beyond that)
    assert set(summary["exit_codes"].values()) == {0}, summary["exit_codes"]
    assert_not_unstable(summary, invalid_ok=summary["rig"]["status"] == "invalid")
    # however long the stack took to come up (25 s on a loaded machine), the run lasts its 12 s
    # from t0, which hil run sets once everything is up: the counts below show the fuzzing hit it
    assert r["fuzz_rate_hz"] > 0.3 * PACE, r["sched"]  # measured 0.5-0.9 of the pace here
    for key in ("link/m2s/rx", "link/s2m/rx"):
        assert r["kept"][key] > 100
        assert r["sent"][key] > 0.25 * PACE * FUZZ_S and r["malformed"][key] > 0.6 * r["sent"][key]
        assert r["replayed"][key] > 50
    for name in ("master", "slave", "recorder", "relay", "device-master", "device-slave"):
        log = (out_dir / "logs" / f"{name}.log").read_text()
        assert "Traceback" not in log, (name, log[-3000:])
    if r["timing_problems"]:
        judge_beside_the_control_path(r["timing_problems"], lambda: control_run(out_dir.parent / "control"),
                                      "the fuzzer")


def _last_timing(rec, topic):
    msgs = list(rec.messages(topic))
    assert msgs, topic
    return msgs[-1].message


def test_nodes_count_every_malformed_payload(fuzzed_run):
    from hil.recording import open_recording

    out_dir, r = fuzzed_run
    with open_recording(out_dir / "run.mcap") as rec:
        for role, key in (("slave", "link/m2s/rx"), ("master", "link/s2m/rx")):
            t = _last_timing(rec, f"{role}/timing")
            assert t.rx.malformed == r["malformed"][key], (role, t.rx, r["malformed"][key])
            assert t.rx.reordered + t.rx.duplicate >= r["replayed"][key], (role, t.rx)
            assert t.device is None or (t.device.malformed == 0 and t.device.faults == 0), t.device


def test_recorder_keeps_malformed_payloads_apart(fuzzed_run):
    from hil.messages import MasterSample, SlaveSample, decode
    from hil.recording import open_recording

    out_dir, r = fuzzed_run
    with open_recording(out_dir / "run.mcap") as rec:
        counts = json.loads(rec.metadata()["hil.recorder"]["channels"])
        for key, type_ in (("link/m2s/rx", MasterSample), ("link/s2m/rx", SlaveSample)):
            assert counts[key]["malformed"] == r["malformed"][key], counts[key]
            bad = list(rec.raw_messages(f"_malformed/{key}"))
            assert len(bad) == r["malformed"][key]
            for m in bad:
                with pytest.raises(Exception):  # noqa: B017 - any decode error
                    decode(type_, m.data)
            for m in rec.raw_messages(key):  # the channel itself holds only valid samples
                decode(type_, m.data)


def test_torques_stay_finite_and_within_limits(fuzzed_run):
    from hil.recording import open_recording

    out_dir, _ = fuzzed_run
    lsb = 2 * 18.0 / 4095
    with open_recording(out_dir / "run.mcap") as rec:
        u_m = rec.table("master/telemetry", ["u_m"])["u_m"]
        u_s = rec.table("slave/telemetry", ["u_s"])["u_s"]
        assert u_m.size > 0.6 * 12 * PACE and u_s.size > 0.6 * 12 * PACE  # the run's rate is the pace
        for u in (u_m, u_s):
            assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= LIMIT
        for site in ("master", "slave"):
            cmd = rec.table(f"can/{site}/motor_command", ["kind", "torque", "kp", "kd"])
            is_cmd = cmd["kind"] == "command"
            assert np.all(np.isfinite(cmd["torque"]))
            assert np.max(np.abs(cmd["torque"][is_cmd])) <= LIMIT + lsb
            assert not np.any(cmd["kp"][is_cmd]) and not np.any(cmd["kd"][is_cmd])
            reply = rec.table(f"can/{site}/motor_reply", ["torque", "fault"])
            assert np.all(np.isfinite(reply["torque"])) and np.max(np.abs(reply["torque"])) <= LIMIT + lsb
            t = _last_timing(rec, f"device/{site}/timing")
            assert t.rx is None or t.rx.malformed == 0, t.rx  # no bad frame reached a driver
