"""Bag sources and sinks (rosbags): MCAP, .db3, ROS 1 .bag and ROS 2 directories, poses, bad bags."""

import os

import numpy as np
import pytest

from bagdata import lidar_points, make_msg, odometry, tf_message, write_bag
from reccodec.errors import FormatError
from reccodec.formats.bag import PC2_TYPE, BagReader, BagWriter, decode_message, is_bag
from reccodec.formats.bagpose import parse_frames_pair, read_pose_track

KINDS = ["drive.mcap", "drive.db3", "drive.bag", "drive_dir"]
T0 = 1_700_000_000_000_000_123


def _clouds(n, ros1=False, topic_frame="velodyne", seed=0):
    return [(T0 + i * 100_000_000 + 17, make_msg(lidar_points(50 + i, seed + i), ros1=ros1, stamp=T0 + i * 100_000_000 + 7,
                                                   frame_id=topic_frame), PC2_TYPE) for i in range(n)]


@pytest.mark.parametrize("name", KINDS)
def test_read_every_bag_kind(tmp_path, name):
    ros1 = name.endswith(".bag")
    bag = write_bag(tmp_path / name, {"/points": _clouds(4, ros1)})
    assert is_bag(str(bag))
    with BagReader(str(bag)) as r:
        assert r.topic == "/points" and r.count == 4 and r.ros1 == ros1
        msgs = list(r.messages())
    assert [m.log_ns for m in msgs] == [T0 + i * 100_000_000 + 17 for i in range(4)]
    clouds = [decode_message(m) for m in msgs]
    assert [c.stamp_ns for c in clouds] == [T0 + i * 100_000_000 + 7 for i in range(4)]
    assert {c.frame_id for c in clouds} == {"velodyne"}
    ref = lidar_points(52, 2)
    np.testing.assert_array_equal(clouds[2].xyz[:, 0], ref["x"])
    np.testing.assert_array_equal(clouds[2].attrs["ring"], ref["ring"])


def test_topic_selection(tmp_path):
    odo = [(T0, odometry(T0, (0, 0, 0), 0.0), "nav_msgs/msg/Odometry")]
    bag = write_bag(tmp_path / "two.mcap", {"/front": _clouds(2), "/rear": _clouds(3), "/odom": odo})
    with pytest.raises(FormatError, match=r"several PointCloud2 topics \(/front, /rear\); choose one with --topic"):
        BagReader(str(bag)).open()
    with BagReader(str(bag), "/rear") as r:
        assert r.count == 3 and len(list(r.messages())) == 3
    with pytest.raises(FormatError, match=r"no topic /nope \(PointCloud2 topics: /front, /rear\)"):
        BagReader(str(bag), "/nope").open()
    with pytest.raises(FormatError, match="carries nav_msgs/msg/Odometry, not sensor_msgs"):
        BagReader(str(bag), "/odom").open()
    only_odom = write_bag(tmp_path / "odom.mcap", {"/odom": odo})
    with pytest.raises(FormatError, match=r"no sensor_msgs/PointCloud2 topic \(topics: /odom \(nav_msgs/msg/Odometry\)\)"):
        BagReader(str(only_odom)).open()


