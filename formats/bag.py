"""ROS bags as a source and a sink of ``sensor_msgs/PointCloud2`` scans (through rosbags).

Source: :class:`BagReader` opens a ROS 2 bag (its directory, or its ``.mcap`` / ``.db3``
file) or a ROS 1 ``.bag``, picks the PointCloud2 topic and streams the raw serialised
messages one at a time; :func:`decode_message` parses one (any process can, from the bytes).
Sink: :class:`BagWriter` writes PointCloud2 messages to ``.mcap``, ``.db3``, ``.bag`` or a
ROS 2 bag directory, into a temporary name renamed on success, so a failed write leaves
nothing behind. Every failure is a one-line :class:`FormatError`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterator

from reccodec.errors import FormatError, one_line

from .pointcloud2 import PC2Cloud, pack_pointcloud2, parse_pointcloud2, split_stamp

__all__ = ["PC2_TYPE", "BAG_SUFFIXES", "is_bag", "BagMessage", "BagReader", "decode_message", "BagWriter",
           "typestore"]

PC2_TYPE = "sensor_msgs/msg/PointCloud2"
BAG_SUFFIXES = (".mcap", ".db3", ".bag")


def is_bag(path: str) -> bool:
    """A bag file by suffix, or a ROS 2 bag directory (one holding ``metadata.yaml``)."""
    p = os.fspath(path)
    if os.path.isdir(p):
        return os.path.isfile(os.path.join(p, "metadata.yaml"))
    return os.path.splitext(p)[1].lower() in BAG_SUFFIXES


@lru_cache(maxsize=2)
def typestore(ros1: bool):
    """The stock message definitions (ROS 1 Noetic or ROS 2 Humble); PointCloud2 is the same in all."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


@dataclass
class BagMessage:
    """One PointCloud2 message as stored: picklable, parsed by :func:`decode_message`."""

    index: int  # position on the topic
    log_ns: int  # the bag's record time
    raw: bytes
    ros1: bool
    topic: str


def decode_message(msg: BagMessage) -> PC2Cloud:
    """Deserialise and parse one message (stamp and frame_id from its header)."""
    ts = typestore(msg.ros1)
    try:
        obj = ts.deserialize_ros1(msg.raw, PC2_TYPE) if msg.ros1 else ts.deserialize_cdr(msg.raw, PC2_TYPE)
    except Exception as exc:  # rosbags raises several types for bad bytes
        raise FormatError(f"message {msg.index} on {msg.topic}: cannot deserialise PointCloud2 ({one_line(exc, joined=True, limit=200)})") from None
    try:
        return parse_pointcloud2(obj)
    except FormatError as exc:
        raise FormatError(f"message {msg.index} on {msg.topic}: {exc}") from None


