"""MCAP variants the MCAP spec allows, written by mcap's own Writer and then damaged in the
test: schemas only inside chunks, trailing fields, unknown opcodes, two channels of one topic,
a damaged chunk length, resync without a summary, record times near zero, every writer
option."""
from __future__ import annotations

import io
import struct

import numpy as np
import pytest

from replay.logs import open_log, read_log
from replay.logs.cdr import encode_odometry
from replay.logs.msgdefs import definition
from tests.conftest import START_NS, run_cli


# --- MCAP variants the spec allows, written by mcap's own Writer (issue 11, part 1) -------

def spec_mcap(path, n=300, chunk_size=4096, compression="none", repeat_schemas=True, repeat_channels=True,
              split_channel=False):
    """Odometry (our CDR encoder, checked against mcap_ros2's decoder above) through mcap's
    own Writer with the given options; returns the message count written."""
    from mcap.writer import CompressionType, Writer

    comp = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=comp, repeat_schemas=repeat_schemas,
                   repeat_channels=repeat_channels)
        w.start("ros2", "test")
        sid = w.register_schema("nav_msgs/msg/Odometry", "ros2msg", definition("nav_msgs/Odometry").encode())
        chans = [w.register_channel("/v/odom", "cdr", sid) for _ in range(2 if split_channel else 1)]
        for i in range(n):
            t_ns = START_NS + i * 100_000_000
            data = encode_odometry(t_ns, "odom", "base_link", (0.0, 0.5 * i, 0.0), (0.0, 0.0, 0.0, 1.0),
                                   (0.5, 0.0, 0.0), (0.0, 0.0, 0.0))
            w.add_message(chans[i % len(chans)], log_time=t_ns, data=data, publish_time=t_ns)
        w.finish()
    return n


def chunk_offsets(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(ci.chunk_start_offset, ci.chunk_length) for ci in make_reader(f).get_summary().chunk_indexes]


def shift_footer(buf: bytearray, by: int) -> None:
    """After inserting `by` bytes before the summary: move the footer's two offsets with it."""
    foot = len(buf) - 8 - 29
    s0, s1 = struct.unpack_from("<QQ", buf, foot + 9)
    struct.pack_into("<QQ", buf, foot + 9, s0 + by if s0 else 0, s1 + by if s1 else 0)
    struct.pack_into("<I", buf, foot + 25, 0)  # summary CRC: 0 means not checked


def test_schemas_only_inside_chunks_are_found(tmp_path):
    """repeat_channels=True, repeat_schemas=False: the summary lists the channels but not their
    schemas. Before: every topic was '(no schema)' and exit 2 'no navigation data'."""
    path = tmp_path / "s.mcap"
    n = spec_mcap(path, repeat_schemas=False)
    df = read_log(path)
    assert len(df) == n and np.allclose(df.x, 0.5 * np.arange(n))  # ENU y is North


def test_a_chunk_extended_with_trailing_fields_is_read(tmp_path):
    """'Records may be extended by adding new fields at the end'. Before: nothing was read."""
    path = tmp_path / "t.mcap"
    n = spec_mcap(path, chunk_size=1 << 20)
    (off, length), = chunk_offsets(path)
    buf = bytearray(path.read_bytes())
    buf[off + length:off + length] = b"\xaa" * 8  # a new field at the end of the chunk record
    struct.pack_into("<Q", buf, off + 1, length - 9 + 8)
    shift_footer(buf, 8)
    path.write_bytes(bytes(buf))
    from mcap.stream_reader import StreamReader

    assert sum(1 for r in StreamReader(io.BytesIO(bytes(buf))).records if type(r).__name__ == "Message") == n
    assert len(read_log(path)) == n


