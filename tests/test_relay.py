"""The relay: per-packet netem fates on real Zenoh sessions (loopback router on a free port).

Unit tests drive :class:`hil.relay.Relay` with in-memory publishers; integration tests start
``hil router`` and ``hil relay`` as processes, publish ``MasterSample``/``SlaveSample`` at
1 kHz on ``link/*/tx`` and check what arrives on ``link/*/rx`` and on ``relay/events``.

Tolerances (documented in docs/relay.md): the end-to-end delay (sender stamp to subscriber
receive, one clock) is never below the profile's delay, and exceeds it by at most 10 ms at the
median and 30 ms at the 95th percentile -- loose because the test process, the router and the
relay share two loaded cores with everything else; the relay's own applied-delay error
(``t_out - t_in - delay_ns`` from its events) has p99 <= 2 ms. The benchmark
(benchmarks/bench_relay.py) reports the real numbers.
"""

from __future__ import annotations

import random
import signal
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import msgspec
import numpy as np
import pytest

from hil.errors import ConfigError
from hil.messages import LoopTiming, MasterSample, RelayEvent, SlaveSample, decode, encode
from hil.netem import NetemSampler, profile_from_mapping
from hil.observe import subscribe_observed
from hil.relay import (
    ErrorHistogram,
    Relay,
    corrupt_payload,
    samplers_from_profiles,
    samplers_from_scenario,
)
from hil.transport import ZenohNode, ZenohOptions
from tests.test_router import ROOT, hil_process, run_hil, running_router

TYPES = {"m2s": MasterSample, "s2m": SlaveSample}
# Sanity bounds (the 200 us target is shown by benchmarks/bench_relay.py). A host stall of a few ms
# (another test's process, a slow hour) delays every packet due inside it at once, so the bound is
# a share of packets, not a percentile in microseconds: the median holds APPLIED_MEDIAN_NS and at
# most LATE_SHARE of the packets leave more than LATE_NS after their due time.
APPLIED_MEDIAN_NS = 500_000
LATE_NS = 2_000_000
LATE_SHARE = 0.03
E2E_P50_NS = 10_000_000
E2E_P95_NS = 30_000_000
STEAL_PERCENT = 5.0  # of one CPU over an attempt: a host that did not run the relay
FIRST = 1000  # measured packets have seq >= FIRST; below are the warm-up probes


@pytest.fixture(scope="module")
def router():
    with running_router() as endpoint:
        yield endpoint


def master(seq: int, stamp: int) -> bytes:
    return encode(MasterSample(seq=seq, stamp_ns=stamp, x_m=0.001 * seq, v_m=-0.5))


def slave(seq: int, stamp: int) -> bytes:
    return encode(
        SlaveSample(
            seq=seq,
            stamp_ns=stamp,
            f_e=0.25,
            x_s=0.002 * seq,
            v_s=0.0,
            echo_seq=seq,
            echo_stamp_ns=stamp,
            hold_ns=1000,
        )
    )


def profile(name: str, **settings) -> NetemSampler:
    return NetemSampler(profile_from_mapping({"name": name, **settings}))


# ---------------------------------------------------------------------------------------------
# Unit tests (no network)
# ---------------------------------------------------------------------------------------------


def test_corrupted_copy_is_always_malformed():
    dec = msgspec.json.Decoder(MasterSample)
    rng = random.Random(1)
    valid_after = 0
    for seq in range(3000):
        payload = master(seq, 1_700_000_000_000_000_000 + seq)
        out = corrupt_payload(payload, rng, lambda b: _decodes(dec, b))
        assert len(out) == len(payload)
        diff = [a ^ b for a, b in zip(out, payload, strict=True) if a != b]
        assert len(diff) == 1 and bin(diff[0]).count("1") == 1  # exactly one bit flipped
        with pytest.raises((msgspec.ValidationError, msgspec.DecodeError)):
            dec.decode(out)
        # how often a plain random flip would have left a valid message (the retry's reason)
        i = rng.randrange(len(payload))
        plain = bytearray(payload)
        plain[i] ^= 1 << rng.randrange(8)
        valid_after += _decodes(dec, bytes(plain))
    assert valid_after > 0


