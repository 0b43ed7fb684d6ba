"""ROS bags end to end: compress BAG -o X.rec, decompress X.rec -o OUT.mcap/.db3/.bag, bad bags."""

import os
import struct
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bagdata import lidar_points, make_msg, odometry, one_error_line, run, tf_message, write_bag
from reccodec import api
from reccodec.cli import main
from reccodec.container import RecFile
from reccodec.formats.bag import PC2_TYPE
from reccodec.projection import pixel_directions
from reccodec.sensor import get_sensor

T0 = 1_700_000_000_000_000_001
DT = 100_000_000  # 10 Hz
FAST = ["--codec", "range", "--sensor", "vlp16", "--no-latent", "-q"]
MAX_ERROR = 0.01


def grid_cloud(seed: int, n: int = 300) -> tuple[dict, np.ndarray]:
    """Points at distinct vlp16 pixel centres (so the range codec keeps every one), ring = row,
    plus their pixel keys (row-major, the order the decoder returns them in)."""
    s = get_sensor("vlp16")
    dirs = pixel_directions(s).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    pix = np.sort(rng.choice(len(dirs), n, replace=False))
    r = rng.uniform(2.0, 60.0, n)
    p = (dirs[pix] * r[:, None]).astype(np.float32)
    perm = rng.permutation(n)  # the message order is not pixel order
    cols = {"x": p[perm, 0], "y": p[perm, 1], "z": p[perm, 2], "intensity": rng.uniform(0, 100, n).astype(np.float32)[perm],
            "ring": (pix // s.width).astype(np.uint16)[perm]}
    return cols, pix[perm]


def drive_msgs(n: int, ros1: bool = False, frame_id: str = "velodyne", points: int = 300):
    out = []
    for i in range(n):
        cols, _ = grid_cloud(i, points)
        out.append((T0 + i * DT + 999, make_msg(cols, ros1=ros1, stamp=T0 + i * DT + i, frame_id=frame_id), PC2_TYPE))
    return out


def read_back(path):
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)]) as r:
        return [(c.topic, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]


def xyz_of(msg) -> np.ndarray:
    from reccodec.formats.pointcloud2 import parse_pointcloud2

    return parse_pointcloud2(msg).xyz


def test_500_message_mcap_round_trip_every_point(tmp_path):
    """The target: 500 messages through an archive (points codec) and back, stamps exact, every
    point back once within the bound, intensity and ring exact."""
    from scipy.spatial import cKDTree

    from reccodec.formats.pointcloud2 import parse_pointcloud2

    msgs = [(T0 + i * DT + 999, make_msg(lidar_points(200, i, rings=32), stamp=T0 + i * DT + i, frame_id="velodyne"),
             PC2_TYPE) for i in range(500)]
    bag = write_bag(tmp_path / "drive.mcap", {"/velodyne_points": msgs})
    res = run("compress", bag, "--codec", "points", "--max-error", MAX_ERROR, "--no-latent", "-q")
    assert res.exit_code == 0, res.stderr
    out = tmp_path / "back.mcap"
    res = run("decompress", tmp_path / "drive.rec", "-o", out, "-q")
    assert res.exit_code == 0, res.stderr
    got = read_back(out)
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in got] == [T0 + i * DT + i for i in range(500)]
    assert [t for _, t, _ in got] == [T0 + i * DT + 999 for i in range(500)]
    assert {(tp, m.header.frame_id) for tp, _, m in got} == {("/velodyne_points", "velodyne")}
    assert [(f.name, f.datatype) for f in got[0][2].fields] == [("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("ring", 4)]
    worst = 0.0
    for i, (_, _, m) in enumerate(got):
        c = lidar_points(200, i, rings=32)
        orig = np.stack([c["x"], c["y"], c["z"]], axis=1)
        back = parse_pointcloud2(m)
        dist, j = cKDTree(orig).query(back.xyz)
        assert len(back) == len(orig) and len(set(j.tolist())) == len(orig)  # every point, once
        worst = max(worst, dist.max())
        np.testing.assert_array_equal(back.intensity, c["intensity"][j])
        np.testing.assert_array_equal(back.attrs["ring"], c["ring"][j])
    assert worst <= MAX_ERROR, worst


def test_mcap_round_trip_range_codec_bound(tmp_path):
    """The range codec through a bag: points on pixel centres (the projection keeps each one)
    come back within max_error."""
    bag = write_bag(tmp_path / "drive.mcap", {"/velodyne_points": drive_msgs(100)})
    res = run("compress", bag, *FAST, "--max-error", MAX_ERROR)
    assert res.exit_code == 0, res.stderr
    rec = tmp_path / "drive.rec"
    with RecFile.open(rec) as ar:
        assert len(ar) == 100
        e = ar.entries[73]
        assert e["stamp_ns"] == T0 + 73 * DT + 73 and e["frame_id"] == "velodyne" and e["topic"] == "/velodyne_points"
        assert ar.meta["topic"] == "/velodyne_points"
    out = tmp_path / "back.mcap"
    res = run("decompress", rec, "-o", out, "-q")
    assert res.exit_code == 0, res.stderr
    got = read_back(out)
    assert len(got) == 100
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in got] == [T0 + i * DT + i for i in range(100)]
    assert [t for _, t, _ in got] == [T0 + i * DT + 999 for i in range(100)]  # the bag's record times too
    assert {(tp, m.header.frame_id) for tp, _, m in got} == {("/velodyne_points", "velodyne")}
    worst = 0.0
    for i in range(0, 100, 3):
        cols, pix = grid_cloud(i)
        orig = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)[np.argsort(pix)]
        back = xyz_of(got[i][2])
        assert back.shape == orig.shape  # every point comes back
        err = np.linalg.norm(back.astype(np.float64) - orig, axis=1)
        worst = max(worst, err.max())
    assert worst <= MAX_ERROR + 1e-4, worst
    names = [(f.name, f.datatype) for f in got[0][2].fields]
    assert names == [("x", 7), ("y", 7), ("z", 7), ("intensity", 7)]


