"""Bag to bag: PointCloud2 topics as ``point_cloud_interfaces/msg/CompressedPointCloud2``, and back.

:func:`compress_bag_to_bag` copies a bag message by message: every ``sensor_msgs/msg/PointCloud2``
message of the chosen topics becomes a ``CompressedPointCloud2`` (the message of ROS 2's
``point_cloud_transport``) on the same topic, whose ``compressed_data`` is one `.rec` frame and
whose ``format`` is ``reccodec/<codec>``; the header, height, width, fields, point_step,
row_step and is_dense of the original message are kept. :func:`decompress_bag_to_bag` turns
such messages back into PointCloud2 (x, y, z, intensity, ring). Every other message is copied
as its raw serialised bytes, at its record time, on a connection with the source's message
type, definition, hash and QoS (ROS 2) or callerid and latching (ROS 1). The output is written
to a temporary name and renamed on success (:class:`~reccodec.formats.bag.BagWriter`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

from reccodec.errors import FormatError, one_line

from .bag import PC2_TYPE, BagWriter, typestore
from .pointcloud2 import pack_pointcloud2, parse_pointcloud2

__all__ = ["COMPRESSED_TYPE", "COMPRESSED_MSG", "FORMAT_PREFIX", "compressed_typestore", "ConvertReport",
           "compress_bag_to_bag", "decompress_bag_to_bag", "check_bag_pair"]

COMPRESSED_TYPE = "point_cloud_interfaces/msg/CompressedPointCloud2"
#: The message definition of point_cloud_interfaces/msg/CompressedPointCloud2.
COMPRESSED_MSG = """\
std_msgs/Header header
uint32 height
uint32 width
sensor_msgs/PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] compressed_data
bool is_dense
string format
"""
#: ``format`` of our messages: ``reccodec/points``, ``reccodec/range``, ...
FORMAT_PREFIX = "reccodec/"


@lru_cache(maxsize=2)
def compressed_typestore(ros1: bool):
    """The stock store (ROS 1 Noetic or ROS 2 Humble) with CompressedPointCloud2 registered."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if COMPRESSED_TYPE not in ts.types:
        ts.register(get_types_from_msg(COMPRESSED_MSG, COMPRESSED_TYPE))
    return ts


def _ros1_path(path: str) -> bool:
    return os.path.splitext(os.fspath(path).rstrip("/"))[1].lower() == ".bag"


def check_bag_pair(src: str, dst: str) -> None:
    """Bag to bag keeps the ROS version: .bag to .bag, ROS 2 (.mcap, .db3, directory) to .mcap or .db3."""
    if os.path.abspath(src) == os.path.abspath(dst):
        raise FormatError(f"{dst}: would overwrite the bag")
    if _ros1_path(src) != _ros1_path(dst):
        raise FormatError(f"{dst}: bag to bag keeps the ROS version: a ROS 1 .bag gives a .bag, "
                          "a ROS 2 bag (.mcap, .db3) gives a .mcap or .db3")


@dataclass
class ConvertReport:
    """What a conversion did."""

    topics: list[str] = field(default_factory=list)  # the converted topics
    converted: int = 0  # messages turned into the other type
    copied: int = 0  # messages copied as they were
    bytes_in: int = 0  # serialised bytes of the converted messages, before
    bytes_out: int = 0  # and after
    codecs: set = field(default_factory=set)


def _open(path: str):
    from rosbags.highlevel import AnyReader

    p = Path(path)
    if not p.exists():
        raise FormatError(f"{path}: no such file")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise FormatError(f"{path}: not a ROS 2 bag directory (no metadata.yaml)")
    ros1 = _ros1_path(path)
    try:
        r = AnyReader([p], default_typestore=typestore(ros1))
        r.open()
    except Exception as exc:
        raise FormatError(f"{path}: not a readable bag ({one_line(exc, joined=True, limit=200)})") from None
    return r, ros1


