"""Ingest speed (issues 3 and 12), every case against the peer a user would pick, measured
in the same run on files our own writers make:

    python benchmarks/bench_ingest.py [--messages 1000000] [--camera-gb 1.0] [--hours 16]
                                      [--bag-messages 1000000] [--csv-rows 3600000] [--only CASES]

1. odometry: nav_msgs/Odometry only, ours against mcap-ros2-support's generic decoder; GB/s
   against a `readinto` of the same file (the disk/page-cache limit); then with the file's
   SHA-256 on its thread, and the hash alone. Every case reads as calibrate, fit and replay
   do (`digests=False`: no hash of the files).
2. camera: the same navigation data with ~1 GB of camera images interleaved.
3. mission: a mission MCAP from our writer (Odometry, NavSatFix, 2 x Float64, zstd), ours
   against rosbags' AnyReader + deserialize_cdr gathering the same fields into numpy.
4. ros1: MEDUSA-stack split ROS 1 bags, ours against rosbags' rosbag1 Reader +
   deserialize_ros1 gathering the same fields.
5. csv: a field-logger CSV with ISO-8601 times, ours against pandas read_csv + to_datetime.
6. calibrate: `auv-replay calibrate` of a mission MCAP of --hours hours (a spiral under law
   11), wall time and peak RSS of the process, against `calibrate()` on the table alone.
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from replay.logs import read_log
from replay.logs.cdr import encode_odometry
from replay.logs.msgdefs import definition

START = 1_780_308_000_000_000_000


def write(path: Path, n: int, camera_bytes: int, rate_hz: float = 50.0) -> None:
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=768 * 1024, compression=CompressionType.NONE)
        w.start(profile="ros2", library="bench")
        s_odo = w.register_schema("nav_msgs/msg/Odometry", "ros2msg", definition("nav_msgs/Odometry").encode())
        c_odo = w.register_channel("/v/odom", "cdr", s_odo)
        c_img = None
        frame = b""
        n_frames = 0
        if camera_bytes:
            s_img = w.register_schema("sensor_msgs/msg/Image", "ros2msg", definition("sensor_msgs/Image").encode())
            c_img = w.register_channel("/v/camera/image_raw", "cdr", s_img)
            frame = b"\x00\x01\x00\x00" + np.random.default_rng(0).integers(0, 255, 1_000_000, dtype=np.uint8).tobytes()
            n_frames = max(1, camera_bytes // len(frame))
        every = max(1, n // n_frames) if n_frames else 0
        for i in range(n):
            t_ns = START + int(i * 1e9 / rate_hz)
            psi = 0.3 * i / rate_hz
            data = encode_odometry(t_ns, "odom", "base_link", (math.cos(psi), math.sin(psi), 0.0),
                                   (0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2)), (0.5, 0.0, 0.0), (0.0, 0.0, 0.3))
            w.add_message(c_odo, log_time=t_ns, data=data, publish_time=t_ns)
            if every and i % every == 0:
                w.add_message(c_img, log_time=t_ns, data=frame, publish_time=t_ns)
        w.finish()


def baseline(path: Path) -> tuple[int, float]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    t0 = time.perf_counter()
    n = 0
    with open(path, "rb") as f:
        for _, _, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/v/odom"]):
            _ = (msg.pose.pose.position.x, msg.pose.pose.orientation.z, msg.twist.twist.linear.x)
            n += 1
    return n, time.perf_counter() - t0


def ours(path: Path, reps: int = 3, digests: bool = False) -> tuple[int, float]:
    """Rows and the best of `reps` reads, as calibrate, fit and replay read a log (no SHA-256
    of its files unless `digests`, as ingest, info and reports read it)."""
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        df = read_log(path, digests=digests)
        best = min(best, time.perf_counter() - t0)
    return len(df), best


def sha256_alone(path: Path) -> float:
    import hashlib

    t0 = time.perf_counter()
    with open(path, "rb") as f:
        hashlib.file_digest(f, "sha256")
    return time.perf_counter() - t0


def limit(path: Path) -> float:
    """GB/s of reading the file into memory (warm page cache): the ceiling for any reader."""
    buf = bytearray(8 << 20)
    view = memoryview(buf)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        with open(path, "rb", buffering=0) as f:
            while f.readinto(view):
                pass
        best = min(best, time.perf_counter() - t0)
    return path.stat().st_size / best / 1e9


def _best(fn, reps=3):
    best, out = math.inf, None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def _sensed(hours: float, seed: int = 1):
    from sim import MEDUSA, DirectionLaw, simulate
    from sim.sensors import SensorConfig, sense

    traj = simulate(MEDUSA, DirectionLaw(45, 15), duration=hours * 3600.0, output_rate=10.0)
    return sense(traj, SensorConfig(), seed=seed)


ORIGIN = (38.6925, -9.2255)


def mission_file(path: Path, hours: float) -> None:
    from replay.logs.writer import write_mission_mcap

    write_mission_mcap(path, _sensed(hours), START, "medusa", ORIGIN, {"origin": list(ORIGIN)}, 0.5)


def peer_mission(path: Path) -> int:
    """rosbags' AnyReader, the same fields into numpy arrays, as a user's script would."""
    from rosbags.highlevel import AnyReader

    cols: dict[str, list] = {}
    n = 0
    with AnyReader([path]) as r:
        for conn, t, raw in r.messages():
            m = r.deserialize(raw, conn.msgtype)
            n += 1
            if conn.msgtype.endswith("Odometry"):
                p, q = m.pose.pose.position, m.pose.pose.orientation
                cols.setdefault("odo", []).append((t, p.x, p.y, q.z, q.w, m.twist.twist.linear.x,
                                                   m.twist.twist.linear.y, m.twist.twist.angular.z))
            elif conn.msgtype.endswith("NavSatFix"):
                cols.setdefault("fix", []).append((t, m.latitude, m.longitude))
            elif conn.msgtype.endswith("Float64"):
                cols.setdefault(conn.topic, []).append((t, m.data))
    {k: np.array(v) for k, v in cols.items()}
    return n


def peer_ros1(paths: list[Path]) -> int:
    from rosbags.rosbag1 import Reader

    from replay.logs.medusa_bag import typestore

    store = typestore()
    cols: dict[str, list] = {}
    n = 0
    for p in paths:
        with Reader(p) as r:
            for conn, t, raw in r.messages():
                m = store.deserialize_ros1(raw, conn.msgtype)
                n += 1
                if conn.msgtype.endswith("NavigationStatus"):
                    cols.setdefault("nav", []).append((t, m.position.north, m.position.east, m.orientation.z))
                elif conn.msgtype.endswith("NavSatFix"):
                    cols.setdefault("fix", []).append((t, m.latitude, m.longitude))
                elif conn.msgtype.endswith("Thruster"):
                    cols.setdefault("thr", []).append((t, *list(m.value)[:2]))
    {k: np.array(v) for k, v in cols.items()}
    return n


def _count_messages(paths) -> int:
    from rosbags.highlevel import AnyReader

    with AnyReader(list(paths)) as r:
        return sum(c.msgcount for c in r.connections)


def case_mission(d: Path, args) -> None:
    path = d / "mission.mcap"
    mission_file(path, args.mission_hours)
    n = _count_messages([path])
    read_log(path)
    df, t_ours = _best(lambda: read_log(path, digests=False))
    _, t_peer = _best(lambda: peer_mission(path), reps=1)
    print(f"mission MCAP ({path.stat().st_size / 1e6:.1f} MB, {n:,} messages): ours {n / t_ours:,.0f} msg/s "
          f"({t_ours:.2f} s), rosbags AnyReader {n / t_peer:,.0f} msg/s ({t_peer:.2f} s): {t_peer / t_ours:.2f}x ahead "
          f"(goal 5x); {path.stat().st_size / t_ours / 1e9:.3f} GB/s against {limit(path):.2f} GB/s readinto")


def case_ros1(d: Path, args) -> None:
    from replay.logs.medusa_bag import write_medusa_bags

    hours = args.bag_messages / (3 * 10 + 5) / 3600  # nav and thrusters at 10 Hz, GPS at 5 Hz (+ others)
    paths = write_medusa_bags(d / "bags", _sensed(hours, 3), START, ORIGIN, split_bytes=50_000_000)
    n = _count_messages(paths)
    size = sum(p.stat().st_size for p in paths)
    read_log(d / "bags")
    _, t_ours = _best(lambda: read_log(d / "bags", digests=False), reps=2)
    _, t_peer = _best(lambda: peer_ros1(paths), reps=1)
    print(f"ROS 1 bags ({len(paths)} files, {size / 1e6:.0f} MB, {n:,} messages): ours {n / t_ours:,.0f} msg/s "
          f"({t_ours:.2f} s), rosbags Reader + deserialize_ros1 {n / t_peer:,.0f} msg/s ({t_peer:.2f} s): "
          f"{t_peer / t_ours:.2f}x ahead (goal 3x)")


def case_csv(d: Path, args) -> None:
    import pandas as pd

    from replay.logs.csvlog import write_field_csv

    path = d / "field.csv"
    # GPS 5 Hz, compass 10 Hz, commands 10 Hz: 25 rows a second
    write_field_csv(path, _sensed(args.csv_rows / 25 / 3600, 2), START, ORIGIN)
    rows = sum(1 for _ in open(path)) - 1

    def peer():
        df = pd.read_csv(path)
        df["time"] = pd.to_datetime(df["time"], format="ISO8601")
        return df

    # in turns, five of each: this VM's speed drifts by 30 % within a minute
    read_log(path)
    peer()
    t_peer, t_ours = [], []
    for _ in range(5):
        t_peer.append(_best(peer, reps=1)[1])
        t_ours.append(_best(lambda: read_log(path, digests=False), reps=1)[1])
    ratios = sorted(o / p for o, p in zip(t_ours, t_peer))
    print(f"field CSV ({path.stat().st_size / 1e6:.0f} MB, {rows:,} rows): ours {min(t_ours):.2f} s, pandas read_csv + "
          f"to_datetime {min(t_peer):.2f} s (best of 5 in turns): {min(t_ours) / min(t_peer):.2f}x pandas' time; "
          f"each turn's ratio {ratios[0]:.2f} … {ratios[-1]:.2f}, median {ratios[2]:.2f} (goal at most 1.3x)")


def case_calibrate(d: Path, args) -> None:
    import json
    import subprocess
    import sys

    from estimators.calibrate import calibrate

    path = d / "long.mcap"
    mission_file(path, args.hours)
    # the command as a user runs it; its own peak RSS printed at exit (of this run only)
    # (VmHWM of its own memory map: ru_maxrss carries the forking parent's peak across exec)
    code = ("import sys\nfrom replay.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "print('RSS', next(ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM')), "
            "file=sys.stderr)")
    exe = [sys.executable, "-c", code, "calibrate", str(path), "--json", "-q"]
    subprocess.run(exe, capture_output=True, check=True)  # warm the page cache and numba's cache
    t0 = time.perf_counter()
    res = subprocess.run(exe, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    rss = int(res.stderr.rsplit("RSS", 1)[1].split()[0]) / 1024
    df = read_log(path)
    _, t_cal = _best(lambda: calibrate(df), reps=1)
    ok = res.returncode == 0 and json.loads(res.stdout)["delta_psi_deg"] is not None
    t_imp = _best(lambda: subprocess.run([sys.executable, "-c", "import replay.cli, estimators.calibrate"],
                                         check=True), reps=3)[1]
    print(f"calibrate of a {args.hours:g} h mission MCAP ({path.stat().st_size / 1e6:.0f} MB, {len(df):,} rows): "
          f"{wall:.2f} s wall, peak RSS {rss:.0f} MiB ({'ok' if ok else 'FAILED: ' + res.stderr.strip()}); "
          f"calibrate() alone {t_cal:.2f} s, start-up imports {t_imp:.2f} s (goal < 2 s, < 400 MiB)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--camera-gb", type=float, default=1.0)
    ap.add_argument("--mission-hours", type=float, default=4.0, help="mission MCAP case (4 h is about 500k messages)")
    ap.add_argument("--hours", type=float, default=16.0, help="calibrate case")
    ap.add_argument("--bag-messages", type=int, default=1_000_000)
    ap.add_argument("--csv-rows", type=int, default=3_600_000)
    ap.add_argument("--only", default="odometry,mission,ros1,csv,calibrate")
    args = ap.parse_args()
    only = set(args.only.split(","))
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for name, case in (("mission", case_mission), ("ros1", case_ros1), ("csv", case_csv),
                           ("calibrate", case_calibrate)):
            if name in only:
                case(d, args)
        if "odometry" not in only:
            return
        nav = Path(d) / "nav.mcap"
        cam = Path(d) / "nav_camera.mcap"
        t0 = time.perf_counter()
        write(nav, args.messages, 0)
        write(cam, args.messages, int(args.camera_gb * 1e9))
        print(f"wrote {args.messages:,} Odometry messages ({nav.stat().st_size / 1e6:.0f} MB), and the same with "
              f"camera ({cam.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t0:.1f} s")
        read_log(nav)  # compile the kernels once
        n_ours, t_ours = ours(nav)
        n_base, t_base = baseline(nav)
        print(f"Odometry ingest: ours {n_ours / t_ours:,.0f} msg/s ({t_ours:.2f} s, "
              f"{nav.stat().st_size / t_ours / 1e9:.2f} GB/s against {limit(nav):.2f} GB/s readinto; goal 1.5), "
              f"generic decoder {n_base / t_base:,.0f} msg/s ({t_base:.1f} s): {t_base / t_ours * n_ours / n_base:.1f}x")
        _, t_dig = ours(nav, digests=True)
        t_sha = min(sha256_alone(nav) for _ in range(3))
        print(f"  with the file's SHA-256 (ingest, info, reports; on a thread beside the parse): {t_dig:.2f} s, "
              f"{nav.stat().st_size / t_dig / 1e9:.2f} GB/s; the hash alone {t_sha:.2f} s, "
              f"{nav.stat().st_size / t_sha / 1e9:.2f} GB/s (one core)")
        _, t_cam = ours(cam)
        print(f"with {args.camera_gb:g} GB of camera: {t_cam:.2f} s against {t_ours:.2f} s without: "
              f"{t_cam / t_ours:.2f}x as long")


if __name__ == "__main__":
    main()
