"""Observer batches: the codec, the producer's stream, the recorder's loss accounting, and on the
running stack that a paused recorder disturbs no control sample and that an overloaded rig says
``invalid`` instead of blaming the controller.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import netns
from hil.errors import DecodeError
from hil.messages import MasterTelemetry, ObserverBatch, decode_batch, encode, encode_batch
from hil.observe import ObserverStream
from tests.stackrun import assert_not_unstable

ROOT = Path(__file__).resolve().parents[1]

topics = st.sampled_from(["master/telemetry", "slave/timing", "link/m2s/rx", "x/" + "y" * 100])
messages = st.lists(st.tuples(topics, st.integers(0, 2**63 - 1), st.binary(max_size=300)), max_size=40)
frames = st.lists(st.tuples(st.sampled_from(["master", "slave"]), st.integers(0, 2**63 - 1),
                            st.integers(0, 2**63 - 1), st.integers(0, 0x1FFFFFFF), st.integers(0, 15),
                            st.binary(max_size=64)), max_size=40)


@settings(max_examples=200, deadline=None)
@given(messages=messages, frames=frames, seq=st.integers(0, 2**63 - 1))
def test_batch_round_trip(messages, frames, seq):
    batch = ObserverBatch(producer="relay", host="h", seq=seq, sent_ns=seq, messages=messages, frames=frames,
                          totals={"master/telemetry": len(messages)}, overflow=3)
    assert decode_batch(encode_batch(batch)) == batch


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=200))
def test_garbage_is_a_decode_error_never_a_crash(data):
    with contextlib.suppress(DecodeError):
        decode_batch(data)


def test_batch_validation_rejects_out_of_range_fields():
    good = ObserverBatch(producer="master", host="h", seq=0, sent_ns=1, frames=[("master", 1, 1, 0x7FF, 0, b"")])
    encode_batch(good)
    for bad in (good.__class__(producer="", host="h", seq=0, sent_ns=1),
                good.__class__(producer="a/b", host="h", seq=0, sent_ns=1),
                good.__class__(producer="m", host="h", seq=-1, sent_ns=1),
                good.__class__(producer="m", host="h", seq=0, sent_ns=1,
                               frames=[("master", 1, 1, 0x20000000, 0, b"")]),
                good.__class__(producer="m", host="h", seq=0, sent_ns=1, frames=[("master", 1, 1, 1, 16, b"")])):
        with pytest.raises(DecodeError):
            decode_batch(encode_batch(bad))


class FakeMsg:
    def __init__(self, fid, data, timestamp=0.0, ext=False):
        self.arbitration_id, self.data, self.timestamp = fid, data, timestamp
        self.is_extended_id, self.is_error_frame, self.is_remote_frame, self.is_fd = ext, False, False, False


def test_stream_flushes_once_per_interval_with_running_totals():
    sent = []
    s = ObserverStream("master", sent.append, interval=0.02, clock=lambda: 0)
    t = 10_000_000_000
    n_puts = 0
    for k in range(100):  # 100 ticks of 1 ms: a batch at k = 0, 20, 40, 60, 80
        s.message("master/telemetry", t + k * 1_000_000, b"{}")
        if k % 2 == 0:
            s.frame("master", t + k * 1_000_000, FakeMsg(0x01, b"\x00" * 8, timestamp=(t + k * 1_000_000) / 1e9))
        n_puts += s.flush(t + k * 1_000_000)
    assert n_puts == 5 and len(sent) == 5
    batches = [decode_batch(b) for b in sent]
    assert [b.seq for b in batches] == [0, 1, 2, 3, 4]
    assert [len(b.messages) for b in batches] == [1, 20, 20, 20, 20]
    assert batches[-1].totals == {"master/telemetry": 81, "can/master/raw": 41}
    assert batches[2].frames[0][3] == 0x01 and batches[2].frames[0][5] == b"\x00" * 8
    s.close()
    last = decode_batch(sent[-1])
    assert last.totals == {"master/telemetry": 100, "can/master/raw": 50} and len(last.messages) == 19


@settings(max_examples=200, deadline=None)
@given(messages=messages, frames=frames, limit=st.integers(50, 5000))
def test_split_batch_keeps_everything_in_order_and_in_bounds(messages, frames, limit):
    from hil.observe import split_batch

    parts = split_batch(messages, frames, limit)
    assert [m for p, _ in parts for m in p] == messages and [f for _, p in parts for f in p] == frames
    for part_m, part_f in parts:
        size = sum(len(m[0]) + len(m[2]) + 16 for m in part_m) + sum(len(f[0]) + len(f[5]) + 40 for f in part_f)
        assert size <= limit or len(part_m) + len(part_f) == 1, (size, limit)
    # a frame never precedes a message: every part after the first frame holds frames only
    first_f = next((i for i, (_, p) in enumerate(parts) if p), len(parts))
    assert all(not p for p, _ in parts[first_f + 1:])


def test_a_large_flush_goes_out_in_parts_the_recorder_takes_whole(tmp_path):
    """After a stall a flush can hold more than one Zenoh batch (64 KiB): it goes out as several
    observer batches below the limit, with consecutive sequence numbers and running totals, and a
    recorder holds every message of them."""
    from hil.recording import open_recording

    sent: list[bytes] = []
    s = ObserverStream("master", sent.append, clock=lambda: 0, max_batch_bytes=4000)
    for k in range(100):
        s.message("master/telemetry", 1_000 + k, encode(MasterTelemetry(stamp_ns=1_000 + k, seq=k, f_h=0, f_r=0,
                                                                        u_m=0, x_m=0, v_m=0, error=0)))
        s.frame("master", 1_000 + k, FakeMsg(0x01, bytes(8)))
    assert s.flush(1, force=True)
    batches = [decode_batch(b) for b in sent]
    assert len(batches) >= 3 and all(len(b) <= 4000 + 200 for b in sent), [len(b) for b in sent]
    assert [b.seq for b in batches] == list(range(len(batches)))
    assert batches[-1].totals == {"master/telemetry": 100, "can/master/raw": 100}
    rec = _recorder(tmp_path)
    for b, data in zip(batches, sent, strict=True):
        rec.on_batch("observe/master", data, 10_000 + b.seq)
    rec.close()
    with open_recording(tmp_path / "r.mcap") as r:
        assert int(r.metadata()["hil.recorder"]["lost_messages"]) == 0
        assert r.table("master/telemetry", ["seq"])["seq"].tolist() == list(range(100))
        assert r.count("can/master/raw") == 100


def test_stream_counts_what_it_had_to_discard():
    sent = []
    s = ObserverStream("slave", sent.append, max_pending=10, clock=lambda: 0)
    for k in range(25):
        s.message("slave/telemetry", k, b"{}")
    s.flush(1, force=True)
    b = decode_batch(sent[-1])
    assert len(b.messages) == 10 and b.overflow == 15


def send_telemetry(stream, seqs, *, flush: bool = False) -> None:
    """Observe one master telemetry message per ``seqs`` value on ``stream`` (a batch after each
    with ``flush``)."""
    for k in seqs:
        stream.message("master/telemetry", time.time_ns(), encode(MasterTelemetry(
            stamp_ns=time.time_ns(), seq=k, f_h=0, f_r=0, u_m=0, x_m=0, v_m=0, error=0)))
        if flush:
            stream.flush(force=True)


def _recorder(tmp_path):
    from hil.recorder import Recorder, RecorderOptions
    from hil.transport import ZenohOptions

    return Recorder(RecorderOptions(output=tmp_path / "r.mcap", zenoh=ZenohOptions()))


def _batch(seq, first, n, *, producer="master"):
    msgs = [("master/telemetry", 1_000 + i, encode(MasterTelemetry(stamp_ns=1_000 + i, seq=i, f_h=0, f_r=0, u_m=0,
                                                                   x_m=0, v_m=0, error=0)))
            for i in range(first, first + n)]
    return encode_batch(ObserverBatch(producer=producer, host="h", seq=seq, sent_ns=1, messages=msgs,
                                      totals={"master/telemetry": first + n}))


def test_recorder_states_exactly_what_it_lost(tmp_path):
    from hil.recording import open_recording

    rec = _recorder(tmp_path)
    rec.on_batch("observe/master", _batch(0, 0, 20), 10_000)
    rec.on_batch("observe/master", _batch(1, 20, 20), 20_000)
    # batches 2 and 3 (40 messages) never arrive
    rec.on_batch("observe/master", _batch(4, 80, 20), 50_000)
    rec.close()
    with open_recording(tmp_path / "r.mcap") as r:
        meta = r.metadata()["hil.recorder"]
        assert int(meta["lost_messages"]) == 40
        assert json.loads(meta["lost_by_topic"]) == {"master/telemetry": 40}
        obs = json.loads(meta["observers"])["master"]
        assert obs["missed_batches"] == 2 and obs["batches"] == 3
        counts = json.loads(meta["channels"])["master/telemetry"]
        assert counts["messages"] == 60 and counts["missing"] == 40 and counts["seq_gaps"] == 1
        tab = r.table("master/telemetry", ["seq"])
        assert tab["seq"].tolist() == list(range(40)) + list(range(80, 100))
        assert tab["log_time_ns"].tolist() == [1_000 + i for i in list(range(40)) + list(range(80, 100))]


def test_recorder_handles_a_producer_restart(tmp_path):
    from hil.recording import open_recording

    rec = _recorder(tmp_path)
    rec.on_batch("observe/master", _batch(0, 0, 20), 10_000)
    rec.on_batch("observe/master", _batch(1, 20, 20), 20_000)
    rec.on_batch("observe/master", _batch(0, 0, 10), 30_000)  # a new process: seq and totals begin again
    rec.on_batch("observe/master", _batch(1, 10, 10), 40_000)
    rec.close()
    with open_recording(tmp_path / "r.mcap") as r:
        meta = r.metadata()["hil.recorder"]
        assert int(meta["lost_messages"]) == 0
        assert json.loads(meta["observers"])["master"]["restarts"] == 1
        assert r.count("master/telemetry") == 60


def test_a_closing_stream_waits_for_every_receipt():
    from hil.observe import receipt

    sent: list[bytes] = []
    answers = iter([[receipt(1, 0)], [receipt(3, 0), receipt(2, 0)], [receipt(3, 1)], [receipt(3, 0)] * 2])
    polls = []

    def receipts(said):
        polls.append(json.loads(said))
        return next(answers)

    s = ObserverStream("master", sent.append, interval=0.02, receipts=receipts)
    s.message("master/telemetry", 1, b"{}")
    s.flush(1, force=True)
    s.message("master/telemetry", 2, b"{}")
    s.frame("master", 2, FakeMsg(0x01, b"\x01"))
    s.flush(2, force=True)
    assert s.close(wait=5.0)  # its last batch is seq 2: receipts until both say next 3, none missing
    assert len(sent) == 3 and len(polls) == 4
    # every query states the stream's end: its last batch and what it sent per channel in all
    assert polls[0] == {"last_seq": 2, "totals": {"master/telemetry": 2, "can/master/raw": 1}, "overflow": 0}
    assert ObserverStream("m", sent.append, receipts=lambda said: []).close(wait=5.0)  # nobody answers
    t0 = time.monotonic()
    assert not ObserverStream("m", sent.append, receipts=lambda said: [receipt(0, 0)]).close(wait=0.3)
    assert 0.3 <= time.monotonic() - t0 < 2.0


def test_a_closing_stream_waits_for_a_receiver_that_catches_up(monkeypatch):
    """A receiver seconds behind (starved of CPU during the run) answers late, then with receipts
    that advance: the stream waits past its stall time while it makes progress, up to the cap."""
    from hil import observe
    from hil.observe import receipt

    monkeypatch.setattr(observe, "RECEIPT_QUERY_S", 0.1)
    sent: list[bytes] = []
    # two queries that expire unanswered (busy), then receipts that advance by one batch a poll
    answers = iter([None, None, *([receipt(k, 0)] for k in range(1, 12))])

    def receipts(said):
        a = next(answers)
        if a is None:
            time.sleep(0.1)
            return []
        return a

    s = ObserverStream("master", sent.append, receipts=receipts)
    for k in range(10):
        s.flush(k, force=True)
    t0 = time.monotonic()
    assert s.close(wait=0.05, wait_max=5.0)  # its last batch is seq 10 (the close's own one)
    assert time.monotonic() - t0 > 0.5  # 2 busy queries and 10 polls 50 ms apart: far past the 50 ms stall

    def never(said):
        time.sleep(0.1)
        return []

    t0 = time.monotonic()
    s = ObserverStream("master", sent.append, receipts=never)
    s.flush(1, force=True)
    assert not s.close(wait=0.05, wait_max=0.6)  # busy, never answering: the cap ends the wait
    assert 0.6 <= time.monotonic() - t0 < 2.0


def test_recorder_receipt_counts_what_it_still_lacks(tmp_path):
    rec = _recorder(tmp_path)
    assert json.loads(rec._receipt("recorded/master")) == {"next_seq": 0, "missing": 0}
    rec.on_batch("observe/master", _batch(0, 0, 20), 10_000)
    rec.on_batch("observe/master", _batch(3, 60, 20), 20_000)  # 1 and 2 missed
    assert json.loads(rec._receipt("recorded/master")) == {"next_seq": 4, "missing": 2}
    rec.on_batch("observe/master", _batch(1, 20, 20), 30_000)  # recovered from the cache
    rec.on_batch("observe/master", _batch(2, 40, 20), 30_000)
    assert json.loads(rec._receipt("recorded/master")) == {"next_seq": 4, "missing": 0}
    rec.close()


def _closing(rec, last_seq, total, producer="master"):
    from hil.observe import statement

    return json.loads(rec._receipt(f"recorded/{producer}", statement(last_seq, {"master/telemetry": total})))


def test_recorder_states_a_tail_that_never_arrived(tmp_path):
    """The producer's closing statement says it sent batches 0-5 (120 messages); batches 3-5 never
    arrive: the 60 messages in them are stated lost, though no later batch showed a gap."""
    from hil.recording import open_recording

    rec = _recorder(tmp_path)
    for seq in range(3):
        rec.on_batch("observe/master", _batch(seq, 20 * seq, 20), 10_000 + seq)
    assert _closing(rec, 5, 120) == {"next_seq": 3, "missing": 0}  # behind: the producer waits
    rec.close()
    with open_recording(tmp_path / "r.mcap") as r:
        meta = r.metadata()["hil.recorder"]
        assert int(meta["lost_messages"]) == 60
        assert json.loads(meta["lost_by_topic"]) == {"master/telemetry": 60}
        obs = json.loads(meta["observers"])["master"]
        assert obs["stated_end"] and obs["tail_batches_missing"] == 3 and obs["missed_batches"] == 0


def test_a_tail_that_arrives_after_the_statement_is_not_lost(tmp_path):
    from hil.recording import open_recording

    rec = _recorder(tmp_path)
    rec.on_batch("observe/master", _batch(0, 0, 20), 10_000)
    assert _closing(rec, 1, 40) == {"next_seq": 1, "missing": 0}
    rec.on_batch("observe/master", _batch(1, 20, 20), 20_000)  # the last batch, just behind the query
    assert _closing(rec, 1, 40) == {"next_seq": 2, "missing": 0}
    # a producer the recorder never heard from: all it stated is lost
    assert _closing(rec, 4, 100, producer="relay") == {"next_seq": 0, "missing": 0}
    rec.close()
    with open_recording(tmp_path / "r.mcap") as r:
        meta = r.metadata()["hil.recorder"]
        assert json.loads(meta["lost_by_topic"]) == {"master/telemetry": 100}
        obs = json.loads(meta["observers"])
        assert obs["master"]["lost_messages"] == 0 and obs["master"]["tail_batches_missing"] == 0
        assert obs["relay"]["lost_messages"] == 100 and obs["relay"]["tail_batches_missing"] == 5


def test_a_stopping_producer_waits_until_the_recorder_has_its_last_batch(tmp_path):
    """Over a real router: the recorder is held back while the producer closes, and the producer
    waits for the recorder's receipt instead of exiting with its last batches (and cache)."""
    import threading

    from hil.observe import open_stream
    from hil.recorder import Recorder, RecorderOptions
    from hil.recording import open_recording
    from hil.transport import ZenohNode, ZenohOptions
    from tests.test_router import running_router

    with running_router() as endpoint:
        opts = ZenohOptions(connect=[endpoint], rig="test/receipt")
        rec = Recorder(RecorderOptions(output=tmp_path / "r.mcap", zenoh=opts))
        rec.start()
        try:
            with ZenohNode(opts, "producer") as zn:
                stream = open_stream(zn, "master")
                time.sleep(0.5)  # the recorder has met the publisher
                send_telemetry(stream, range(5), flush=True)
                hold = 1.0
                rec._batch_lock.acquire()  # the recorder stalls: batches queue up in front of it
                threading.Timer(hold, rec._batch_lock.release).start()
                send_telemetry(stream, [5])
                t0 = time.monotonic()
                assert stream.close()
                waited = time.monotonic() - t0
            assert hold * 0.9 <= waited < hold + 2.5, waited
        finally:
            rec.close()
    with open_recording(tmp_path / "r.mcap") as r:
        assert r.table("master/telemetry", ["seq"])["seq"].tolist() == list(range(6))
        assert int(r.metadata()["hil.recorder"]["lost_messages"]) == 0


