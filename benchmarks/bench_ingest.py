"""Ingest speed (issue 3), measured in one run:

    python benchmarks/bench_ingest.py [--messages 1000000] [--camera-gb 1.0]

1. nav_msgs/Odometry: our ingest against mcap-ros2-support's generic DecoderFactory, on the
   same file of N messages (the baseline decodes every message, as a user's script would).
2. The same navigation data with and without ~1 GB of camera images interleaved in the file,
   written the way a ROS 2 recorder does (uncompressed chunks of 768 KiB with CRCs).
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


def ours(path: Path, reps: int = 3) -> tuple[int, float]:
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        df = read_log(path)
        best = min(best, time.perf_counter() - t0)
    return len(df), best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--camera-gb", type=float, default=1.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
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
        print(f"Odometry ingest: ours {n_ours / t_ours:,.0f} msg/s ({t_ours:.2f} s), generic decoder "
              f"{n_base / t_base:,.0f} msg/s ({t_base:.1f} s): {t_base / t_ours * n_ours / n_base:.1f}x")
        _, t_cam = ours(cam)
        print(f"with {args.camera_gb:g} GB of camera: {t_cam:.2f} s against {t_ours:.2f} s without: "
              f"{t_cam / t_ours:.2f}x as long")


if __name__ == "__main__":
    main()
