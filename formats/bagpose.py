"""Poses from a bag topic, matched to scans by time.

``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` and ``PoseWithCovarianceStamped`` give one
pose per message; a tf topic (``tf2_msgs/TFMessage``) gives the transforms from ``parent`` to ``child`` (one direct edge,
``--frames parent:child``). A scan takes the pose nearest its stamp; the offsets are kept so
the caller can say how far off the match was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reccodec.errors import FormatError

from .pointcloud2 import stamp_ns

__all__ = ["PoseTrack", "read_pose_track", "pose_matrix", "parse_frames_pair"]

ODOM = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF = "tf2_msgs/msg/TFMessage"
TF_TYPES = (TF, "tf/msg/tfMessage")  # the second: old ROS 1 bags


def pose_matrix(t, q) -> np.ndarray:
    """4×4 transform from a translation (x, y, z) and a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q)
    n = x * x + y * y + z * z + w * w
    if not n > 0:
        raise FormatError("pose with a zero quaternion")
    s = 2.0 / n
    m = np.eye(4)
    m[:3, :3] = [[1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
                 [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
                 [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)]]
    m[:3, 3] = [float(v) for v in t]
    return m


def parse_frames_pair(spec: str | None) -> tuple[str, str] | None:
    if spec is None:
        return None
    parent, sep, child = str(spec).partition(":")
    if not sep or not parent.strip("/ ") or not child.strip("/ "):
        raise FormatError(f"--frames {spec!r}: use parent:child, e.g. odom:base_link")
    return parent.strip("/ "), child.strip("/ ")


@dataclass
class PoseTrack:
    stamps: np.ndarray  # (n,) int64 ns, sorted
    poses: np.ndarray  # (n, 4, 4) float64

    def nearest(self, ns: int) -> tuple[np.ndarray, int]:
        """The pose nearest ``ns`` and |offset| in ns."""
        j = int(np.searchsorted(self.stamps, ns))
        cands = [k for k in (j - 1, j) if 0 <= k < len(self.stamps)]
        k = min(cands, key=lambda c: abs(int(self.stamps[c]) - ns))
        return self.poses[k], abs(int(self.stamps[k]) - ns)


def _vec(v, names="xyz"):
    return [getattr(v, a) for a in names]


def read_pose_track(reader, topic: str, frames: tuple[str, str] | None = None) -> PoseTrack:
    """All poses on ``topic`` of an open :class:`~reccodec.formats.bag.BagReader`."""
    types = reader.topics()
    if topic not in types:
        raise FormatError(f"{reader.path}: no pose topic {topic}")
    ty = types[topic]
    is_tf = ty in TF_TYPES
    if is_tf and frames is None:
        raise FormatError(f"{reader.path}: {topic} is tf; say which transform with --frames parent:child")
    if not is_tf and ty not in (ODOM, POSE, POSE_COV):
        raise FormatError(f"{reader.path}: pose topic {topic} carries {ty} (use {ODOM}, {POSE}, {POSE_COV} or tf with --frames)")
    stamps, mats = [], []
    for _, msg in reader.raw_topic(topic):
        if is_tf:
            for tr in msg.transforms:
                if (tr.header.frame_id.strip("/"), tr.child_frame_id.strip("/")) == frames:
                    stamps.append(stamp_ns(tr.header.stamp))
                    mats.append(pose_matrix(_vec(tr.transform.translation), _vec(tr.transform.rotation, "xyzw")))
        else:
            p = msg.pose if ty == POSE else msg.pose.pose
            stamps.append(stamp_ns(msg.header.stamp))
            mats.append(pose_matrix(_vec(p.position), _vec(p.orientation, "xyzw")))
    if not stamps:
        what = f" from {frames[0]} to {frames[1]}" if is_tf else ""
        raise FormatError(f"{reader.path}: no poses{what} on {topic}")
    s = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(s, kind="stable")
    return PoseTrack(s[order], np.asarray(mats)[order])