def _choose(path: str, reader, msgtype: str, topic: str | None, what: str) -> list[str]:
    types = {name: (info.msgtype or "?") for name, info in reader.topics.items()}
    match = sorted(t for t, ty in types.items() if ty == msgtype)
    if topic is not None:
        if topic not in types:
            raise FormatError(f"{path}: no topic {topic} ({what} topics: {', '.join(match) or 'none'})")
        if types[topic] != msgtype:
            raise FormatError(f"{path}: topic {topic} carries {types[topic]}, not {msgtype}")
        return [topic]
    if not match:
        listed = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"
        raise FormatError(f"{path}: no {msgtype} topic (topics: {listed})")
    return match


def _copy_bag(path: str, output: str, force: bool, msgtype: str, new_type: str, topic: str | None, what: str,
              convert: Callable, progress: Callable | None = None) -> ConvertReport:
    """Copy ``path`` to ``output``; messages of ``msgtype`` on the chosen topics go through
    ``convert(topic, index, deserialised message, raw) -> new raw bytes or None (copy as is)``."""
    check_bag_pair(path, output)
    reader, ros1 = _open(path)
    rep = ConvertReport()
    try:
        rep.topics = _choose(path, reader, msgtype, topic, what)
        chosen = set(rep.topics)
        cts = compressed_typestore(ros1)
        with BagWriter(output, force=force) as w:
            if w.ros1 != ros1:  # a bag directory output never reaches here (suffix checked)
                raise FormatError(f"{output}: bag to bag keeps the ROS version")
            out_conns: dict[int, object] = {}  # source connection id -> output connection
            keyed: dict[tuple, object] = {}
            for c in reader.connections:
                convert_it = c.topic in chosen and c.msgtype == msgtype
                if convert_it:
                    key = (c.topic, new_type)
                    if key not in keyed:
                        ext = c.ext
                        keyed[key] = w.connection(c.topic, new_type, typestore=cts, ext=ext)
                else:
                    key = (c.topic, c.msgtype, repr(c.ext))
                    if key not in keyed:
                        msgdef = c.msgdef.data if c.msgdef is not None else None
                        keyed[key] = w.connection(c.topic, c.msgtype, typestore=reader.typestore,
                                                  msgdef=msgdef or None, digest=c.digest or None, ext=c.ext)
                out_conns[c.id] = keyed[key]
            counts: dict[str, int] = {}
            it = reader.messages()
            n = 0
            while True:
                try:
                    conn, log_ns, raw = next(it)
                except StopIteration:
                    break
                except Exception as exc:
                    raise FormatError(f"{path}: corrupt bag after {n} messages ({one_line(exc, joined=True, limit=200)})") from None
                n += 1
                raw = bytes(raw)
                if conn.topic in chosen and conn.msgtype == msgtype:
                    i = counts.get(conn.topic, 0)
                    counts[conn.topic] = i + 1
                    try:
                        msg = (cts.deserialize_ros1(raw, msgtype) if ros1 else cts.deserialize_cdr(raw, msgtype))
                    except Exception as exc:
                        raise FormatError(f"{path}: message {i} on {conn.topic}: cannot deserialise {msgtype} "
                                          f"({one_line(exc, joined=True, limit=200)})") from None
                    new = convert(conn.topic, i, msg, raw)
                    if new is not None:
                        w.write_raw(out_conns[conn.id], log_ns, new)
                        rep.converted += 1
                        rep.bytes_in += len(raw)
                        rep.bytes_out += len(new)
                        if progress is not None:
                            progress(rep.converted)
                        continue
                    raise FormatError(f"{path}: message {i} on {conn.topic} cannot be converted")
                w.write_raw(out_conns[conn.id], log_ns, raw)
                rep.copied += 1
    finally:
        try:
            reader.close()
        except Exception:
            pass
    return rep