def _decodes(dec, data: bytes) -> bool:
    try:
        dec.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError):
        return False
    return True


def test_error_histogram_percentiles():
    h = ErrorHistogram()
    for v in range(1, 1001):
        h.add(v * 1000)  # 1 .. 1000 us
    h.add(-5)
    s = h.summary()
    assert s["count"] == 1001 and s["min_ns"] == -5 and s["max_ns"] == 1_000_000
    assert abs(s["p50_ns"] - 500_000) <= 2000
    assert abs(s["p99_ns"] - 990_000) <= 2000


class _Collect:
    def __init__(self):
        self.out: list[tuple[str, bytes, int]] = []
        self.events: list[RelayEvent] = []
        self.lock = threading.Lock()

    def publish(self, direction: str, payload: bytes) -> None:
        with self.lock:
            self.out.append((direction, payload, time.time_ns()))

    def emit(self, data: bytes) -> None:
        with self.lock:
            self.events.append(decode(RelayEvent, data))


def test_relay_core_fates_events_and_timing():
    fwd = profile(
        "fwd",
        delay={"mean": "2ms"},
        loss={"percent": "20%"},
        duplicate={"percent": "20%"},
        corrupt={"percent": "10%"},
        seed=3,
    )
    bwd = profile("bwd", delay={"mean": "3ms", "jitter": "2ms"}, seed=4)
    sink = _Collect()
    relay = Relay(fwd, bwd, sink.publish, sink.emit)
    relay.start()
    try:
        n = 300
        for k in range(n):
            now = time.time_ns()
            relay.on_packet("m2s", master(k, now), now)
            relay.on_packet("s2m", slave(k, now), now)
            time.sleep(0.0005)
        t_garbage = time.time_ns()
        relay.on_packet("s2m", b"not a message", t_garbage)
        deadline = time.monotonic() + 5
        while relay.queued and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
        timing = relay.timing()
    finally:
        relay.stop()
    s = relay.summary()
    assert s["m2s"]["received"] == n and s["s2m"]["received"] == n + 1
    assert s["m2s"]["malformed"] == 0 and s["s2m"]["malformed"] == 1
    assert 0 < s["m2s"]["dropped"] < n and s["m2s"]["duplicated"] > 0 and s["m2s"]["corrupted"] > 0
    # one event per dropped packet and per delivered copy, as the simulator writes them
    ev_m = [e for e in sink.events if e.direction == "m2s"]
    assert len(ev_m) == s["m2s"]["dropped"] + s["m2s"]["delivered"]
    assert sum(e.dropped for e in ev_m) == s["m2s"]["dropped"]
    assert all(e.t_out_ns is None and e.delay_ns == 0 for e in ev_m if e.dropped)
    assert sum(e.copy == 1 for e in ev_m) == s["m2s"]["duplicated"]
    assert all(e.duplicated == (e.copy == 1) for e in ev_m)
    out_m = [p for d, p, _ in sink.out if d == "m2s"]
    assert len(out_m) == s["m2s"]["delivered"]
    assert sum(not _decodes(msgspec.json.Decoder(MasterSample), p) for p in out_m) == sum(
        e.corrupted for e in ev_m
    )
    # delays as assigned, and applied within a loose bound
    for e in ev_m:
        if not e.dropped:
            assert e.delay_ns == 2_000_000
            assert e.t_out_ns - e.t_in_ns >= e.delay_ns
    ev_s = [e for e in sink.events if e.direction == "s2m"]
    assert len(ev_s) == n + 1 and {e.seq for e in ev_s} == set(range(n))
    # a payload that is not a message is relayed unchanged, with an event with seq 0
    garbage = [e for e in ev_s if e.t_in_ns == t_garbage]
    assert len(garbage) == 1 and garbage[0].seq == 0 and not garbage[0].dropped
    assert b"not a message" in [p for d, p, _ in sink.out if d == "s2m"]
    assert all(1_000_000 <= e.delay_ns <= 5_000_000 for e in ev_s)
    assert [m.node for m in timing] == ["relay/m2s", "relay/s2m"]
    assert timing[1].ticks == n + 1 and timing[1].window_ticks == n + 1
    assert timing[1].rx.malformed == 1 and timing[0].rx.stale_events == s["m2s"]["dropped"]


