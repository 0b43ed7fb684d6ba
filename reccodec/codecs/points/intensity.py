"""Intensity as integers: lossless on a detected grid, ``bits``-bit lossy, or float bit patterns.

Modes (payload byte): 0 none, 1 grid (value = offset + k·scale, exact in float32), 2 lossy
(k in 0..2^bits-1 spread over [offset, offset + scale·(2^bits-1)]), 3 float32 bit patterns
(lossless for anything else, mapped so that the integer order follows the value order), 4 palette
(k indexes the sorted distinct values, lossless, for few distinct values off every grid).
"""

from __future__ import annotations

import numpy as np

from ...errors import CodecError

NONE, GRID, LOSSY, FLOAT, PALETTE = 0, 1, 2, 3, 4
PALETTE_MAX = 1 << 16  # distinct values at most, and at most one in PALETTE_SHARE of the points
PALETTE_SHARE = 8
PALETTE_SPAN = 4096  # grid steps from the lowest to the highest value above which a palette is tried
_SCALES = (1.0, 0.01, 0.001, 1 / 255, 1 / 256, 1 / 65535, 1 / 65536, 0.1, 0.5, 0.25, 0.05, 0.0001)


def _sortable(v32: np.ndarray) -> np.ndarray:
    b = v32.view(np.int32).astype(np.int64)
    return np.where(b < 0, -(b & 0x7FFFFFFF) - 1, b)


def _unsortable(k: np.ndarray) -> np.ndarray:
    k = k.astype(np.int64)
    b = np.where(k < 0, (-(k + 1)) | np.int64(-0x80000000), k).astype(np.int64)
    return (b & 0xFFFFFFFF).astype(np.uint32).view(np.float32)


