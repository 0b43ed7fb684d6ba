"""The encoder's per-point path before the entropy coder: ring lookup, grid phases, quantization
and coding order (``_path.c``, a compiled library; the numpy functions here are its reference
and give the same integers).
"""

from __future__ import annotations

import ctypes

import numpy as np

from ...numeric import median_int
from .geometry import Frame
from .native import native_library


def _load():
    lib = native_library("_path")
    if lib is None:
        return None
    try:
        P, I, D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
        lib.rpt_lookup.argtypes = [I, P, I, D, D, I, P, P, P, P, P, P]
        lib.rpt_lookup.restype = None
        lib.rpt_phases.argtypes = [I, P, P, I, D, P, P]
        lib.rpt_phases.restype = None
        lib.rpt_ring_points.argtypes = [I, P, I, P, P, I, P, P, P, P, P, D, D, D, D, D, I, D, I, D, P, P, P, P, P, P]
        lib.rpt_ring_points.restype = I
        lib.rpt_xyz_fast.argtypes = [I, P, P, P, P, P, D, D, D, D, D, I, P, P, P, P, P, P]
        lib.rpt_xyz_fast.restype = I
        lib.rpt_azimuth.argtypes = [I, P, I, P]
        lib.rpt_azimuth.restype = None
        lib.rpt_rest.argtypes = [I, I, P, P]
        lib.rpt_rest.restype = I
        lib.rpt_typical_step.argtypes = [I, P, P]
        lib.rpt_typical_step.restype = I
        lib.rpt_on_grid.argtypes = [I, P, D, D, P]
        lib.rpt_on_grid.restype = I
        lib.rpt_ring_sums.argtypes = [I, P, P, P, P, I, P]
        lib.rpt_ring_sums.restype = I
    except AttributeError:  # a library of an older build, without these functions
        return None
    return lib


_LIB = _load()


def compiled() -> bool:
    return _LIB is not None


def library(symbol: str):
    """The compiled path library when it is built and exports ``symbol``, else None."""
    return _LIB if _LIB is not None and hasattr(_LIB, symbol) else None


def _p(a):
    return a.ctypes.data


def _f64(a):
    return np.ascontiguousarray(a, dtype=np.float64)


def _i64(a):
    return np.ascontiguousarray(a, dtype=np.int64)


def _i32(a):
    return np.ascontiguousarray(a, dtype=np.int32)


def _pts(p):
    """(N×3 array for the compiled path, whether it is float32): float32 points go as they are."""
    a = np.asarray(p)
    if a.dtype == np.float32 and a.ndim == 2 and a.shape[1] == 3 and a.flags.c_contiguous:
        return a, 1
    return _f64(a), 0


_AZ_T1, _AZ_T2 = float.fromhex("0x1.975f5e0553158p-3"), float.fromhex("0x1.561b82ab7f990p-1")
_AZ_C1, _AZ_A1, _AZ_A2 = (float.fromhex(h) for h in ("0x1.a827999fcef32p-2", "0x1.921fb54442d18p-2", "0x1.921fb54442d18p-1"))


def azimuth(p: np.ndarray, python: bool = False) -> np.ndarray:
    """atan2(y, x) of every row of ``p`` (N×3), to within 1e-15 rad, by the same IEEE operations
    in C and numpy (no maths library), so the azimuths, and the codec's decisions on them, are
    the same on every machine."""
    if _LIB is not None and not python:
        q, f32 = _pts(p)
        out = np.empty(len(q))
        _LIB.rpt_azimuth(len(q), _p(q), f32, _p(out))
        return out
    p = _f64(p)
    x, y = p[:, 0], p[:, 1]
    ax, ay = np.abs(x), np.abs(y)
    swap = ay > ax
    num, den = np.where(swap, ax, ay), np.where(swap, ay, ax)
    t = num / np.where(den > 0, den, 1.0)
    hi, mid = t > _AZ_T2, (t > _AZ_T1) & ~(t > _AZ_T2)
    ck = np.where(hi, 1.0, np.where(mid, _AZ_C1, 0.0))
    base = np.where(hi, _AZ_A2, np.where(mid, _AZ_A1, 0.0))
    u = (t - ck) / (1 + t * ck)
    u2 = u * u
    s = np.full(len(u), 1.0 / 19)
    for d in (17, 15, 13, 11, 9, 7, 5, 3):
        s = 1.0 / d - u2 * s
    a = base + u * (1 - u2 * s)
    a = np.where(swap, np.pi / 2 - a, a)
    a = np.where(x < 0, np.pi - a, a)
    return np.where(y < 0, -a, a)