def test_recorder_keeps_a_malformed_batch_out(tmp_path):
    rec = _recorder(tmp_path)
    rec.on_batch("observe/master", b"\x93garbage", 1)
    rec.close()
    assert rec.malformed_batches == 1 and not rec.producers


def test_a_tail_the_recorder_never_received_is_stated_lost(tmp_path):
    """Over a real router: the recorder stops taking the producer's batches after the third (as it
    did once after a SIGSTOP in CI); the producer's closing statement, carried by its receipt
    query, makes the recorder state the tail as lost instead of ending the channel silently."""
    from hil.observe import open_stream
    from hil.recorder import Recorder, RecorderOptions
    from hil.recording import open_recording
    from hil.transport import ZenohNode, ZenohOptions
    from tests.test_router import running_router

    with running_router() as endpoint:
        opts = ZenohOptions(connect=[endpoint], rig="test/tail")
        rec = Recorder(RecorderOptions(output=tmp_path / "r.mcap", zenoh=opts))
        take = rec.on_batch

        def deaf_after_three(suffix, payload, recv_ns):
            if decode_batch(payload).seq < 5:  # 2 warm-up batches of open_stream, then 3 of ours
                take(suffix, payload, recv_ns)

        rec.on_batch = deaf_after_three
        rec.start()
        try:
            with ZenohNode(opts, "producer") as zn:
                stream = open_stream(zn, "master")
                time.sleep(0.5)  # the recorder has met the publisher
                send_telemetry(stream, range(10), flush=True)
                assert not stream.close(wait=1.0)  # the recorder never gets batches 5-12
        finally:
            rec.close()
    with open_recording(tmp_path / "r.mcap") as r:
        meta = r.metadata()["hil.recorder"]
        assert r.table("master/telemetry", ["seq"])["seq"].tolist() == [0, 1, 2]
        assert json.loads(meta["lost_by_topic"]) == {"master/telemetry": 7}
        obs = json.loads(meta["observers"])["master"]
        assert obs["stated_end"] and obs["tail_batches_missing"] == 8, obs  # 7 and the closing one