class BagReader:
    """A bag opened for reading one PointCloud2 topic; use as a context manager."""

    def __init__(self, path: str, topic: str | None = None):
        self.path = os.fspath(path)
        self._want = topic
        self._reader = None
        self.topic: str = ""
        self.ros1 = False
        self.count = 0

    def __enter__(self) -> "BagReader":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        from rosbags.highlevel import AnyReader

        p = Path(self.path)
        if not p.exists():
            raise FormatError(f"{self.path}: no such file")
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            raise FormatError(f"{self.path}: not a ROS 2 bag directory (no metadata.yaml)")
        self.ros1 = p.suffix.lower() == ".bag"
        try:
            r = AnyReader([p], default_typestore=typestore(self.ros1))
            r.open()
        except Exception as exc:
            raise FormatError(f"{self.path}: not a readable bag ({one_line(exc, joined=True, limit=200)})") from None
        self._reader = r
        try:
            self._select()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:
                pass
            self._reader = None

    def topics(self) -> dict[str, str]:
        """Every topic's message type."""
        return {name: (info.msgtype or "?") for name, info in self._reader.topics.items()}

    def _select(self) -> None:
        types = self.topics()
        clouds = sorted(t for t, ty in types.items() if ty == PC2_TYPE)
        if self._want is not None:
            if self._want not in types:
                have = ", ".join(clouds) if clouds else "none"
                raise FormatError(f"{self.path}: no topic {self._want} (PointCloud2 topics: {have})")
            if types[self._want] != PC2_TYPE:
                raise FormatError(f"{self.path}: topic {self._want} carries {types[self._want]}, not {PC2_TYPE}")
            self.topic = self._want
        elif not clouds:
            listed = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"
            raise FormatError(f"{self.path}: no sensor_msgs/PointCloud2 topic (topics: {listed})")
        elif len(clouds) > 1:
            raise FormatError(f"{self.path}: several PointCloud2 topics ({', '.join(clouds)}); choose one with --topic")
        else:
            self.topic = clouds[0]
        self._conns = [c for c in self._reader.connections if c.topic == self.topic]
        self.count = sum(int(c.msgcount) for c in self._conns)

    def messages(self) -> Iterator[BagMessage]:
        """The topic's messages in bag order, one at a time (the bag is never held whole)."""
        it = self._reader.messages(connections=self._conns)
        i = 0
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                if i < self.count:  # the bag's own summary promised more
                    raise FormatError(f"{self.path}: corrupt bag: {i} of {self.count} messages on {self.topic} readable") from None
                return
            except Exception as exc:
                raise FormatError(f"{self.path}: corrupt bag after {i} messages on {self.topic} ({one_line(exc, joined=True, limit=200)})") from None
            yield BagMessage(i, int(t), bytes(raw), self.ros1, self.topic)
            i += 1

    def raw_topic(self, topic: str) -> Iterator[tuple[str, object]]:
        """(message type, deserialised message) of another topic, e.g. poses."""
        conns = [c for c in self._reader.connections if c.topic == topic]
        it = self._reader.messages(connections=conns)
        while True:
            try:
                conn, _t, raw = next(it)
                msg = self._reader.deserialize(raw, conn.msgtype)
            except StopIteration:
                return
            except Exception as exc:
                raise FormatError(f"{self.path}: corrupt bag while reading {topic} ({one_line(exc, joined=True, limit=200)})") from None
            yield conn.msgtype, msg


# ----------------------------------------------------------------------------- writing
_KINDS = {".mcap": "mcap", ".db3": "sqlite3", ".bag": "ros1"}