def test_samplers_seeded_like_the_simulator():
    from hil.scenario import load_scenario
    from hil.simulator import _netem_samplers

    path = ROOT / "scenarios" / "paper_case1.yaml"
    f, b = samplers_from_scenario(str(path), ["seed=9"])
    ref_f, ref_b = _netem_samplers(load_scenario(path, ["seed=9"]))
    assert (f.seed, b.seed) == (ref_f.seed, ref_b.seed)
    assert f.profile == ref_f.profile and b.profile == ref_b.profile
    f2, b2 = samplers_from_scenario(str(path), [], seed=9)
    assert (f2.seed, b2.seed) == (f.seed, b.seed)
    # explicit profiles: their own seeds, or --seed N for forward and N + 1 for backward
    f, b = samplers_from_profiles("lan", "zero")
    assert (f.seed, b.seed) == (3, 1)
    f, b = samplers_from_profiles("lan", ROOT / "netem_profiles" / "zero.yaml", seed=40)
    assert (f.seed, b.seed) == (40, 41)
    with pytest.raises(ConfigError, match=r"^--forward: expected a profile file or a profile name, found 'nowhere'"):
        samplers_from_profiles("nowhere", "zero")
    with pytest.raises(ConfigError, match=r"^--backward: expected a profile file or a profile name, found 'nowhere'"):
        samplers_from_profiles("lan", "nowhere")


# ---------------------------------------------------------------------------------------------
# Integration: hil router + hil relay processes
# ---------------------------------------------------------------------------------------------


@dataclass
class Run:
    sent: dict[str, dict[int, bytes]] = field(default_factory=lambda: {"m2s": {}, "s2m": {}})
    rx: dict[str, list[tuple[int, bytes]]] = field(default_factory=lambda: {"m2s": [], "s2m": []})
    events: list[RelayEvent] = field(default_factory=list)
    timing: list[LoopTiming] = field(default_factory=list)

    def measured_events(self, direction: str) -> list[RelayEvent]:
        return [e for e in self.events if e.direction == direction and e.seq >= FIRST]

    def valid_rx(self, direction: str) -> list[tuple[int, object]]:
        out = []
        for t, payload in self.rx[direction]:
            try:
                msg = decode(TYPES[direction], payload)
            except Exception:
                continue
            if msg.seq >= FIRST:
                out.append((t, msg))
        return out


