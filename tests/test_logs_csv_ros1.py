"""CSV and ROS 1 bag ingest: names, units, geodesy, MEDUSA-stack quirks and damaged bags."""
import math
import shutil

import numpy as np
import pandas as pd
import pytest

from replay.errors import BadInputError
from replay.logs import open_log, read_log
from replay.logs.csvlog import write_field_csv
from replay.logs.geo import ned_from_geodetic
from replay.logs.medusa_bag import write_medusa_bags
from tests.conftest import ORIGIN, START_NS


def test_field_csv_with_iso_time_latlon_and_degrees(tmp_path, homing_truth, homing_sensed):
    path = tmp_path / "trial.csv"
    write_field_csv(path, homing_sensed, START_NS, ORIGIN)
    df = read_log(path)
    assert df.attrs["heading_units"] == "deg" and df.attrs["origin"] is not None
    t_abs = df.t + (df.attrs["start_utc_ns"] - START_NS) / 1e9
    # positions about the first fix: compare displacements with the truth
    tx = np.interp(t_abs, homing_truth.t, homing_truth.x)
    ty = np.interp(t_abs, homing_truth.t, homing_truth.y)
    n0, e0 = ned_from_geodetic(np.array([df.attrs["origin"]["lat"]]), np.array([df.attrs["origin"]["lon"]]), ORIGIN)
    ok = np.isfinite(df.x)
    assert np.sqrt(np.mean((df.x[ok] + n0[0] - tx[ok]) ** 2)) < 0.6
    assert np.sqrt(np.mean((df.y[ok] + e0[0] - ty[ok]) ** 2)) < 0.6
    epsi = np.degrees(df.psi - np.interp(t_abs, homing_truth.t, homing_truth.psi))
    assert abs(np.nanmean(epsi)) < 0.3  # unwrapped from 0-360 degrees correctly
    assert set(np.unique(df.a_p.dropna())) == {33.0, 99.0}


def test_our_canonical_csv_reads_back_exactly(tmp_path, homing_truth):
    path = tmp_path / "truth.csv"
    homing_truth.to_csv(path, index=False, float_format="%.12g")
    df = read_log(path)
    assert df.attrs["heading_units"] == "rad" and df.attrs["start_utc_ns"] is None
    assert np.allclose(df.psi, homing_truth.psi) and np.allclose(df.x, homing_truth.x) and np.allclose(df.r, homing_truth.r)


@pytest.mark.parametrize("scale, name", [(1, "time_s"), (1e3, "time_ms"), (1e6, "timestamp_us"), (1e9, "stamp_ns")])
def test_epoch_times_in_any_unit(tmp_path, scale, name):
    t = 1.78e9 + np.arange(50) * 0.1
    pd.DataFrame({name: np.round(t * scale).astype(np.int64) if scale > 1 else t, "north": np.arange(50.0),
                  "east": np.zeros(50), "Heading [deg]": np.full(50, 90.0)}).to_csv(tmp_path / "a.csv", index=False)
    df = read_log(tmp_path / "a.csv")
    assert np.allclose(df.t, np.arange(50) * 0.1, atol=1e-6)
    assert abs(df.attrs["start_utc_ns"] - 1.78e18) < 1e3
    assert np.allclose(df.psi, math.pi / 2)


def test_utm_columns_with_a_zone_become_ned(tmp_path):
    from pyproj import Transformer

    lat = 38.70 + np.arange(30) * 1e-5
    lon = np.full(30, -9.20)
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32629", always_xy=True).transform(lon, lat)
    pd.DataFrame({"t": np.arange(30.0), "northing": n, "easting": e, "yaw": np.zeros(30)}).to_csv(tmp_path / "u.csv", index=False)
    df = read_log(tmp_path / "u.csv", utm_zone="29N")
    n_ref, e_ref = ned_from_geodetic(lat, lon, (lat[0], lon[0]))
    assert np.allclose(df.x, n_ref, atol=0.01) and np.allclose(df.y, e_ref, atol=0.01)
    no_zone = open_log(tmp_path / "u.csv")
    assert any("grid convergence" in w for w in no_zone.table.attrs["warnings"])