@pytest.mark.parametrize("name", ["drive.db3", "drive.bag", "drive_dir"])
def test_db3_ros1_and_directory_inputs(tmp_path, name):
    bag = write_bag(tmp_path / name, {"/points": drive_msgs(6, ros1=name.endswith(".bag"), frame_id="os_lidar")})
    rec = tmp_path / "x.rec"
    res = run("compress", bag, "-o", rec, *FAST)
    assert res.exit_code == 0, res.stderr
    with RecFile.open(rec) as ar:
        assert [e["stamp_ns"] for e in ar.entries] == [T0 + i * DT + i for i in range(6)]
        assert {e["frame_id"] for e in ar.entries} == {"os_lidar"}
        assert ar.read_frame(0).header["source"]["format"] == "rosbag"
    for out in ("o.bag", "o.db3"):
        res = run("decompress", rec, "-o", tmp_path / out, "-q")
        assert res.exit_code == 0, res.stderr
        got = read_back(tmp_path / out)
        assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in got] == [T0 + i * DT + i for i in range(6)]
        assert {m.header.frame_id for _, _, m in got} == {"os_lidar"}
    res = run("decompress", rec, "--format", "rosbag2", "-o", tmp_path / "o_dir", "-q")
    assert res.exit_code == 0, res.stderr
    assert (tmp_path / "o_dir" / "metadata.yaml").is_file() and len(read_back(tmp_path / "o_dir")) == 6


def test_process_pool_and_dask_give_identical_archives(tmp_path):
    bag = write_bag(tmp_path / "d.mcap", {"/points": drive_msgs(12)})
    ref, t2, dk = tmp_path / "ref.rec", tmp_path / "t2.rec", tmp_path / "dask.rec"
    assert run("compress", bag, "-o", ref, *FAST).exit_code == 0
    res = run("compress", bag, "-o", t2, "-T", "2", *FAST)
    assert res.exit_code == 0, res.stderr
    res = run("compress", bag, "-o", dk, "--engine", "dask", "-T", "2", *FAST)
    assert res.exit_code == 0, res.stderr
    assert t2.read_bytes() == ref.read_bytes() == dk.read_bytes()
    assert run("compress", bag, "-o", tmp_path / "again.rec", *FAST).exit_code == 0
    assert (tmp_path / "again.rec").read_bytes() == ref.read_bytes()


def test_resume_a_bag_archive(tmp_path):
    from reccodec import batch
    from reccodec.batch.bags import bag_items

    bag = write_bag(tmp_path / "d.mcap", {"/points": drive_msgs(8)})
    ref = tmp_path / "ref.rec"
    assert run("compress", bag, "-o", ref, *FAST).exit_code == 0
    out = tmp_path / "out.rec"

    def stop(i, _):
        if i == 4:
            raise KeyboardInterrupt

    cfg = dict(codec="range", sensor="vlp16", latent=False)
    info, items = bag_items(str(bag))
    with pytest.raises(KeyboardInterrupt):
        batch.create_archive(items, str(out), batch.EncodeConfig(**cfg), meta=info.meta(), on_frame=stop)
    assert not out.exists() and (tmp_path / "out.rec.part").exists()
    info, items = bag_items(str(bag))
    res = batch.create_archive(items, str(out), batch.EncodeConfig(**cfg), meta=info.meta(), resume=True)
    assert res.resumed == 5 and res.frames == 8
    assert out.read_bytes() == ref.read_bytes()


