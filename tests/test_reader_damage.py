"""A damaged chunk in the middle of a valid recording: skipped, counted and reported by the reader,
by ``hil analyze`` (as a real process) and by ``recover``; ``strict=True`` still raises.

The damage is a few bytes overwritten inside one chunk's compressed data, at an offset taken
from the reader's chunk index; what that chunk held is counted independently, with the stock
``mcap`` reader on the intact file.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import breakup_chunk

from hil.errors import RecordingError
from hil.recording import open_recording, recover
from hil.simulation import run_simulation
from tests.analysis_synth import scenario
from tests.test_recording_writer import PREFIX, sample_items, write_items

ROOT = Path(__file__).resolve().parents[1]
TELEMETRY = f"{PREFIX}/master/telemetry"


def stock_chunks(path: Path) -> list[dict]:
    """Per chunk, from the stock reader: offset, record length, time range and its messages."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    out = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[ci.chunk_start_offset + 9 :])))
        msgs = [
            (summary.channels[r.channel_id].topic, r.log_time, r.publish_time, r.sequence, r.data)
            for r in breakup_chunk(chunk)
        ]
        out.append(
            {
                "offset": ci.chunk_start_offset,
                "length": ci.chunk_length,
                "start": ci.message_start_time,
                "end": ci.message_end_time,
                "messages": msgs,
            }
        )
    return out


def damage_middle_chunk(src: Path, dst: Path, *, nbytes: int = 16) -> tuple[int, int]:
    """Overwrite ``nbytes`` in the middle of the compressed data of the middle chunk (found with
    the reader's chunk index); (index of that chunk, its file offset)."""
    with open_recording(src) as rec:
        chunks = sorted((c for c in rec._chunks if not c.loose), key=lambda c: c.offset)
        assert len(chunks) >= 3, "needs a chunk in the middle"
        k = len(chunks) // 2
        ch = chunks[k]
        assert ch.data_length > 4 * nbytes
        pos = ch.data_offset + ch.data_length // 2
    data = bytearray(src.read_bytes())
    data[pos : pos + nbytes] = bytes(b ^ 0xA5 for b in data[pos : pos + nbytes])
    dst.write_bytes(bytes(data))
    return k, ch.offset


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("damage") / "intact.mcap"
    write_items(path, sample_items(), chunk_size=2500, flush_interval=None)
    return path


@pytest.fixture(params=["zstd", "none"])
def damaged(request, tmp_path_factory) -> tuple[Path, list[dict], int, str]:
    """(damaged file, the intact file's stock chunks, index of the damaged chunk, compression).

    zstd chunks fail decompression (the frame checksum), uncompressed ones their CRC-32.
    """
    base = tmp_path_factory.mktemp("damage")
    intact = base / "intact.mcap"
    write_items(intact, sample_items(), chunk_size=2500, flush_interval=None, compression=request.param)
    bad = base / "damaged.mcap"
    k, offset = damage_middle_chunk(intact, bad)
    chunks = stock_chunks(intact)
    assert chunks[k]["offset"] == offset  # the reader's chunk index agrees with the stock one
    return bad, chunks, k, request.param


def test_damaged_chunk_is_skipped_counted_and_noted(damaged):
    path, chunks, k, compression = damaged
    lost = chunks[k]["messages"]
    assert len(lost) > 0
    kept = [m for i, c in enumerate(chunks) if i != k for m in c["messages"]]
    total = sum(len(c["messages"]) for c in chunks)
    n_tel = sum(1 for c in chunks for m in c["messages"] if m[0] == TELEMETRY)
    n_tel_lost = sum(1 for m in lost if m[0] == TELEMETRY)
    assert n_tel_lost > 0
    with open_recording(path) as rec:
        assert rec.damaged_chunks == [] and rec.notes == []  # found when the chunk is read
        table = rec.table(TELEMETRY, ["seq", "f_h"])
        assert len(table["seq"]) == len(table["log_time_ns"]) == n_tel - n_tel_lost
        raw = [tuple(m) for m in rec.raw_messages()]
        assert len(raw) == total - len(lost)
        assert raw == kept  # exactly the messages of the other chunks, payloads included
        assert len(list(rec.messages())) == total - len(lost)
        (d,) = rec.damaged_chunks  # read three times, reported once
        assert d.offset == chunks[k]["offset"]
        assert d.messages == rec.lost_messages == len(lost)
        assert d.size_bytes == rec.damaged_bytes == chunks[k]["length"]
        assert (d.start_ns, d.end_ns) == (chunks[k]["start"], chunks[k]["end"])
        assert rec.notes == [d.note]
        note = d.note
        assert f"damaged chunk at offset {d.offset} skipped" in note
        assert f"log times {chunks[k]['start']} to {chunks[k]['end']} ns" in note
        assert f"{len(lost)} messages and {d.size_bytes} bytes lost" in note
        why = "does not decompress (zstd)" if compression == "zstd" else "fails its CRC-32 check"
        assert why in note
        assert not rec.truncated and rec.lost_bytes == 0
        assert rec.count(TELEMETRY) == n_tel  # from the summary: damaged messages included
        assert "1 damaged chunk skipped" in repr(rec)


