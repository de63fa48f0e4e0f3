"""The review's own cut of messages out of chunks, against the mcap library's reader."""

from __future__ import annotations

import random

import pytest
from mcap.reader import make_reader
from mcap.records import Channel
from mcap.writer import CompressionType, Writer

from logs.recording import _records


def write(path, compression, n=5000, chunk_size=4096):
    rng = random.Random(3)
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression)
        w.start(profile="test", library="test")
        sid = w.register_schema("S", "jsonschema", b"{}")
        cids = [w.register_channel(f"/topic/{i}", "json", sid) for i in range(3)]
        for k in range(n):
            if k == n // 2:
                cids.append(w.register_channel("/late", "raw", 0))  # a channel that appears mid-file
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 80)))
            w.add_message(rng.choice(cids), log_time=10**9 + k * 1000 + rng.randrange(500), data=data,
                          publish_time=k, sequence=k)
        w.finish()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_every_message_as_the_library_reads_it(tmp_path, compression):
    path = tmp_path / "x.mcap"
    write(path, compression)
    with path.open("rb") as f:
        expected = [(m.channel_id, m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(
            log_time_order=False)]
    with path.open("rb") as f:
        records = list(_records(f))
    got = [r for r in records if type(r) is tuple]
    assert got == expected and len(got) == 5000
    topics = {r.topic for r in records if isinstance(r, Channel)}
    assert topics == {"/topic/0", "/topic/1", "/topic/2", "/late"}


def test_a_file_cut_inside_a_chunk_yields_the_chunks_before_it_then_stops(tmp_path):
    path = tmp_path / "x.mcap"
    write(path, CompressionType.ZSTD)
    whole = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) // 2])
    got = []
    with cut.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever the damaged record raises
        for r in _records(f):
            if type(r) is tuple:
                got.append(r)
    with path.open("rb") as f:
        expected = [(m.channel_id, m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(
            log_time_order=False)]
    assert 0 < len(got) < len(expected) and got == expected[: len(got)]  # a prefix, every message intact


def test_the_recorders_file_without_message_indexes_reads_by_topic_and_its_index_stays_small(tmp_path):
    """The recorder writes no per-channel message indexes (issue 27: they were most of its memory
    growth). The mcap library's seeking reader still finds every message of a topic, in time order,
    and what the writer keeps per chunk until the summary is a fraction of a KiB."""
    import tracemalloc

    from logs.recorder import McapSink

    sink = McapSink(tmp_path / "run.mcap", flush_interval_s=1.0)
    topics = [f"/tx/T{i}" for i in range(12)] + ["/events", "/plant/step"]

    def chunk(c: int) -> None:
        for i, topic in enumerate(topics):
            sink.handle(("j", topic, c * 100 + i, {"kind": "x", "c": c}))
        sink.flush()

    for c in range(20):
        chunk(c)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for c in range(20, 320):
        chunk(c)
    per_chunk = (tracemalloc.get_traced_memory()[0] - base) / 300
    tracemalloc.stop()
    sink.finish()
    assert per_chunk < 512, per_chunk  # 1.1 KiB a chunk with message indexes, for these 14 channels
    with (tmp_path / "run.mcap").open("rb") as f:
        reader = make_reader(f)
        assert all(not ci.message_index_offsets for ci in reader.get_summary().chunk_indexes)
        got = [m.log_time for _, _, m in reader.iter_messages(topics=["/events"])]
    assert got == [c * 100 + 12 for c in range(320)]