def _bit_patterns(v32: np.ndarray) -> tuple:
    """FLOAT (k = ordinal − its minimum), or PALETTE when there are few distinct values (k = the
    rank of the value; the palette, sorted ordinals, as the 5th item)."""
    k = _sortable(v32)
    if len(k) >= PALETTE_SHARE:
        u = np.unique(k)
        if len(u) <= min(PALETTE_MAX, len(k) // PALETTE_SHARE):
            return PALETTE, 1.0, 0.0, np.searchsorted(u, k).astype(np.int64), u
    m = int(k.min())
    return FLOAT, 1.0, float(m), k - m


def to_ints(values, bits: int | None = None) -> tuple:
    """(mode, scale, offset, integers k >= 0) for the intensity of every point; PALETTE adds the
    palette (sorted float32 ordinals) as a 5th item."""
    v32 = np.ascontiguousarray(np.asarray(values), dtype=np.float32)
    if len(v32) == 0:
        return GRID, 1.0, 0.0, np.zeros(0, np.int64)
    fin = np.isfinite(v32)
    if not fin.all():
        if bits is None:  # NaN or inf values: their bit patterns, losslessly
            return _bit_patterns(v32)
        v32 = np.where(fin, v32, v32[fin].min() if fin.any() else 0.0).astype(np.float32)
    lo, hi = float(v32.min()), float(v32.max())
    if bits is not None:
        bits = int(bits)
        if not 1 <= bits <= 16:
            raise CodecError(f"--intensity-bits must lie in 1..16, got {bits}")
        if fin.all():  # values on a grid of at most 2^bits levels: lossless, and no larger
            g = _grid(v32, lo, hi, (1 << bits) - 1)
            if g is not None:
                return g
        scale = (hi - lo) / ((1 << bits) - 1) if hi > lo else 1.0
        k = np.clip(np.round((v32.astype(np.float64) - lo) / scale), 0, (1 << bits) - 1).astype(np.int64)
        return LOSSY, scale, lo, k
    g = _grid(v32, lo, hi, 2**31)
    if g is not None:
        k = g[3]
        span = int(k.max())
        if PALETTE_SPAN < span < 1 << 24:  # a wide grid: its values may be few (16-bit counts of 100 levels)
            present = np.flatnonzero(np.bincount(k, minlength=span + 1))
            if len(present) <= min(PALETTE_MAX, len(k) // PALETTE_SHARE, span // 4):
                rank = np.zeros(span + 1, np.int64)
                rank[present] = np.arange(len(present))
                return PALETTE, 1.0, 0.0, rank[k], _sortable(from_ints(GRID, g[1], g[2], present))
        return g
    return _bit_patterns(v32)


_CHUNK = 1 << 13  # values a pass takes at a time: the temporaries stay small


def _lib():
    from . import path

    return path.library("rpt_on_grid")


def _on_grid(v32: np.ndarray, s: float, base: float, k: np.ndarray | None = None) -> bool:
    """Whether every value is offset + k·s exactly (offset = base·s, k = round(v/s) − base),
    writing k into ``k`` when given; chunk by chunk, the same values as one pass (compiled:
    _path.c's rpt_on_grid, the same operations)."""
    lib = _lib()
    if lib is not None and v32.dtype == np.float32 and v32.flags.c_contiguous and (k is None or k.flags.c_contiguous):
        return bool(lib.rpt_on_grid(len(v32), v32.ctypes.data, float(s), float(base),
                                    None if k is None else k.ctypes.data))
    for a in range(0, len(v32), _CHUNK):
        v = v32[a:a + _CHUNK]
        kc = (np.round(v.astype(np.float64) / s) - base).astype(np.int64)
        if not (from_ints(GRID, s, base * s, kc) == v).all():
            return False
        if k is not None:
            k[a:a + len(v)] = kc
    return True


def _grid(v32: np.ndarray, lo: float, hi: float, max_steps: float):
    """(GRID, scale, offset, k) for finite values exactly on offset + k·scale (one of _SCALES,
    at most ``max_steps`` steps from the lowest to the highest value), else None."""
    for s in _SCALES:
        if (hi - lo) / s > max_steps:
            continue
        base = np.round(lo / s)
        if not _on_grid(v32[:256], s, base):
            continue  # off the grid already in the first values
        k = np.empty(len(v32), np.int64)
        if _on_grid(v32, s, base, k):
            return GRID, s, float(base * s), k
    return None


def pack_palette(u: np.ndarray) -> bytes:
    """The palette after the intensity head: its size, the first ordinal (zigzag), then each
    step to the next less one (varints)."""
    from ..varint import write_varint, write_varints

    first = int(u[0])
    return write_varint(len(u)) + write_varint((first << 1) ^ (first >> 63)) + write_varints(np.diff(u) - 1)


def unpack_palette(buf: bytes, pos: int, n: int, error) -> tuple[np.ndarray, int]:
    """(float32 palette values, position after) of :func:`pack_palette`; ``error`` for a size of
    0 or above min(PALETTE_MAX, n), or ordinals outside float32's."""
    from ..varint import read_varint, read_varints

    m, pos = read_varint(buf, pos, error=error)
    if not 1 <= m <= min(PALETTE_MAX, n):
        raise error(f"bad intensity palette size {m}")
    z, pos = read_varint(buf, pos, error=error)
    if z >= 1 << 32:
        raise error("bad intensity palette")
    steps, pos = read_varints(buf, pos, m - 1, max_bits=33, error=error, too_large="bad intensity palette")
    u = ((z >> 1) ^ -(z & 1)) + np.concatenate([[0], np.cumsum(steps + 1)])
    if u[0] < -(1 << 31) or u[-1] >= 1 << 31:
        raise error("bad intensity palette")
    return _unsortable(u), pos


def from_ints(mode: int, scale: float, offset: float, k: np.ndarray, palette: np.ndarray | None = None) -> np.ndarray:
    if mode == PALETTE:
        if len(k) and (int(k.min()) < 0 or int(k.max()) >= len(palette)):
            raise CodecError("intensity index outside its palette")
        return palette[k]
    if mode == FLOAT:
        return _unsortable(k + int(offset))
    return (offset + k.astype(np.float64) * scale).astype(np.float32)


# --------------------------------------------------------------------------- prediction
# Ring points are coded by lifting over LEVELS levels: the base points of each ring (ring-local
# index divisible by 2^LEVELS) as deltas along the ring, then, level by level, the points halfway
# between known ones (index ≡ 2^l mod 2^(l+1)) from the mean of their two neighbours at distance
# 2^l (the left one twice past the ring's end), with a context of how much those differ.
# Other points: deltas.
LEVELS = 3
N_EVEN_CTX = 8
N_ODD_CTX = 6 * 8
N_ICTX = N_EVEN_CTX + N_ODD_CTX + 1


def _lg(v):
    return np.frexp(np.abs(v).astype(np.float64) + 1.0)[1].astype(np.int64) - 1


class Lifting:
    """Index sets of the lifting passes for ring points with ring starts ``first`` (mask), n_rest others."""

    def __init__(self, first: np.ndarray, n_rest: int):
        nr = len(first)
        idx = np.arange(nr)
        start = np.maximum.accumulate(np.where(first, idx, 0)) if nr else idx
        local = idx - start
        cnt = np.diff(np.concatenate([np.flatnonzero(first), [nr]])) if nr else np.zeros(0, np.int64)
        end = np.repeat(start[first] + cnt, cnt) if nr else idx  # one past each point's ring
        top = 1 << LEVELS
        self.even = np.flatnonzero(local % top == 0)
        self.even_first = first[self.even]
        self.levels = []
        for lvl in range(LEVELS - 1, -1, -1):
            h = 1 << lvl
            sel = np.flatnonzero(local % (2 * h) == h)
            nxt = sel + h
            self.levels.append((sel, sel - h, np.where(nxt < end[sel], nxt, sel - h)))
        self.nr, self.n_rest = nr, n_rest

    @staticmethod
    def _pred(K, a, b):
        ka, kb = K[a], K[b]
        return (ka + kb) >> 1, np.minimum(_lg(ka - kb), 5) * 8 + np.minimum(_lg((ka + kb) >> 1), 7)

    def encode_streams(self, K, even_ctx):
        """[(values, contexts, count)] in decoding order."""
        Ke = K[self.even]
        de = Ke - np.where(self.even_first, 0, np.concatenate([[0], Ke[:-1]]))
        out = [(de, even_ctx, len(de))]
        for sel, a, b in self.levels:
            pred, oc = self._pred(K, a, b)
            out.append((K[sel] - pred, oc + N_EVEN_CTX, len(sel)))
        rest = K[self.nr :]
        out.append((np.diff(rest, prepend=0), np.full(len(rest), N_ICTX - 1), len(rest)))
        return out

    def decode(self, read, even_ctx) -> np.ndarray:
        """``read(ctx)`` returns residuals for the contexts."""
        K = np.zeros(self.nr + self.n_rest, np.int64)
        de = read(even_ctx)
        if len(de):
            cs = np.cumsum(de)
            lr = np.maximum.accumulate(np.where(self.even_first, np.arange(len(de)), 0))
            K[self.even] = cs - (cs[lr] - de[lr])
        for sel, a, b in self.levels:
            if len(sel):
                pred, oc = self._pred(K, a, b)
                K[sel] = pred + read(oc + N_EVEN_CTX)
        if self.n_rest:
            K[self.nr :] = np.cumsum(read(np.full(self.n_rest, N_ICTX - 1)))
        return K
