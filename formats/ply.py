"""Stanford ``.ply``: vertex x, y, z (+ intensity); ascii and binary (little or big endian)."""

from __future__ import annotations

import numpy as np

from reccodec.errors import FormatError

from .cloud import PointCloud
from .registry import RING_NAMES, header_lines, pick_field, register_format

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_ENDIAN = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}
_MAX_HEADER_LINES = 10000


def _parse_header(buf: bytes, path: str):
    """Returns (format, elements, data_offset); elements are (name, count, props)."""
    if not (buf.startswith(b"ply\n") or buf.startswith(b"ply\r\n")):
        raise FormatError(f"{path}: not a PLY file (missing 'ply' magic)")
    pos = buf.find(b"\n") + 1
    fmt = None
    elements: list[tuple[str, int, list]] = []
    lines = header_lines(buf, pos, max_lines=_MAX_HEADER_LINES, truncated=f"{path}: truncated PLY header (no end_header)",
                         too_long=f"{path}: PLY header too long (no end_header)", non_ascii=f"{path}: non-ASCII PLY header",
                         skip=lambda w: w[0] in ("comment", "obj_info"))
    for _line, parts, pos in lines:
        key = parts[0]
        if key == "end_header":
            break
        if key == "format":
            if len(parts) != 3 or parts[1] not in _ENDIAN:
                raise FormatError(f"{path}: unsupported PLY format line {' '.join(parts)!r}")
            fmt = parts[1]
        elif key == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise FormatError(f"{path}: bad PLY element line {' '.join(parts)!r}")
            elements.append((parts[1], int(parts[2]), []))
        elif key == "property":
            if not elements:
                raise FormatError(f"{path}: PLY property before any element")
            if len(parts) == 3 and parts[1] in _TYPES:
                elements[-1][2].append((parts[2], _TYPES[parts[1]]))
            elif len(parts) == 5 and parts[1] == "list" and parts[2] in _TYPES and parts[3] in _TYPES:
                elements[-1][2].append((parts[4], None))
            else:
                raise FormatError(f"{path}: bad PLY property line {' '.join(parts)!r}")
        else:
            raise FormatError(f"{path}: unexpected PLY header line {' '.join(parts)[:40]!r}")
    if fmt is None:
        raise FormatError(f"{path}: PLY header has no format line")
    return fmt, elements, pos


_PAD = b"\r\n\t \x00"


def _check_extra(path, n, vsize, after, tail):
    """Refuse bytes past the declared elements: they are vertices the header does not count (a
    line break or padding shorter than one vertex is no data and passes). Elements after the
    vertices with list properties have no fixed size, so the check stops there."""
    if any(dt is None for _, _, props in after for _, dt in props):
        return
    rest = sum(count * sum(np.dtype(dt).itemsize for _, dt in props) for _, count, props in after)
    extra = len(tail) - rest
    if vsize == 0 or extra <= 0 or (extra < vsize and not tail[rest:].strip(_PAD)):
        return
    if after:
        raise FormatError(f"{path}: {extra} bytes follow the {n} points and the other elements the header "
                          "declares; refusing rather than dropping them")
    m, part = divmod(extra, vsize)
    if part == 0:
        raise FormatError(f"{path}: header declares {n} points but the data holds {n + m}; "
                          f"refusing rather than dropping {m}")
    raise FormatError(f"{path}: header declares {n} points ({n * vsize} bytes) but {n * vsize + extra} bytes of "
                      f"data follow the header; refusing rather than dropping {extra} bytes")


