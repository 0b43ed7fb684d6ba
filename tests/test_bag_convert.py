"""Bag to bag: compress BAG -o SMALL.mcap|.db3|.bag (PointCloud2 -> CompressedPointCloud2), decompress back."""

import os
import time
from pathlib import Path

import numpy as np
import pytest

from bagdata import make_msg, one_error_line, run, tf_message, typestore, write_bag
from reccodec.formats.bag import PC2_TYPE
from reccodec.formats.bagconvert import COMPRESSED_TYPE
from reccodec.formats.pointcloud2 import parse_pointcloud2, split_stamp

T0 = 1_700_000_000_000_000_001
DT = 100_000_000  # 10 Hz
MAX_ERROR = 0.01
N_SCANS = 6
IMU_TYPE = "sensor_msgs/msg/Imu"
TF_TYPE = "tf2_msgs/msg/TFMessage"


def scan(i: int, n: int = 4000) -> dict:
    """A 16-ring spinning scan (ring, sensor-like integer intensity, per-point time)."""
    rng = np.random.default_rng(i)
    ring = np.repeat(np.arange(16, dtype=np.uint16), n // 16)
    az = np.tile(np.linspace(-np.pi, np.pi, n // 16, endpoint=False), 16) + 0.01 * i
    el = np.deg2rad(-15.0 + 2.0 * ring)
    r = 8.0 + 4.0 * np.sin(3 * az) + 0.5 * np.cos(5 * el) + rng.normal(0, 0.02, ring.size)
    return {"x": (r * np.cos(el) * np.cos(az)).astype(np.float32), "y": (r * np.cos(el) * np.sin(az)).astype(np.float32),
            "z": (r * np.sin(el)).astype(np.float32), "intensity": rng.integers(0, 100, ring.size).astype(np.float32),
            "ring": ring, "time": rng.integers(0, 100_000, ring.size).astype(np.float32)}


def imu(stamp: int, i: int, ros1: bool = False):
    T = typestore(ros1).types
    sec, nsec = split_stamp(stamp)
    hdr = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": "imu"}
    if ros1:
        hdr["seq"] = i
    v = T["geometry_msgs/msg/Vector3"]
    return T[IMU_TYPE](header=T["std_msgs/msg/Header"](**hdr),
                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                       orientation_covariance=np.zeros(9), angular_velocity=v(x=0.01 * i, y=0.0, z=0.0),
                       angular_velocity_covariance=np.zeros(9), linear_acceleration=v(x=0.0, y=0.0, z=9.81),
                       linear_acceleration_covariance=np.zeros(9))


def drive(path, ros1: bool = False) -> Path:
    pts = [(T0 + i * DT + 777, make_msg(scan(i), ros1=ros1, stamp=T0 + i * DT + i, frame_id="velodyne"), PC2_TYPE)
           for i in range(N_SCANS)]
    imus = [(T0 + k * DT // 10 + 3, imu(T0 + k * DT // 10, k, ros1), IMU_TYPE) for k in range(N_SCANS * 10)]
    tfs = [(T0 + k * DT // 2 + 5, tf_message(T0 + k * DT // 2, "odom", "base_link", (0.1 * k, 0.0, 0.0), 0.01 * k, ros1),
            TF_TYPE) for k in range(N_SCANS * 2)]
    return write_bag(path, {"/velodyne_points": pts, "/imu": imus, "/tf": tfs})


def raw_messages(path) -> dict:
    """topic -> [(log ns, msgtype, raw bytes)] in bag order."""
    from rosbags.highlevel import AnyReader

    out: dict = {}
    with AnyReader([Path(path)]) as r:
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, c.msgtype, bytes(raw)))
    return out


def connections(path) -> dict:
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)]) as r:
        return {c.topic: (c.msgtype, c.msgdef.data, c.digest) for c in r.connections}