def test_strict_raises_on_the_damaged_chunk(damaged):
    path, chunks, k, compression = damaged
    why = "does not decompress" if compression == "zstd" else "CRC mismatch"
    with open_recording(path, strict=True) as rec:
        with pytest.raises(RecordingError, match=rf"damaged\.mcap: corrupt MCAP file: chunk at offset "
                                                 rf"{chunks[k]['offset']}.*{why}"):
            rec.table(TELEMETRY)
        assert rec.damaged_chunks == []


def test_damaged_chunk_without_a_message_index(intact, tmp_path):
    """A truncated file whose last complete chunk has no message index and is damaged: found at
    open, skipped, and its message count is unknown."""
    chunks = stock_chunks(intact)
    k = len(chunks) // 2
    bad = tmp_path / "bad.mcap"
    damage_middle_chunk(intact, bad)
    end = chunks[k]["offset"] + chunks[k]["length"]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bad.read_bytes()[: end + 3])  # 3 bytes into the chunk's first Message Index
    with open_recording(cut) as rec:
        assert rec.truncated
        (d,) = rec.damaged_chunks
        assert d.offset == chunks[k]["offset"] and d.messages is None and rec.lost_messages == 0
        assert any("an unknown number of messages" in n for n in rec.notes)
        raw = [tuple(m) for m in rec.raw_messages()]
        assert raw == [m for c in chunks[:k] for m in c["messages"]]
    with pytest.raises(RecordingError, match=rf"chunk at offset {chunks[k]['offset']}"):
        open_recording(cut, strict=True)


def test_recover_skips_the_damaged_chunk(damaged, tmp_path):
    path, chunks, k, _ = damaged
    fixed = tmp_path / "fixed.mcap"
    report = recover(path, fixed)
    total = sum(len(c["messages"]) for c in chunks)
    assert report.messages == total - len(chunks[k]["messages"])
    assert report.bytes_lost == chunks[k]["length"]
    assert any(f"damaged chunk at offset {chunks[k]['offset']}" in n for n in report.notes)
    with open_recording(fixed) as rec:
        assert rec.message_count == report.messages and rec.damaged_chunks == []
    assert report.damaged_chunks == 1 and report.lost_messages == len(chunks[k]["messages"])