class BagWriter:
    """Write PointCloud2 messages to ``path``: ``.mcap`` / ``.db3`` (ROS 2, one file), ``.bag``
    (ROS 1), or with ``directory=True`` a ROS 2 bag directory (MCAP storage).

    Everything goes to a temporary name in the target's folder; :meth:`close` renames it into
    place, :meth:`abort` (or an exception inside ``with``) removes it.
    """

    def __init__(self, path: str, *, directory: bool = False, force: bool = False):
        self.path = os.fspath(path).rstrip("/") or "/"
        suffix = os.path.splitext(self.path)[1].lower()
        self.kind = "dir" if directory else _KINDS.get(suffix)
        if self.kind is None:
            raise FormatError(f"{path}: unknown bag type (use .mcap, .db3 or .bag)")
        if os.path.lexists(self.path) and not force:
            raise FormatError(f"{self.path}: already exists; use -f to overwrite")
        folder = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(folder):
            raise FormatError(f"{self.path}: cannot write, directory {folder} does not exist")
        self.ros1 = self.kind == "ros1"
        self._ts = typestore(self.ros1)
        self._tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(self.path)}.", dir=folder)
        self._conns: dict[str, object] = {}
        self.count = 0
        try:
            self._open()
        except BaseException as exc:
            self.abort()
            if isinstance(exc, FormatError) or not isinstance(exc, Exception):
                raise
            raise FormatError(f"{self.path}: cannot write ({one_line(exc, joined=True, limit=200)})") from None

    def _open(self) -> None:
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self._file = os.path.join(self._tmp, "bag.bag")
            self._w = Writer(Path(self._file))
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.SQLITE3 if self.kind == "sqlite3" else StoragePlugin.MCAP
            bagdir = Path(self._tmp) / "bag"
            self._w = Writer(bagdir, version=8, storage_plugin=plugin)
            self._file = str(bagdir) if self.kind == "dir" else str(bagdir / f"bag.{'db3' if self.kind == 'sqlite3' else 'mcap'}")
        self._w.open()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, *rest) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def add(self, topic: str, stamp_ns: int, frame_id: str, xyz, intensity=None, ring=None,
            log_ns: int | None = None) -> None:
        """Append one scan as a PointCloud2 (fields x, y, z [, intensity] [, ring])."""
        T = self._ts.types
        fields, step, data = pack_pointcloud2(xyz, intensity, ring)
        n = data.shape[0] // step if step else 0
        sec, nsec = split_stamp(stamp_ns)
        hdr = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": str(frame_id)}
        if self.ros1:
            hdr["seq"] = self.count
        pf = T["sensor_msgs/msg/PointField"]
        msg = T[PC2_TYPE](
            header=T["std_msgs/msg/Header"](**hdr), height=1, width=n,
            fields=[pf(name=a, offset=o, datatype=d, count=c) for a, o, d, c in fields],
            is_bigendian=False, point_step=step, row_step=step * n, data=data, is_dense=True)
        try:
            conn = self._conns.get(topic)
            if conn is None:
                conn = self._conns[topic] = self._w.add_connection(topic, PC2_TYPE, typestore=self._ts)
            raw = self._ts.serialize_ros1(msg, PC2_TYPE) if self.ros1 else self._ts.serialize_cdr(msg, PC2_TYPE)
            self._w.write(conn, int(stamp_ns if log_ns is None else log_ns), raw)
        except Exception as exc:
            raise FormatError(f"{self.path}: cannot write message {self.count} ({one_line(exc, joined=True, limit=200)})") from None
        self.count += 1

    def connection(self, topic: str, msgtype: str, *, typestore=None, msgdef: str | None = None,
                   digest: str | None = None, ext=None):
        """A connection to write raw messages on: the definition and hash (RIHS01 for ROS 2,
        MD5 for ROS 1) as given, else generated from ``typestore``; ``ext`` carries the
        source connection's QoS profiles (ROS 2) or callerid and latching (ROS 1)."""
        try:
            if self.ros1:
                kw = {"callerid": getattr(ext, "callerid", None), "latching": getattr(ext, "latching", None)}
                if msgdef and digest:
                    return self._w.add_connection(topic, msgtype, msgdef=msgdef, md5sum=digest, **kw)
                return self._w.add_connection(topic, msgtype, typestore=typestore or self._ts, **kw)
            kw = {"serialization_format": getattr(ext, "serialization_format", None) or "cdr",
                  "offered_qos_profiles": list(getattr(ext, "offered_qos_profiles", None) or ())}
            if msgdef and not digest:  # MCAP stores no hash: the definition's own, keeping its text
                try:
                    digest = (typestore or self._ts).hash_rihs01(msgtype)
                except Exception:
                    digest = None
            if msgdef and digest:
                return self._w.add_connection(topic, msgtype, msgdef=msgdef, rihs01=digest, **kw)
            return self._w.add_connection(topic, msgtype, typestore=typestore or self._ts, **kw)
        except FormatError:
            raise
        except Exception as exc:
            raise FormatError(f"{self.path}: cannot add topic {topic} ({msgtype}): {one_line(exc, joined=True, limit=200)}") from None

    def write_raw(self, conn, log_ns: int, raw: bytes) -> None:
        """Append one serialised message as it is, at record time ``log_ns``."""
        try:
            self._w.write(conn, int(log_ns), raw)
        except Exception as exc:
            raise FormatError(f"{self.path}: cannot write message {self.count} ({one_line(exc, joined=True, limit=200)})") from None
        self.count += 1

    def close(self) -> None:
        """Finish the bag and move it into place."""
        if self._tmp is None:
            return
        try:
            self._w.close()
            if os.path.isdir(self.path) and not os.path.islink(self.path):
                shutil.rmtree(self.path)  # only reached with force (checked on open)
            os.replace(self._file, self.path)
        except Exception as exc:
            self.abort()
            raise FormatError(f"{self.path}: cannot write ({one_line(exc, joined=True, limit=200)})") from None
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None

    def abort(self) -> None:
        """Drop everything written so far."""
        if self._tmp is not None:
            try:
                w = getattr(self, "_w", None)
                if w is not None and hasattr(w, "abort"):
                    w.abort()
            except Exception:
                pass
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
