"""Issue 21's table, measured: each hostile case run as a user would, by the real CLI in a
process of its own, with its exit code, peak RSS (of the CLI and every process it waited
for) and wall time.

    python benchmarks/bench_hostile.py [--only ROW]

The inputs are built here as the tests build them (official writers, then damaged); the
tests assert the behaviour, this prints the figures. "before" in the closing note is the
issue's own measurement of the same case.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SAMPLES = ROOT / "sample_logs"


def run(args, cwd, timeout=600, env=None):
    """(exit code, peak RSS MiB, wall s, last stderr line, stdout) of `auv-replay ARGS`."""
    wrapper = ("import subprocess,sys,resource;p=subprocess.run(sys.argv[1:]);"
               "sys.stdout.write('\\n'+str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss));"
               "sys.exit(p.returncode)")
    t0 = time.perf_counter()
    try:
        res = subprocess.run([sys.executable, "-c", wrapper, sys.executable, "-m", "replay.cli", *map(str, args)],
                             capture_output=True, text=True, cwd=cwd, timeout=timeout, env={**os.environ, **(env or {})})
    except subprocess.TimeoutExpired:
        return None, float("nan"), time.perf_counter() - t0, f"still running after {timeout} s", ""
    wall = time.perf_counter() - t0
    err = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("auv-replay: [")]
    out = res.stdout.rsplit("\n", 1)
    return res.returncode, int(out[-1]) / 1024, wall, (err[-1] if err else "")[:160], out[0]


def _trial(d: Path, name="trial.csv") -> Path:
    p = d / name
    shutil.copy(SAMPLES / "trial.csv", p)
    return p


# --- the cases: each builds its input in d and returns the CLI's arguments --------------------

def row2_mcap_storage_chunk_bomb(d):
    from tests.test_hostile import _mcap_storage_bag, official_mcap, patch_mcap_chunk, zeros_compressed

    bag = _mcap_storage_bag(d / "bag")
    storage = next(bag.glob("*.mcap"))
    off, _ = official_mcap(storage, "zstd", profile="ros2")
    patch_mcap_chunk(storage, off, zeros_compressed("zstd", 10 << 30), 10 << 30)
    return ["info", bag]


def row2_db3_message_bomb(d):
    import zstandard
    from rosbags.rosbag2 import CompressionMode

    from tests.test_formats_details import _db3_bag

    folder = _db3_bag(d / "bag", n=100, compression=CompressionMode.MESSAGE)
    bomb = zstandard.ZstdCompressor(level=19).compress(b"\0" * (1 << 30))
    with sqlite3.connect(next(folder.glob("*.db3"))) as con:
        con.execute("UPDATE messages SET data = ? WHERE id = 50", (bomb,))
    return ["info", folder]


def row3_odd_vehicle_metadata(d):
    from mcap.writer import Writer

    logs = d / "logs"
    logs.mkdir()
    _trial(logs)
    from mcap.reader import make_reader

    with open(SAMPLES / "incident.mcap", "rb") as src, open(logs / "odd.mcap", "wb") as f:
        # the incident again, its metadata saying the vehicle is the number 42
        reader = make_reader(src)
        summary = reader.get_summary()
        w = Writer(f)
        w.start("ros2", "bench")
        for sch in summary.schemas.values():
            w.register_schema(sch.name, sch.encoding, sch.data)
        for ch in summary.channels.values():
            w.register_channel(ch.topic, ch.message_encoding, ch.schema_id)
        for _, ch, m in reader.iter_messages():
            w.add_message(ch.id, log_time=m.log_time, data=m.data, publish_time=m.publish_time)
        w.add_metadata("auv_replay", {"vehicle": "42"})
        w.finish()
    return ["batch", "calibrate", logs, "-o", d / "s.parquet", "--scheduler", "synchronous"]


def row5_symlink_loops(d):
    logs = d / "logs"
    (logs / "a").mkdir(parents=True)
    _trial(logs / "a")
    (logs / "a" / "loop").symlink_to(logs)
    (logs / "a" / "loop2").symlink_to(logs / "a")
    return ["batch", "calibrate", logs, "-o", d / "s.parquet", "--scheduler", "synchronous"]


def row6_upload_limit_sparse(d):
    big = d / "big.mcap"
    with open(big, "wb") as f:  # 3.2 GB, sparse: its size says it all
        f.truncate(3_200_000_000)
    return ["batch", "calibrate", big, "-o", d / "s.parquet", "--upload", "--upload-limit", "1MiB", "--workers", "1"]


def row6_sweep_beyond_memory(d):
    return ["sweep", "--vehicle", "medusa", "--n", "500", "--duration", "1e6", "-o", d / "s.parquet"]


def row6_levels_beyond_budget(d):
    return ["levels", "--vehicle", "medusa", "--param-sd", "0.05", "--a0", "0:100:0.1", "--da", "0:50:0.1",
            "--samples", "10000"]


def row7_formula_names(d):
    _trial(d, "=HYPERLINK(x).csv")
    return ["batch", "calibrate", "=HYPERLINK(x).csv", "-o", d / "s.parquet", "--csv", "--scheduler", "synchronous"]


def row8_escapes_in_a_file_name(d):
    p = d / "run\x1b]52;c;aGVsbG8=\x07\x1b[2J.csv"  # an OSC-52 clipboard write and a screen clear
    p.write_text("t,x,y\n0,0,0\n1,1,1\n")
    return ["info", p]


def row9_fifo_in_bag(d):
    folder = d / "bag"
    shutil.copytree(SAMPLES / "medusa_bag", folder)
    os.mkfifo(folder / "extra_9.bag")
    return ["info", folder]


def _peer(kind):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)

    def serve():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            if kind == "junk":
                try:
                    c.sendall(b"\xff" * 64)
                except OSError:
                    pass

    threading.Thread(target=serve, daemon=True).start()
    return srv


def row10_silent_peer(d):
    srv = _peer("silent")
    return ["batch", "calibrate", _trial(d), "-o", d / "s.parquet", "--scheduler",
            f"tcp://127.0.0.1:{srv.getsockname()[1]}"]


def row10_junk_peer(d):
    srv = _peer("junk")
    return ["batch", "calibrate", _trial(d), "-o", d / "s.parquet", "--scheduler",
            f"tcp://127.0.0.1:{srv.getsockname()[1]}"]


def row11_huge_metadata(d):
    folder = d / "bag"
    folder.mkdir()
    with open(folder / "metadata.yaml", "w") as f:
        f.write("rosbag2_bagfile_information:\n  topics_with_message_count:\n")
        line = "  - topic_metadata: {name: /t, type: std_msgs/msg/Float64}\n"
        f.write(line * (100_000_000 // len(line)))
    return ["info", folder]


def row11_40k_topics(d):
    from tests.test_hostile import many_topics_bag

    return ["info", many_topics_bag(d / "bag", 40_000)]


def row12_dollar_name_pdf(d):
    log = d / "run_$1_$2.mcap"
    shutil.copy(SAMPLES / "incident.mcap", log)
    return ["replay", log, "--vehicle", "medusa", "--report", d / "x.pdf", "--rrd", d / "x.rrd", "-q"]


def row13_bool_in_model(d):
    from sim import MEDUSA

    p = d / "m.json"
    p.write_text(json.dumps({"params": {**MEDUSA.to_dict(), "K": True}}))
    return ["simulate", "--model", p, "--duration", "10", "-o", d / "o.csv"]


def row13_nested_model(d):
    p = d / "m.json"
    p.write_text("[" * 100_000 + "]" * 100_000)
    return ["replay", SAMPLES / "incident.mcap", "--model", p, "--rrd", d / "o.rrd"]


def row14_dash_and_bidi_names(d):
    logs = d / "logs"
    logs.mkdir()
    _trial(logs, "-x.csv")
    _trial(logs, "trial\u202egpj.csv")
    return ["batch", "calibrate", "--scheduler", "synchronous", "-o", d / "s.parquet", "--", logs / "-x.csv",
            logs / "trial\u202egpj.csv"]


CASES = [v for k, v in sorted(globals().items(), key=lambda kv: int(kv[0][3:].split("_")[0])
                                                 if kv[0].startswith("row") else 0) if k.startswith("row")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", type=int, default=None, help="one row of the issue's table")
    a = ap.parse_args()
    print(f"{'case':<36} {'exit':>4} {'peak MiB':>9} {'wall s':>7}  last line")
    for case in CASES:
        row = int(case.__name__[3:].split("_")[0])
        if a.only is not None and row != a.only:
            continue
        with tempfile.TemporaryDirectory(prefix="bench-hostile.") as tmp:
            args = case(Path(tmp))
            rc, peak, wall, last, out = run(args, tmp)
            seen = _outcome(Path(tmp), out)
        print(f"{case.__name__:<36} {rc!s:>4} {peak:>9.0f} {wall:>7.1f}  {seen or last}")


def _outcome(d: Path, stdout: str) -> str:
    """What a batch wrote (its summary's rows), or what was printed, in a few words."""
    if (d / "s.parquet").exists():
        import pandas as pd

        df = pd.read_parquet(d / "s.parquet")
        cells = "; ".join(f"{Path(p).name}: {st}" + (f" (vehicle {v!r})" if isinstance(v, str) and v else "")
                          for p, st, v in zip(df.path, df.status, df.get("vehicle", [None] * len(df))))
        csv = d / "s.csv"
        if csv.exists():
            cells += " | CSV cell: " + csv.read_text().splitlines()[1].split(",")[0]
        return f"{len(df)} row(s): {cells}"[:200]
    if stdout.strip():
        text = stdout.strip().splitlines()
        shown = [ln.strip() for ln in text if "\\x1b" in ln] or text[:1]
        raw = any("\x1b" in ln for ln in text)
        return ("RAW ESCAPES on stdout; " if raw else "") + "stdout: " + " / ".join(shown)[:150]
    return ""


if __name__ == "__main__":
    main()
