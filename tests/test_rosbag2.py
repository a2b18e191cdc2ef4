"""ROS 2 bags as field systems record them (issue 11, parts 3 and 4): a Humble rosbag2 folder
(metadata.yaml + .db3) written with rosbags' own Writer, holding nav_msgs/Odometry in a local
`odom` frame (its origin where the vehicle started, its axes turned 12° from North), GPS
fixes with 0.5 m noise and 2 % multipath outliers, and the two thruster commands, and no
geodetic origin anywhere. The frame is placed by the GPS, and the main job runs with a
lat/lon target."""
import json
import math

import numpy as np
import pymap3d
import pytest

from tests.conftest import run_cli

ORIGIN = (38.6925, -9.2255)  # the geodetic position of the simulation's NED origin
YAW = math.radians(12.0)  # the odom frame's axes, clockwise from North


def write_humble_bag(folder, truth, sensed, storage="sqlite3", seed=4):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    rng = np.random.default_rng(seed)
    start_ns = 1_780_308_000_000_000_000
    p0 = (float(truth.x.iloc[0]), float(truth.y.iloc[0]))

    def stamp(t):
        ns = start_ns + int(round(t * 1e9))
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="odom"), ns

    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(folder, version=8, storage_plugin=plugin) as w:
        c_odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        c_fix = w.add_connection("/gps/fix", "sensor_msgs/msg/NavSatFix", typestore=ts)
        c_port = w.add_connection("/thrusters/port", "std_msgs/msg/Float64", typestore=ts)
        c_stbd = w.add_connection("/thrusters/starboard", "std_msgs/msg/Float64", typestore=ts)
        Odometry, NavSatFix, Float64 = T["nav_msgs/msg/Odometry"], T["sensor_msgs/msg/NavSatFix"], T["std_msgs/msg/Float64"]
        Pose, PoseC, Point, Quat = (T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/PoseWithCovariance"],
                                    T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"])
        Twist, TwistC, Vec = T["geometry_msgs/msg/Twist"], T["geometry_msgs/msg/TwistWithCovariance"], T["geometry_msgs/msg/Vector3"]
        Status = T["sensor_msgs/msg/NavSatStatus"]
        msgs = []
        c, s = math.cos(-YAW), math.sin(-YAW)
        # the truth's columns taken out once: a DataFrame column read copies the frame's attrs
        tt, tx, ty, tpsi = (truth[k].to_numpy() for k in ("t", "x", "y", "psi"))
        ts_ = np.arange(0.0, float(tt[-1]), 0.1)
        for t, n, e, psi in zip(ts_, np.interp(ts_, tt, tx) - p0[0], np.interp(ts_, tt, ty) - p0[1],
                                np.interp(ts_, tt, tpsi) - YAW):
            t, n, e, psi = float(t), float(n), float(e), float(psi)
            ln, le = c * n - s * e, s * n + c * e  # the odom frame's own axes
            yaw_enu = math.pi / 2 - psi
            hdr, ns = stamp(t)
            m = Odometry(header=hdr, child_frame_id="base_link",
                         pose=PoseC(pose=Pose(position=Point(x=le, y=ln, z=0.0),
                                              orientation=Quat(x=0.0, y=0.0, z=math.sin(yaw_enu / 2), w=math.cos(yaw_enu / 2))),
                                    covariance=np.zeros(36)),
                         twist=TwistC(twist=Twist(linear=Vec(x=0.0, y=0.0, z=0.0), angular=Vec(x=0.0, y=0.0, z=0.0)),
                                      covariance=np.r_[-1.0, np.zeros(35)]))
            msgs.append((ns, c_odom, ts.serialize_cdr(m, "nav_msgs/msg/Odometry")))
        gps = sensed["gps"]
        jumps = rng.random(len(gps)) < 0.02
        for (t, x, y), jump in zip(gps[["t", "x", "y"]].to_numpy(), jumps):
            if jump:
                ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(5, 30)
                x, y = x + r * math.cos(ang), y + r * math.sin(ang)
            lat, lon, _ = pymap3d.ned2geodetic(x, y, 0.0, ORIGIN[0], ORIGIN[1], 0.0)
            hdr, ns = stamp(t)
            hdr.frame_id = "gps"
            m = NavSatFix(header=hdr, status=Status(status=0, service=1), latitude=float(lat), longitude=float(lon),
                          altitude=0.0, position_covariance=np.full(9, 0.25), position_covariance_type=2)
            msgs.append((ns, c_fix, ts.serialize_cdr(m, "sensor_msgs/msg/NavSatFix")))
        for t, ap, as_ in sensed["commands"][["t", "a_p", "a_s"]].to_numpy():
            ns = start_ns + int(round(t * 1e9))
            msgs.append((ns, c_port, ts.serialize_cdr(Float64(data=float(ap)), "std_msgs/msg/Float64")))
            msgs.append((ns + 1, c_stbd, ts.serialize_cdr(Float64(data=float(as_)), "std_msgs/msg/Float64")))
        for ns, conn, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conn, ns, raw)
    return p0