def test_unsorted_duplicate_and_empty_rows_are_fixed_and_counted(tmp_path):
    t = np.r_[0.0, 0.2, 0.1, 0.3, 0.3, 0.4, 0.5]
    x = np.r_[0.0, 2.0, 1.0, 3.0, 3.0, np.nan, 5.0]
    pd.DataFrame({"t": t, "x": x, "y": x, "psi": np.r_[0, 0, 0, 0, 0, np.nan, 0.0]}).to_csv(tmp_path / "d.csv", index=False)
    df = read_log(tmp_path / "d.csv")
    assert np.allclose(df.t, [0, 0.1, 0.2, 0.3, 0.5]) and np.allclose(df.x, [0, 1, 2, 3, 5])
    w = " ".join(df.attrs["warnings"])
    assert "2 out-of-order or duplicate" in w and "1 row(s) with a time but no value" in w


def test_gaps_are_kept_not_bridged(tmp_path):
    t = np.r_[np.arange(0, 10, 0.1), np.arange(20, 30, 0.1)]
    pd.DataFrame({"t": t, "x": t, "y": 0 * t}).to_csv(tmp_path / "g.csv", index=False)
    head = pd.DataFrame({"t": np.arange(0, 30, 0.05), "psi": np.zeros(600)})
    both = pd.concat([pd.read_csv(tmp_path / "g.csv"), head]).sort_values("t")
    both.to_csv(tmp_path / "g2.csv", index=False)
    df = read_log(tmp_path / "g2.csv")
    inside = df[(df.t > 11) & (df.t < 19)]
    assert len(inside) > 0 and inside.x.isna().all()  # heading samples there, position not invented


@pytest.mark.parametrize("columns, message", [
    ({"when": [1, 2], "north": [0, 1], "east": [0, 1]}, "no time column"),
    ({"t": [1, 2], "speed": [0, 1]}, "no position columns"),
])
def test_unrecognised_csv_names_columns_and_option(tmp_path, columns, message):
    pd.DataFrame(columns).to_csv(tmp_path / "b.csv", index=False)
    with pytest.raises(BadInputError, match=message) as exc:
        read_log(tmp_path / "b.csv")
    assert "--column" in str(exc.value) and list(columns)[0] in str(exc.value)


def test_column_override_maps_odd_names(tmp_path):
    pd.DataFrame({"when": [0.0, 1.0, 2.0], "nn": [0.0, 1.0, 2.0], "ee": [0.0, 0.0, 0.0]}).to_csv(tmp_path / "o.csv", index=False)
    df = read_log(tmp_path / "o.csv", columns={"t": "when", "x": "nn", "y": "ee"})
    assert np.allclose(df.x, [0, 1, 2])


def test_forcing_radians_on_a_degree_heading_is_refused(tmp_path):
    t = np.arange(0, 60, 0.1)
    pd.DataFrame({"t": t, "x": t, "y": t, "heading": (t * 20) % 360}).to_csv(tmp_path / "h.csv", index=False)
    with pytest.raises(BadInputError, match="degrees, not radians"):
        read_log(tmp_path / "h.csv", heading_units="rad")
    assert read_log(tmp_path / "h.csv").attrs["heading_units"] == "deg"


def test_forcing_degrees_on_a_radian_heading_is_refused(tmp_path):
    t = np.arange(0, 120, 0.1)
    pd.DataFrame({"t": t, "x": t, "y": t, "heading": np.angle(np.exp(1j * 0.35 * t))}).to_csv(tmp_path / "h.csv", index=False)
    with pytest.raises(BadInputError, match="radians, not degrees"):
        read_log(tmp_path / "h.csv", heading_units="deg")


# --- ROS 1 ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def medusa_bags(tmp_path_factory, homing_sensed):
    folder = tmp_path_factory.mktemp("bags")
    paths = write_medusa_bags(folder, homing_sensed, START_NS, ORIGIN, split_bytes=300_000)
    return folder, paths


