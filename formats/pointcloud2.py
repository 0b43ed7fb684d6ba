"""``sensor_msgs/PointCloud2`` <-> numpy arrays, vectorised.

Reading builds one numpy structured dtype from the message's fields (any order, datatypes
INT8..FLOAT64, ``count`` > 1, padding inside ``point_step``, byte order from
``is_bigendian``) and views ``data`` through it with strides ``(row_step, point_step)``, so
organised clouds (height > 1) with padded rows are read without a Python loop. Points whose
x, y or z is not finite (the NaN padding of organised clouds) are dropped and counted.

Messages are duck-typed: anything with the PointCloud2 attributes (a rosbags message, or a
SimpleNamespace in tests) works.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from reccodec.errors import FormatError
from reccodec.numeric import finite_rows

__all__ = ["DATATYPES", "PC2Cloud", "cloud_dtype", "parse_pointcloud2", "pack_pointcloud2",
           "ATTR_FIELDS", "stamp_ns", "split_stamp"]

#: PointField datatype constants -> numpy base type codes.
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
NO_RING = 0xFFFF

INTENSITY_FIELDS = ("intensity", "reflectance", "reflectivity", "i")
#: Per-point fields passed to the codec as cloud attributes, under these names.
ATTR_FIELDS = ("ring", "t", "time", "timestamp", "offset_time")


@dataclass
class PC2Cloud:
    """One parsed message: finite points (row-major over an organised cloud) and their fields."""

    xyz: np.ndarray  # (N,3) float32
    intensity: np.ndarray | None  # (N,) float32
    attrs: dict = field(default_factory=dict)  # name -> (N,) array in its own dtype
    stamp_ns: int = 0
    frame_id: str = ""
    height: int = 1
    width: int = 0
    nonfinite: int = 0  # points dropped for a non-finite x/y/z (organised padding)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def stamp_ns(stamp) -> int:
    """``builtin_interfaces/Time`` (sec, nanosec) as exact integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def split_stamp(ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> (sec, nanosec) with 0 <= nanosec < 1e9."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return sec, nsec


def cloud_dtype(fields, point_step: int, bigendian: bool) -> np.dtype:
    """Structured dtype of one point: the known fields at their offsets, itemsize ``point_step``.

    Fields with an unknown datatype are left out (their bytes are padding to us); a repeated
    name keeps its first field. A field reaching past ``point_step`` is an error.
    """
    order = ">" if bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        name, off, dt, count = str(f.name), int(f.offset), int(f.datatype), int(f.count)
        base = DATATYPES.get(dt)
        if base is None or name in names or not name:
            continue
        count = max(count, 1)
        size = int(base[1]) * count
        if off < 0 or off + size > point_step:
            raise FormatError(f"PointCloud2 field {name!r} (offset {off}, {size} bytes) lies outside point_step {point_step}")
        names.append(name)
        formats.append(np.dtype(order + base) if count == 1 else np.dtype((order + base, (count,))))
        offsets.append(off)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)})


def _records(msg) -> np.ndarray:
    """The message's points as a (height, width) structured array (a view when possible)."""
    h, w = int(msg.height), int(msg.width)
    step, row = int(msg.point_step), int(msg.row_step)
    if h < 0 or w < 0:
        raise FormatError("PointCloud2 with negative size")
    dt = cloud_dtype(msg.fields, step, bool(msg.is_bigendian))
    if h * w == 0:
        return np.zeros((h, w), dtype=dt)
    if step <= 0:
        raise FormatError("PointCloud2 with point_step 0")
    if row < w * step:
        raise FormatError(f"PointCloud2 row_step {row} is smaller than width x point_step ({w} x {step})")
    data = msg.data
    buf = data if isinstance(data, (bytes, bytearray, memoryview)) else np.ascontiguousarray(data, dtype=np.uint8)
    need = (h - 1) * row + w * step
    nbytes = buf.nbytes if hasattr(buf, "nbytes") else len(buf)
    if nbytes < need:
        raise FormatError(f"PointCloud2 data holds {nbytes} bytes, needs {need} for {h} x {w} points")
    return np.ndarray((h, w), dtype=dt, buffer=buf, offset=0, strides=(row, step))


def _column(rec: np.ndarray, name: str) -> np.ndarray:
    col = rec[name]
    return col[..., 0] if col.ndim > rec.ndim else col  # count > 1: the first element


def parse_pointcloud2(msg) -> PC2Cloud:
    """Parse a PointCloud2 message into finite float32 points, intensity and attributes."""
    rec = _records(msg)
    names = rec.dtype.names or ()
    missing = [a for a in "xyz" if a not in names]
    if missing:
        raise FormatError(f"PointCloud2 has no {'/'.join(missing)} field (fields: {', '.join(names) or 'none'})")
    flat = rec.reshape(-1)
    xyz = np.empty((flat.shape[0], 3), dtype=np.float32)
    for j, a in enumerate("xyz"):
        xyz[:, j] = _column(flat, a)
    finite = finite_rows(xyz)
    dropped = int(flat.shape[0] - np.count_nonzero(finite))
    keep = slice(None) if not dropped else finite
    lower = {n.lower(): n for n in reversed(names)}
    inten_name = next((lower[c] for c in INTENSITY_FIELDS if c in lower), None)
    intensity = None
    if inten_name is not None:
        intensity = np.ascontiguousarray(_column(flat, inten_name)[keep], dtype=np.float32)
    attrs = {}
    for a in ATTR_FIELDS:
        if a in lower:
            col = _column(flat, lower[a])[keep]
            attrs[a] = np.ascontiguousarray(col, dtype=col.dtype.newbyteorder("="))
    header = getattr(msg, "header", None)
    stamp = stamp_ns(header.stamp) if header is not None else 0
    frame_id = str(header.frame_id) if header is not None else ""
    return PC2Cloud(np.ascontiguousarray(xyz[keep]), intensity, attrs, stamp, frame_id,
                    int(msg.height), int(msg.width), dropped)


def pack_pointcloud2(xyz, intensity=None, ring=None) -> tuple[list[tuple[str, int, int, int]], int, np.ndarray]:
    """Point bytes for an unorganised little-endian cloud: (fields as (name, offset, datatype,
    count), point_step, data as uint8). x, y, z, intensity are FLOAT32; ring is UINT16, with
    :data:`NO_RING` (65535) for points without one (a negative ring, e.g. a codec's fallback)."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    n = xyz.shape[0]
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]
    step = 12
    if intensity is not None:
        fields.append(("intensity", 12, FLOAT32, 1))
        step = 16
    if ring is not None:
        fields.append(("ring", step, UINT16, 1))
        step += 4  # ring plus 2 bytes padding keeps points 4-byte aligned
    dt = np.dtype({"names": [f[0] for f in fields], "formats": ["<f4"] * (len(fields) - (ring is not None))
                   + (["<u2"] if ring is not None else []), "offsets": [f[1] for f in fields], "itemsize": step})
    out = np.zeros(n, dtype=dt)
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if intensity is not None:
        out["intensity"] = np.asarray(intensity, dtype=np.float32).reshape(n)
    if ring is not None:
        r = np.asarray(ring).reshape(n).astype(np.int64)
        if r.size and r.max() > 0xFFFF:
            raise FormatError("ring values do not fit UINT16")
        out["ring"] = np.where(r < 0, NO_RING, r).astype(np.uint16)
    return fields, step, out.view(np.uint8).reshape(-1)