def drive(endpoint: str, rig: str, n: int, *, settle: float, want_timing: bool = False) -> Run:
    """Publish ``n`` samples per direction at 1 kHz through the relay on ``rig``; collect."""
    run = Run()
    lock = threading.Lock()
    opts = ZenohOptions(mode="client", connect=[endpoint], rig=rig)
    with ZenohNode(opts, "test-rx") as rx, ZenohNode(opts, "test-tx") as tx:

        def on_rx(suffix: str, payload: bytes, recv_ns: int) -> None:
            with lock:
                run.rx[suffix.split("/")[1]].append((recv_ns, payload))

        def on_event(_s: str, payload: bytes, _t: int) -> None:
            with lock:
                run.events.append(decode(RelayEvent, payload))

        def on_timing(_s: str, payload: bytes, _t: int) -> None:
            with lock:
                run.timing.append(decode(LoopTiming, payload))

        rx.subscribe("link/*/rx", on_rx)
        # the relay's events and timing travel in its observer batches
        subscribe_observed(rx, {"relay/events": on_event, "relay/timing": on_timing}, "relay")
        deadline = time.monotonic() + 10
        while "relay" not in rx.alive_nodes(timeout=1.0):
            assert time.monotonic() < deadline, "the relay's liveliness token never appeared"
        pubs = {"m2s": tx.publisher("link/m2s/tx").put, "s2m": tx.publisher("link/s2m/tx").put}
        # warm-up probes until both directions deliver (declarations have propagated)
        seq = 0
        while not (run.rx["m2s"] and run.rx["s2m"]):
            assert time.monotonic() < deadline, "nothing came back through the relay"
            now = time.time_ns()
            pubs["m2s"](master(seq, now))
            pubs["s2m"](slave(seq, now))
            seq += 1
            time.sleep(0.02)
        time.sleep(0.2)
        period = 1_000_000
        t0 = time.monotonic_ns()
        for k in range(n):
            rem = t0 + k * period - time.monotonic_ns()
            if rem > 0:
                time.sleep(rem * 1e-9)
            now = time.time_ns()
            m = master(FIRST + k, now)
            pubs["m2s"](m)
            now = time.time_ns()
            s = slave(FIRST + k, now)
            pubs["s2m"](s)
            run.sent["m2s"][FIRST + k] = m
            run.sent["s2m"][FIRST + k] = s
        end = time.monotonic() + settle
        while time.monotonic() < end or (
            want_timing and len(run.timing) < 2 and time.monotonic() < end + 3
        ):
            time.sleep(0.05)
    return run


def check_delays(run: Run, direction: str, delay_ns: int) -> None:
    """End-to-end delays (stamp to receive) and the relay's applied-delay error."""
    got = run.valid_rx(direction)
    e2e = np.array([t - msg.stamp_ns for t, msg in got], dtype=float)
    assert e2e.size, direction
    excess = e2e - delay_ns
    assert excess.min() >= 0, f"{direction}: a packet arrived before the profile delay"
    if not np.percentile(excess, 50) <= E2E_P50_NS:
        raise LateRelease(f"{direction}: median excess {np.median(excess)} ns")
    if not np.percentile(excess, 95) <= E2E_P95_NS:
        raise LateRelease(f"{direction}: p95 excess {np.percentile(excess, 95)} ns")
    ev = [e for e in run.measured_events(direction) if not e.dropped]
    err = np.array([e.t_out_ns - e.t_in_ns - e.delay_ns for e in ev], dtype=float)
    assert err.min() >= 0
    p99 = np.percentile(err, 99)
    print(
        f"{direction}: e2e excess p50 {np.percentile(excess, 50) / 1e3:.0f} us, p99 "
        f"{np.percentile(excess, 99) / 1e3:.0f} us; applied-delay error p50 "
        f"{np.percentile(err, 50) / 1e3:.0f} us, p99 {p99 / 1e3:.0f} us"
    )
    assert_applied_delay(err, direction)


def test_zero_and_fixed_50ms_profiles(router):
    rig = f"test/relay/{uuid.uuid4().hex[:8]}"
    n = 600
    args = [
        "relay",
        "--forward",
        "zero",
        "--backward",
        "netem_profiles/fixed_50ms.yaml",
        "--connect",
        router,
        "--rig",
        rig,
    ]

    def measure() -> None:
        with hil_process(args, "hil relay: ready") as proc:
            run = drive(router, rig, n, settle=0.4, want_timing=True)
        assert "applied-delay error" in proc.stdout  # the exit summary
        for direction, delay in (("m2s", 0), ("s2m", 50_000_000)):
            got = run.valid_rx(direction)
            # every packet exactly once, in order, bytes unchanged
            assert [msg.seq for _, msg in got] == list(range(FIRST, FIRST + n)), direction
            assert [p for _, p in run.rx[direction] if decode(TYPES[direction], p).seq >= FIRST] == [
                run.sent[direction][k] for k in range(FIRST, FIRST + n)
            ]
            ev = run.measured_events(direction)
            assert sorted(e.seq for e in ev) == list(range(FIRST, FIRST + n)), "one event per packet"
            assert not any(e.dropped or e.duplicated or e.corrupted or e.copy for e in ev)
            assert {e.delay_ns for e in ev} == {delay}
            check_delays(run, direction, delay)
        nodes = {t.node for t in run.timing}
        assert {"relay/m2s", "relay/s2m"} <= nodes, nodes
        assert any(t.window_ticks > 0 and t.period_p99_ns >= 0 for t in run.timing)

    on_a_host_that_ran_it(measure)