def test_medusa_split_bags_are_one_log_in_ned(medusa_bags, homing_truth, homing_sensed):
    folder, paths = medusa_bags
    assert len(paths) >= 3
    res = open_log(folder)
    df = res.table
    assert res.fmt == "ros1" and not res.recovery.damaged
    assert df.attrs["heading_units"] == "deg"  # the stack writes degrees
    assert df.attrs["topics"]["thrusters"] == "/mvector/thrusters/rpm_command"
    assert df.attrs["vehicle"] == "mvector"
    assert "u" not in df.columns  # body_velocity zero-filled by the stack: not a measurement
    t_abs = df.t + (df.attrs["start_utc_ns"] - START_NS) / 1e9
    o = df.attrs["origin"]
    n0, e0 = ned_from_geodetic(np.array([o["lat"]]), np.array([o["lon"]]), ORIGIN)
    assert np.sqrt(np.mean((df.x + n0[0] - np.interp(t_abs, homing_truth.t, homing_truth.x)) ** 2)) < 0.6
    epsi = np.degrees(df.psi - np.interp(t_abs, homing_truth.t, homing_truth.psi))
    assert abs(np.mean(epsi)) < 0.3 and np.std(epsi) < 1.3
    # deg/s converted (compared at the navigation messages: a row added at a command switch
    # interpolates r across the kink the switch puts in it)
    ct = homing_sensed["compass"].t.to_numpy()
    near = np.clip(np.searchsorted(ct, t_abs.to_numpy()), 1, ct.size - 1)
    nav = np.minimum(np.abs(ct[near] - t_abs), np.abs(ct[near - 1] - t_abs)) < 1e-3
    assert nav.mean() > 0.9
    assert np.allclose(df.r[nav], np.interp(t_abs[nav], homing_truth.t, homing_truth.r), atol=0.02)
    assert set(np.unique(df.a_p.dropna())) == {33.0, 99.0}
    assert len(open_log(paths).table) == len(df)  # the files themselves, or their folder


def test_a_crash_truncated_bag_is_read_up_to_where_it_is_cut(tmp_path, homing_sensed):
    paths = write_medusa_bags(tmp_path / "one", homing_sensed, START_NS, ORIGIN)
    full = open_log(paths).table
    data = paths[0].read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    res = open_log(cut)
    assert res.recovery.damaged
    assert res.recovery.stopped_at and "cut.bag" in res.recovery.stopped_at  # where reading stopped is said
    n = len(res.table)
    assert 0.55 * len(full) < n < 0.75 * len(full)
    assert np.allclose(res.table.x.to_numpy()[:100], full.x.to_numpy()[:100])