def compress_bag_to_bag(path: str, output: str, options=None, *, topic: str | None = None, force: bool = False,
                        progress: Callable | None = None) -> ConvertReport:
    """Write ``output``: ``path`` with its PointCloud2 messages (all topics, or ``topic``) as
    CompressedPointCloud2 carrying one `.rec` frame each; every other message copied as it is."""
    from reccodec.api import CompressOptions
    from reccodec.api.stream import Encoder
    from reccodec.cloud import Cloud

    opts = options if isinstance(options, CompressOptions) else CompressOptions.build(options)
    encoders: dict[str, Encoder] = {}
    ros1 = _ros1_path(path)
    ts = compressed_typestore(ros1)
    rep_codecs: set = set()

    def convert(topic_name: str, i: int, msg, raw: bytes) -> bytes:
        try:
            pc = parse_pointcloud2(msg)
        except FormatError as exc:
            raise FormatError(f"{path}: message {i} on {topic_name}: {exc}") from None
        enc = encoders.setdefault(topic_name, Encoder(opts))
        data, info = enc.compress(Cloud(pc.xyz, pc.intensity, pc.attrs), return_info=True)
        codec = str(info.header.get("codec") or "points")
        rep_codecs.add(codec)
        out = ts.types[COMPRESSED_TYPE](
            header=msg.header, height=int(msg.height), width=int(msg.width), fields=list(msg.fields),
            is_bigendian=bool(msg.is_bigendian), point_step=int(msg.point_step), row_step=int(msg.row_step),
            compressed_data=_u8(data), is_dense=bool(msg.is_dense), format=FORMAT_PREFIX + codec)
        return bytes(ts.serialize_ros1(out, COMPRESSED_TYPE) if ros1 else ts.serialize_cdr(out, COMPRESSED_TYPE))

    rep = _copy_bag(path, output, force, PC2_TYPE, COMPRESSED_TYPE, topic, "PointCloud2", convert, progress)
    rep.codecs = rep_codecs
    return rep


def decompress_bag_to_bag(path: str, output: str, *, topic: str | None = None, force: bool = False,
                          progress: Callable | None = None) -> ConvertReport:
    """Write ``output``: ``path`` with its CompressedPointCloud2 messages in our format back as
    PointCloud2 (x, y, z, intensity, ring where the codec keeps it); every other message copied."""
    import numpy as np

    from reccodec.api import decompress
    from reccodec.errors import RecError, one_line

    ros1 = _ros1_path(path)
    ts = compressed_typestore(ros1)
    T = ts.types
    rep = ConvertReport()

    def convert(topic_name: str, i: int, msg, raw: bytes) -> bytes:
        fmt = str(msg.format)
        if not fmt.startswith(FORMAT_PREFIX):
            raise FormatError(f"{path}: message {i} on {topic_name} is compressed as {fmt!r}, not by reccodec")
        try:
            cloud = decompress(bytes(np.asarray(msg.compressed_data, dtype=np.uint8).tobytes()))
        except RecError as exc:
            raise FormatError(f"{path}: message {i} on {topic_name}: {one_line(exc)}") from None
        inten = cloud.intensity
        if inten is None:
            inten = np.zeros(len(cloud), np.float32)
        fields, step, data = pack_pointcloud2(cloud.xyz, inten, cloud.attrs.get("ring"))
        n = data.shape[0] // step if step else 0
        pf = T["sensor_msgs/msg/PointField"]
        out = T[PC2_TYPE](header=msg.header, height=1, width=n,
                          fields=[pf(name=a, offset=o, datatype=d, count=c) for a, o, d, c in fields],
                          is_bigendian=False, point_step=step, row_step=step * n, data=data, is_dense=True)
        return bytes(ts.serialize_ros1(out, PC2_TYPE) if ros1 else ts.serialize_cdr(out, PC2_TYPE))

    rep = _copy_bag(path, output, force, COMPRESSED_TYPE, PC2_TYPE, topic, "CompressedPointCloud2", convert,
                    progress)
    return rep


def _u8(data: bytes):
    import numpy as np

    return np.frombuffer(data, dtype=np.uint8)