def test_topic_selection_from_the_command_line(tmp_path):
    bag = write_bag(tmp_path / "two.mcap", {"/front": drive_msgs(2), "/rear": drive_msgs(3)})
    res = run("compress", bag, *FAST)
    assert res.exit_code == 1
    assert one_error_line(res).endswith("several PointCloud2 topics (/front, /rear); choose one with --topic")
    res = run("compress", bag, "--topic", "/lidar", *FAST)
    assert res.exit_code == 1 and "no topic /lidar (PointCloud2 topics: /front, /rear)" in one_error_line(res)
    assert sorted(os.listdir(tmp_path)) == ["two.mcap"]
    res = run("compress", bag, "--topic", "/rear", *FAST)
    assert res.exit_code == 0, res.stderr
    with RecFile.open(tmp_path / "two.rec") as ar:
        assert len(ar) == 3 and ar.entries[0]["topic"] == "/rear"
    odo = write_bag(tmp_path / "odo.mcap", {"/odom": [(T0, odometry(T0, (0, 0, 0), 0.0), "nav_msgs/msg/Odometry")]})
    res = run("compress", odo, *FAST)
    assert res.exit_code == 1 and "no sensor_msgs/PointCloud2 topic (topics: /odom (nav_msgs/msg/Odometry))" in one_error_line(res)
    assert not (tmp_path / "odo.rec").exists()
    res = run("compress", tmp_path / "scan.bin", "--topic", "/x", *FAST)
    assert res.exit_code == 2 and "read ROS bags" in res.stderr  # a usage error


def test_corrupt_bags_leave_nothing(tmp_path):
    bag = write_bag(tmp_path / "d.mcap", {"/points": drive_msgs(30, points=2000)})
    data = bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    res = run("compress", cut, *FAST)
    assert res.exit_code == 1 and "cut.mcap: not a readable bag" in one_error_line(res)
    broken = bytearray(data)  # message 15's record length overwritten: found only while streaming
    at = data.index(struct.pack("<Q", T0 + 15 * DT + 999)) - 14
    broken[at : at + 8] = struct.pack("<Q", 2**40)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(broken))
    res = run("compress", bad, *FAST)
    assert res.exit_code == 1 and "bad.mcap" in one_error_line(res)
    ros1 = write_bag(tmp_path / "r1.bag", {"/points": drive_msgs(30, ros1=True, points=2000)}).read_bytes()
    t = T0 + 15 * DT + 999
    at = ros1.index(b"time=" + struct.pack("<II", *divmod(t, 10**9))) - 4  # message 15's header field size
    (tmp_path / "r1.bag").write_bytes(ros1[:at] + struct.pack("<I", 0xFFFFFF) + ros1[at + 4 :])
    res = run("compress", tmp_path / "r1.bag", *FAST)  # 15 frames are written before the bag breaks
    assert res.exit_code == 1 and "r1.bag: corrupt bag after 15 messages on /points" in one_error_line(res)
    res = run("compress", tmp_path / "missing.bag", *FAST)
    assert res.exit_code == 1 and "no such file" in one_error_line(res)
    left = sorted(p for p in os.listdir(tmp_path) if p.endswith((".rec", ".part")) or p.startswith("."))
    assert left == []


def test_organised_big_endian_nan_padded_cloud(tmp_path):
    h, w = 4, 75
    cols, pix = grid_cloud(3, h * w)
    hole = np.zeros(h * w, bool)
    hole[::5] = True
    for a in ("x", "y", "z"):
        cols[a] = np.where(hole, np.float32(np.nan), cols[a])
    cols = {"t": np.arange(h * w, dtype=np.uint32), "z": cols["z"], "ring": cols["ring"], "y": cols["y"],
            "x": cols["x"], "intensity": cols["intensity"]}
    layout = [("t", 0), ("z", 8), ("ring", 12), ("y", 16), ("x", 24), ("intensity", 28)]
    msg = make_msg(cols, stamp=T0, layout=layout, point_step=36, height=h, row_pad=12, bigendian=True)
    bag = write_bag(tmp_path / "org.mcap", {"/os/points": [(T0, msg, PC2_TYPE)]})
    res = run("compress", bag, *FAST)
    assert res.exit_code == 0, res.stderr
    with RecFile.open(tmp_path / "org.rec") as ar:
        src = ar.read_frame(0).header["source"]
        assert src["organised"] == [h, w] and src["nonfinite"] == int(hole.sum())
        back = api.decompress(ar.read_frame(0)).xyz
    keep = ~hole
    orig = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)[keep][np.argsort(pix[keep])]
    assert back.shape == orig.shape
    assert np.linalg.norm(back - orig, axis=1).max() <= MAX_ERROR + 1e-4


