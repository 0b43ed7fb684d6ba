"""PCL ``.pcd`` v0.5-0.7: DATA ascii, binary and binary_compressed (LZF)."""

from __future__ import annotations

import struct

import numpy as np

from reccodec.errors import FormatError

from . import lzf
from .cloud import PointCloud
from .registry import RING_NAMES, header_lines, pick_field, register_format

_KEYS = {"VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA"}
_TYPES = {("F", 2): "<f2", ("F", 4): "<f4", ("F", 8): "<f8"}
for _s in (1, 2, 4, 8):
    _TYPES[("I", _s)] = f"<i{_s}"
    _TYPES[("U", _s)] = f"<u{_s}"
_MAX_HEADER_LINES = 1000


def _ints(path, key, vals, n=None):
    try:
        out = [int(v) for v in vals]
    except ValueError:
        raise FormatError(f"{path}: bad PCD {key} line {' '.join(vals)!r}") from None
    if (n is not None and len(out) != n) or any(v < 0 for v in out):
        raise FormatError(f"{path}: bad PCD {key} line {' '.join(vals)!r}")
    return out


def _parse_header(buf: bytes, path: str):
    """Returns (fields, dtypes, counts, n_points, data_kind, data_offset)."""
    hdr: dict[str, list[str]] = {}
    pos = 0
    lines = header_lines(buf, 0, max_lines=_MAX_HEADER_LINES, truncated=f"{path}: truncated PCD header (no DATA line)",
                         too_long=f"{path}: PCD header too long (no DATA line)",
                         non_ascii=f"{path}: not a PCD file (non-ASCII header)", skip=lambda w: w[0].startswith("#"))
    for line, parts, pos in lines:
        key = parts[0].upper()
        if key not in _KEYS:
            raise FormatError(f"{path}: not a PCD file (unexpected header line {line[:40]!r})")
        hdr["FIELDS" if key == "COLUMNS" else key] = parts[1:]
        if key == "DATA":
            break

    fields = hdr.get("FIELDS")
    if not fields:
        raise FormatError(f"{path}: PCD header has no FIELDS line")
    nf = len(fields)
    if "SIZE" not in hdr:
        raise FormatError(f"{path}: PCD header has no SIZE line")
    sizes = _ints(path, "SIZE", hdr["SIZE"], nf)
    types = [t.upper() for t in hdr.get("TYPE", ["F"] * nf)]
    if len(types) != nf:
        raise FormatError(f"{path}: PCD TYPE line has {len(types)} entries for {nf} fields")
    counts = _ints(path, "COUNT", hdr["COUNT"], nf) if "COUNT" in hdr else [1] * nf
    dtypes = []
    for f, t, s in zip(fields, types, sizes):
        if (t, s) not in _TYPES:
            raise FormatError(f"{path}: PCD field {f!r} has unsupported TYPE {t} SIZE {s}")
        dtypes.append(np.dtype(_TYPES[(t, s)]))

    width = _ints(path, "WIDTH", hdr["WIDTH"], 1)[0] if "WIDTH" in hdr else None
    height = _ints(path, "HEIGHT", hdr["HEIGHT"], 1)[0] if "HEIGHT" in hdr else 1
    points = _ints(path, "POINTS", hdr["POINTS"], 1)[0] if "POINTS" in hdr else None
    if points is None:
        if width is None:
            raise FormatError(f"{path}: PCD header has neither POINTS nor WIDTH")
        points = width * height
    elif width is not None and width * height != points:
        raise FormatError(f"{path}: PCD WIDTH*HEIGHT = {width}*{height} does not match POINTS {points}")
    if "VIEWPOINT" in hdr:
        try:
            vp = [float(v) for v in hdr["VIEWPOINT"]]
        except ValueError:
            vp = []
        if len(vp) != 7:
            raise FormatError(f"{path}: bad PCD VIEWPOINT line (needs 7 numbers)")
    data = hdr.get("DATA", [])
    if len(data) != 1 or data[0].lower() not in ("ascii", "binary", "binary_compressed"):
        raise FormatError(f"{path}: unsupported PCD DATA {' '.join(data)!r}")
    return fields, dtypes, counts, points, data[0].lower(), pos


_PAD = b"\r\n\t \x00"


def _check_extra(path, n, point_size, tail):
    """Refuse bytes after the declared points: they are points the header does not count (a line
    break or padding shorter than one point is no data and passes)."""
    if point_size == 0 or not tail or (len(tail) < point_size and not tail.strip(_PAD)):
        return
    m, rest = divmod(len(tail), point_size)
    if rest == 0:
        raise FormatError(f"{path}: header declares {n} points but the data holds {n + m}; "
                          f"refusing rather than dropping {m}")
    raise FormatError(f"{path}: header declares {n} points ({n * point_size} bytes) but {n * point_size + len(tail)} "
                      f"bytes of data follow the header; refusing rather than dropping {len(tail)} bytes")


def _columns(path, fields, counts):
    """Indices of x, y, z and the optional intensity and ring fields."""
    idx = []
    for name in ("x", "y", "z"):
        f = pick_field(fields, (name,))
        if f is None:
            raise FormatError(f"{path}: PCD has no {name!r} field (fields: {' '.join(fields)})")
        idx.append(fields.index(f))
    f = pick_field(fields)
    idx.append(fields.index(f) if f is not None else None)
    f = pick_field(fields, RING_NAMES)
    idx.append(fields.index(f) if f is not None and counts[fields.index(f)] == 1 else None)
    for k in idx:
        if k is not None and counts[k] != 1:
            raise FormatError(f"{path}: PCD field {fields[k]!r} has COUNT {counts[k]}, expected 1")
    return idx