def test_a_record_of_unknown_opcode_is_skipped(tmp_path):
    path = tmp_path / "u.mcap"
    n = spec_mcap(path)
    buf = bytearray(path.read_bytes())
    hdr_len = struct.unpack_from("<Q", buf, 8 + 1)[0]
    at = 8 + 9 + hdr_len  # right after the Header record
    rec = bytes([0x10]) + struct.pack("<Q", 5) + b"hello"
    buf[at:at] = rec
    shift_footer(buf, len(rec))
    path.write_bytes(bytes(buf))
    res = open_log(path)
    assert len(res.table) == n
    assert any("opcode" in d for d in res.recovery.details)


def test_two_channels_of_one_topic_are_merged(tmp_path):
    """After a merge or a reconnect. Before: half the messages were dropped."""
    path = tmp_path / "two.mcap"
    n = spec_mcap(path, split_channel=True)
    res = open_log(path)
    assert len(res.table) == n and np.allclose(res.table.x, 0.5 * np.arange(n))
    assert [t.name for t in res.topics].count("/v/odom") == 1 and res.topics[0].count == n
    assert not any("not /v/odom" in w for w in res.table.attrs["warnings"])


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_a_damaged_chunk_length_is_read_by_the_summarys_index(tmp_path, compression):
    """One flipped byte in a chunk's length field, the summary intact. Before, for uncompressed
    chunks (what rosbags-convert writes): 1,690 of 3,952 rows."""
    path = tmp_path / "d.mcap"
    n = spec_mcap(path, n=2000, chunk_size=8192, compression=compression)
    chunks = chunk_offsets(path)
    assert len(chunks) > 10
    off, _ = chunks[len(chunks) // 2]
    buf = bytearray(path.read_bytes())
    buf[off + 3] ^= 0x40
    path.write_bytes(bytes(buf))
    res = open_log(path)
    assert len(res.table) == n, len(res.table)
    assert res.recovery.damaged and any("summary's chunk index" in d for d in res.recovery.details)


def test_resync_finds_an_uncompressed_chunk_without_a_summary(tmp_path):
    """No summary to step past the damage: the search finds the next uncompressed chunk, so
    only the damaged one is lost."""
    path = tmp_path / "r.mcap"
    n = spec_mcap(path, n=2000, chunk_size=8192)
    chunks = chunk_offsets(path)
    off, length = chunks[len(chunks) // 2]
    buf = bytearray(path.read_bytes())
    buf[off + 3] ^= 0x40
    summary_start = struct.unpack_from("<Q", buf, len(buf) - 8 - 29 + 9)[0]
    path.write_bytes(bytes(buf[:summary_start]))  # the summary and the footer gone, as after a crash
    res = open_log(path)
    per_chunk = n / len(chunks)
    assert n - 2 * per_chunk <= len(res.table) < n


def test_info_shows_indexed_and_read_counts_after_a_dropped_chunk(tmp_path):
    """Before: the index's per-topic count (3,952) although 3,389 rows were recovered."""
    path = tmp_path / "z.mcap"
    n = spec_mcap(path, n=2000, chunk_size=8192, compression="zstd")
    chunks = chunk_offsets(path)
    off, length = chunks[3]
    buf = bytearray(path.read_bytes())
    buf[off + length - 20] ^= 0xFF  # inside the compressed records: the CRC or the codec says so
    path.write_bytes(bytes(buf))
    res = open_log(path)
    t = next(t for t in res.topics if t.name == "/v/odom")
    assert res.recovery.dropped_chunks == 1
    assert t.count == n and t.read == len(res.table) < n
    assert res.recovery.messages == t.read
    text = run_cli("info", path).stdout
    assert f"(read {t.read})" in text and "of the topics read" in text


@pytest.mark.parametrize("damage", ["codec", "crc"])
def test_a_run_of_zstd_chunks_with_one_damaged_reads_as_chunk_by_chunk(tmp_path, monkeypatch, damage):
    """zstd chunks are inflated in runs by one call on a helper thread; a run holding one
    damaged chunk gives the table and the recovery the chunk-by-chunk path gives (ZSTD_RUN
    = 1 sends every chunk alone), with that one chunk lost: a flipped byte the codec finds,
    or a chunk whose bytes inflate but fail their CRC (its stored CRC changed)."""
    import replay.logs.mcaplog as ml

    path = tmp_path / "z.mcap"
    spec_mcap(path, n=2000, chunk_size=8192, compression="zstd")
    buf = bytearray(path.read_bytes())
    if damage == "codec":
        off, length = chunk_offsets(path)[5]
        buf[off + length - 20] ^= 0xFF
    else:
        from replay.logs.mcap_scan import scan

        ref = scan(bytes(buf), len(buf), "z").chunks[5]
        assert ref.crc  # the Writer stores each chunk's CRC; it sits 4 bytes before the compression's name
        at = bytes(buf).rindex(struct.pack("<I", ref.crc), 0, ref.data_off)
        buf[at] ^= 0x01
    path.write_bytes(bytes(buf))
    runs = open_log(path)
    monkeypatch.setattr(ml, "ZSTD_RUN", 1)
    alone = open_log(path)
    assert runs.recovery.dropped_chunks == alone.recovery.dropped_chunks == 1
    assert runs.recovery.details == alone.recovery.details
    assert runs.table.equals(alone.table) and runs.table.attrs["recovery"] == alone.table.attrs["recovery"]
    assert 0 < len(runs.table) < 2000


def test_record_times_near_zero_are_not_called_utc(tmp_path):
    """Before: start_utc 1970-01-01T00:00:47Z."""
    path = tmp_path / "boot.mcap"
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start("ros2", "test")
        sid = w.register_schema("nav_msgs/msg/Odometry", "ros2msg", definition("nav_msgs/Odometry").encode())
        cid = w.register_channel("/v/odom", "cdr", sid)
        for i in range(100):
            t_ns = 47 * 10**9 + i * 100_000_000
            w.add_message(cid, log_time=t_ns, publish_time=t_ns, data=encode_odometry(
                t_ns, "odom", "b", (float(i), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
        w.finish()
    df = read_log(path)
    assert df.attrs["start_utc_ns"] is None
    assert any("not a UTC time" in w for w in df.attrs["warnings"])
    assert "1970" not in run_cli("info", path).stdout


@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
def test_every_writer_option_combination_reads_in_full(tmp_path, compression):
    """mcap's own Writer under every combination of its options (chunking, what the summary
    repeats, offsets, statistics, indexes): every message read, every time."""
    import itertools

    from mcap.writer import CompressionType, IndexType, Writer

    comp = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
    n = 120
    combos = list(itertools.product([True, False], repeat=5)) + [None]
    for k, combo in enumerate(combos):
        opts = dict(zip(("use_chunking", "repeat_schemas", "repeat_channels", "use_summary_offsets", "use_statistics"),
                        combo or (True,) * 5))
        index = IndexType.NONE if combo is None else IndexType.ALL
        path = tmp_path / f"w{k}.mcap"
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=2048, compression=comp, index_types=index, **opts)
            w.start("ros2", "test")
            sid = w.register_schema("nav_msgs/msg/Odometry", "ros2msg", definition("nav_msgs/Odometry").encode())
            cid = w.register_channel("/v/odom", "cdr", sid)
            for i in range(n):
                t_ns = START_NS + i * 100_000_000
                w.add_message(cid, log_time=t_ns, publish_time=t_ns, data=encode_odometry(
                    t_ns, "odom", "b", (0.0, float(i), 0.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
            w.finish()
        res = open_log(path)
        assert len(res.table) == n and not res.recovery.damaged, (opts, index)
        assert np.allclose(res.table.x, np.arange(n)), (opts, index)


def test_the_mission_log_writers_origin_is_read_back(tmp_path):
    """MissionLogWriter's origin places the NED positions exactly (before, the reader fitted
    an origin to the GPS fixes); a later auv_replay record keeps it."""
    import math

    import pymap3d

    from replay.logs.writer import MissionLogWriter

    path = tmp_path / "m.mcap"
    with MissionLogWriter(path, vehicle="mred", origin=(38.70, -9.20)) as w:
        w.metadata("auv_replay", {"note": "field trial"})
        for k in range(300):
            t = START_NS + k * 100_000_000
            x, y = 50 + 10 * math.cos(k / 50), -30 + 10 * math.sin(k / 50)
            w.odometry(t, x, y, k / 50 + math.pi / 2, 0.5, 0.0, 0.2)
            if k % 5 == 0:
                lat, lon, _ = pymap3d.ned2geodetic(x + 0.3, y - 0.2, 0, 38.70, -9.20, 0)  # a GPS 0.36 m off
                w.gps(t, lat, lon)
    df = open_log([path]).table
    assert df.attrs["origin"] == {"lat": 38.70, "lon": -9.20} and df.attrs["frame_fit"] is None
    assert df.attrs["metadata"]["note"] == "field trial"
    assert abs(df.x.iloc[0] - 60.0) < 1e-6 and abs(df.y.iloc[0] + 30.0) < 1e-6


# --- the messages found from the chunks' message indexes (issue 24) ---------------------

def _message_index_entries(buf: bytes) -> list[int]:
    """Byte offsets in the file of every MessageIndex entry (log time, then offset)."""
    out, off = [], 8
    while off + 9 <= len(buf):
        op, length = buf[off], struct.unpack_from("<Q", buf, off + 1)[0]
        if op == 0x02:  # footer
            break
        if op == 0x07:
            nbytes = struct.unpack_from("<I", buf, off + 9 + 2)[0]
            out += [off + 9 + 6 + 16 * k for k in range(nbytes // 16)]
        off += 9 + length
    return out


def _reads_without_numba(path) -> tuple[int, bool]:
    import subprocess
    import sys

    code = (f"import sys; from replay.logs import read_log; n = len(read_log({str(path)!r})); "
            "print(n, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return int(out[0]), out[1] == "False"


def test_messages_are_found_from_their_index_and_an_index_that_disagrees_is_not_believed(tmp_path, monkeypatch):
    """An intact file of mcap's Writer is read from its message indexes, without numba's
    import (its compiled record walk cost a 16 h calibrate 0.9 s and 100 MiB). An index whose
    entry points at another message (a log time that disagrees), a byte off (no message
    record there) or at a message listed twice (so one is left out) is not believed: those
    chunks are walked, and every message is still read, the same as from the intact file."""
    from replay.logs import mcap_scan, mcaplog

    walked = []
    real_walk = mcap_scan.walk_chunk

    def counting_walk(data):
        walked.append(data.size)
        return real_walk(data)

    monkeypatch.setattr(mcap_scan, "walk_chunk", counting_walk)
    monkeypatch.setattr(mcaplog, "walk_chunk", counting_walk)
    path = tmp_path / "ok.mcap"
    n = spec_mcap(path, n=300, chunk_size=4096)
    intact = read_log(path)
    assert len(intact) == n and np.allclose(intact.x, 0.5 * np.arange(n))
    assert not walked  # every chunk from its index
    assert _reads_without_numba(path) == (n, True)
    raw = path.read_bytes()
    entries = _message_index_entries(raw)
    assert len(entries) == n  # one entry a message: the walk below reads the real file's layout
    a, b = entries[40], entries[41]  # two messages of one chunk's index
    t_a, o_a = struct.unpack_from("<QQ", raw, a)
    t_b, o_b = struct.unpack_from("<QQ", raw, b)
    damaged = {
        "another message": [(a, t_a, o_b)],
        "a byte off": [(a, t_a, o_a + 1)],
        "listed twice": [(b, t_a, o_a)],
    }
    for name, edits in damaged.items():
        buf = bytearray(raw)
        for at, t, o in edits:
            struct.pack_into("<QQ", buf, at, t, o)
        p = tmp_path / f"{name.replace(' ', '_')}.mcap"
        p.write_bytes(bytes(buf))
        walked.clear()
        df = read_log(p)
        assert len(df) == n and np.array_equal(df.x.to_numpy(), intact.x.to_numpy()), name
        assert walked, name  # the walk read that chunk