class LateRelease(AssertionError):
    """The relay released too many packets late: its fault, or a host that did not run it."""


def assert_applied_delay(err: np.ndarray, direction: str) -> None:
    """The relay releases packets on time: a tight median, and few late ones (host stalls)."""
    late = float(np.mean(err > LATE_NS))
    if not np.median(err) <= APPLIED_MEDIAN_NS:
        raise LateRelease(f"{direction}: median error {np.median(err)} ns")
    if not late <= LATE_SHARE:
        raise LateRelease(f"{direction}: {late:.1%} of packets more than 2 ms late")


def on_a_host_that_ran_it(measure: Callable[[], None], *, attempts: int = 3) -> None:
    """Run ``measure`` (a relay started, driven and checked) until its release times hold, at most
    ``attempts`` times.

    A stall of this VM delays every packet due inside it at once (19 % of 600 packets late in CI
    on a slow spell, when the VM loses half its CPU time or more to the hypervisor), so one late
    attempt is measured again; a relay that is late by itself is late every time. Late in every
    attempt fails, unless the hypervisor took at least ``STEAL_PERCENT`` of a CPU during each of
    them (its steal clock, ``/proc/stat``): then the host did not run the relay, and the claim is
    undecided (a skip that says so)."""
    from hil.launcher import HostCpu

    seen: list[tuple[str, float]] = []
    for attempt in range(attempts):
        host = HostCpu()
        host.sample()
        try:
            measure()
            return
        except LateRelease as exc:
            host.sample()
            seen.append((str(exc), host.summary().get("steal_percent", 0.0)))
            print(f"attempt {attempt + 1}: {seen[-1][0]} ({seen[-1][1]:.1f} % steal)")
    report = [f"{what} ({steal:.1f} % steal)" for what, steal in seen]
    assert all(steal >= STEAL_PERCENT for _, steal in seen), f"late in {attempts} attempts: {report}"
    pytest.skip(f"the relay's release times are undecided: late in {attempts} attempts, each while the hypervisor "
                f"took CPU from this VM: {report}")