def _struct_dtype(dtypes, counts):
    return np.dtype(
        [(f"f{k}", dt, (c,)) if c != 1 else (f"f{k}", dt) for k, (dt, c) in enumerate(zip(dtypes, counts))]
    )


def _read_pcd(path: str) -> PointCloud:
    with open(path, "rb") as fh:
        buf = fh.read()
    fields, dtypes, counts, n, kind, off = _parse_header(buf, path)
    cols = _columns(path, fields, counts)
    point_size = sum(dt.itemsize * c for dt, c in zip(dtypes, counts))

    if kind == "binary":
        need = n * point_size
        if len(buf) - off < need:
            raise FormatError(f"{path}: truncated PCD data ({len(buf) - off} of {need} bytes for {n} points)")
        _check_extra(path, n, point_size, buf[off + need :])
        arr = np.frombuffer(buf, dtype=_struct_dtype(dtypes, counts), count=n, offset=off)
        get = lambda k: arr[f"f{k}"]  # noqa: E731
    elif kind == "binary_compressed":
        if len(buf) - off < 8:
            raise FormatError(f"{path}: truncated PCD binary_compressed data (no size header)")
        csize, usize = struct.unpack_from("<II", buf, off)
        if usize > n * point_size and point_size and usize % point_size == 0:
            raise FormatError(f"{path}: header declares {n} points but the data holds {usize // point_size}; "
                              f"refusing rather than dropping {usize // point_size - n}")
        if usize != n * point_size:
            raise FormatError(
                f"{path}: PCD binary_compressed holds {usize} bytes, expected {n * point_size} for {n} points"
            )
        if len(buf) - off - 8 < csize:
            raise FormatError(f"{path}: truncated PCD binary_compressed data ({len(buf) - off - 8} of {csize} bytes)")
        tail = buf[off + 8 + csize :]
        if tail.strip(_PAD):
            raise FormatError(f"{path}: {len(tail)} bytes follow the {csize} bytes of PCD binary_compressed data "
                              f"for the {n} points the header declares; refusing (they may hold more points)")
        try:
            raw = lzf.decompress(buf[off + 8 : off + 8 + csize], usize) if usize else b""
        except lzf.LZFError as e:
            raise FormatError(f"{path}: corrupt PCD binary_compressed data ({e})") from None
        starts = np.cumsum([0] + [dt.itemsize * c * n for dt, c in zip(dtypes, counts)]).tolist()
        get = lambda k: np.frombuffer(raw, dtype=dtypes[k], count=n, offset=starts[k])  # noqa: E731
    else:
        try:
            text = buf[off:].decode("ascii")
        except UnicodeDecodeError:
            raise FormatError(f"{path}: PCD ascii data is not ASCII text") from None
        tokens = text.split()
        width = sum(counts)
        if len(tokens) > n * width and width and len(tokens) % width == 0:
            raise FormatError(f"{path}: header declares {n} points but the data holds {len(tokens) // width}; "
                              f"refusing rather than dropping {len(tokens) // width - n}")
        if len(tokens) != n * width:
            raise FormatError(
                f"{path}: PCD ascii data has {len(tokens)} values, expected {n} points x {width} = {n * width}"
            )
        try:
            vals = np.array(tokens, dtype=np.float64).reshape(n, width)
        except ValueError:
            raise FormatError(f"{path}: PCD ascii data has a non-numeric value") from None
        starts = np.cumsum([0] + counts).tolist()
        get = lambda k: vals[:, starts[k]]  # noqa: E731

    xyz = np.empty((n, 3), dtype=np.float32)
    for j in range(3):
        xyz[:, j] = get(cols[j])
    inten = np.array(get(cols[3]), dtype=np.float32) if cols[3] is not None else None
    attrs = {"ring": np.array(get(cols[4]))} if cols[4] is not None else {}
    used = {k for k in cols if k is not None}
    return PointCloud(xyz, inten, attrs, ignored=tuple(f for k, f in enumerate(fields) if k not in used and f != "_"))


def _header(cloud: PointCloud, data: str) -> bytes:
    n = len(cloud)
    has_i = cloud.intensity is not None
    nf = 4 if has_i else 3
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS x y z" + (" intensity" if has_i else ""),
        "SIZE" + " 4" * nf,
        "TYPE" + " F" * nf,
        "COUNT" + " 1" * nf,
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        f"DATA {data}",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def _columns_f32(cloud: PointCloud) -> np.ndarray:
    cols = [cloud.xyz] if cloud.intensity is None else [cloud.xyz, cloud.intensity[:, None]]
    return np.ascontiguousarray(np.concatenate(cols, axis=1), dtype="<f4")


@register_format("pcd", suffixes=(".pcd",), options={"pcd_data": ("binary", "ascii", "binary_compressed")})
class Pcd:
    """PCD reader/writer; write option ``pcd_data`` (default ``binary``)."""

    def read(self, path: str) -> PointCloud:
        return _read_pcd(path)

    def write(self, f, cloud: PointCloud, path: str, pcd_data: str = "binary") -> None:
        a = _columns_f32(cloud)
        f.write(_header(cloud, pcd_data))
        if pcd_data == "binary":
            f.write(a.tobytes())
        elif pcd_data == "binary_compressed":
            raw = np.ascontiguousarray(a.T).tobytes()  # PCL stores fields one after another
            comp = lzf.compress(raw) if raw else b""
            f.write(struct.pack("<II", len(comp), len(raw)))
            f.write(comp)
        else:
            if len(a):
                line = " ".join(["%.9g"] * a.shape[1]) + "\n"
                f.write(((line * len(a)) % tuple(a.ravel().tolist())).encode("ascii"))