class Lookup:
    """A fixed table's ring lookup: lasers by rank (decreasing elevation), the slopes halfway
    between neighbours, and per laser the accepted slope interval (``tol`` radians about it)."""

    def __init__(self, el_deg, off, tol):
        el = np.radians(np.asarray(el_deg, np.float64))
        self.L = len(el)
        self.lid = np.argsort(-el, kind="stable").astype(np.int64)
        er = el[self.lid]
        self.orank = np.asarray(off, np.float64)[self.lid].copy()
        self.masc = np.ascontiguousarray(np.tan(0.5 * (er[1:] + er[:-1]))[::-1])
        t = np.asarray(tol, np.float64)[self.lid]
        self.lo, self.hi = np.tan(er - t), np.tan(er + t)

    def rings(self, p: np.ndarray, tilt=(0.0, 0.0), python: bool = False) -> np.ndarray:
        """Table index of every point of ``p`` (N×3 float64), -1 off every laser."""
        ta, tb = float(tilt[0]), float(tilt[1])
        if _LIB is not None and not python:
            q, f32 = _pts(p)
            out = np.empty(len(q), np.int64)
            _LIB.rpt_lookup(len(q), _p(q), f32, ta, tb, self.L, _p(self.masc), _p(self.orank), _p(self.lo), _p(self.hi),
                            _p(self.lid), _p(out))
            return out
        p = _f64(p)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        with np.errstate(all="ignore"):
            rxy = np.sqrt(x * x + y * y)
            good = (rxy > 1e-3) & (rxy < 1e30) & (np.abs(z) < 1e30)
            rxy = np.where(good, rxy, 1.0)
            s = (ta * x + tb * y) / rxy
            v = z / rxy - s
            k = (self.L - 1) - np.searchsorted(self.masc, v, side="right")
            v = (z - self.orank[k]) / rxy - s
            k = (self.L - 1) - np.searchsorted(self.masc, v, side="right")
            ok = good & (v >= self.lo[k]) & (v <= self.hi[k])
        return np.where(ok, self.lid[k], -1).astype(np.int64)


def ring_sums(ring, L: int, rxy, z, w):
    """(n, Σw·ρ, Σ(w·ρ)·ρ, Σw·z, Σ(w·ρ)·z) per ring as ring.py's _refit's bincounts give them, or
    None without the compiled path (or for a ring outside 0..L-1)."""
    if _LIB is None:
        return None
    ring, rxy, z, w = _i64(ring), _f64(rxy), _f64(z), _f64(w)
    out = np.empty(5 * max(L, 1))
    if _LIB.rpt_ring_sums(len(ring), _p(ring), _p(w), _p(rxy), _p(z), L, _p(out)):
        return None
    return tuple(out[k * L:(k + 1) * L] for k in range(5))


def phase_sums(phi: np.ndarray, ring: np.ndarray, L: int, daz: float, python: bool = False):
    """Per ring (ring -1 counts as ring 0), the sums of cos and sin of phi·2π/daz over every 4th point."""
    phi, ring = _f64(phi), _i64(ring)
    if _LIB is not None and not python:
        cs, sn = np.empty(L), np.empty(L)
        _LIB.rpt_phases(len(phi), _p(phi), _p(ring), L, float(daz), _p(cs), _p(sn))
        return cs, sn
    a = phi[::4] * (2 * np.pi / daz)
    r = np.maximum(ring[::4], 0)
    return np.bincount(r, weights=np.cos(a), minlength=L), np.bincount(r, weights=np.sin(a), minlength=L)


def ring_points(p: np.ndarray, phi: np.ndarray, ring: np.ndarray, rank: np.ndarray, fr: Frame, e: float,
                out32: bool, slack=None, tol: float = 0.0, python: bool = False):
    """The ring-coded points in coding order: (rp input index, c, R, X, Y as int32, counts per rank).

    A point of ring ``ring[i] >= 0`` is kept when its error bound is within ``e`` (less the
    float32 rounding room ``slack`` when the output is float32: ``out32`` 1 from the largest
    coordinate, 2 from the norm), its integers fit 31 bits and,
    with ``tol`` > 0, its elevation residual is within ``tol`` radians (|X|·s_t ≤ tol·ρ); the
    order is rank (``rank[ring]``), column, azimuth offset, input order.
    """
    phi, ring, rank = _f64(phi), _i64(ring), _i64(rank)
    L = len(rank)
    if _LIB is not None and not python:
        q, f32 = _pts(p)
        n = len(q)
        rp = np.empty(n, np.int32)  # apart: the caller frees it before coding
        c, R, X, Y = np.empty((4, n), np.int32)  # one block: fewer fresh pages to fault in
        counts = np.empty(max(L, 1), np.int64)
        consts = [_f64(v) for v in (fr.el, fr.off, fr.phase, fr.cos_el)]
        m = _LIB.rpt_ring_points(n, _p(q), f32, _p(phi), _p(ring), L, _p(rank), *map(_p, consts), float(fr.tilt[0]),
                                 float(fr.tilt[1]), fr.s_r, fr.s_t, fr.daz, fr.ncol, float(e), int(out32),
                                 float(tol), _p(rp), _p(c), _p(R), _p(X), _p(Y), _p(counts))
        if m < 0:
            raise MemoryError("points encoder")
        return rp[:m], c[:m], R[:m], X[:m], Y[:m], counts[:L]  # views of the block: no copies
    p = _f64(p)
    idx = np.flatnonzero(ring >= 0)
    c, R, X, Y, err = fr.quantize(p[idx], ring[idx], phi[idx])
    lim = e - slack[idx] if out32 else np.full(len(idx), e * (1 - 1e-9))
    lim31 = 1 << 31
    ok = (R < lim31) & (np.abs(X) < lim31) & (np.abs(Y) < lim31) & (err <= lim)
    if tol > 0:
        ok &= np.abs(X) * fr.s_t <= tol * ((R + 0.5) * fr.s_r)
    keep = np.flatnonzero(ok)
    idx, c, R, X, Y = idx[keep], c[keep], R[keep], X[keep], Y[keep]
    rk = rank[ring[idx]]
    key = (rk << 44) | (c << 24) | np.clip(Y + (1 << 23), 0, (1 << 24) - 1)
    o = np.argsort(key, kind="stable")
    return (*(v[o].astype(np.int32) for v in (idx, c, R, X, Y)), np.bincount(rk, minlength=L)[:L])


