"""Recording (reader), truncated files, recover(): exact messages, columns, clear errors."""

from __future__ import annotations

import io
import math
import struct

import msgspec
import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import breakup_chunk
from mcap.writer import IndexType, Writer

from hil import messages as M
from hil.errors import RecordingError
from hil.recording import McapWriter, open_recording, recover
from tests.test_recording_writer import (
    PREFIX,
    T0,
    expected_raw,
    record_spans,
    sample_items,
    stock_messages,
    write_items,
)

TELEMETRY = f"{PREFIX}/master/telemetry"
RELAY = f"{PREFIX}/relay/events"
TIMING = f"{PREFIX}/master/timing"


@pytest.fixture(scope="module")
def items():
    return sample_items()


@pytest.fixture(scope="module")
def recording(tmp_path_factory, items):
    """A finished file with many small chunks."""
    path = tmp_path_factory.mktemp("r") / "rec.mcap"
    write_items(path, items, chunk_size=2500, flush_interval=None)
    return path


def raw_of(rec) -> list[tuple[str, int, int, int, bytes]]:
    return [tuple(m) for m in rec.raw_messages()]


# ---------------------------------------------------------------------------------------------
# complete files
# ---------------------------------------------------------------------------------------------


def test_round_trip_exact(recording, items):
    with open_recording(recording) as rec:
        assert not rec.truncated and rec.lost_bytes == 0 and rec.notes == []
        assert rec.profile == "hil"
        assert rec.topics() == sorted({f"{PREFIX}/{k}" for k, *_ in items})
        assert rec.channel_types() == {
            f"{PREFIX}/{k}": M.schema_name(M.CHANNELS[k]) for k, *_ in items
        }
        assert raw_of(rec) == expected_raw(items)
        decoded = list(rec.messages())
        assert decoded == [(f"{PREFIX}/{k}", lt, pt, m) for k, m, lt, pt, _ in items]
        assert all(type(d.message) is type(m) for d, (_, m, *_) in zip(decoded, items, strict=True))
        assert rec.count(TELEMETRY) == 300 and rec.count(TIMING) == 3
        assert rec.message_count == len(items)
        assert rec.time_range() == (items[0][2], items[-1][2])
        assert rec.message_type(RELAY) is M.RelayEvent
        only = list(rec.messages([RELAY, TIMING]))
        assert [m.topic for m in only] == [
            f"{PREFIX}/{k}" for k, *_ in items if k in ("relay/events", "master/timing")
        ]


def test_metadata_and_attachments(recording):
    with open_recording(recording) as rec:
        assert rec.metadata() == {"scenario": {"name": "case I", "seed": "7"}}
        assert rec.attachments() == {"scenario.yaml": b"name: case I\n"}
        (att,) = rec.attachment_records()
        assert (att.media_type, att.log_time) == ("application/yaml", T0)


def test_table_all_fields(recording, items):
    rows = [(m, lt, pt) for k, m, lt, pt, _ in items if k == "master/telemetry"]
    with open_recording(recording) as rec:
        t = rec.table(TELEMETRY)
    assert list(t) == ["log_time_ns", "publish_time_ns", *M.MasterTelemetry.__struct_fields__]
    assert t["log_time_ns"].dtype == np.int64
    np.testing.assert_array_equal(t["log_time_ns"], [lt for _, lt, _ in rows])
    np.testing.assert_array_equal(t["publish_time_ns"], [pt for _, _, pt in rows])
    np.testing.assert_array_equal(t["seq"], np.arange(300))
    assert t["seq"].dtype == np.int64 and t["stamp_ns"].dtype == np.int64
    np.testing.assert_array_equal(t["f_r"], [m.f_r for m, _, _ in rows])
    assert t["y_hat"].dtype == np.float64
    np.testing.assert_array_equal(
        t["y_hat"], [math.nan if m.y_hat is None else m.y_hat for m, _, _ in rows]
    )
    assert np.isnan(t["delay_fir"]).all()
    # optional int: float64 with NaN
    assert t["rx_age_ns"].dtype == np.float64
    np.testing.assert_array_equal(
        t["rx_age_ns"], [math.nan if m.rx_age_ns is None else m.rx_age_ns for m, _, _ in rows]
    )
    assert t["stale"].dtype == bool
    np.testing.assert_array_equal(t["stale"], [m.stale for m, _, _ in rows])
    assert all(len(v) == 300 for v in t.values())