def _read_ply(path: str) -> PointCloud:
    with open(path, "rb") as fh:
        buf = fh.read()
    fmt, elements, off = _parse_header(buf, path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise FormatError(f"{path}: PLY has no vertex element")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    if any(dt is None for _, dt in props):
        raise FormatError(f"{path}: PLY vertex element with list properties is not supported")
    pnames = [p for p, _ in props]
    if len(set(pnames)) != len(pnames):
        raise FormatError(f"{path}: PLY vertex element has duplicate property names")
    cols = []
    for c in ("x", "y", "z"):
        f = pick_field(pnames, (c,))
        if f is None:
            raise FormatError(f"{path}: PLY vertex has no {c!r} property")
        cols.append(f)
    icol = pick_field(pnames)
    rcol = pick_field(pnames, RING_NAMES)

    if fmt == "ascii":
        try:
            text = buf[off:].decode("ascii")
        except UnicodeDecodeError:
            raise FormatError(f"{path}: PLY ascii data is not ASCII text") from None
        skip = sum(e[1] for e in elements[:vi])
        lines = [ln for ln in text.splitlines() if ln.strip()]
        declared = sum(e[1] for e in elements)
        if len(lines) > declared:
            more = len(lines) - declared
            if vi == len(elements) - 1:
                raise FormatError(f"{path}: header declares {n} points but the data holds {n + more}; "
                                  f"refusing rather than dropping {more}")
            raise FormatError(f"{path}: header declares {declared} element lines ({n} points) but the data holds "
                              f"{len(lines)}; refusing rather than dropping {more} lines")
        lines = lines[skip : skip + n]
        tokens = " ".join(lines).split()
        if len(lines) != n or len(tokens) != n * len(props):
            raise FormatError(
                f"{path}: truncated PLY ascii data ({len(lines)} of {n} vertex lines, "
                f"{len(tokens)} of {n * len(props)} values)"
            )
        try:
            vals = np.array(tokens, dtype=np.float64).reshape(n, len(props))
        except ValueError:
            raise FormatError(f"{path}: PLY ascii data has a non-numeric value") from None
        get = lambda name: vals[:, pnames.index(name)]  # noqa: E731
    else:
        e = _ENDIAN[fmt]
        for name, count, eprops in elements[:vi]:
            if any(dt is None for _, dt in eprops):
                raise FormatError(f"{path}: PLY element {name!r} with list properties before vertex is not supported")
            off += count * sum(np.dtype(dt).itemsize for _, dt in eprops)
        dt = np.dtype([(f"p{k}", e + t) for k, (_, t) in enumerate(props)])
        need = n * dt.itemsize
        if len(buf) - off < need:
            raise FormatError(f"{path}: truncated PLY data ({max(len(buf) - off, 0)} of {need} bytes for {n} vertices)")
        _check_extra(path, n, dt.itemsize, elements[vi + 1 :], buf[off + need :])
        arr = np.frombuffer(buf, dtype=dt, count=n, offset=off)
        get = lambda name: arr[f"p{pnames.index(name)}"]  # noqa: E731

    xyz = np.empty((n, 3), dtype=np.float32)
    for j, c in enumerate(cols):
        xyz[:, j] = get(c)
    inten = np.array(get(icol), dtype=np.float32) if icol is not None else None
    attrs = {"ring": np.array(get(rcol))} if rcol is not None else {}
    used = set(cols) | {icol, rcol}
    return PointCloud(xyz, inten, attrs, ignored=tuple(p for p in pnames if p not in used))


@register_format("ply", suffixes=(".ply",), options={"ply_format": ("binary_little_endian", "binary", "ascii")})
class Ply:
    """PLY reader/writer; write option ``ply_format`` (default ``binary_little_endian``)."""

    def read(self, path: str) -> PointCloud:
        return _read_ply(path)

    def write(self, f, cloud: PointCloud, path: str, ply_format: str = "binary_little_endian") -> None:
        fmt = "binary_little_endian" if ply_format == "binary" else ply_format
        has_i = cloud.intensity is not None
        props = ["x", "y", "z"] + (["intensity"] if has_i else [])
        head = ["ply", f"format {fmt} 1.0", "comment reccodec", f"element vertex {len(cloud)}"]
        head += [f"property float {p}" for p in props] + ["end_header"]
        f.write(("\n".join(head) + "\n").encode("ascii"))
        cols = [cloud.xyz] if not has_i else [cloud.xyz, cloud.intensity[:, None]]
        a = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype="<f4")
        if fmt == "ascii":
            if len(a):
                line = " ".join(["%.9g"] * a.shape[1]) + "\n"
                f.write(((line * len(a)) % tuple(a.ravel().tolist())).encode("ascii"))
        else:
            f.write(a.tobytes())