def test_corrupt_bags_are_one_line_errors(tmp_path):
    bag = write_bag(tmp_path / "d.mcap", {"/points": _clouds(5)})
    data = bag.read_bytes()
    cases = {"trunc.mcap": data[: len(data) // 2], "garbage.mcap": b"not a bag at all" * 10,
             "empty.db3": b"", "garbage.bag": b"#ROSBAG V2.0\n" + b"\x00" * 200}
    zeroed = bytearray(data)
    zeroed[len(data) // 3 : len(data) // 3 + 3000] = b"\xff" * 3000
    cases["zeroed.mcap"] = bytes(zeroed)
    for name, blob in cases.items():
        p = tmp_path / name
        p.write_bytes(blob)
        with pytest.raises(FormatError) as e:
            with BagReader(str(p)) as r:
                for m in r.messages():
                    decode_message(m)
        assert str(p) in str(e.value) and "\n" not in str(e.value), name
    with pytest.raises(FormatError, match="no such file"):
        BagReader(str(tmp_path / "missing.mcap")).open()
    os.mkdir(tmp_path / "plain_dir")
    with pytest.raises(FormatError, match="no metadata.yaml"):
        BagReader(str(tmp_path / "plain_dir")).open()


@pytest.mark.parametrize("name", ["out.mcap", "out.db3", "out.bag", "outdir"])
def test_writer_roundtrip_readable_by_rosbags(tmp_path, name):
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    out = tmp_path / name
    rng = np.random.default_rng(0)
    sent = []
    with BagWriter(str(out), directory=name == "outdir") as w:
        for i in range(3):
            xyz, inten, ring = rng.normal(size=(40, 3)), rng.uniform(0, 1, 40), rng.integers(0, 64, 40)
            w.add("/lidar/points", T0 + i, "os_sensor", xyz, inten, ring if i else None, log_ns=T0 + 1000 + i)
            sent.append((xyz, inten, ring))
    assert sorted(os.listdir(tmp_path)) == [name]  # no temporary left behind
    with AnyReader([Path(out)]) as r:  # rosbags itself, with the bag's own definitions
        assert list(r.topics) == ["/lidar/points"]
        got = [(t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]
    assert [t for t, _ in got] == [T0 + 1000 + i for i in range(3)]
    for i, (_, msg) in enumerate(got):
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(T0 + i, 10**9)
        assert msg.header.frame_id == "os_sensor"
        names = [(f.name, f.datatype) for f in msg.fields]
        assert names[:4] == [("x", 7), ("y", 7), ("z", 7), ("intensity", 7)]
        assert (("ring", 4) in names) == (i > 0)
        rec = np.frombuffer(bytes(msg.data), dtype=np.float32).reshape(40, -1)
        np.testing.assert_array_equal(rec[:, :3], sent[i][0].astype(np.float32))


def test_writer_aborts_without_output(tmp_path):
    out = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError):
        with BagWriter(str(out)) as w:
            w.add("/p", T0, "f", np.zeros((3, 3)))
            raise RuntimeError("stop")
    assert os.listdir(tmp_path) == []
    out.write_bytes(b"keep")
    with pytest.raises(FormatError, match="already exists"):
        BagWriter(str(out))
    with pytest.raises(FormatError, match="unknown bag type"):
        BagWriter(str(tmp_path / "x.pcd"))
    assert out.read_bytes() == b"keep"


@pytest.mark.parametrize("ros1", [False, True])
def test_pose_tracks_odometry_and_tf(tmp_path, ros1):
    suffix = ".bag" if ros1 else ".mcap"
    odo = [(T0 + k * 10_000_000, odometry(T0 + k * 10_000_000, (k * 0.1, 0, 0), 0.01 * k, ros1), "nav_msgs/msg/Odometry")
           for k in range(50)]
    tf = [(T0 + k * 20_000_000, tf_message(T0 + k * 20_000_000, "map" if k % 2 else "odom", "base_link", (0, k, 0), 0.0, ros1),
           "tf2_msgs/msg/TFMessage") for k in range(20)]
    bag = write_bag(tmp_path / f"p{suffix}", {"/points": _clouds(2, ros1), "/odom": odo, "/tf": tf})
    with BagReader(str(bag)) as r:
        track = read_pose_track(r, "/odom")
        assert len(track.stamps) == 50
        pose, off = track.nearest(T0 + 123_000_000)  # between odometry 12 and 13, nearer 12
        assert off == 3_000_000
        assert pose[0, 3] == pytest.approx(1.2)
        assert pose[1, 0] == pytest.approx(np.sin(0.12))
        tft = read_pose_track(r, "/tf", parse_frames_pair("odom:base_link"))
        assert len(tft.stamps) == 10 and list(tft.poses[:3, 1, 3]) == [0, 2, 4]  # only odom->base_link
        with pytest.raises(FormatError, match="--frames parent:child"):
            read_pose_track(r, "/tf")
        with pytest.raises(FormatError, match="no poses from odom to lidar"):
            read_pose_track(r, "/tf", ("odom", "lidar"))
        with pytest.raises(FormatError, match="carries sensor_msgs/msg/PointCloud2"):
            read_pose_track(r, "/points")
        with pytest.raises(FormatError, match="no pose topic /gps"):
            read_pose_track(r, "/gps")
    with pytest.raises(FormatError, match="parent:child"):
        parse_frames_pair("odom")


def test_pose_stamped_and_covariance_topics(tmp_path):
    from bagdata import typestore

    T = typestore(False).types

    def pose_msg(k, cov):
        sec, nsec = divmod(T0 + k * 50_000_000, 10**9)
        hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="map")
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(k), y=0.0, z=0.0),
                                           orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        if cov:
            return T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=hdr, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)))
        return T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose)

    bag = write_bag(tmp_path / "p.mcap", {
        "/points": _clouds(1),
        "/pose": [(T0 + k * 50_000_000, pose_msg(k, False), "geometry_msgs/msg/PoseStamped") for k in range(5)],
        "/amcl": [(T0 + k * 50_000_000, pose_msg(k, True), "geometry_msgs/msg/PoseWithCovarianceStamped") for k in range(5)]})
    with BagReader(str(bag)) as r:
        for topic in ("/pose", "/amcl"):
            pose, off = read_pose_track(r, topic).nearest(T0 + 160_000_000)
            assert pose[0, 3] == 3.0 and off == 10_000_000