def test_table_subset_strings_nested_and_errors(recording, items):
    with open_recording(recording) as rec:
        t = rec.table(RELAY, ["direction", "t_out_ns", "dropped"])
        assert list(t) == ["log_time_ns", "publish_time_ns", "direction", "t_out_ns", "dropped"]
        relay = [m for k, m, *_ in items if k == "relay/events"]
        assert t["direction"].dtype == object
        assert t["direction"].tolist() == [m.direction for m in relay]
        np.testing.assert_array_equal(
            t["t_out_ns"], [math.nan if m.t_out_ns is None else m.t_out_ns for m in relay]
        )
        timing = rec.table(TIMING, ["node", "rx"])
        assert timing["node"].tolist() == ["master"] * 3
        assert timing["rx"][0] is None
        assert timing["rx"][1]["received"] == 199  # nested structs come back as dicts
        with pytest.raises(RecordingError, match="no field.*nope"):
            rec.table(RELAY, ["seq", "nope"])
        with pytest.raises(RecordingError, match="no topic 'missing'"):
            rec.table("missing")
        both = rec.tables([TELEMETRY, RELAY], ["seq"])
        for topic in (TELEMETRY, RELAY):
            single = rec.table(topic, ["seq"])
            for key in ("log_time_ns", "publish_time_ns", "seq"):
                np.testing.assert_array_equal(both[topic][key], single[key])


def test_table_sorts_by_log_time(tmp_path):
    path = tmp_path / "o.mcap"
    with McapWriter(path, chunk_size=200) as w:
        cid = w.register("t", M.MasterSample)
        for i, t in enumerate([50, 30, 90, 10, 70, 20]):
            w.write_message(cid, t, M.MasterSample(seq=i, stamp_ns=t, x_m=0.0, v_m=0.0))
    with open_recording(path) as rec:
        t = rec.table("t", ["seq"])
        assert t["log_time_ns"].tolist() == [10, 20, 30, 50, 70, 90]
        assert t["seq"].tolist() == [3, 5, 1, 0, 4, 2]
        assert [m.log_time_ns for m in rec.messages()] == [50, 30, 90, 10, 70, 20]  # file order


def test_unknown_and_non_json_channels(tmp_path):
    path = tmp_path / "u.mcap"
    with McapWriter(path) as w:
        a = w.register_raw("custom", "my.Thing", "jsonschema", b'{"type":"object"}', "json")
        b = w.register_raw("blob", "", "", b"", "octets")
        # a hil name with a schema that is not this version's: decoded as plain JSON
        c = w.register_raw("old", "hil.MasterSample", "jsonschema", b'{"type":"object"}', "json")
        w.write(a, 1, b'{"x":1.5,"n":2,"s":"a"}')
        w.write(a, 2, b'{"x":null,"n":3,"s":"b"}')
        w.write(b, 3, b"\x00\xff")
        w.write(c, 4, b'{"seq":1,"extra":true}')
    with open_recording(path) as rec:
        assert rec.channel_types() == {"blob": "", "custom": "my.Thing", "old": "hil.MasterSample"}
        got = list(rec.messages())
        assert got == [
            ("custom", 1, 1, {"x": 1.5, "n": 2, "s": "a"}),
            ("custom", 2, 2, {"x": None, "n": 3, "s": "b"}),
            ("blob", 3, 3, b"\x00\xff"),
            ("old", 4, 4, {"seq": 1, "extra": True}),
        ]
        assert any("differs from this hil version" in n for n in rec.notes)
        t = rec.table("custom")
        assert t["n"].dtype == np.int64 and t["n"].tolist() == [2, 3]
        np.testing.assert_array_equal(t["x"], [1.5, math.nan])
        assert t["s"].tolist() == ["a", "b"]


def test_invalid_payload_raises_recording_error(tmp_path):
    path = tmp_path / "bad.mcap"
    with McapWriter(path) as w:
        cid = w.register("t", M.MasterSample)
        w.write(cid, 1, b'{"seq":-5,"stamp_ns":0,"x_m":0.0,"v_m":0.0}')
        other = w.register("u", M.MasterSample)
        w.write(other, 2, b'{"seq":"one","stamp_ns":0,"x_m":0.0,"v_m":0.0}')
    with open_recording(path) as rec:
        with pytest.raises(RecordingError, match=r"bad\.mcap.*'t'.*decode"):
            list(rec.messages("t"))  # typed decoding validates (seq >= 0)
        assert rec.table("t")["seq"].tolist() == [-5]  # columns are lenient on bounds
        with pytest.raises(RecordingError, match=r"bad\.mcap.*'u'"):
            rec.table("u")  # ... not on types


