"""Archive inputs from a ROS bag: one item per PointCloud2 message, streamed.

:func:`bag_items` walks the topic once, reads each message's header (stamp, frame_id) in this
process to match a pose by time, and yields :class:`BagItem` s that carry the raw message
bytes, so any worker (process pool or Dask) parses the cloud itself. The whole bag is never
held: the engines keep a bounded window of items in flight.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from ..cloud import Cloud

__all__ = ["BagItem", "BagInputs", "bag_items"]


@dataclass
class BagItem:
    """One PointCloud2 message to encode (picklable)."""

    path: str  # the bag
    name: str
    frame: int  # position on the topic
    topic: str
    stamp_ns: int
    frame_id: str
    log_ns: int
    raw: bytes = field(repr=False)
    ros1: bool = False
    pose: list[float] | None = None
    pose_dt_ns: int | None = None  # |stamp - stamp of the matched pose|

    @property
    def timestamp(self) -> float:
        return self.stamp_ns * 1e-9

    def load(self, fmt: str | None = None) -> tuple[Cloud, dict, dict]:
        """(cloud, header source, header meta) of this message."""
        from ..formats.bag import BagMessage, decode_message

        pc = decode_message(BagMessage(self.frame, self.log_ns, self.raw, self.ros1, self.topic))
        source = {"format": "rosbag", "name": self.name, "suffix": ".pcd", "bytes": len(self.raw),
                  "intensity": pc.intensity is not None, "topic": self.topic,
                  "organised": [pc.height, pc.width] if pc.height > 1 else None, "nonfinite": pc.nonfinite}
        source = {k: v for k, v in source.items() if v is not None}
        meta = {"frame": self.frame, "stamp_ns": self.stamp_ns, "timestamp": self.timestamp,
                "frame_id": self.frame_id, "topic": self.topic, "log_ns": self.log_ns}
        if self.pose is not None:
            meta["pose"] = list(self.pose)
            meta["pose_dt_ns"] = int(self.pose_dt_ns)
        return Cloud(pc.xyz, pc.intensity, pc.attrs), source, meta


@dataclass
class BagInputs:
    """What :func:`bag_items` found: the topic, its message count, and the pose match offsets."""

    path: str
    topic: str = ""
    count: int = 0
    pose_source: str | None = None
    offsets_ns: list[int] = field(default_factory=list)

    def meta(self) -> dict:
        m = {"source": "rosbag", "topic": self.topic}
        if self.pose_source:
            m["pose"] = "T_world_sensor"
            m["pose_source"] = self.pose_source
        return m

    def pose_report(self) -> str | None:
        """``poses from /odom: nearest within max 4.1 ms, median 1.2 ms``, once items are consumed."""
        if not self.offsets_ns:
            return None
        ms = np.asarray(self.offsets_ns, dtype=np.float64) / 1e6
        return (f"poses from {self.pose_source}: nearest in time, off by max {ms.max():.1f} ms, "
                f"median {np.median(ms):.1f} ms over {len(ms)} scans")


def _header(ts, raw: bytes, ros1: bool):
    """(stamp ns, frame_id) of a serialised PointCloud2 (deserialising is zero-copy for ``data``)."""
    from ..formats.bag import PC2_TYPE
    from ..formats.pointcloud2 import stamp_ns

    msg = ts.deserialize_ros1(raw, PC2_TYPE) if ros1 else ts.deserialize_cdr(raw, PC2_TYPE)
    return stamp_ns(msg.header.stamp), str(msg.header.frame_id)


def bag_items(path: str, topic: str | None = None, pose_topic: str | None = None,
              frames: str | None = None) -> tuple[BagInputs, Iterator[BagItem]]:
    """Open the bag, choose the topic, read the pose track; then stream the items.

    Errors in opening, topic choice and poses are raised here, before anything is written;
    a bag that turns out corrupt part-way raises :class:`~reccodec.errors.FormatError` from the
    iterator.
    """
    from ..formats.bag import BagReader, typestore
    from ..formats.bagpose import parse_frames_pair, read_pose_track

    pair = parse_frames_pair(frames)
    if pair is not None and pose_topic is None:
        pose_topic = "/tf"
    reader = BagReader(path, topic)
    reader.open()
    try:
        info = BagInputs(path, reader.topic, reader.count)
        track = None
        if pose_topic is not None:
            track = read_pose_track(reader, pose_topic, pair)
            info.pose_source = pose_topic + (f" ({pair[0]} -> {pair[1]})" if pair else "")
    except BaseException:
        reader.close()
        raise

    def items() -> Iterator[BagItem]:
        ts = typestore(reader.ros1)
        try:
            for m in reader.messages():
                try:
                    stamp, fid = _header(ts, m.raw, m.ros1)
                except Exception:
                    stamp, fid = m.log_ns, ""  # the worker reports the broken message
                it = BagItem(path, f"{m.index:06d}", m.index, m.topic, stamp, fid, m.log_ns, m.raw, m.ros1)
                if track is not None:
                    pose, dt = track.nearest(stamp)
                    it.pose, it.pose_dt_ns = [float(v) for v in pose.reshape(16)], dt
                    info.offsets_ns.append(dt)
                yield it
        finally:
            reader.close()

    return info, items()