def check_compressed(small, src, ros1: bool):
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(small)]) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        assert types == {"/velodyne_points": COMPRESSED_TYPE, "/imu": IMU_TYPE, "/tf": TF_TYPE}
        conn = next(c for c in r.connections if c.topic == "/velodyne_points")
        assert "compressed_data" in conn.msgdef.data  # the bag carries the definition
        msgs = [(t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages(connections=[conn])]
    assert len(msgs) == N_SCANS
    assert [t for t, _, _ in raw_messages(src)["/velodyne_points"]] == [t for t, _ in msgs]  # record times kept
    for i, (t, m) in enumerate(msgs):
        assert m.format == "reccodec/points"
        assert m.header.frame_id == "velodyne"
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == T0 + i * DT + i
        assert (m.height, m.width) == (1, 4000)
        assert [f.name for f in m.fields] == ["x", "y", "z", "intensity", "ring", "time"]
        assert m.point_step == 22 and m.row_step == 22 * 4000 and m.is_dense is False and m.is_bigendian is False
        assert len(m.compressed_data) > 0


def check_others_identical(a, b):
    ra, rb = raw_messages(a), raw_messages(b)
    ca, cb = connections(a), connections(b)
    same_kind = Path(a).suffix == Path(b).suffix
    for topic in ("/imu", "/tf"):
        assert ra[topic] == rb[topic]  # raw bytes, log times and types, in order
        assert ca[topic][:2] == cb[topic][:2]  # message type and definition
        if same_kind:
            assert ca[topic][2] == cb[topic][2]  # and hash (MCAP stores none, sqlite3 a RIHS01)


def check_points_back(full, src):
    from scipy.spatial import cKDTree

    back = raw_messages(full)["/velodyne_points"]
    orig = raw_messages(src)["/velodyne_points"]
    ros1 = str(full).endswith(".bag")
    ts = typestore(ros1)
    assert [t for t, _, _ in back] == [t for t, _, _ in orig]
    for (t, ty, raw), (_, _, raw0) in zip(back, orig):
        assert ty == PC2_TYPE
        m = ts.deserialize_ros1(raw, PC2_TYPE) if ros1 else ts.deserialize_cdr(raw, PC2_TYPE)
        m0 = ts.deserialize_ros1(raw0, PC2_TYPE) if ros1 else ts.deserialize_cdr(raw0, PC2_TYPE)
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (m0.header.stamp.sec, m0.header.stamp.nanosec)
        assert m.header.frame_id == m0.header.frame_id
        pc, pc0 = parse_pointcloud2(m), parse_pointcloud2(m0)
        assert [f.name for f in m.fields] == ["x", "y", "z", "intensity", "ring"]
        assert len(pc) == len(pc0)
        d, j = cKDTree(pc.xyz.astype(np.float64)).query(pc0.xyz.astype(np.float64))
        assert d.max() <= MAX_ERROR * (1 + 1e-3)
        assert len(np.unique(j)) == len(pc0)  # every point back once
        np.testing.assert_array_equal(pc.intensity[j], pc0.intensity)
        np.testing.assert_array_equal(pc.attrs["ring"][j], pc0.attrs["ring"])


@pytest.mark.parametrize("suffix", [".mcap", ".db3", ".bag"])
def test_bag_to_bag_round_trip(tmp_path, suffix):
    src = drive(tmp_path / f"drive{suffix}", ros1=suffix == ".bag")
    small, full = tmp_path / f"small{suffix}", tmp_path / f"full{suffix}"
    t0 = time.perf_counter()
    res = run("compress", src, "-o", small, "--max-error", MAX_ERROR)
    t1 = time.perf_counter()
    assert res.exit_code == 0, res.output
    assert "CompressedPointCloud2" in res.stderr + res.stdout
    if suffix != ".bag":
        check_compressed(small, src, False)
    else:
        assert {ty for ty, _, _ in connections(small).values()} == {COMPRESSED_TYPE, IMU_TYPE, TF_TYPE}
    check_others_identical(src, small)
    # the points topic dominates the bag: it shrinks by far
    pts_in = sum(len(r) for _, _, r in raw_messages(src)["/velodyne_points"])
    pts_out = sum(len(r) for _, _, r in raw_messages(small)["/velodyne_points"])
    assert pts_out * 4 < pts_in, (pts_in, pts_out)
    assert os.path.getsize(small) * 3 < os.path.getsize(src)
    res = run("decompress", small, "-o", full)
    t2 = time.perf_counter()
    assert res.exit_code == 0, res.output
    check_others_identical(src, full)
    check_points_back(full, src)
    print(f"{suffix}: {os.path.getsize(src)} -> {os.path.getsize(small)} -> {os.path.getsize(full)} bytes; "
          f"points {pts_in} -> {pts_out}; compress {t1 - t0:.2f}s, decompress {t2 - t1:.2f}s")
    assert sorted(os.listdir(tmp_path)) == sorted([src.name, small.name, full.name])  # no temporaries left


def test_topic_choice_and_mcap_to_db3(tmp_path):
    src = drive(tmp_path / "drive.mcap")
    small = tmp_path / "small.db3"
    res = run("compress", src, "-o", small, "--topic", "/velodyne_points", "-q")
    assert res.exit_code == 0 and res.output == ""
    assert connections(small)["/velodyne_points"][0] == COMPRESSED_TYPE
    check_others_identical(src, small)


def test_refusals_leave_no_output(tmp_path):
    src = drive(tmp_path / "drive.mcap")
    res = run("compress", src, "-o", tmp_path / "x.mcap", "--topic", "/imu")
    assert res.exit_code == 1 and "sensor_msgs/msg/Imu" in one_error_line(res)
    res = run("compress", src, "-o", tmp_path / "x.mcap", "--topic", "/nope")
    assert res.exit_code == 1 and "/nope" in one_error_line(res)
    res = run("compress", src, "-o", tmp_path / "x.bag")
    assert res.exit_code == 1 and "ROS version" in one_error_line(res)
    res = run("decompress", src, "-o", tmp_path / "x.mcap")  # nothing compressed in it
    assert res.exit_code == 1 and "CompressedPointCloud2" in one_error_line(res)
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a bag" * 50)
    res = run("compress", garbage, "-o", tmp_path / "x.mcap")
    assert res.exit_code == 1 and "garbage.mcap" in one_error_line(res)
    assert sorted(os.listdir(tmp_path)) == ["drive.mcap", "garbage.mcap"]
    taken = tmp_path / "taken.mcap"
    taken.write_bytes(b"x")
    res = run("compress", src, "-o", taken)
    assert res.exit_code == 1 and "already exists" in one_error_line(res) and taken.read_bytes() == b"x"
    res = run("compress", src, "-o", taken, "-f", "-q")
    assert res.exit_code == 0 and connections(taken)["/velodyne_points"][0] == COMPRESSED_TYPE


def test_a_bad_message_leaves_no_output(tmp_path):
    src = drive(tmp_path / "drive.mcap")
    small = tmp_path / "small.mcap"
    assert run("compress", src, "-o", small, "-q").exit_code == 0
    # a compressed message whose .rec bytes are cut: decompressing fails in one line, nothing written
    from bagdata import write_bag as _w
    from reccodec.formats.bagconvert import compressed_typestore

    ts = compressed_typestore(False)
    items = {}
    for topic, msgs in raw_messages(small).items():
        for t, ty, raw in msgs:
            m = ts.deserialize_cdr(raw, ty)
            if ty == COMPRESSED_TYPE:
                m.compressed_data = m.compressed_data[: len(m.compressed_data) // 2]
            items.setdefault(topic, []).append((t, m, ty))
    _register_store(ts)
    bad = _w(tmp_path / "bad.mcap", items)
    res = run("decompress", bad, "-o", tmp_path / "out.mcap")
    assert res.exit_code == 1 and "message 0 on /velodyne_points" in one_error_line(res)
    assert not (tmp_path / "out.mcap").exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]


def _register_store(ts):
    """Let bagdata's writer serialise CompressedPointCloud2 (its ROS 2 store is the stock one)."""
    from rosbags.typesys import get_types_from_msg

    from reccodec.formats.bagconvert import COMPRESSED_MSG

    store = typestore(False)
    if COMPRESSED_TYPE not in store.types:
        store.register(get_types_from_msg(COMPRESSED_MSG, COMPRESSED_TYPE))
