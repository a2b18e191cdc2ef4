"""Files that are not files, and outputs that would destroy the input (issue 10, parts 2 and 3).

Every case runs the real CLI in a subprocess with a time bound: a device or a FIFO once read
forever (or hung), and `ingest t.csv -o t.csv` once replaced the field log."""
import hashlib
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "sample_logs"


def cli(*args, cwd, timeout=60):
    """The CLI in a process of its own, for the inputs that once hung it (devices, FIFOs) and
    its warnings as a fresh interpreter shows them; the rest run in this process (run_cli)."""
    return subprocess.run([sys.executable, "-m", "replay.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


def digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture
def logs(tmp_path):
    shutil.copy(SAMPLES / "trial.csv", tmp_path / "trial.csv")
    shutil.copy(SAMPLES / "incident.mcap", tmp_path / "incident.mcap")
    return tmp_path


@pytest.mark.parametrize("make,cmd", [
    (lambda d: d / "trial.csv", ["ingest", "trial.csv", "-o", "trial.csv"]),
    (lambda d: (d / "link.csv").symlink_to(d / "trial.csv"), ["ingest", "trial.csv", "-o", "link.csv"]),
    (lambda d: os.link(d / "trial.csv", d / "hard.csv"), ["ingest", "trial.csv", "-o", "hard.csv"]),
    (lambda d: shutil.copy(d / "incident.mcap", d / "mission.rrd"), ["replay", "mission.rrd"]),
    (lambda d: (d / "m.json").symlink_to(d / "incident.mcap"), ["fit", "incident.mcap", "-o", "m.json"]),
])
def test_an_output_onto_an_input_is_refused_before_any_work(logs, make, cmd):
    make(logs)
    before = {p.name: digest(p) for p in logs.iterdir() if p.is_file()}
    res = run_cli(*cmd, cwd=logs)
    assert res.returncode == 2, res.stderr
    assert "would be overwritten" in res.stderr and "Traceback" not in res.stderr
    assert {p.name: digest(p) for p in logs.iterdir() if p.is_file()} == before
    assert not any(p.name.endswith(".part") for p in logs.iterdir())


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom", "/dev/null"])
def test_a_device_is_not_a_log(tmp_path, device):
    if not Path(device).exists():
        pytest.skip(f"{device} is not on this machine")
    res = cli("info", device, cwd=tmp_path, timeout=30)
    assert res.returncode == 2 and "not a regular file" in res.stderr, res.stderr


def test_a_device_named_like_a_log_is_refused_and_the_process_exits(tmp_path):
    (tmp_path / "zero.mcap").symlink_to("/dev/zero")
    (tmp_path / "rand.bag").symlink_to("/dev/urandom")
    for name in ("zero.mcap", "rand.bag"):
        res = cli("info", name, cwd=tmp_path, timeout=30)  # once: 10.5 GB after 60 s, or never exited
        assert res.returncode == 2 and "not a regular file" in res.stderr, res.stderr


def test_a_fifo_is_refused_without_hanging(tmp_path):
    fifo = tmp_path / "log.csv"
    os.mkfifo(fifo)
    res = cli("calibrate", fifo, cwd=tmp_path, timeout=30)
    assert res.returncode == 2 and "not a regular file" in res.stderr, res.stderr


# --- decompression bombs and lying lengths: memory bounded by what the file can hold ------

PEAK_LIMIT_MB = 500


def run_bounded(args, cwd, timeout=120):
    """(exit code, stderr, peak RSS in MB) of the CLI, measured by a wrapper process whose
    only child is the CLI (RUSAGE_CHILDREN is then that child's alone)."""
    wrapper = ("import os,subprocess,sys,resource;"
               "p=subprocess.run(sys.argv[1:]);"
               "sys.stdout.write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss));"
               "sys.exit(p.returncode)")
    res = subprocess.run([sys.executable, "-c", wrapper, sys.executable, "-m", "replay.cli", *map(str, args)],
                         capture_output=True, text=True, cwd=cwd, timeout=timeout)
    return res.returncode, res.stderr, int(res.stdout.strip().splitlines()[-1]) / 1024


def zeros_compressed(compression: str, n_bytes: int) -> bytes:
    """n_bytes of zeros through the codec's own streaming compressor."""
    import bz2

    import lz4.frame
    import zstandard

    block = bytes(1 << 20)
    if compression == "zstd":
        c = zstandard.ZstdCompressor().compressobj()
        return b"".join(c.compress(block) for _ in range(n_bytes >> 20)) + c.flush()
    if compression == "lz4":
        c = lz4.frame.LZ4FrameCompressor()
        return c.begin() + b"".join(c.compress(block) for _ in range(n_bytes >> 20)) + c.flush()
    # bz2: whole streams of 32 MiB of zeros back to back, which bz2.decompress (as rosbags
    # used it) reads as one: compressing 1 GiB as a single stream took 10 s of the suite
    unit = min(n_bytes, 32 << 20)
    return bz2.compress(bytes(unit), 9) * (n_bytes // unit)


def official_mcap(path: Path, compression: str, profile: str = "") -> tuple[int, int]:
    """An MCAP from mcap's own Writer: one chunk of 6 MB of incompressible messages. Returns
    the chunk's (offset, length) as mcap's own reader finds them in the summary."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from replay.logs.msgdefs import definition

    rng = np.random.default_rng(0)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 << 20, compression={"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression])
        w.start(profile)
        # a navigation topic, so that the reader must open the chunk (a topic without a role
        # is never inflated)
        sid = w.register_schema("nav_msgs/msg/Odometry", "ros2msg", definition("nav_msgs/Odometry").encode())
        cid = w.register_channel("/medusa/odom", "cdr", sid)
        for k in range(12):
            w.add_message(cid, log_time=k * 10**9, data=rng.bytes(512 * 1024), publish_time=k * 10**9)
        w.finish()
    with open(path, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[0]
    return ci.chunk_start_offset, ci.chunk_length


def patch_mcap_chunk(path: Path, offset: int, payload: bytes, declared: int) -> None:
    """The chunk's records replaced in place by `payload` (zero-padded to their length), its
    declared uncompressed size set, its CRC cleared: the file stays well framed."""
    buf = bytearray(path.read_bytes())
    p = offset + 1 + 8 + 16  # opcode, length, message start and end times
    struct.pack_into("<QI", buf, p, declared, 0)
    clen = struct.unpack_from("<I", buf, p + 12)[0]
    q = p + 12 + 4 + clen
    rlen = struct.unpack_from("<Q", buf, q)[0]
    assert len(payload) <= rlen
    buf[q + 8:q + 8 + rlen] = payload + bytes(rlen - len(payload))
    path.write_bytes(bytes(buf))


@pytest.fixture(scope="module")
def bombs(tmp_path_factory):
    d = tmp_path_factory.mktemp("bombs")
    z10 = zeros_compressed("zstd", 10 << 30)  # 10 GiB of zeros in about 320 KB
    cases = {}
    p = d / "zstd_10g.mcap"  # declares and inflates to 10 GiB
    off, _ = official_mcap(p, "zstd")
    patch_mcap_chunk(p, off, z10, 10 << 30)
    cases["zstd declaring 10 GiB"] = p
    cases["10 GiB of zstd zeros"] = z10
    p = d / "zstd_truncated.mcap"  # the last chunk cut off, declaring 4 KiB (the salvage path)
    off, _ = official_mcap(p, "zstd")
    patch_mcap_chunk(p, off, z10, 4096)
    p.write_bytes(p.read_bytes()[:off + 60 + len(z10) // 2])
    cases["truncated zstd declaring 4 KiB"] = p
    p = d / "zstd_zero_bytes.mcap"  # a chunk of zero bytes declaring 10 GiB
    off, length = official_mcap(p, "zstd")
    patch_mcap_chunk(p, off, b"", 10 << 30)
    cases["zstd of zero bytes"] = p
    p = d / "lz4_100.mcap"  # declares 100 bytes, inflates to 1 GiB
    off, _ = official_mcap(p, "lz4")
    patch_mcap_chunk(p, off, zeros_compressed("lz4", 1 << 30), 100)
    cases["lz4 declaring 100 bytes"] = p
    return cases


@pytest.mark.parametrize("case", ["zstd declaring 10 GiB", "truncated zstd declaring 4 KiB", "zstd of zero bytes",
                                  "lz4 declaring 100 bytes"])
def test_an_mcap_bomb_is_dropped_in_bounded_memory(bombs, tmp_path, case):
    """Before: 10.5 GB, 12.4 GB, over 14 GB (killed) and 4.5 GB of peak memory."""
    rc, err, peak = run_bounded(["info", bombs[case]], tmp_path)
    assert peak < PEAK_LIMIT_MB, (case, peak)
    assert rc in (0, 2) and "Traceback" not in err, err
    assert "no navigation data" in err or "dropped" in err, err


def _mcap_storage_bag(folder: Path, compression=None) -> Path:
    """A rosbag2 folder with MCAP storage from rosbags' Writer: 50 odometry messages."""
    from rosbags.rosbag2 import CompressionFormat, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    w = Writer(folder, version=8, storage_plugin=StoragePlugin.MCAP)
    if compression is not None:
        w.set_compression(compression, CompressionFormat.ZSTD)
    with w:
        c = w.add_connection("/medusa/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for i in range(50):
            t = 1_780_308_000_000_000_000 + i * 100_000_000
            m = T["nav_msgs/msg/Odometry"](
                header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                                                frame_id="odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=0.0, y=0.1 * i, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)), covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)), covariance=np.zeros(36)))
            w.write(c, t, ts.serialize_cdr(m, "nav_msgs/msg/Odometry"))
    return folder


@pytest.mark.slow
def test_rosbag2_mcap_storage_bombs_stay_bounded(bombs, tmp_path):
    """rosbag2 with MCAP storage, read by rosbags before, inflated without bound (a 101 KB
    storage file took 6.1 GB). Now: the storage file is a chunk bomb, a message is a bomb,
    4,000 small message bombs add up to 4 GiB, a per-file bomb: each in bounded memory, the
    messages that are whole kept, no temporary file left."""
    import glob
    import tempfile

    import zstandard
    from mcap.reader import make_reader
    from mcap.writer import Writer
    from rosbags.rosbag2 import CompressionMode

    # the chunk bomb as the bag's storage file (the ros2 profile, as rosbag2 writes it)
    bag = _mcap_storage_bag(tmp_path / "chunk_bomb")
    storage = next(bag.glob("*.mcap"))
    off, _ = official_mcap(storage, "zstd", profile="ros2")
    patch_mcap_chunk(storage, off, bombs["10 GiB of zstd zeros"], 10 << 30)
    rc, err, peak = run_bounded(["info", bag], tmp_path)
    assert peak < PEAK_LIMIT_MB and rc in (0, 2) and "Traceback" not in err, (peak, err)
    assert "dropped" in err or "no navigation data" in err, err
    # compressed per message: the bag rewritten by mcap's Writer with bombs for messages
    good = _mcap_storage_bag(tmp_path / "per_message", CompressionMode.MESSAGE)
    one_gib = zeros_compressed("zstd", 1 << 30)
    one_mib = zstandard.ZstdCompressor().compress(b"\xff" * (1 << 20))  # no CDR header: never decodes
    for name, bad in (("one", {7: one_gib}), ("many", {k: one_mib for k in range(50, 4050)})):
        folder = tmp_path / f"bomb_{name}"
        shutil.copytree(good, folder)
        path = next(folder.glob("*.mcap"))
        with open(next(good.glob("*.mcap")), "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            msgs = [(m.channel_id, m.log_time, m.data) for _, _, m in reader.iter_messages()]
        with open(path, "wb") as f:
            w = Writer(f)
            w.start("ros2", "rosbags")
            for sch in summary.schemas.values():
                w.register_schema(sch.name, sch.encoding, sch.data)
            for ch in summary.channels.values():
                w.register_channel(ch.topic, ch.message_encoding, ch.schema_id)
            for k, (cid, t, data) in enumerate(msgs):
                w.add_message(cid, log_time=t, data=bad.get(k, data), publish_time=t)
            for k in sorted(x for x in bad if x >= len(msgs)):  # more messages, each a bomb
                w.add_message(cid, log_time=msgs[-1][1] + k, data=bad[k], publish_time=msgs[-1][1] + k)
            w.finish()
        rc, err, peak = run_bounded(["ingest", folder, "-o", tmp_path / f"{name}.csv"], tmp_path)
        assert peak < PEAK_LIMIT_MB and rc == 0 and "Traceback" not in err, (name, peak, err)
        rows = len((tmp_path / f"{name}.csv").read_text().splitlines()) - 1
        assert rows == (49 if name == "one" else 50), (name, rows)
    # compressed per file: the file a bomb; refused, nothing left in the temporary folder
    folder = tmp_path / "bomb_file"
    src = _mcap_storage_bag(tmp_path / "src_file", CompressionMode.FILE)
    shutil.copytree(src, folder)
    next(folder.glob("*.zstd")).write_bytes(one_gib)
    before = set(glob.glob(tempfile.gettempdir() + "/auv-replay-rosbag2.*"))
    rc, err, peak = run_bounded(["info", folder], tmp_path)
    assert peak < PEAK_LIMIT_MB and rc == 2 and len(err.strip().splitlines()) == 1, (peak, err)
    assert set(glob.glob(tempfile.gettempdir() + "/auv-replay-rosbag2.*")) == before
    rc, err, _ = run_bounded(["info", src], tmp_path)
    assert rc == 0, err


def many_topics_bag(folder: Path, n: int) -> Path:
    """A rosbag2 sqlite3 store as rosbag2 lays it out, of n topics each with its own type,
    stored definition and one message (no metadata.yaml)."""
    import sqlite3

    folder.mkdir()
    con = sqlite3.connect(folder / f"{folder.name}_0.db3")
    con.executescript(
        "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, serialization_format "
        "TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL, type_description_hash TEXT NOT NULL);"
        "CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL, encoding TEXT NOT NULL, "
        "encoded_message_definition TEXT NOT NULL, type_description_hash TEXT NOT NULL);"
        "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, "
        "data BLOB NOT NULL);")
    con.executemany("INSERT INTO topics VALUES (?,?,?,?,?,?)",
                    [(i + 1, f"/t{i}", f"pkg{i}/msg/T{i}", "cdr", "", "") for i in range(n)])
    con.executemany("INSERT INTO message_definitions VALUES (?,?,?,?,?)",
                    [(i + 1, f"pkg{i}/msg/T{i}", "ros2msg", "float64 x\n" * 50, "") for i in range(n)])
    con.executemany("INSERT INTO messages VALUES (?,?,?,?)", [(i + 1, i + 1, 10**18 + i, bytes(8)) for i in range(n)])
    con.commit()
    con.close()
    return folder


def test_a_bag_of_40000_typed_topics_is_read_in_seconds_and_named_in_one_short_line(tmp_path):
    """A rosbag2 sqlite3 store (as rosbag2 lays it out) of 40,000 topics, each with its own
    type and stored definition. Before: 5 min 25 s registering every type, then an error line
    of 1.2 MB listing them all. Now only the planned topics' types are parsed, and the
    error names a few and counts the rest."""
    import time

    folder = many_topics_bag(tmp_path / "many_topics", 40_000)
    t0 = time.perf_counter()
    rc, err, _ = run_bounded(["info", folder], tmp_path)
    assert time.perf_counter() - t0 < 60 and rc == 2 and "Traceback" not in err, err[:500]
    assert len(err) < 2000 and "39,988 more" in err and "no navigation data" in err, err[:500]


def official_bag(path: Path) -> None:
    """A ROS 1 bag from rosbags' Writer with bz2 chunks of random Float64 values."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    Float64 = ts.types["std_msgs/msg/Float64"]
    rng = np.random.default_rng(1)
    w = Writer(path)
    w.set_compression(Writer.CompressionFormat.BZ2)
    with w:
        conn = w.add_connection("/mvector/nav/port", "std_msgs/msg/Float64", typestore=ts)
        for k in range(4000):
            w.write(conn, 10**9 + k * 10**8, ts.serialize_ros1(Float64(data=float(rng.normal())), "std_msgs/msg/Float64"))


def bag_records(buf: bytes):
    """(offset, header fields, data offset, data length) of each top-level record."""
    p = len(b"#ROSBAG V2.0\n")
    while p + 4 <= len(buf):
        hlen = struct.unpack_from("<I", buf, p)[0]
        fields, q = {}, p + 4
        while q < p + 4 + hlen:
            n = struct.unpack_from("<I", buf, q)[0]
            k, _, v = buf[q + 4:q + 4 + n].partition(b"=")
            fields[k] = (q + 4 + len(k) + 1, v)
            q += 4 + n
        dlen = struct.unpack_from("<I", buf, q)[0]
        yield p, fields, q + 4, dlen
        p = q + 4 + dlen


@pytest.mark.slow
def test_a_ros1_bz2_bomb_is_dropped_in_bounded_memory(tmp_path):
    """A bz2 chunk declaring 1000 bytes that inflates to 1 GiB. Before: 8.2 GB."""
    path = tmp_path / "bomb.bag"
    official_bag(path)
    buf = bytearray(path.read_bytes())
    chunk = next(r for r in bag_records(bytes(buf)) if r[1][b"op"][1] == b"\x05")
    _, fields, d0, dlen = chunk
    bomb = zeros_compressed("bz2", 1 << 30)
    assert len(bomb) <= dlen
    buf[d0:d0 + dlen] = bomb + bytes(dlen - len(bomb))  # the index stays valid: rosbags' own path is tried first
    struct.pack_into("<I", buf, fields[b"size"][0], 1000)
    path.write_bytes(bytes(buf))
    rc, err, peak = run_bounded(["info", path], tmp_path)
    assert peak < PEAK_LIMIT_MB, peak
    assert rc in (0, 2) and "Traceback" not in err, err


@pytest.mark.parametrize("what", ["data length 4 GiB", "index_pos past EOF"])
def test_ros1_lengths_beyond_the_file_are_bounded(tmp_path, what):
    path = tmp_path / "lie.bag"
    official_bag(path)
    buf = bytearray(path.read_bytes())
    recs = list(bag_records(bytes(buf)))
    if what == "index_pos past EOF":
        struct.pack_into("<Q", buf, recs[0][1][b"index_pos"][0], len(buf) + (1 << 40))
    else:
        _, _, d0, _ = recs[1]
        struct.pack_into("<I", buf, d0 - 4, 0xFFFFFFFF)
    path.write_bytes(bytes(buf))
    rc, err, peak = run_bounded(["info", path], tmp_path)
    assert peak < PEAK_LIMIT_MB, peak
    assert rc in (0, 2) and "Traceback" not in err, err


# --- pathological CSV shapes and sparse files: refused after a bounded read ---------------

def _sparse(path: Path) -> None:
    """A 2 GiB file of holes: zeros that take no disk."""
    with open(path, "wb") as f:
        f.truncate(2 << 30)


@pytest.mark.parametrize("name,make,words", [
    ("wide.csv", lambda p: p.write_text(",".join(f"c{i}" for i in range(1_000_000)) + "\n"), "header line"),
    ("many.csv", lambda p: p.write_text(",".join(f"c{i}" for i in range(5000)) + "\n1\n"), "5,000 columns"),
    ("line.csv", lambda p: p.write_bytes(b"t,x\n" + b"1" * (2 << 20) + b"\n"), "a line is longer"),
    ("sparse.csv", lambda p: _sparse(p), "NUL"),
    ("sparse.bag", lambda p: _sparse(p), "bad magic"),
])
def test_pathological_files_are_refused_quickly(tmp_path, name, make, words):
    path = tmp_path / name
    make(path)
    rc, err, peak = run_bounded(["info", path], tmp_path, timeout=60)
    assert rc == 2 and words in err and "Traceback" not in err, err
    assert peak < 300, peak  # before: 1.4 GB (1 M columns), 7.3 GB (1 GiB line), 14 GB and 6.4 GB (sparse)


# --- an output is complete, or absent -----------------------------------------------------

@pytest.fixture
def small_tmpfs(tmp_path):
    """A 2 MiB tmpfs: a full disk. Root can mount one here; elsewhere the test is skipped."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.strip() or 'not root'})")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)


def test_a_full_disk_is_one_line_and_leaves_nothing(small_tmpfs, tmp_path):
    """Before: exit 0, 'wrote …', and a file rerun could not read ('Missing RRD footer')."""
    # the model is given (no fit): the test is of the recording's write
    res = run_cli("replay", SAMPLES / "incident.mcap", "--vehicle", "medusa", "--rrd", small_tmpfs / "x.rrd", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "no space left" in res.stderr and "x.rrd" in res.stderr and "Traceback" not in res.stderr
    assert [ln for ln in res.stderr.splitlines() if not ln.startswith("auv-replay: [")] == \
        [ln for ln in res.stderr.splitlines() if ln.startswith("auv-replay: error")]
    assert list(small_tmpfs.iterdir()) == []


def test_a_read_only_folder_is_refused_before_the_work(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)], capture_output=True)
    if res.returncode != 0:
        ro.chmod(0o500)
        if os.geteuid() == 0:
            pytest.skip("root ignores folder permissions and no read-only mount can be made here")
    try:
        r = run_cli("replay", SAMPLES / "incident.mcap", "--rrd", ro / "x.rrd", cwd=tmp_path)
        assert r.returncode == 2 and "cannot write in folder" in r.stderr, r.stderr
        assert "ingesting" not in r.stderr  # refused before any work (before: 25.6 s, then exit 1)
    finally:
        subprocess.run(["umount", str(ro)], check=False, capture_output=True)


def test_the_recording_is_whole_under_its_final_name(tmp_path):
    rrd = tmp_path / "r.rrd"
    res = run_cli("replay", SAMPLES / "incident.mcap", "--vehicle", "medusa", "--rrd", rrd, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr


def test_sigterm_exits_143_and_leaves_no_temporary_file(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "replay.cli", "replay", str(SAMPLES / "incident.mcap"), "--rrd",
                          str(tmp_path / "r.rrd")], cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    # wait until it is at work (its first progress line), then terminate it
    first = p.stderr.readline()
    assert "ingesting" in first, first
    p.terminate()
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143, err
    assert "terminated" in err and "Traceback" not in err
    assert [q.name for q in tmp_path.iterdir()] == []


def test_a_killed_runs_temporary_file_is_removed_by_the_next_run(tmp_path):
    shutil.copy(SAMPLES / "trial.csv", tmp_path / "trial.csv")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".t.parquet.{dead.pid}.abcd1234.part"  # as a SIGKILL leaves it
    alive = tmp_path / f".t.parquet.{os.getpid()}.efgh5678.part"  # another run, still writing
    stale.write_bytes(b"half")
    alive.write_bytes(b"half")
    res = cli("ingest", "trial.csv", "-o", "t.parquet", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert not stale.exists() and alive.exists() and (tmp_path / "t.parquet").exists()


def test_the_canonical_tables_peak_is_under_300_bytes_a_row_plus_a_chunk(tmp_path):
    """Measured with tracemalloc (the allocations of the ingest, not the interpreter's
    baseline or the mapped file). Before: a 115 MB zstd MCAP needed 2.1 GB for 1.3 M rows
    (every chunk kept inflated, every Float64 and NavSatFix a Python object)."""
    import tracemalloc

    from mcap.reader import make_reader

    from replay.logs import open_log
    from replay.logs.writer import write_mission_mcap
    from sim import MEDUSA, DirectionLaw, simulate
    from sim.sensors import SensorConfig, sense

    tr = simulate(MEDUSA, DirectionLaw(45, 15), duration=8000.0, output_rate=20.0)
    path = tmp_path / "long.mcap"
    write_mission_mcap(path, sense(tr, SensorConfig(), seed=5), 1_780_308_000_000_000_000, "medusa", (38.7, -9.2),
                       {"origin": [38.7, -9.2]}, 0.5)
    del tr
    with open(path, "rb") as f:
        largest = max(ci.uncompressed_size for ci in make_reader(f).get_summary().chunk_indexes)
    tracemalloc.start()
    try:
        df = open_log(path).table
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(df) > 75_000
    from replay.logs.mcaplog import GROUP_BYTES

    # chunks are decoded in groups of up to GROUP_BYTES (1 MiB) inflated, or one larger chunk alone
    assert peak < 300 * len(df) + max(largest, GROUP_BYTES), (peak / len(df), largest)


def test_a_raw_python_warning_becomes_one_of_our_warning_lines(tmp_path):
    code = ("import sys, warnings, click, numpy as np; from replay import cli;"
            "cli.cli.add_command(click.Command('warn', callback=lambda: np.mean(np.array([]))));"
            "cli.main(['warn'])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 0 and len(lines) >= 1, res.stderr
    assert all(ln.startswith("auv-replay: WARNING: RuntimeWarning: ") for ln in lines), res.stderr
