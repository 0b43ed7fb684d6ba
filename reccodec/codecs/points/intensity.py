"""Intensity as integers: lossless on a detected grid, ``bits``-bit lossy, or float bit patterns.

Modes (payload byte): 0 none, 1 grid (value = offset + k·scale, exact in float32), 2 lossy
(k in 0..2^bits-1 spread over [offset, offset + scale·(2^bits-1)]), 3 float32 bit patterns
(lossless for anything else, mapped so that the integer order follows the value order).
"""

from __future__ import annotations

import numpy as np

from ...errors import CodecError

NONE, GRID, LOSSY, FLOAT = 0, 1, 2, 3
_SCALES = (1.0, 0.01, 0.001, 1 / 255, 1 / 256, 1 / 65535, 1 / 65536, 0.1, 0.5, 0.25, 0.05, 0.0001)


def _sortable(v32: np.ndarray) -> np.ndarray:
    b = v32.view(np.int32).astype(np.int64)
    return np.where(b < 0, -(b & 0x7FFFFFFF) - 1, b)


def _unsortable(k: np.ndarray) -> np.ndarray:
    k = k.astype(np.int64)
    b = np.where(k < 0, (-(k + 1)) | np.int64(-0x80000000), k).astype(np.int64)
    return (b & 0xFFFFFFFF).astype(np.uint32).view(np.float32)


def to_ints(values, bits: int | None = None) -> tuple[int, float, float, np.ndarray]:
    """(mode, scale, offset, integers k >= 0) for the intensity of every point."""
    v = np.asarray(values)
    v32 = v.astype(np.float32)
    if not np.isfinite(v32).all():
        v32 = np.nan_to_num(v32, nan=0.0, posinf=np.finfo(np.float32).max, neginf=np.finfo(np.float32).min)
    if len(v32) == 0:
        return GRID, 1.0, 0.0, np.zeros(0, np.int64)
    lo, hi = float(v32.min()), float(v32.max())
    if bits is not None:
        bits = int(bits)
        if not 1 <= bits <= 16:
            raise CodecError(f"--intensity-bits must lie in 1..16, got {bits}")
        scale = (hi - lo) / ((1 << bits) - 1) if hi > lo else 1.0
        k = np.clip(np.round((v32.astype(np.float64) - lo) / scale), 0, (1 << bits) - 1).astype(np.int64)
        return LOSSY, scale, lo, k
    v64 = v32.astype(np.float64)
    for s in _SCALES:
        if (hi - lo) / s > 2**31:
            continue
        base = np.round(lo / s)
        k = np.round(v64 / s) - base
        if (from_ints(GRID, s, base * s, k.astype(np.int64)) == v32).all():
            return GRID, s, float(base * s), k.astype(np.int64)
    k = _sortable(v32)
    m = int(k.min())
    return FLOAT, 1.0, float(m), k - m


def from_ints(mode: int, scale: float, offset: float, k: np.ndarray) -> np.ndarray:
    if mode == FLOAT:
        return _unsortable(k + int(offset))
    return (offset + k.astype(np.float64) * scale).astype(np.float32)
