"""``hil device`` as real processes on udp_multicast, inside a private network namespace.

One script runs inside the namespace (``hil.netns.wrap``): it starts a Zenoh router and both
devices (master and slave, each on its own group and port), talks to each with a MotorClient
from the script's process, checks that the two buses do not hear each other, measures the
command-to-reply latency, sees the devices' liveliness tokens and timing, then stops one device
with SIGINT and the other with SIGTERM. It prints one JSON object.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil import netns
from hil.can.bus import udp_multicast_supported

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.netns

SCRIPT = textwrap.dedent(r"""
    import json, os, signal, socket, subprocess, sys, tempfile, time
    import numpy as np
    from hil.can.bus import default_can_specs, open_bus
    from hil.can.client import MotorClient
    from hil.models.devices import load_device
    from hil.messages import LoopTiming, decode
    from hil.transport import ZenohNode, ZenohOptions
    from hil.observe import subscribe_observed

    def die_with_parent():  # no orphaned device if this script is killed
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    root, scenario = sys.argv[1], sys.argv[2]
    out = {"inside": os.environ.get("HIL_NETNS"),
           "ifaces": sorted(n for _, n in socket.if_nameindex())}
    specs = default_can_specs()
    out["specs"] = specs
    endpoint = "tcp/127.0.0.1:17448"
    router = ZenohNode(ZenohOptions(mode="router", connect=[], listen=[endpoint]), "test-router")
    alive, timing = set(), []
    router.watch_alive(lambda name, up: alive.add(name) if up else alive.discard(name))
    # the devices' timing travels in their observer batches (hil.observe)
    subscribe_observed(router, {t: lambda key, payload, _ns: timing.append((key, decode(LoopTiming, payload)))
                                for t in ("device/master/timing", "device/slave/timing")})
    procs, logs = {}, {}
    logdir = tempfile.mkdtemp()
    try:
        for role in ("master", "slave"):
            logs[role] = open(os.path.join(logdir, role + ".err"), "w+")
            procs[role] = subprocess.Popen(
                [sys.executable, "-m", "hil", "device", "--role", role, "--scenario", scenario,
                 "--can", specs[role],
                 "--connect", endpoint] + sys.argv[3:],
                stdout=subprocess.DEVNULL, stderr=logs[role], text=True, cwd=root,
                preexec_fn=die_with_parent)
        devices = {r: load_device(f"{root}/devices/paper_{r}.yaml") for r in ("master", "slave")}
        result = {}
        with open_bus(specs["master"]) as mbus, open_bus(specs["slave"]) as sbus:
            dm, ds = devices["master"], devices["slave"]
            clients = {"master": MotorClient(mbus, dm.motor, dm.force_sensor),
                       "slave": MotorClient(sbus, ds.motor, ds.force_sensor)}
            t_start = time.monotonic()
            for role, cl in clients.items():
                while cl.wait_reply(-1, 0.05) is None:
                    cl.enter_motor_mode()
                    if time.monotonic() - t_start > 30 or procs[role].poll() is not None:
                        logs[role].seek(0)
                        raise SystemExit(f"{role} device did not answer: rc {procs[role].poll()} "
                                         f"{logs[role].read()}")
            out["startup_s"] = time.monotonic() - t_start
            for role, cl in clients.items():
                lat, faults = [], 0
                # the watchdog expired while the other device started: re-enter (zero command)
                n = cl.latest_reply.count
                cl.enter_motor_mode()
                r = cl.wait_reply(n, 1.0)
                if r is None:
                    raise SystemExit(f"{role} device did not answer enter")
                out[f"{role}_reenter_fault"] = r.fault
                f0 = cl.latest_force
                t0 = time.monotonic()
                for i in range(600):
                    sent = time.time_ns()
                    cl.command_torque(1.0 if role == "master" else 3.0)
                    nxt = cl.wait_reply(r.count, 0.5)
                    if nxt is None:
                        continue
                    r = nxt
                    lat.append(r.recv_ns - sent)
                    faults += r.fault != 0
                    time.sleep(max(0.0, t0 + (i + 1) * 1e-3 - time.monotonic()))
                f1 = cl.latest_force
                elapsed = time.monotonic() - t0
                cl.command_torque(0.0)
                cl.exit_motor_mode()
                lat = np.array(lat, dtype=float)
                result[role] = {
                    "replies": int(lat.size), "faults": faults,
                    "p50_us": float(np.percentile(lat, 50) / 1e3),
                    "p99_us": float(np.percentile(lat, 99) / 1e3),
                    "max_us": float(lat.max() / 1e3),
                    "position": r.position, "torque": r.torque,
                    "force": f1.force, "force_rate_hz": (f1.count - f0.count) / elapsed,
                    "force_seq_gap": (f1.seq - f0.seq) % 65536 - (f1.count - f0.count),
                    "counters": cl.counters,
                }
            time.sleep(1.2)  # one timing report
            out["alive"] = sorted(alive)
            out["timing_keys"] = sorted({k for k, _ in timing})
            out["timing_nodes"] = sorted({t.node for _, t in timing})
            for cl in clients.values():
                cl.close()
        procs["master"].send_signal(signal.SIGINT)
        procs["slave"].send_signal(signal.SIGTERM)
        for role, p in procs.items():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            logs[role].seek(0)
            result[role]["rc"] = p.returncode
            result[role]["stderr"] = logs[role].read()[-2000:]
        time.sleep(0.5)
        out["alive_after"] = sorted(alive)
        out["result"] = result
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        router.close()
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def netns_run(tmp_path_factory):
    ok, why = netns.available()
    if not ok:
        pytest.skip(
            f"no private network namespace here (udp_multicast must not run in the host's): {why}"
        )
    if not udp_multicast_supported():
        pytest.skip(
            "python-can's udp_multicast needs msgpack (pip install 'python-can[multicast]')"
        )
    script = tmp_path_factory.mktemp("netns") / "run_devices.py"
    script.write_text(SCRIPT)
    extra = os.environ.get(
        "HIL_TEST_DEVICE_ARGS", "--no-rt"
    ).split()  # e.g. "" to measure with SCHED_FIFO
    argv = netns.wrap(
        [
            sys.executable,
            str(script),
            str(ROOT),
            str(ROOT / "scenarios" / "paper_case1.yaml"),
            *extra,
        ]
    )
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=90, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-4000:]
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    print(
        json.dumps(
            {
                r: {k: v for k, v in d.items() if k.endswith("_us") or k == "force_rate_hz"}
                for r, d in data["result"].items()
            }
        )
    )
    return data