@pytest.fixture(scope="module")
def humble_bag(tmp_path_factory, incident_truth):
    from sim.sensors import SensorConfig, sense

    folder = tmp_path_factory.mktemp("bags") / "incident_bag"
    p0 = write_humble_bag(folder, incident_truth, sense(incident_truth, SensorConfig(), seed=11))
    return folder, p0


def test_a_humble_db3_bag_folder_is_read(humble_bag):
    from replay.logs import open_log

    folder, _ = humble_bag
    assert sorted(p.suffix for p in folder.iterdir()) == [".db3", ".yaml"]
    res = open_log(folder)
    assert res.fmt == "rosbag2"
    assert {"x", "y", "psi", "a_p", "a_s", "lat", "lon"} <= set(res.table.columns)
    assert res.table.attrs["origin"] is not None


def test_the_local_frame_is_placed_by_gps_within_a_metre(humble_bag, incident_truth):
    from replay.logs import open_log

    folder, p0 = humble_bag
    df = open_log(folder).table
    fit = df.attrs["frame_fit"]
    true_origin = pymap3d.ned2geodetic(p0[0], p0[1], 0.0, ORIGIN[0], ORIGIN[1], 0.0)[:2]
    n, e, _ = pymap3d.geodetic2ned(*fit["origin"], 0.0, true_origin[0], true_origin[1], 0.0)
    assert math.hypot(n, e) < 1.0, (n, e)
    assert math.degrees(fit["rotation"]) == pytest.approx(12.0, abs=0.5) and fit["rotated"]
    assert fit["outliers"] >= 1 and fit["rms_m"] < 1.0 and not fit["drift"]
    # the table is in true NED about the frame's origin: position and heading against the truth
    t = df.t.to_numpy()
    tn = np.interp(t, incident_truth.t, incident_truth.x) - p0[0]
    te = np.interp(t, incident_truth.t, incident_truth.y) - p0[1]
    assert np.nanmax(np.hypot(df.x - tn, df.y - te)) < 1.0
    dpsi = np.angle(np.exp(1j * (df.psi.to_numpy() - np.interp(t, incident_truth.t, incident_truth.psi))))
    assert np.nanmax(np.abs(np.degrees(dpsi))) < 1.0