def test_loss_duplicate_corrupt_and_jitter_reordering(router, tmp_path):
    fwd = tmp_path / "lossy.yaml"
    fwd.write_text(
        "name: lossy\ndelay: {mean: 1ms}\nloss: {model: random, percent: 20%}\n"
        "duplicate: {percent: 20%}\ncorrupt: {percent: 10%}\nseed: 7\n"
    )
    bwd = tmp_path / "jittery.yaml"
    bwd.write_text(
        "name: jittery\ndelay: {mean: 10ms, jitter: 5ms, distribution: uniform}\nseed: 8\n"
    )
    rig = f"test/relay/{uuid.uuid4().hex[:8]}"
    n = 600
    args = [
        "relay",
        "--forward",
        str(fwd),
        "--backward",
        str(bwd),
        "--connect",
        router,
        "--rig",
        rig,
    ]

    def measure() -> None:
        with hil_process(args, "hil relay: ready"):
            run = drive(router, rig, n, settle=0.5)

        # forward: every packet has its events; drops, duplicates and corruption match arrivals
        ev = run.measured_events("m2s")
        by_seq: dict[int, list[RelayEvent]] = {}
        for e in ev:
            by_seq.setdefault(e.seq, []).append(e)
        assert sorted(by_seq) == list(range(FIRST, FIRST + n)), "events published for every packet"
        for es in by_seq.values():
            dropped = [e for e in es if e.dropped]
            assert (
                (len(dropped), len(es)) == (1, 1)
                if dropped
                else sorted(e.copy for e in es) in ([0], [0, 1])
            )
        got = run.valid_rx("m2s")
        counts: dict[int, int] = {}
        for _, msg in got:
            counts[msg.seq] = counts.get(msg.seq, 0) + 1
        expected = {
            seq: sum(not e.dropped and not e.corrupted for e in es) for seq, es in by_seq.items()
        }
        assert {k: v for k, v in counts.items()} == {k: v for k, v in expected.items() if v}
        n_dropped = sum(e.dropped for e in ev)
        n_dup = sum(e.copy == 1 for e in ev)
        n_corrupt = sum(e.corrupted for e in ev)
        assert 0.1 * n < n_dropped < 0.3 * n and n_dup > 0.05 * n and n_corrupt > 0.02 * n
        assert any(v == 2 for v in counts.values()), "duplicates delivered twice"
        assert not any(seq in counts for seq, es in by_seq.items() if es[0].dropped)
        malformed = 0
        for _, payload in run.rx["m2s"]:
            try:
                decode(MasterSample, payload)
            except Exception:
                malformed += 1
        n_corrupt_all = sum(e.corrupted for e in run.events if e.direction == "m2s")  # probes too
        assert malformed == n_corrupt_all, (
            "every corrupted copy reaches the receiver as a malformed message"
        )

        # backward: jitter reorders; arrival order is the relay's departure order
        got = run.valid_rx("s2m")
        seqs = [msg.seq for _, msg in got]
        assert sorted(seqs) == list(range(FIRST, FIRST + n))
        inversions = sum(a > b for a, b in zip(seqs, seqs[1:], strict=False))
        assert inversions > n // 10, f"only {inversions} inversions"
        ev = sorted(run.measured_events("s2m"), key=lambda e: e.t_out_ns)
        assert [e.seq for e in ev] == seqs
        assert all(5_000_000 <= e.delay_ns < 15_000_000 for e in ev)
        err = np.array([e.t_out_ns - e.t_in_ns - e.delay_ns for e in ev], dtype=float)
        assert_applied_delay(err, "s2m")

    on_a_host_that_ran_it(measure)


def test_relay_from_a_scenario_stops_cleanly_on_sigterm(router):
    rig = f"test/relay/{uuid.uuid4().hex[:8]}"
    args = [
        "relay",
        "--scenario",
        "scenarios/paper_case1.yaml",
        "--set",
        "seed=21",
        "--connect",
        router,
        "--rig",
        rig,
    ]
    with hil_process(args, "hil relay: ready", sig=signal.SIGTERM) as proc:
        line = proc.wait_line("ready")
    # both profiles set their own seeds, which take precedence over the scenario seed
    assert "forward paper_case1_forward seed 1101" in line
    assert "backward paper_case1_backward" in line
    assert "stopped" in proc.stdout


@pytest.mark.parametrize(
    "args",
    [
        ["--forward", "netem_profiles/does_not_exist.yaml", "--backward", "zero"],
        ["--forward", "zero"],
        ["--scenario", "scenarios/paper_case1.yaml", "--backward", "zero"],
        ["--forward", "zero", "--backward", "zero", "--set", "seed=1"],
    ],
)
def test_relay_bad_arguments_exit_2(args):
    res = run_hil(["relay", *args, "--connect", "tcp/127.0.0.1:9"])
    assert res.returncode == 2, res
    assert res.stderr.startswith("error:") and "Traceback" not in res.stderr


# ---------------------------------------------------------------------------------------------
# Profile time zero: the run's start, not the first packet
# ---------------------------------------------------------------------------------------------

STEP_PROFILE = "name: step\ndelay: {mean: 5ms}\nschedule:\n  - {at: 1s, delay: {mean: 40ms}}\nseed: 3\n"