def test_runs_inside_a_private_namespace(netns_run):
    assert netns_run["inside"] == "1" and netns_run["ifaces"] == ["lo"]
    assert netns_run["specs"] == {
        "master": "udp_multicast:239.74.0.1:43101",
        "slave": "udp_multicast:239.74.0.2:43102",
    }


def test_watchdog_gap_is_reported(netns_run):
    # both watchdogs expired during start-up: the reply to the next frame (enter) reports the gap
    assert netns_run["slave_reenter_fault"] == 0x80


def test_devices_answer_every_command_quickly(netns_run):
    for role, r in netns_run["result"].items():
        assert r["replies"] >= 590, (role, r["replies"])
        assert r["faults"] == 0
        assert r["p50_us"] < 5000, (role, r["p50_us"])
        assert r["counters"]["malformed"] == 0 and r["counters"]["other_motor"] == 0


def test_the_two_buses_are_separate(netns_run):
    for role, r in netns_run["result"].items():
        # a master client hearing the slave's bus would count other_motor / unknown_id
        assert r["counters"]["unknown_id"] == 0, (role, r["counters"])


def test_motion_and_force_stream(netns_run):
    m, s = netns_run["result"]["master"], netns_run["result"]["slave"]
    assert m["position"] > 0.0 and s["position"] > 0.0
    assert m["torque"] == pytest.approx(1.0, abs=0.01) and s["torque"] == pytest.approx(
        3.0, abs=0.01
    )
    # master: F_h of the step operator (amplitude 1 from 1 s; the run is a few seconds old by now)
    assert m["force"] == 1.0
    # slave: F_e = K_e x_s with the paper's K_e = 1
    assert s["force"] == pytest.approx(s["position"], abs=0.005)
    for r in (m, s):
        assert r["force_rate_hz"] == pytest.approx(1000, rel=0.2)
        assert r["force_seq_gap"] == 0  # no force frame lost


def test_liveliness_and_timing(netns_run):
    assert {"device-master", "device-slave"} <= set(netns_run["alive"])
    assert not {"device-master", "device-slave"} & set(netns_run["alive_after"])
    assert netns_run["timing_keys"] == ["device/master/timing", "device/slave/timing"]
    assert netns_run["timing_nodes"] == ["device-master", "device-slave"]


def test_sigint_and_sigterm_stop_cleanly(netns_run):
    for role, r in netns_run["result"].items():
        assert r["rc"] == 0, (role, r["stderr"])
        assert "Traceback" not in r["stderr"]