def test_file_of_the_stock_writer(tmp_path, items):
    """Channels and schemas inside chunks (what mcap's Writer does), finished and cut."""
    path = tmp_path / "stock.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=3000)
        w.start("hil", "stock")
        ids: dict[str, int] = {}
        for key, msg, lt, pt, seq in items:
            topic = f"{PREFIX}/{key}"
            if topic not in ids:
                t = M.CHANNELS[key]
                sid = w.register_schema(M.schema_name(t), "jsonschema", M.schema_bytes(t))
                ids[topic] = w.register_channel(topic, "json", sid)
            w.add_message(ids[topic], lt, M.encode(msg), pt, seq)
        w.finish()
    with open_recording(path) as rec:
        assert raw_of(rec) == expected_raw(items)
        assert rec.table(TELEMETRY)["seq"].tolist() == list(range(300))
    data = path.read_bytes()
    cut = tmp_path / "stock_cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with open_recording(cut) as rec:
        assert rec.truncated
        got = raw_of(rec)
        assert 0 < len(got) < len(items)
        assert got == expected_raw(items)[: len(got)]


def test_file_without_summary(tmp_path, items):
    path = tmp_path / "nosummary.mcap"
    with open(path, "wb") as f:
        w = Writer(
            f,
            chunk_size=3000,
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_statistics=False,
            use_summary_offsets=False,
        )
        w.start()
        t = M.MasterTelemetry
        sid = w.register_schema(M.schema_name(t), "jsonschema", M.schema_bytes(t))
        cid = w.register_channel(TELEMETRY, "json", sid)
        for key, msg, lt, pt, seq in items:
            if key == "master/telemetry":
                w.add_message(cid, lt, M.encode(msg), pt, seq)
        w.finish()
    with open_recording(path) as rec:
        assert not rec.truncated and rec.lost_bytes == 0
        assert any("no summary" in n for n in rec.notes)
        assert rec.count(TELEMETRY) == 300
        assert raw_of(rec) == [m for m in expected_raw(items) if m[0] == TELEMETRY]


def test_unchunked_file(tmp_path, items):
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        t = M.MasterSample
        cid = w.register_channel(
            "m", "json", w.register_schema(M.schema_name(t), "jsonschema", M.schema_bytes(t))
        )
        for key, msg, lt, pt, seq in items[:200]:
            if key == "link/m2s/tx":
                w.add_message(cid, lt, M.encode(msg), pt, seq)
        w.finish()
    want = [
        ("m", lt, pt, seq, M.encode(m)) for k, m, lt, pt, seq in items[:200] if k == "link/m2s/tx"
    ]
    with open_recording(path) as rec:
        assert raw_of(rec) == want
        assert rec.count("m") == len(want)
        assert rec.table("m", ["seq"])["seq"].tolist() == [w[3] for w in want]


# ---------------------------------------------------------------------------------------------
# truncated files
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trunc_items():
    return sample_items(60)


@pytest.fixture(scope="module")
def trunc_recording(tmp_path_factory, trunc_items):
    """About 7 chunks of 8 kB, then a small last chunk of the last three messages."""
    path = tmp_path_factory.mktemp("t") / "trunc.mcap"
    with McapWriter(path, chunk_size=8000, flush_interval=None) as w:
        ids: dict[str, int] = {}
        for i, (key, msg, log_time, publish_time, seq) in enumerate(trunc_items):
            if i == len(trunc_items) - 3:
                w.flush()
            topic = f"{PREFIX}/{key}"
            if topic not in ids:
                ids[topic] = w.register(topic, M.CHANNELS[key])
            w.write_message(ids[topic], log_time, msg, publish_time, seq)
        w.add_metadata("scenario", {"name": "case I", "seed": "7"})
        w.add_attachment("scenario.yaml", "application/yaml", b"name: case I\n", log_time_ns=T0)
    return path


@pytest.fixture(scope="module")
def layout(trunc_recording):
    """Chunk spans and the exact messages of each chunk, according to the stock reader."""
    recording = trunc_recording
    data = recording.read_bytes()
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = []
    for ci in summary.chunk_indexes:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[ci.chunk_start_offset + 9 :])))
        msgs = [
            (summary.channels[r.channel_id].topic, r.log_time, r.publish_time, r.sequence, r.data)
            for r in breakup_chunk(chunk)
        ]
        chunks.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, msgs))
    spans = record_spans(data)
    data_end = next(end for op, _, end in spans if op == 0x0F)
    boundaries = [end for _, _, end in spans]  # summary records and the footer included
    assert boundaries[-1] == len(data) - 8
    return data, chunks, boundaries, data_end


