"""Test bags generated with the rosbags writers: PointCloud2 in any layout, odometry, tf."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from click.testing import CliRunner

from reccodec.cli import main
from reccodec.formats.bag import PC2_TYPE
from reccodec.formats.bag import typestore as _stock
from reccodec.formats.pointcloud2 import DATATYPES, split_stamp

NAMES = {v: k for k, v in DATATYPES.items()}
_STORES: dict = {}


def typestore(ros1: bool):
    """The stock store, plus tf2_msgs/TFMessage for ROS 1 (Noetic's store lacks it)."""
    if ros1 not in _STORES:
        from rosbags.typesys import Stores, get_typestore, get_types_from_msg

        ts = get_typestore(Stores.ROS1_NOETIC) if ros1 else _stock(False)
        if ros1:
            ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        _STORES[ros1] = ts
    return _STORES[ros1]


def lidar_points(n: int, seed: int = 0, rings: int = 16) -> dict:
    """A small spinning-LiDAR-like cloud: x, y, z, intensity, ring, t."""
    rng = np.random.default_rng(seed)
    ring = rng.integers(0, rings, n).astype(np.uint16)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(-15 + 2.0 * ring)
    r = rng.uniform(3, 40, n)
    return {"x": (r * np.cos(el) * np.cos(az)).astype(np.float32), "y": (r * np.cos(el) * np.sin(az)).astype(np.float32),
            "z": (r * np.sin(el)).astype(np.float32), "intensity": rng.uniform(0, 255, n).astype(np.float32),
            "ring": ring, "t": rng.integers(0, 100_000_000, n).astype(np.uint32)}


def make_msg(cols: dict, *, ros1: bool = False, stamp: int = 0, frame_id: str = "velodyne", layout=None,
             point_step: int | None = None, height: int = 1, row_pad: int = 0, bigendian: bool = False,
             counts: dict | None = None):
    """A PointCloud2 message object for ``cols`` (name -> (N,) array).

    ``layout``: [(name, offset)] in the order the fields are listed (default: packed, in dict
    order); ``point_step`` defaults to the end of the last field; ``row_pad`` bytes end each row.
    ``counts``: name -> count for fields stored as count > 1 (the column repeats).
    """
    ts = typestore(ros1)
    T = ts.types
    counts = counts or {}
    n = len(next(iter(cols.values())))
    assert n % height == 0
    width = n // height
    order = ">" if bigendian else "<"
    if layout is None:
        layout, off = [], 0
        for name, a in cols.items():
            layout.append((name, off))
            off += a.dtype.itemsize * counts.get(name, 1)
    end = max(off + cols[nm].dtype.itemsize * counts.get(nm, 1) for nm, off in layout)
    step = point_step or end
    dt = np.dtype({"names": [nm for nm, _ in layout],
                   "formats": [(order + cols[nm].dtype.str[1:], (counts[nm],)) if nm in counts else order + cols[nm].dtype.str[1:]
                               for nm, _ in layout],
                   "offsets": [o for _, o in layout], "itemsize": step})
    rec = np.zeros(n, dtype=dt)
    for nm, _ in layout:
        rec[nm] = cols[nm][:, None] if nm in counts else cols[nm]
    rows = rec.view(np.uint8).reshape(height, width * step)
    row_step = width * step + row_pad
    data = np.zeros((height, row_step), dtype=np.uint8)
    data[:, : width * step] = rows
    sec, nsec = split_stamp(stamp)
    hdr = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": frame_id}
    if ros1:
        hdr["seq"] = 0
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf(name=nm, offset=o, datatype=NAMES[cols[nm].dtype.str[1:]], count=counts.get(nm, 1)) for nm, o in layout]
    return T[PC2_TYPE](header=T["std_msgs/msg/Header"](**hdr), height=height, width=width, fields=fields,
                       is_bigendian=bigendian, point_step=step, row_step=row_step, data=data.reshape(-1),
                       is_dense=False)


def serialize(msg, typename: str, ros1: bool):
    ts = typestore(ros1)
    return ts.serialize_ros1(msg, typename) if ros1 else ts.serialize_cdr(msg, typename)


def odometry(stamp: int, xyz, yaw: float, ros1: bool = False, frame="odom", child="base_link"):
    T = typestore(ros1).types
    sec, nsec = split_stamp(stamp)
    hdr = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": frame}
    if ros1:
        hdr["seq"] = 0
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)))
    cov = np.zeros(36)
    twist = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                         angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
    return T["nav_msgs/msg/Odometry"](
        header=T["std_msgs/msg/Header"](**hdr), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))


def tf_message(stamp: int, parent: str, child: str, xyz, yaw: float, ros1: bool = False):
    T = typestore(ros1).types
    sec, nsec = split_stamp(stamp)
    hdr = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": parent}
    if ros1:
        hdr["seq"] = 0
    tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                                          rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)))
    ts_ = T["geometry_msgs/msg/TransformStamped"](header=T["std_msgs/msg/Header"](**hdr), child_frame_id=child, transform=tr)
    return T["tf2_msgs/msg/TFMessage"](transforms=[ts_])


def write_bag(path, topics: dict) -> Path:
    """Write ``{topic: [(log_ns, msg_object, typename), ...]}`` to ``path`` (.mcap, .db3 or .bag
    file, or a directory name for a ROS 2 bag directory with MCAP storage); returns the bag path."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

    path = Path(path)
    ros1 = path.suffix == ".bag"
    ts = typestore(ros1)
    if ros1:
        w = Writer1(path)
    else:
        plugin = StoragePlugin.SQLITE3 if path.suffix == ".db3" else StoragePlugin.MCAP
        bagdir = path.parent / f".{path.name}.d" if path.suffix else path
        w = Writer2(bagdir, version=8, storage_plugin=plugin)
    msgs = []
    with w:
        for topic, items in topics.items():
            if not items:
                continue
            conn = w.add_connection(topic, items[0][2], typestore=ts)
            msgs += [(t, conn, m, ty) for t, m, ty in items]
        for t, conn, m, ty in sorted(msgs, key=lambda x: x[0]):
            w.write(conn, t, serialize(m, ty, ros1))
    if ros1 or not path.suffix:
        return path
    (bagdir / f"{bagdir.name}{path.suffix}").rename(path)  # keep the single .mcap / .db3 file
    shutil.rmtree(bagdir)
    return path


def run(*args):
    """``reccodec ARGS`` in process (click's runner; exceptions propagate)."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def one_error_line(res) -> str:
    """The single stderr line of a failed run (no traceback, nothing else printed)."""
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in res.stderr and len(lines) == 1, res.stderr
    return lines[0]