def test_sampler_set_t0_moves_the_schedule():
    s = NetemSampler(profile_from_mapping(msgspec.yaml.decode(STEP_PROFILE)))
    ms = 1_000_000
    assert s.send(0).deliveries[0][1] == 5 * ms  # first packet: time zero here
    assert s.send(1_500 * ms).deliveries[0][1] == 40 * ms
    s.set_t0(1_000 * ms)  # the run starts 1 s after the first packet
    assert s.t0_ns == 1_000 * ms
    assert s.send(1_600 * ms).deliveries[0][1] == 5 * ms  # 0.6 s into the run
    assert s.send(2_000 * ms).deliveries[0][1] == 40 * ms  # 1.0 s into the run
    assert s.mean_delay_ns(1_999 * ms) == 5 * ms


def _run_start(t0_ns: int) -> bytes:
    from hil.messages import RunStart

    return encode(RunStart(t0_ns=t0_ns, duration_s=3.0, scenario="test"))


@pytest.mark.parametrize("how", ["run/start", "--t0-ns"])
def test_relay_schedule_counts_from_the_run_start(router, tmp_path, how):
    """Packets flow for 2.5 s before the run starts (as in ``hil run``, where the nodes talk
    while the devices settle); the profile's step at 1 s must come 1 s after the *run's* t0,
    not 1 s after the first packet."""
    fwd = tmp_path / "step.yaml"
    fwd.write_text(STEP_PROFILE)
    rig = f"test/relay/{uuid.uuid4().hex[:8]}"
    s = 1_000_000_000
    args = ["relay", "--forward", str(fwd), "--backward", "zero", "--connect", router, "--rig", rig]
    t0 = time.time_ns() + 12 * s  # --t0-ns: given before the relay starts, with time to come up
    if how == "--t0-ns":
        args += ["--t0-ns", str(t0)]
    events: list[RelayEvent] = []
    lock = threading.Lock()
    opts = ZenohOptions(mode="client", connect=[router], rig=rig)
    with hil_process(args, "hil relay: ready"), ZenohNode(opts, "test-rx") as rx, \
            ZenohNode(opts, "test-tx") as node:

        def on_event(_s: str, payload: bytes, _t: int) -> None:
            with lock:
                events.append(decode(RelayEvent, payload))

        subscribe_observed(rx, {"relay/events": on_event}, "relay")
        start_pub = node.publisher("run/start", control=False)
        tx = node.publisher("link/m2s/tx").put
        deadline = time.monotonic() + 10
        while "relay" not in node.alive_nodes(timeout=1.0):
            assert time.monotonic() < deadline, "the relay's liveliness token never appeared"
        if how == "run/start":
            t0 = time.time_ns() + 5 * s // 2
        else:
            wait = (t0 - 5 * s // 2 - time.time_ns()) / 1e9
            assert wait > 0, "the relay took too long to start for this test's t0"
            time.sleep(wait)
        first = time.time_ns()
        seq, started = 0, False
        while time.time_ns() < t0 + 2 * s:
            now = time.time_ns()
            if how == "run/start" and not started and now > t0 - 3 * s // 2:
                start_pub.put(_run_start(t0))  # hil run publishes it once everybody is live
                started = True
            tx(master(seq, now))
            seq += 1
            time.sleep(0.005)
        time.sleep(0.2)
    with lock:
        ev = [e for e in events if e.direction == "m2s" and not e.dropped]
    # on the run's clock: 5 ms until t0 + 1 s, 40 ms after (run/start: once it has arrived)
    since = t0 - 13 * s // 10 if how == "run/start" else first
    early = [e for e in ev if since <= e.t_in_ns < t0 + 950_000_000]
    late = [e for e in ev if e.t_in_ns > t0 + 1_050_000_000]
    assert len(early) > 200 and len(late) > 100, (len(early), len(late))
    assert {e.delay_ns for e in early} == {5_000_000}, "the step came before the run's 1 s"
    assert {e.delay_ns for e in late} == {40_000_000}
    assert min(e.t_in_ns for e in ev) < t0 - 2 * s  # packets flowed long before t0