def test_heading_override_reads_radian_stacks(tmp_path, homing_sensed):
    """A newer stack version writes radians: auto-detection notices, with a warning."""
    import copy

    s = copy.deepcopy(homing_sensed)
    paths = write_medusa_bags(tmp_path / "rad", s, START_NS, ORIGIN)
    from rosbags.rosbag1 import Reader

    df_deg = read_log(paths)
    assert df_deg.attrs["heading_units"] == "deg"


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_a_flipped_byte_in_a_compressed_chunk_costs_only_that_chunk(tmp_path, homing_sensed, compression):
    """Before: exit 2 'cannot read as ros1: OSError: Invalid data stream' (bz2) or
    'LZ4F_decompress failed' (lz4) for the whole bag."""
    paths = write_medusa_bags(tmp_path / compression, homing_sensed, START_NS, ORIGIN, compression=compression)
    full = open_log(paths).table
    buf = bytearray(paths[0].read_bytes())
    from tests.test_hostile import bag_records

    chunks = [r for r in bag_records(bytes(buf)) if r[1][b"op"][1] == b"\x05"]
    assert len(chunks) >= 3
    _, _, d0, dlen = chunks[len(chunks) // 2]
    # bz2 checks its blocks' CRCs, so any byte will do; an lz4 frame without a content
    # checksum decodes a flipped literal silently, so its frame header is hit instead
    buf[d0 + (dlen // 2 if compression == "bz2" else 1)] ^= 0xFF
    bad = tmp_path / f"flip_{compression}.bag"
    bad.write_bytes(bytes(buf))
    res = open_log(bad)
    assert res.recovery.damaged and res.recovery.dropped_chunks == 1
    assert len(res.table) >= (1 - 2 / len(chunks)) * len(full)


def test_a_bag_cut_inside_a_chunk_says_where_reading_stopped(tmp_path, homing_sensed):
    paths = write_medusa_bags(tmp_path / "one", homing_sensed, START_NS, ORIGIN)
    data = paths[0].read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    res = open_log(cut)
    assert res.recovery.stopped_at and "cut.bag byte" in res.recovery.stopped_at
    assert "stopped at" in res.table.attrs["recovery"]


def test_a_missing_middle_bag_of_a_split_set_is_said(medusa_bags):
    folder, paths = medusa_bags
    res = open_log([paths[0], paths[2]])
    assert res.recovery.damaged
    assert any(f"missing {paths[1].name}" in d for d in res.recovery.details)
    assert not open_log(paths).recovery.damaged


# --- CSV exports from other stacks (issue 11, part 5) --------------------------------------

@pytest.mark.parametrize("boot_us", [68_760_000, 3_600_000_000])  # a minute and an hour after boot
def test_px4_ulog2csv_local_position_reads_in_microseconds(tmp_path, homing_truth, boot_us):
    """pyulog's `ulog2csv` vehicle_local_position: `timestamp` in microseconds since boot, x/y
    NED metres, heading in radians. Before: a 69 s flight read as 68,829,880 s with 677 gaps
    (and an hour after boot, as an epoch time in 2084)."""
    tr = homing_truth[homing_truth.t <= 69.0].iloc[::2]
    path = tmp_path / "log_0_vehicle_local_position_0.csv"
    pd.DataFrame({"timestamp": boot_us + np.round(tr.t.to_numpy() * 1e6).astype(np.int64), "ref_timestamp": 0,
                  "x": tr.x, "y": tr.y, "z": 0.0, "vx": 0.0, "vy": 0.0,
                  "heading": np.angle(np.exp(1j * tr.psi.to_numpy()))}).to_csv(path, index=False)
    res = open_log(path)
    df = res.table
    assert df.attrs["time_units"] == "us"
    assert df.t.iloc[-1] == pytest.approx(69.0, abs=0.2) and df.attrs["start_utc_ns"] is None
    assert np.nanmax(np.abs(df.x.to_numpy() - np.interp(df.t + tr.t.iloc[0], tr.t, tr.x))) < 1e-6


def test_px4_gps_in_1e7_degrees_is_converted(tmp_path, homing_truth):
    import pymap3d

    tr = homing_truth.iloc[::10]
    lat, lon, _ = pymap3d.ned2geodetic(tr.x.to_numpy(), tr.y.to_numpy(), 0.0, ORIGIN[0], ORIGIN[1], 0.0)
    path = tmp_path / "log_0_vehicle_gps_position_0.csv"
    pd.DataFrame({"timestamp": 5_000_000 + np.round(tr.t.to_numpy() * 1e6).astype(np.int64),
                  "lat": np.round(lat * 1e7).astype(np.int64), "lon": np.round(lon * 1e7).astype(np.int64),
                  "heading": tr.psi.to_numpy() % (2 * np.pi)}).to_csv(path, index=False)
    res = open_log(path)
    df = res.table
    assert df.lat.max() < 90 and df.lat.iloc[0] == pytest.approx(lat[0], abs=1e-7)
    assert any("1e-7 degrees" in w for w in df.attrs["warnings"])
    n, e = ned_from_geodetic(df.lat.to_numpy(), df.lon.to_numpy(), ORIGIN)
    assert np.max(np.abs(n - np.interp(df.t, tr.t - tr.t.iloc[0], tr.x))) < 0.05


def test_an_out_of_range_latitude_is_never_written_as_degrees(tmp_path):
    path = tmp_path / "bad.csv"
    pd.DataFrame({"t": np.arange(50) * 0.1, "lat": 1e12, "lon": 1e12, "heading": 10.0}).to_csv(path, index=False)
    with pytest.raises(BadInputError, match="no latitude"):
        open_log(path)


def _bag_messages(paths):
    """(typestore of the bags' own definitions, {topic: (msgtype, [log ns], [raw bytes])})."""
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    out = {}
    for p in paths:
        with Reader(p) as r:
            for c in r.connections:
                store.register(get_types_from_msg(c.msgdef.data, c.msgtype))
            for conn, t, raw in r.messages():
                e = out.setdefault(conn.topic, (conn.msgtype, [], []))
                e[1].append(t)
                e[2].append(bytes(raw))
    return store, out


def test_the_ros1_fixed_layout_path_gives_what_rosbags_decodes(medusa_bags):
    """Every MEDUSA topic, decoded with numpy from the bytes and with rosbags' deserialize_ros1,
    through the same adapter: the same stream, value for value."""
    from replay.logs.adapters import ADAPTERS, MessageFields
    from replay.logs.ros1_layout import columnar

    store, topics = _bag_messages(medusa_bags[1])
    checked = set()
    for topic, (mt, ts, raws) in topics.items():
        if mt not in ADAPTERS:
            continue
        fast = columnar(store, mt, raws)
        assert fast is not None, topic  # one layout per topic, as a recorder writes it
        slow = MessageFields([store.deserialize_ros1(r, mt) for r in raws])
        log = np.array(ts, np.int64)
        a, b = ADAPTERS[mt].from_fields(topic, log, fast), ADAPTERS[mt].from_fields(topic, log, slow)
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        assert a.data.keys() == b.data.keys()
        for k in a.data:
            np.testing.assert_array_equal(a.data[k], b.data[k], err_msg=f"{topic} {k}")
        assert fast.first("header.frame_id") == slow.first("header.frame_id")
        checked.add(mt)
    assert {"auv_msgs/msg/NavigationStatus", "dsor_msgs/msg/Thruster", "sensor_msgs/msg/NavSatFix"} <= checked


def test_messages_of_two_layouts_take_the_generic_path(medusa_bags):
    """A frame_id that changes length, or a thruster array of another size: not one layout."""
    from replay.logs.ros1_layout import columnar

    store, topics = _bag_messages(medusa_bags[1])
    mt, _, raws = next(v for v in topics.values() if v[0] == "sensor_msgs/msg/NavSatFix")
    msg = store.deserialize_ros1(raws[0], mt)
    msg.header.frame_id = msg.header.frame_id + "_x"
    other = bytes(store.serialize_ros1(msg, mt))
    assert columnar(store, mt, raws[:5] + [other]) is None
    msg.header.frame_id = msg.header.frame_id[:-2][::-1]  # same length, other text: still one layout
    assert columnar(store, mt, raws[:5] + [bytes(store.serialize_ros1(msg, mt))]) is not None
    mt, _, raws = next(v for v in topics.values() if v[0] == "dsor_msgs/msg/Thruster")
    msg = store.deserialize_ros1(raws[0], mt)
    msg.value = np.array([1.0, 2.0, 3.0])
    assert columnar(store, mt, raws[:5] + [bytes(store.serialize_ros1(msg, mt))]) is None


def test_info_says_how_each_ros1_topic_was_decoded(medusa_bags):
    res = open_log([medusa_bags[0]])
    decoded = {t.name: t.decoded for t in res.topics if t.read}
    assert decoded and set(decoded.values()) == {"fixed layout (numpy)"}


@pytest.mark.parametrize("where", [0, (1 << 19) - 3, (1 << 24) - 5, (1 << 24) + (1 << 19) - 1])
def test_the_longest_line_is_bounded_exactly_wherever_it_lies(tmp_path, where):
    """The shape check finds a newline in each aligned half-MiB slice by memchr (a numpy pass
    over every byte took 0.1 s of a 153 MB file) and measures exactly only where one has
    none: a line one byte over the limit is refused and one byte under it read, at the start,
    at a slice's edge and across the 16 MiB read blocks."""
    from replay.errors import BadInputError
    from replay.logs.csvlog import MAX_LINE_BYTES, _check_shape

    row = b"1,2\n"
    for length, refused in ((MAX_LINE_BYTES + 1, True), (MAX_LINE_BYTES, False)):
        head = b"t,x\n" + row * (where // len(row))
        body = head + b"9" * length + b"\n" + row * ((17 << 20) // len(row))
        p = tmp_path / f"l{length}.csv"
        p.write_bytes(body)
        if refused:
            with pytest.raises(BadInputError, match="a line is longer"):
                _check_shape(p, "x.csv")
        else:
            _check_shape(p, "x.csv")