_CHUNK = 1 << 15


def rest(n: int, rp: np.ndarray, python: bool = False) -> np.ndarray:
    """The input indices (int64, ascending) of the n points not in ``rp`` (distinct indices)."""
    if _LIB is not None and not python:
        rp = _i32(rp)
        out = np.empty(n - len(rp), np.int64)
        if _LIB.rpt_rest(n, len(rp), _p(rp), _p(out)):
            raise MemoryError("points encoder")
        return out
    taken = np.zeros(n, bool)
    taken[rp] = True
    return np.flatnonzero(~taken)


def typical_step(c: np.ndarray, counts: np.ndarray, python: bool = False) -> int:
    """max(1, median_int of the column steps within rings): rings in coding order of ``counts`` points."""
    counts = _i64(counts)
    if _LIB is not None and not python:
        c = _i32(c)
        v = _LIB.rpt_typical_step(len(counts), _p(counts), _p(c))
        if v == -2:
            raise MemoryError("points encoder")
        if v > 0:
            return int(v)
    return _typical_step(c, counts)


def _typical_step(c: np.ndarray, counts: np.ndarray) -> int:
    """max(1, median_int of the column steps within rings), counted chunk by chunk (the same value)."""
    first = np.zeros(len(c), bool)
    first[(np.cumsum(counts) - counts)[counts > 0]] = True

    def steps():
        for a in range(1, len(c), _CHUNK):
            b = min(a + _CHUNK, len(c))
            d = np.subtract(c[a:b], c[a - 1:b - 1], dtype=np.int64)
            yield d[~first[a:b]]

    m, lo, hi = 0, 0, 0
    for d in steps():
        if len(d):
            lo, hi = (int(d.min()), int(d.max())) if not m else (min(lo, int(d.min())), max(hi, int(d.max())))
            m += len(d)
    if not m:
        return 1
    if lo < 0 or hi > max(4 * m, 1 << 16):  # median_int's own fallback
        return max(int(median_int(np.concatenate(list(steps())))), 1)
    cnt = np.zeros(hi + 1, np.int64)
    for d in steps():
        cnt += np.bincount(d, minlength=hi + 1)
    np.cumsum(cnt, out=cnt)
    k = m // 2
    top = int(np.searchsorted(cnt, k, side="right"))
    med = float(top) if m % 2 else (int(np.searchsorted(cnt, k - 1, side="right")) + top) / 2
    return max(int(med), 1)



def xyz(fr: Frame, counts: np.ndarray, lasers: np.ndarray, c, R, X, Y, out: np.ndarray, python: bool = False) -> None:
    """The decoded ring points (Frame.xyz) written into ``out`` (N×3, float32 or float64, C order):
    rings in coding order of ``counts`` points each, ``lasers`` the table index of each ring."""
    counts, lasers = _i64(counts), _i64(lasers)
    if _LIB is None or python:
        out[:] = fr.xyz(np.repeat(lasers, counts), *map(_i64, (c, R, X, Y)))
        return
    c, R, X, Y = map(_i32, (c, R, X, Y))
    if not out.flags.c_contiguous or out.shape != (len(c), 3) or out.dtype not in (np.float32, np.float64):
        raise ValueError("xyz needs a C-contiguous N x 3 float32 or float64 output")
    o64 = out.ctypes.data if out.dtype == np.float64 else None
    o32 = out.ctypes.data if out.dtype == np.float32 else None
    rc = _LIB.rpt_xyz_fast(len(counts), _p(counts), _p(lasers), _p(_f64(fr.el)), _p(_f64(fr.off)), _p(_f64(fr.phase)),
                           float(fr.tilt[0]), float(fr.tilt[1]), fr.s_r, fr.s_t, fr.daz, fr.ncol,
                           _p(c), _p(R), _p(X), _p(Y), o64, o32)
    if rc:
        raise MemoryError("points decoder")