@pytest.mark.parametrize("ros1", [False, True])
def test_poses_nearest_in_time(tmp_path, ros1):
    suffix = ".bag" if ros1 else ".mcap"
    odo = [(T0 + k * 33_000_000, odometry(T0 + k * 33_000_000, (k * 1.0, 0, 0), 0.0, ros1), "nav_msgs/msg/Odometry")
           for k in range(40)]
    tf = [(T0 + k * 50_000_000, tf_message(T0 + k * 50_000_000, "odom", "base_link", (0, k * 2.0, 0), 0.0, ros1),
           "tf2_msgs/msg/TFMessage") for k in range(30)]
    bag = write_bag(tmp_path / f"p{suffix}", {"/points": drive_msgs(10, ros1), "/odom": odo, "/tf": tf})
    res = CliRunner().invoke(main, [str(a) for a in ("compress", bag, "-o", tmp_path / "o.rec", "--pose-topic", "/odom",
                                                     *FAST[:-1])], catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    assert "poses from /odom: nearest in time, off by max " in res.stderr
    with RecFile.open(tmp_path / "o.rec") as ar:
        for i in range(10):
            stamp = T0 + i * DT + i
            k = int(round((stamp - T0) / 33_000_000))
            assert ar.pose(i)[0, 3] == pytest.approx(k * 1.0)
            assert ar.read_frame(i).header["meta"]["pose_dt_ns"] == abs(stamp - (T0 + k * 33_000_000))
        assert ar.meta["pose"] == "T_world_sensor" and ar.meta["pose_source"] == "/odom"
    res = run("compress", bag, "-o", tmp_path / "tf.rec", "--frames", "odom:base_link", *FAST)
    assert res.exit_code == 0, res.stderr
    with RecFile.open(tmp_path / "tf.rec") as ar:
        assert [ar.pose(i)[1, 3] for i in range(3)] == [0.0, 4.0, 8.0]
    res = run("compress", bag, "-o", tmp_path / "x.rec", "--frames", "odom:camera", *FAST)
    assert res.exit_code == 1 and "no poses from odom to camera on /tf" in one_error_line(res)
    assert not (tmp_path / "x.rec").exists()


def test_decompress_bag_errors(tmp_path):
    bag = write_bag(tmp_path / "d.mcap", {"/points": drive_msgs(3)})
    assert run("compress", bag, *FAST).exit_code == 0
    rec = tmp_path / "d.rec"
    (tmp_path / "taken.mcap").write_bytes(b"x")
    res = run("decompress", rec, "-o", tmp_path / "taken.mcap")
    assert res.exit_code == 1 and "already exists" in one_error_line(res)
    assert (tmp_path / "taken.mcap").read_bytes() == b"x"
    import json

    rows = json.loads(run("list", rec, "--json").stdout)["frames"]
    assert [(r["stamp_ns"], r["frame_id"], r["topic"]) for r in rows] == [(T0 + i * DT + i, "velodyne", "/points") for i in range(3)]
    res = run("decompress", rec, "-o", tmp_path / "slice.bag", "--frames", "1:", "--topic", "/renamed", "-q")
    assert res.exit_code == 0, res.stderr
    got = read_back(tmp_path / "slice.bag")
    assert [(tp, m.header.stamp.nanosec) for tp, _, m in got] == [("/renamed", (T0 + i * DT + i) % 10**9) for i in (1, 2)]
    garbage = tmp_path / "g.rec"
    garbage.write_bytes(b"\x89REC" + b"\x00" * 50)
    res = run("decompress", garbage, "-o", tmp_path / "g.mcap")
    assert res.exit_code == 1 and not (tmp_path / "g.mcap").exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]


def test_bag_archive_golden(tmp_path, regen_golden):
    """``fixtures/golden/archive_bag_v1.rec`` pins a bag archive: exact stamps, frame_id and topic
    in frames and index (regenerate with --regen-golden after a deliberate change)."""
    from conftest import GOLDEN

    bag = write_bag(tmp_path / "g.mcap", {"/points": drive_msgs(3, points=100)})
    out = tmp_path / "g.rec"
    res = run("compress", bag, "-o", out, *FAST)
    assert res.exit_code == 0, res.stderr
    path = GOLDEN / "archive_bag_v1.rec"
    if regen_golden:
        path.write_bytes(out.read_bytes())
    assert path.read_bytes() == out.read_bytes(), "bag archive output changed; bump the format version or regenerate"
    with RecFile.open(path) as ar:
        assert [(e["stamp_ns"], e["frame_id"], e["topic"], e["name"]) for e in ar.entries] == [
            (T0 + i * DT + i, "velodyne", "/points", f"{i:06d}") for i in range(3)]
        m = ar.read_frame(2).header["meta"]
        assert (m["stamp_ns"], m["log_ns"], m["frame"]) == (T0 + 2 * DT + 2, T0 + 2 * DT + 999, 2)
        assert all(len(api.decompress(ar.read_frame(i)).xyz) == 100 for i in range(3))