def expected_for_cut(layout, cut):
    data, chunks, boundaries, data_end = layout
    msgs = [m for _, end, ms in chunks if end <= cut for m in ms]
    last = max([8, *[b for b in boundaries if b <= cut]])
    return msgs, cut - last


def check_cut(layout, tmp_path, cut, full=True):
    """Open ``data[:cut]``: truncated, the right bytes lost, the messages of complete chunks.

    ``full`` compares every message (payload, times, sequence) and a table; otherwise counts.
    """
    data = layout[0]
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    want, lost = expected_for_cut(layout, cut)
    with open_recording(path) as rec:
        assert rec.truncated, cut
        assert rec.lost_bytes == lost, cut
        assert rec.notes and "scanning" in rec.notes[-1]
        assert rec.message_count == len(want), cut
        if full:
            assert raw_of(rec) == want, cut
            if TELEMETRY in rec.topics():
                n_tel = sum(1 for m in want if m[0] == TELEMETRY)
                assert rec.count(TELEMETRY) == n_tel
                assert rec.table(TELEMETRY, ["seq"])["seq"].tolist() == list(range(n_tel))
    return want


def test_cut_at_every_offset_of_the_last_chunk(layout, tmp_path):
    data, chunks, boundaries, data_end = layout
    start, end, last = chunks[-1]
    assert len(last) == 3 and len(chunks) > 6
    n_all = sum(len(ms) for *_, ms in chunks)
    kept_all = 0
    near = {b + d for b in boundaries for d in (-1, 0, 1)}
    # from just before the last chunk to past the DataEnd record: every single offset
    for cut in range(start - 3, data_end + 3):
        want = check_cut(layout, tmp_path, cut, full=cut % 16 == 0 or cut in near)
        assert len(want) == (n_all if cut >= end else n_all - 3)
        kept_all += len(want) == n_all
    assert kept_all == data_end + 3 - end  # from the chunk's end on, nothing is lost