def test_recover_cli_json_names_the_damaged_chunk(damaged, tmp_path):
    path, chunks, k, _ = damaged
    proc = subprocess.run([sys.executable, "-m", "hil", "recover", str(path), "-o", str(tmp_path / "f.mcap"),
                           "--json"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["damaged_chunks"] == 1
    assert out["lost_messages"] == len(chunks[k]["messages"])
    assert out["bytes_lost"] == chunks[k]["length"]


def test_undamaged_file_reports_no_loss(intact):
    with open_recording(intact) as rec:
        assert len(rec.table(TELEMETRY)["seq"]) == rec.count(TELEMETRY)
        assert len(list(rec.raw_messages())) == rec.message_count
        assert rec.damaged_chunks == [] and rec.lost_messages == 0 and rec.damaged_bytes == 0
        assert rec.notes == [] and "damaged" not in repr(rec)


# --- hil analyze -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_pair(tmp_path_factory) -> tuple[Path, Path, list[dict], int]:
    """A real ``hil sim`` recording, a copy with its middle chunk damaged, the stock chunks."""
    base = tmp_path_factory.mktemp("damage_sim")
    good = base / "run.mcap"
    run_simulation(scenario(["duration=3s"]), output=good)
    bad = base / "DAMAGED.mcap"
    k, offset = damage_middle_chunk(good, bad)
    chunks = stock_chunks(good)
    assert chunks[k]["offset"] == offset
    return good, bad, chunks, k


def analyze_cli(path: Path, out: Path) -> tuple[subprocess.CompletedProcess, dict]:
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "analyze", str(path), "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 0, proc.stderr
    return proc, json.loads(proc.stdout)


def test_hil_analyze_reports_the_damaged_chunk(sim_pair, tmp_path):
    _, bad, chunks, k = sim_pair
    proc, m = analyze_cli(bad, tmp_path / "report")
    rec = m["recording"]
    assert rec["damaged_chunks"] == 1
    assert rec["lost_messages"] == len(chunks[k]["messages"])
    assert rec["damaged_bytes"] == chunks[k]["length"]
    assert not rec["truncated"] and rec["lost_bytes"] == 0
    assert any("1 damaged chunk" in n and "lost" in n for n in rec["notes"])
    assert any(f"damaged chunk at offset {chunks[k]['offset']}" in n and "log times" in n for n in rec["notes"])
    assert rec["master_ticks"] > 0 and m["verdict"] is not None
    md = (tmp_path / "report" / "report.md").read_text()
    assert f"damaged chunk at offset {chunks[k]['offset']}" in md
    assert "1 damaged chunk(s) skipped" in md


def test_hil_analyze_of_the_intact_file_reports_no_loss(sim_pair, tmp_path):
    good, _, _, _ = sim_pair
    _, m = analyze_cli(good, tmp_path / "report")
    rec = m["recording"]
    assert rec["damaged_chunks"] == 0 and rec["lost_messages"] == 0 and rec["damaged_bytes"] == 0
    assert not any("damaged" in n for n in rec["notes"])


def test_parallel_and_sequential_reads_report_the_same_damage(sim_pair):
    from hil.analysis.load import load_run

    _, bad, chunks, k = sim_pair
    runs = [load_run(bad, parallel=p) for p in (False, True)]
    for run in runs:
        assert run.damaged_chunks == 1 and run.lost_messages == len(chunks[k]["messages"])
        assert sum(f"offset {chunks[k]['offset']}" in n for n in run.notes) == 1
    assert runs[0].notes == runs[1].notes
    assert runs[0].tables.keys() == runs[1].tables.keys()
    for topic, tab in runs[0].tables.items():
        assert len(tab["log_time_ns"]) == len(runs[1].tables[topic]["log_time_ns"])


def test_damage_found_only_by_the_worker_process_is_reported(sim_pair, tmp_path):
    """A damaged chunk holding only the worker's channels (``slave/telemetry``, ``relay/events``):
    the main process never reads it, the forked worker reports it."""
    from hil.analysis.load import WORKER_TOPICS, load_run
    from hil.recording import McapWriter

    good, _, _, _ = sim_pair
    path = tmp_path / "worker_only.mcap"
    with open_recording(good) as rec:
        raw = list(rec.raw_messages())
        t1, t2 = raw[len(raw) // 3].log_time_ns, raw[2 * len(raw) // 3].log_time_ns
        alone = [m for m in raw if t1 <= m.log_time_ns < t2 and m.topic in WORKER_TOPICS]
        before = [m for m in raw if m.log_time_ns < t1]
        after = [m for m in raw if m.log_time_ns >= t1 and not (m.log_time_ns < t2 and m.topic in WORKER_TOPICS)]
        with McapWriter(path, flush_interval=None, profile=rec.profile) as w:
            ids = {}
            for topic in rec.topics():
                ch, schema = rec.channel(topic), rec.schema(topic)
                ids[topic] = w.register_raw(topic, schema.name, schema.encoding, schema.data, ch.message_encoding,
                                            ch.metadata)
            for md in rec.metadata_records():
                w.add_metadata(md.name, md.metadata)
            for att in rec.attachment_records():
                w.add_attachment(att.name, att.media_type, att.data, att.log_time, att.create_time)
            for part in (before, alone, after):
                for m in part:
                    w.write(ids[m.topic], m.log_time_ns, m.data, m.publish_time_ns, m.sequence)
                w.flush()
    with open_recording(path) as rec:
        worker_ids = {cid for t in WORKER_TOPICS for cid in rec._ids(t)}
        (target,) = [c for c in rec._chunks if c.index_offsets and set(c.index_offsets) <= worker_ids]
        pos = target.data_offset + target.data_length // 2
    data = bytearray(path.read_bytes())
    data[pos : pos + 16] = bytes(b ^ 0xA5 for b in data[pos : pos + 16])
    path.write_bytes(bytes(data))
    runs = [load_run(path, parallel=p) for p in (False, True)]
    for run in runs:
        assert run.damaged_chunks == 1 and run.lost_messages == len(alone)
        assert sum(f"damaged chunk at offset {target.offset}" in n for n in run.notes) == 1
        assert any("1 damaged chunk" in n for n in run.notes)
    assert runs[0].notes == runs[1].notes


def test_delays_from_a_damaged_recording_warns(sim_pair, caplog):
    from hil.replay import replay_samplers

    good, bad, chunks, k = sim_pair
    with caplog.at_level("WARNING", logger="hil.replay"):
        replay_samplers(good)
    assert not caplog.records
    with caplog.at_level("WARNING", logger="hil.replay"):
        fwd, bwd = replay_samplers(bad)
    (record,) = caplog.records
    assert "1 damaged chunk(s) skipped" in record.getMessage()
    assert f"({len(chunks[k]['messages'])} messages lost)" in record.getMessage()
    assert fwd.send(0).deliveries  # the rest still replays
