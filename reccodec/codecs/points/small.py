"""The ``points`` small stream: a cloud of a few distinct cells, coded as those cells.

A single point, a handful of points, or many copies of one point cost the general payload
(:mod:`.payload`) about 150 bytes of fixed fields. Here the points sit on one cubic grid of
step ``s`` (cell diagonal within the bound, as the fallback grid): the sorted distinct cells as
zigzag varint deltas, their counts when points repeat, and the intensity as float32 bit
patterns, one value when all are equal. Byte layout: docs/FORMAT.md ("Small stream").
"""

from __future__ import annotations

import struct

import numpy as np

from ..varint import read_varint, read_varints, write_varint, write_varints
from .coder import unzigzag, zigzag

MAGIC = b"RPS"
F_INTENSITY, F_COUNTS, F_CONSTANT = 1, 2, 4
F_RESERVED = 0xF8
MAX_CELLS = 256  # distinct cells at most, for writer and reader
MAX_POINTS = 1 << 26
K_LIMIT = 1 << 52  # |cell index|: k·s is exact in f64
MARGIN = 0.98
F32_MAX = float(np.finfo(np.float32).max)


class SmallError(ValueError):
    """A small stream that is truncated, has reserved flags set or counts out of range."""


def step(e: float) -> float:
    """The largest float32 s with s·√3/2 ≤ MARGIN·e: the cell's half-diagonal within the bound."""
    b = 2 * MARGIN * e / np.sqrt(3)
    s = np.float32(b)
    if float(s) > b:
        s = np.nextafter(s, np.float32(0))
    return float(s)


def candidate(xyz: np.ndarray) -> bool:
    """Whether a cloud is worth the small stream: few points, or every point the same."""
    n = len(xyz)
    if n <= MAX_CELLS:
        return True
    return bool((xyz[:8] == xyz[0]).all() and (xyz == xyz[0]).all())


def encode(xyz: np.ndarray, intensity: np.ndarray | None, max_error: float) -> bytes | None:
    """The small stream of float32 points ``xyz`` (N×3) within ``max_error``; None when the
    cloud has more than MAX_CELLS distinct cells or a cell's float32 centre misses the bound
    (coordinates far from the origin)."""
    p = np.ascontiguousarray(xyz, dtype=np.float32)
    n = len(p)
    if n > MAX_POINTS:
        return None
    s = step(max_error)
    x = p.astype(np.float64)
    k = np.round(x / s)
    if n and np.abs(k).max() >= K_LIMIT:
        return None
    k = k.astype(np.int64)
    if n and np.sqrt(((decode_cells(k, s) - x) ** 2).sum(axis=1)).max() > max_error:
        return None
    cells, inv, counts = np.unique(k, axis=0, return_inverse=True, return_counts=True)
    if len(cells) > MAX_CELLS:
        return None
    flags = 0
    tail = b""
    if intensity is not None:
        flags |= F_INTENSITY
        v = np.ascontiguousarray(intensity, dtype="<f4").view("<u4")
        if n and (v == v[0]).all():
            flags |= F_CONSTANT
            tail = v[:1].tobytes()
        else:
            tail = v[np.argsort(inv.reshape(-1), kind="stable")].tobytes()
    head = bytearray(MAGIC)
    dups = len(cells) < n
    if dups:
        flags |= F_COUNTS
    head.append(flags)
    head += write_varint(n)
    if dups:
        head += write_varint(len(cells))
    head += struct.pack("<f", s)
    d = np.diff(cells, axis=0, prepend=np.zeros((1, 3), np.int64))
    head += write_varints(zigzag(d.reshape(-1)))
    if dups:
        head += write_varints(counts - 1)
    return bytes(head) + tail


def decode_cells(k: np.ndarray, s: float) -> np.ndarray:
    """The float32 points of cells ``k`` (k·s per axis in f64, then rounded to float32), as f64."""
    return (k.astype(np.float64) * s).astype(np.float32).astype(np.float64)


def decode(buf: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    """(xyz float32 N×3, intensity float32 or None) of a small stream."""
    buf = bytes(buf)
    if buf[:3] != MAGIC or len(buf) < 4:
        raise SmallError("not a small points stream")
    flags = buf[3]
    if flags & F_RESERVED or (flags & F_CONSTANT and not flags & F_INTENSITY):
        raise SmallError(f"reserved flags set ({flags:#04x})")
    n, pos = read_varint(buf, 4, error=SmallError)
    if n > MAX_POINTS:
        raise SmallError(f"too many points ({n})")
    m = n
    if flags & F_COUNTS:
        m, pos = read_varint(buf, pos, error=SmallError)
        if not 1 <= m < n:
            raise SmallError(f"bad cell count {m} for {n} points")
    if m > MAX_CELLS:
        raise SmallError(f"too many cells ({m})")
    if len(buf) < pos + 4 + 3 * m:  # a varint is at least one byte
        raise SmallError("truncated")
    (s,) = struct.unpack_from("<f", buf, pos)
    pos += 4
    if not (np.isfinite(s) and s > 0):
        raise SmallError(f"bad step {s}")
    z, pos = read_varints(buf, pos, 3 * m, max_bits=54, error=SmallError, too_large="cell index too large")
    cells = np.cumsum(unzigzag(z).reshape(m, 3), axis=0)  # 256 steps below 2^53: no overflow
    if m and np.abs(cells).max() >= K_LIMIT:
        raise SmallError("cell index too large")
    reps = None
    if flags & F_COUNTS:
        c, pos = read_varints(buf, pos, m, max_bits=27, error=SmallError, too_large="bad point count")
        reps = c + 1
        if int(reps.sum()) != n:
            raise SmallError("cell counts do not add up to the points")
    inten = None
    if flags & F_INTENSITY:
        cnt = 1 if flags & F_CONSTANT else n
        if len(buf) != pos + 4 * cnt:
            raise SmallError("truncated" if len(buf) < pos + 4 * cnt else "trailing bytes")
        v = np.frombuffer(buf, "<f4", count=cnt, offset=pos)
        inten = np.repeat(v, n) if flags & F_CONSTANT else v.copy()
        inten = inten.astype(np.float32)
    elif len(buf) != pos:
        raise SmallError("trailing bytes")
    xyz = cells.astype(np.float64) * s
    if m and np.abs(xyz).max() > F32_MAX:
        raise SmallError("a point beyond the float32 range")
    xyz = xyz.astype(np.float32)
    if reps is not None:
        xyz = np.repeat(xyz, reps, axis=0)
    return np.ascontiguousarray(xyz), inten