# --- on the running stack ------------------------------------------------------------------------

stack = pytest.mark.skipif(not netns.available()[0], reason=f"no private network namespace: {netns.available()[1]}")


def hil_run(out: Path, *args: str, duration: float, prefix: tuple[str, ...] = (), timeout: float = 240):
    cmd = [*prefix, sys.executable, "-m", "hil", "run", "scenarios/paper_case2.yaml", "--duration", f"{duration:g}",
           "--out", str(out), "--json", "--no-progress", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def window_stats(rec, t0_ns: int, lo: float, hi: float):
    """Overruns of the nodes and devices and the relay's p99 applied-delay error, inside
    ``[lo, hi)`` s of scenario time and outside it (per second, so the two compare)."""
    out = {}
    for topic in ("master/timing", "slave/timing", "device/master/timing", "device/slave/timing"):
        tb = rec.table(topic, ["stamp_ns", "overruns_window"])
        t = (tb["stamp_ns"] - t0_ns) / 1e9
        keep = t > 1.0  # past the start-up
        inside = keep & (t >= lo) & (t < hi + 1.0)  # a window report covers the second before it
        out[topic] = (float(tb["overruns_window"][inside].sum()), float(tb["overruns_window"][keep & ~inside].sum()))
    ev = rec.table("relay/events", ["t_in_ns", "t_out_ns", "delay_ns", "dropped"])
    ok = ~ev["dropped"].astype(bool)
    t = (ev["t_in_ns"][ok] - t0_ns) / 1e9
    err = (ev["t_out_ns"][ok].astype(float) - ev["t_in_ns"][ok] - ev["delay_ns"][ok]) / 1e3
    inside = (t >= lo) & (t < hi)
    later = t >= hi + 0.5
    # None: no event of the window in the recording (a recorder that could not fetch what it
    # missed while paused; the caller checks that the recording states the loss)
    out["relay_p99_us"] = tuple(float(np.percentile(err[w], 99)) if w.any() else None for w in (inside, later))
    return out


def _control_path_disturbance(out: Path, lo: float, hi: float) -> list[str]:
    """What the nodes, the drivers and the relay showed in ``[lo, hi)`` s (a pause) that they did
    not outside it: overruns and stale onsets per second, the relay's p99 error. Empty: nothing."""
    from hil.recording import open_recording

    found = []
    with open_recording(out / "run.mcap") as rec:
        t0 = int(rec.table("run/start", ["t0_ns"])["t0_ns"][0])
        stats = window_stats(rec, t0, lo, hi)
        for topic in ("master/timing", "slave/timing", "device/master/timing", "device/slave/timing"):
            inside, outside = stats[topic]
            # 3 s (4 reports) in the pause against about 8 s outside: no more overruns per second inside
            if not inside <= 5 + 4 / 8 * outside * 1.5:
                found.append(f"{topic}: {inside:g} overruns inside, {outside:g} outside")
        p99_in, p99_after = stats["relay_p99_us"]
        if p99_in is None or p99_after is None:
            lost = json.loads(rec.metadata()["hil.recorder"]["lost_by_topic"]).get("relay/events", 0)
            if not lost:
                found.append(f"relay events missing from the recording (p99 inside {p99_in}, after {p99_after}) "
                             f"and none stated lost")
            print(f"the relay's error in the pause is not in the recording: {lost} relay events lost (stated)")
        elif not p99_in <= max(2 * p99_after, 300.0):
            found.append(f"relay p99 {p99_in:.0f} us inside, {p99_after:.0f} us after")
        for node in ("master", "slave"):
            # a link going stale (no fresh sample for the stale timeout) inside the pause, against
            # the rest of the run: 3 s inside against about 10 s outside, per second no more often
            tb = rec.table(f"{node}/telemetry", ["stamp_ns", "stale"])
            t = (tb["stamp_ns"] - t0) / 1e9
            stale = tb["stale"].astype(bool)
            onset = np.flatnonzero(~stale[:-1] & stale[1:]) + 1
            onset = onset[t[onset] > 1.0]  # past the start-up
            inside = (t[onset] >= lo) & (t[onset] < hi + 0.2)
            n_in, n_out = int(inside.sum()), int((~inside).sum())
            if not n_in <= 3 / 10 * n_out * 1.5:
                found.append(f"{node}: {n_in} stale onsets inside, {n_out} outside "
                             f"(at {', '.join(f'{x:.2f}' for x in t[onset])} s)")
    return found


@stack
def test_a_paused_recorder_delays_no_control_sample(tmp_path):
    """SIGSTOP the recorder for 3 s of a 1 kHz run, then SIGCONT: the control path does not notice,
    and the recording is complete (recovered from the producers' caches) or says what it lost.

    The control-path bounds compare the pause's window with the rest of the same run. A host
    hiccup that hits every process at once inside the window (seen once here: some 45 overruns in
    one second in all four loops, the devices' too, on a slow spell) breaks them without any
    help from the recorder, so a run that breaks them is repeated once: the pause's effect would
    show in both."""
    from hil.recording import open_recording

    seen = []
    for attempt in range(2):
        out = tmp_path / f"paused{attempt}"
        proc = hil_run(out, "--fault", "stop:recorder@5", "--fault", "cont:recorder@8", duration=14)
        assert proc.returncode in (0, 3), proc.stderr[-3000:]
        disturbed = _control_path_disturbance(out, 5.0, 8.0)
        if not disturbed:
            break
        seen.append(disturbed)
        print(f"attempt {attempt + 1}: the control path showed {disturbed}")
    assert len(seen) < 2, seen
    # the recorder may fail to fetch what it missed (the producers' cache replies are dropped, not
    # queued, while the link to it is still congested: seen in CI on a slow host), and a slow host
    # may overrun ticks (or starve Zenoh's I/O threads into a stale link) all through the run; then
    # the run says ``invalid`` and why (that the pause itself made no link stale was checked above)
    summary = json.loads(proc.stdout)
    if proc.returncode == 3:
        assert summary["verdict"] == "invalid" and "invalid run" in proc.stderr, summary["rig"]
        assert summary["rig"]["reasons"], summary["rig"]
        print("invalid (accepted here):", summary["rig"]["reasons"])
    else:
        assert summary["rig"]["status"] == "valid", summary["rig"]
        assert_not_unstable(summary)
    # peer sessions: the samples go straight from process to process, none through the router
    # (through it, the router takes about 2/3 of the relay's CPU)
    cpu = json.loads((out / "resources.json").read_text())["cpu_percent"]
    assert cpu["router"] < 0.2 * cpu["relay"], cpu
    with open_recording(out / "run.mcap") as rec:
        meta = rec.metadata()["hil.recorder"]
        t0 = int(rec.table("run/start", ["t0_ns"])["t0_ns"][0])
        counts = json.loads(meta["channels"])
        lost = json.loads(meta["lost_by_topic"])
        for topic in ("master/telemetry", "slave/telemetry", "link/m2s/tx", "link/s2m/tx"):
            # every gap in a channel's own sequence numbers is a loss the recorder stated
            assert counts[topic]["missing"] == lost.get(topic, 0), (topic, counts[topic], lost)
        assert int(meta["lost_messages"]) == sum(lost.values())
        tel = rec.table("master/telemetry", ["stamp_ns"])
        t = (tel["stamp_ns"] - t0) / 1e9
        # the 3 s pause is in the recording: about 3000 telemetry messages of each node in it
        held = int(np.sum((t >= 5.0) & (t < 8.0))) + lost.get("master/telemetry", 0)
        # the producers stated their ends (their closing statements): a tail that never arrived
        # would be in ``lost``, not missing from both
        observers = json.loads(meta["observers"])
        for name in ("master", "slave", "relay"):
            assert observers[name]["stated_end"], (name, observers[name])
        assert held >= 0.95 * 3000, held


@stack
@pytest.mark.skipif(shutil.which("taskset") is None, reason="needs taskset (util-linux)")
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to pin the stack to one of them")
def test_an_overloaded_rig_is_invalid_not_unstable(tmp_path):
    """The whole stack pinned to one CPU at twice the paper's rate cannot hold its timing: the run
    must say ``invalid`` (exit status 3) and name who fell behind; it must not call the (stable)
    controller unstable. (Pinned to one CPU at 1 kHz it overran 30-38 % of its ticks here, but once held its budget in
    CI: not an overload every time. At 2 kHz it overran 80 %.)"""
    out = tmp_path / "pinned"
    proc = hil_run(out, "--rate", "2000", duration=10, prefix=("taskset", "-c", "0"))
    assert proc.returncode == 3, (proc.returncode, proc.stderr[-3000:])
    summary = json.loads(proc.stdout)
    assert summary["verdict"] == "invalid"
    assert summary["rig"]["status"] == "invalid" and summary["rig"]["behind"], summary["rig"]
    assert "growth_rate" not in summary and "oscillation_ratio" not in summary
    text = json.dumps(summary)
    assert '"stable"' not in text and '"unstable"' not in text
    assert "invalid run" in proc.stderr