def test_cut_elsewhere(layout, tmp_path):
    data, chunks, boundaries, data_end = layout
    first_end = chunks[0][1]
    cuts = {
        9,
        20,
        chunks[0][0],
        chunks[0][0] + 10,
        first_end - 1,
        first_end,
        first_end + 1,
        chunks[len(chunks) // 2][0] + 100,
        chunks[len(chunks) // 2][1] + 3,
        len(data) - 100,
        len(data) - 9,
        len(data) - 1,
    }
    cuts |= set(range(first_end, chunks[3][1], 97))
    for cut in sorted(cuts):
        check_cut(layout, tmp_path, cut)
    for cut in range(data_end, len(data), 29):  # in the summary section
        check_cut(layout, tmp_path, cut, full=False)


def test_zero_filled_tail_is_truncation(layout, tmp_path):
    data, chunks, _, _ = layout
    path = tmp_path / "zeros.mcap"
    cut = chunks[4][1] + 20
    path.write_bytes(data[:cut] + b"\x00" * 10_000)
    want, _ = expected_for_cut(layout, cut)
    with open_recording(path) as rec:
        assert rec.truncated and raw_of(rec) == want


def test_recover(layout, tmp_path, recording):
    data, chunks, _, _ = layout
    for cut in (chunks[-1][0] + 50, chunks[len(chunks) // 2][1] + 5, len(data) - 1):
        src = tmp_path / f"cut{cut}.mcap"
        dst = tmp_path / f"fixed{cut}.mcap"
        src.write_bytes(data[:cut])
        want, lost = expected_for_cut(layout, cut)
        report = recover(src, dst)
        assert report.truncated and report.messages == len(want) and report.bytes_lost == lost
        with open_recording(src) as rec:
            assert report.channels == len(rec.topics()) >= 5
        assert stock_messages(dst) == want
        with open(dst, "rb") as f:
            summary = make_reader(f, validate_crcs=True).get_summary()
            assert summary.statistics.message_count == len(want)
        with open_recording(src) as rec:
            meta, atts = rec.metadata(), rec.attachments()
        if cut > chunks[-1][0]:  # both records precede the last chunk
            assert meta == {"scenario": {"name": "case I", "seed": "7"}}
            assert atts == {"scenario.yaml": b"name: case I\n"}
        with open_recording(dst) as rec:
            assert not rec.truncated
            assert raw_of(rec) == want
            assert rec.metadata() == meta
            assert rec.attachments() == atts
            assert rec.profile == "hil"
    assert "kept" in str(report)
    with pytest.raises(RecordingError, match="different output"):
        recover(recording, recording)


def test_reading_a_file_that_is_being_written(tmp_path):
    path = tmp_path / "live.mcap"
    w = McapWriter(path, flush_interval=None, threaded=True)
    cid = w.register(TELEMETRY, M.MasterSample)
    for i in range(5):
        w.write_message(cid, T0 + i, M.MasterSample(seq=i, stamp_ns=T0, x_m=0.0, v_m=0.0))
    w.flush()
    w.write_message(cid, T0 + 9, M.MasterSample(seq=9, stamp_ns=T0, x_m=0.0, v_m=0.0))
    with open_recording(path) as rec:
        assert rec.truncated and rec.lost_bytes == 0
        assert rec.table(TELEMETRY, ["seq"])["seq"].tolist() == [0, 1, 2, 3, 4]
    w.finish()
    with open_recording(path) as rec:
        assert not rec.truncated and rec.count(TELEMETRY) == 6


# ---------------------------------------------------------------------------------------------
# not MCAP, corrupt
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "content",
    [b"", b"\x89MCAP", b"hello world, this is not an MCAP file at all" * 10, bytes(range(256)) * 4],
)
def test_not_mcap(tmp_path, content):
    path = tmp_path / "junk.bin"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=r"junk\.bin.*not an MCAP file"):
        open_recording(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        open_recording(tmp_path / "nope.mcap")
    with pytest.raises(RecordingError, match="directory"):
        open_recording(tmp_path)


def test_magic_then_garbage(tmp_path):
    path = tmp_path / "garbage.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + bytes(range(1, 200)) * 3)
    with pytest.raises(RecordingError, match=r"garbage\.mcap.*corrupt.*Header"):
        open_recording(path)


def test_corrupt_chunk_in_the_middle(layout, tmp_path):
    """Skipped and reported by default (tests/test_reader_damage.py has more); strict raises."""
    data, chunks, _, _ = layout
    start, end, lost = chunks[len(chunks) // 2]
    bad = bytearray(data)
    for i in range(end - 40, end - 20):
        bad[i] ^= 0x5A
    cut = chunks[len(chunks) // 2 + 1][0] + 10  # in the next chunk: this one's index is complete
    for name, content in (("bad.mcap", bytes(bad)), ("bad_cut.mcap", bytes(bad[:cut]))):
        path = tmp_path / name
        path.write_bytes(content)
        with open_recording(path, strict=True) as rec:
            with pytest.raises(RecordingError, match=rf"{name}.*chunk at offset {start}"):
                rec.table(TELEMETRY)
            with pytest.raises(RecordingError, match=name):
                list(rec.messages())
        want, _ = expected_for_cut(layout, len(content))
        with open_recording(path) as rec:
            assert raw_of(rec) == [m for m in want if m not in lost]
            assert [d.offset for d in rec.damaged_chunks] == [start]
            assert rec.lost_messages == len(lost)
            assert f"damaged chunk at offset {start}" in rec.notes[-1]


def test_corrupt_record_structure(layout, tmp_path):
    data, chunks, _, _ = layout
    start, _, _ = chunks[2]
    bad = bytearray(data)
    struct.pack_into("<Q", bad, start + 9 + 24, 1)  # a chunk whose data length is inconsistent
    path = tmp_path / "structure.mcap"
    path.write_bytes(bytes(bad))
    with pytest.raises(RecordingError, match=r"structure\.mcap.*chunk at offset"):
        open_recording(path)
    path.write_bytes(bytes(bad[: len(bad) - 50]))  # same, without the summary: scan mode
    with pytest.raises(RecordingError, match=r"structure\.mcap.*corrupt"):
        open_recording(path)


def test_light_decoder_is_cached(recording):
    with open_recording(recording) as rec:
        rec.table(TELEMETRY, ["f_h"])
        n = len(rec._decoders)
        rec.table(TELEMETRY, ["f_h"])
        assert len(rec._decoders) == n
        assert isinstance(next(iter(rec._decoders.values())), msgspec.json.Decoder)