def test_info_reports_the_frame_fit(humble_bag):
    folder, _ = humble_bag
    res = run_cli("info", folder, "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["frame_fit"]["fixes"] > 100 and "rotation_deg" in out["frame_fit"]
    assert "placed by" in res.stderr


def test_replay_with_a_lat_lon_target_on_a_humble_bag(humble_bag, tmp_path):
    """The main job on a bag with no origin metadata: before, exit 2 'no geodetic origin'."""
    folder, _ = humble_bag
    res = run_cli("replay", folder, "--target", f"{ORIGIN[0]},{ORIGIN[1]}", "--vehicle", "medusa", "--json",
                  "--rrd", tmp_path / "b.rrd")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["controller"]["dpsi_deg"] == pytest.approx(-90.0, abs=3.0)
    assert out["logged"]["time_to_radius_s"] is not None


def test_a_db3_file_alone_says_to_pass_the_folder(humble_bag):
    folder, _ = humble_bag
    db3 = next(folder.glob("*.db3"))
    res = run_cli("info", db3)
    assert res.returncode == 2 and "pass its folder" in res.stderr


def test_a_rosbag2_folder_with_mcap_storage_is_read(tmp_path, incident_truth):
    from replay.logs import open_log
    from sim.sensors import SensorConfig, sense

    folder = tmp_path / "iron_bag"
    write_humble_bag(folder, incident_truth, sense(incident_truth, SensorConfig(), seed=12), storage="mcap")
    assert any(p.suffix == ".mcap" for p in folder.iterdir())
    res = open_log(folder)
    assert res.fmt == "rosbag2" and res.table.attrs["frame_fit"]["fixes"] > 100


def test_what_simulate_writes_reads_back_through_rosbags_anyreader(tmp_path):
    """ROS tools can open what we write: rosbags' AnyReader reads and decodes every message
    of a `simulate -o` MCAP, and its odometry is what our reader reads."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from replay.logs import open_log

    path = tmp_path / "run.mcap"
    res = run_cli("simulate", "--target-ned", "0,0", "--start", "-20,20,0", "--duration", "120", "-o", path)
    assert res.returncode == 0, res.stderr
    xs = []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        total = sum(c.msgcount for c in reader.connections)
        n = 0
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            n += 1
            if conn.msgtype == "nav_msgs/msg/Odometry":
                xs.append(msg.pose.pose.position.y)  # ENU y is North
    assert types["/medusa/odom"] == "nav_msgs/msg/Odometry" and n == total > 0
    ours = open_log(path).table
    assert xs[0] == pytest.approx(ours.x.iloc[0], abs=1e-9)


def test_compressed_bags_inflate_within_the_bounds(tmp_path):
    """A rosbag2 compressed per message or per file, made with rosbags' Writer, is read; one
    whose message is a zstd bomb (a tiny frame declaring gigabytes) loses that message, not
    the machine's memory, and a per-file bomb is refused without a temporary file left."""
    import glob
    import tempfile

    import zstandard
    from rosbags.rosbag2 import CompressionMode

    from replay.errors import BadInputError
    from replay.logs import open_log
    from tests.test_formats_details import _db3_bag

    def write(folder, mode):
        return _db3_bag(folder, n=100, compression=mode)

    for mode in (CompressionMode.MESSAGE, CompressionMode.FILE):
        df = open_log(write(tmp_path / f"ok_{mode.name}", mode)).table
        assert len(df) == 100 and np.allclose(df.y, 0.1 * np.arange(100))
    # a message bomb: one row's data replaced by a 1 GiB frame of zeros compressed to a few KB
    import sqlite3

    folder = write(tmp_path / "bomb_msg", CompressionMode.MESSAGE)
    bomb = zstandard.ZstdCompressor(level=19).compress(b"\0" * (1 << 30))
    db = next(folder.glob("*.db3"))
    with sqlite3.connect(db) as con:
        con.execute("UPDATE messages SET data = ? WHERE id = 50", (bomb,))
    res = open_log(folder)
    assert len(res.table) == 99 and res.recovery.damaged
    # a per-file bomb: refused, and nothing left in the temporary folder
    folder = tmp_path / "bomb_file"
    folder.mkdir()
    src = write(tmp_path / "src_file", CompressionMode.FILE)
    (folder / "metadata.yaml").write_text((src / "metadata.yaml").read_text())
    name = next(src.glob("*.zstd")).name
    (folder / name).write_bytes(bomb)
    before = set(glob.glob(tempfile.gettempdir() + "/auv-replay-rosbag2.*"))
    with pytest.raises(BadInputError):
        open_log(folder)
    assert set(glob.glob(tempfile.gettempdir() + "/auv-replay-rosbag2.*")) == before
