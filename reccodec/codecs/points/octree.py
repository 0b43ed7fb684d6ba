"""Octree coding of integer voxel cells and optional integer attributes, for clouds no laser model fits.

Geometry follows MPEG G-PCC's octree: breadth first over a depth-``D`` octree, each occupied node
codes its occupancy with an adaptive binary range coder (LZMA-style carry handling): a flag for a
single child, then that child's x, y and z bits; otherwise the eight child bits in child order.
Each decision's probability mixes adaptive models (two-rate counters) in the logistic domain, with
weights learnt online. The contexts are the six face neighbours of the node at its depth (known
from the level above), the full occupancy of its -x, -y and -z neighbours (coded before it in
Morton order), whether the children are leaves and the bits already coded; for the eight-bit
form also the child position, the bits already set and the occupancy of the child's three lower
face neighbours one level down (siblings coded before it, or children of the lower neighbours).
A node with no face neighbours, two levels or more above the leaves, codes a direct flag; a
direct node sends its point (the stream allows two) as raw bits. Each point codes its duplicate
count (a flag, then the count). Attributes are coded per point in Morton order. Coder 2 (the
writer's): the prediction is the inverse-distance mean of the four nearest of the previous 64
points, and each bit of the residual's binarisation (zero, sign, exponent, four modelled
mantissa bits, raw bits) mixes three models: the nearest distance and the neighbours' spread,
the prediction's level and the two nearest values' offsets from the prediction. Coder 1 (read,
and written on request): the three nearest of the previous 32 points, the residual coded under
one context.

Stream: one byte ``D | flags`` (bit 7: attribute coder 2; bits 5 and 6 reserved); with
attributes, a varint byte length of the geometry stream; the geometry range-coder stream; the
attribute range-coder stream. The decoded order is Morton order of the cells (x bit above y bit
above z bit), duplicates kept in input order.

The compiled core (``_octree.c``) and the pure-Python reference below give the same bytes; the
reference runs when the compiled core is missing.
"""

from __future__ import annotations

import ctypes

import numpy as np

from reccodec.codecs.points.native import native_library
from reccodec.codecs.points.rangecoder import AdaptiveCoder
from reccodec.codecs.varint import read_varint, write_varint

__all__ = ["OctreeError", "encode", "decode", "compiled", "estimate_bits", "MAX_DEPTH"]

MAX_DEPTH = 21
MAX_POINTS = (1 << 40) - 1
MAX_DISTINCT = (1 << 31) - 2
K_LIMIT = 1 << 40
NEXP = 41
NBITS = 2 + (NEXP + 1) * 4
DMAX = 1  # the encoder's choice; the stream allows direct nodes of 2 points
KW = 32
N_OCC = 2 * 3 * 64 * 8 * 8
N_PART = 256 * 8
NIN = 5
N_NBO = 257 * 256
WMAX = 1 << 22
N_KM = 1 + 6 * 8 * 4
AX = (4, 2, 1)
ATTR2 = 0x80  # bit 7 of the first byte: attribute coder 2 (bits 5 and 6 are reserved, 0)


class OctreeError(ValueError):
    """A malformed octree stream (truncated, corrupted, or inconsistent with the expected count)."""


def _load():
    lib = native_library("_octree")
    if lib is None:
        return None
    P, I, C = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    lib.oct_geom_decode.argtypes = [C, I, P, I, I, P, P]
    lib.oct_k_decode.argtypes = [I, I, P, P, P, I]
    lib.oct_morton_sort.argtypes = [I, C, P, I, P, P]
    lib.oct_estimate.argtypes = [I, C, P, I, P, P, P, I]
    lib.oct_encode.argtypes = [C, I, P, I, P, I, P, I, P]
    lib.oct_free.argtypes = [P]
    lib.oct_free.restype = None
    for f in (lib.oct_geom_decode, lib.oct_k_decode, lib.oct_morton_sort,
              lib.oct_estimate, lib.oct_encode):
        f.restype = I
    return lib


_LIB = _load()


def compiled() -> bool:
    """Whether the compiled core is loaded (else the pure-Python reference runs)."""
    return _LIB is not None


# --------------------------------------------------------------------------- Morton keys
def _spread(v):
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for s, m in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                 (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(s))) & np.uint64(m)
    return v


def _compact(v):
    v = v & np.uint64(0x1249249249249249)
    for s, m in ((2, 0x10C30C30C30C30C3), (4, 0x100F00F00F00F00F), (8, 0x1F0000FF0000FF),
                 (16, 0x1F00000000FFFF), (32, 0x1FFFFF)):
        v = (v ^ (v >> np.uint64(s))) & np.uint64(m)
    return v.astype(np.int64)


def morton(cells) -> np.ndarray:
    """Morton keys (uint64) of N×3 cells with coordinates in [0, 2^21)."""
    c = np.asarray(cells)
    return (_spread(c[:, 0]) << np.uint64(2)) | (_spread(c[:, 1]) << np.uint64(1)) | _spread(c[:, 2])


def unmorton(keys) -> np.ndarray:
    """N×3 int64 cells of Morton keys."""
    k = np.asarray(keys, dtype=np.uint64)
    out = np.empty((len(k), 3), np.int64)
    out[:, 0] = _compact(k >> np.uint64(2))
    out[:, 1] = _compact(k >> np.uint64(1))
    out[:, 2] = _compact(k)
    return out


def _check_cells(cells, depth):
    c = np.asarray(cells)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError("cells must be N x 3")
    if len(c) and not np.issubdtype(c.dtype, np.integer):
        raise ValueError("cells must be integers")
    c = np.ascontiguousarray(c, dtype=np.int32 if c.dtype == np.int32 else np.int64)  # int32 cells: no copy
    if len(c) > MAX_POINTS:
        raise ValueError("too many points")
    mx = int(c.max()) if len(c) else 0
    if len(c) and int(c.min()) < 0:
        raise ValueError("cells must be non-negative")
    D = mx.bit_length() if depth is None else int(depth)
    if not 0 <= D <= MAX_DEPTH or mx >= (1 << D):
        raise ValueError(f"cells need a depth in [0, {MAX_DEPTH}] with every coordinate below 2^depth")
    return c, D


def _sorted_distinct(c, D=MAX_DEPTH, python=False):
    """(order, distinct keys, counts): the stable Morton order of the cells, its distinct keys."""
    if _LIB is None or python or len(c) == 0:
        keys = morton(c)
        order = np.argsort(keys, kind="stable")
        sk = keys[order]
    else:
        sk = np.empty(len(c), np.uint64)
        order = np.empty(len(c), np.int64)
        if _LIB.oct_morton_sort(len(c), D, _ptr(c), c.itemsize, _ptr(sk), _ptr(order)) != 0:
            raise MemoryError("octree sort")
    first = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    counts = np.diff(np.r_[first, len(sk)]).astype(np.int64)
    return order, np.ascontiguousarray(sk[first]), counts


# --------------------------------------------------------------------------- public API
def encode(cells, K=None, depth=None, python: bool = False, attr_coder: int = 2):
    """(stream, order) of the N×3 non-negative integer ``cells`` (coordinates below 2^depth; the
    depth defaults to the bit length of the largest coordinate) and optional integer attributes
    ``K`` (N values in [0, 2^40)). ``order`` lists the input rows in decoding order: the cells'
    Morton order, duplicates in input order. ``python`` runs the pure-Python reference.
    ``attr_coder`` picks the attribute coder (2, flagged in the first byte; 1, the original
    one, kept so that its streams stay testable)."""
    if attr_coder not in (1, 2):
        raise ValueError("attr_coder must be 1 or 2")
    c, D = _check_cells(cells, depth)
    n = len(c)
    if K is not None:
        K = np.asarray(K)
        if K.shape != (n,) or (n and not np.issubdtype(K.dtype, np.integer)):
            raise ValueError("K must be N integers")
        K = np.ascontiguousarray(K, dtype=np.int64)
        if n and (int(K.min()) < 0 or int(K.max()) >= K_LIMIT):
            raise ValueError("K must lie in [0, 2^40)")
    if n == 0:
        return b"", np.zeros(0, np.int64)
    if _LIB is not None and not python:
        order, g, kb = _encode_c(D, c, K, attr_coder)
        if K is None:
            return bytes([D]) + g, order
        return bytes([D | (ATTR2 if attr_coder == 2 else 0)]) + write_varint(len(g)) + g + kb, order
    order, U, counts = _sorted_distinct(c, D, python)
    if len(U) > MAX_DISTINCT:
        raise ValueError("too many distinct cells")
    g = _geom_encode(D, U, counts, n, python)
    if K is None:
        return bytes([D]) + g, order
    kb = _k_encode(np.ascontiguousarray(c[order]), np.ascontiguousarray(K[order]), python, attr_coder)
    head = D | (ATTR2 if attr_coder == 2 else 0)
    return bytes([head]) + write_varint(len(g)) + g + kb, order


def decode(buf, n: int, has_k: bool, python: bool = False):
    """(cells N×3 int64, K int64 or None) of a stream of :func:`encode` holding ``n`` points, in
    decoding order. Raises :class:`OctreeError` on a malformed stream or one that does not hold
    exactly ``n`` points. ``python`` runs the pure-Python reference."""
    buf = bytes(buf)
    n = int(n)
    if not 0 <= n <= MAX_POINTS:
        raise OctreeError("point count out of range")
    if n == 0:
        if buf:
            raise OctreeError("stream of an empty cloud is not empty")
        return np.zeros((0, 3), np.int64), (np.zeros(0, np.int64) if has_k else None)
    if not buf:
        raise OctreeError("empty stream")
    D, pos = buf[0] & 0x1F, 1
    if buf[0] & 0x60:
        raise OctreeError("reserved header bits set")
    if D > MAX_DEPTH:
        raise OctreeError("depth out of range")
    coder = 2 if buf[0] & ATTR2 else 1
    if coder == 2 and not has_k:
        raise OctreeError("attribute coder flag without attributes")
    if has_k:
        glen, pos = read_varint(buf, 1, max_bytes=8, canonical=True, error=OctreeError)
        if pos + glen > len(buf):
            raise OctreeError("truncated stream")
    else:
        glen = len(buf) - 1
    keys, counts = _geom_decode(D, n, buf[pos:pos + glen], python)
    srt = np.argsort(keys, kind="stable")
    keys, counts = keys[srt], counts[srt]
    if len(keys) > 1 and not bool(np.all(keys[1:] > keys[:-1])):
        raise OctreeError("repeated cell")
    if int(counts.sum()) != n:
        raise OctreeError("point count mismatch")
    cells = np.repeat(unmorton(keys), counts, axis=0)
    if not has_k:
        return cells, None
    return cells, _k_decode(cells, buf[pos + glen:], python, coder)


def estimate_bits(cells, depth=None) -> float:
    """A cheap estimate of :func:`encode`'s geometry size in bits, from the occupied nodes per
    level (no coding): each child bit costs the binary entropy of that level's fill rate, scaled
    by the typical gain of the neighbour contexts, plus a few bits per duplicate run."""
    c, D = _check_cells(cells, depth)
    if len(c) == 0:
        return 0.0
    nodes = np.ones(D + 1)
    got = _estimate_c(c, D)
    if got is not None:  # the histogram below from the compiled core, without the key arrays
        nd, dup, hist, big = got
        if len(big):
            hist = hist + _split_hist(big, D)
        if nd > 1:
            nodes[1:] += np.cumsum(hist)
        return _estimate_sum(D, nodes, nd, dup)
    _, U, counts = _sorted_distinct(c, D)
    if len(U) > 1:
        hist = _split_hist(U[1:] ^ U[:-1], D)
        nodes[1:] += np.cumsum(hist)
    return _estimate_sum(D, nodes, len(U), int(np.count_nonzero(counts > 1)))


def _split_hist(x, D):
    top = np.floor(np.log2(x.astype(np.float64))).astype(np.int64) // 3  # highest differing triple
    split = D - 1 - top  # the level whose node's children first separate the two keys
    return np.bincount(split, minlength=D)[:D]


def _estimate_sum(D, nodes, nd, dup):
    bits = 8.0
    for lv in range(D):
        p = min(max(nodes[lv + 1] / (8 * nodes[lv]), 1e-9), 1 - 1e-9)
        h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
        bits += 0.68 * 8 * nodes[lv] * h
    return float(bits + 0.1 * nd + 4.0 * dup)


# --------------------------------------------------------------------------- compiled core calls
def _ptr(a):
    return a.ctypes.data


def _estimate_c(c, D):
    """(distinct cells, those with duplicates, split histogram, xors of the pairs it leaves out)
    from the compiled core, or None."""
    if _LIB is None:
        return None
    hist, stats, big = np.zeros(max(D, 1), np.int64), np.zeros(3, np.int64), np.empty(1 << 16, np.uint64)
    r = _LIB.oct_estimate(len(c), D, _ptr(c), c.itemsize, _ptr(hist), _ptr(stats), _ptr(big), len(big))
    if r == -2:
        raise MemoryError("octree estimate")
    if r < 0:
        return None
    return int(stats[0]), int(stats[1]), hist[:D], big[:int(stats[2])]


def _take(ptr, size):
    try:
        return ctypes.string_at(ptr, size) if size else b""
    finally:
        if ptr:
            _LIB.oct_free(ptr)


def _encode_c(D, c, K, coder):
    """(order, geometry stream, attribute stream) from the compiled core in one call: the sort, the
    distinct cells and the reordered attributes stay in its own buffers."""
    n = len(c)
    order = np.empty(n, np.int64)
    res = np.zeros(4, np.int64)
    r = _LIB.oct_encode(D, n, _ptr(c), c.itemsize, None if K is None else _ptr(K), coder, _ptr(order), MAX_DISTINCT,
                        _ptr(res))
    if r == -5:
        raise ValueError("too many distinct cells")
    if r == -2:
        raise MemoryError("octree coder")
    if r != 0:
        raise AssertionError("octree encoder state")
    g = _take(int(res[0]), int(res[1]))
    kb = _take(int(res[2]), int(res[3]))
    return order, g, kb


def _geom_encode(D, U, counts, n, python):
    return _py_geom(True, D, U.tolist(), counts.tolist(), n)  # the compiled encoder is _encode_c


def _geom_decode(D, n, g, python):
    if _LIB is None or python:
        keys, counts = _py_geom(False, D, None, None, n, g)
        return np.array(keys, np.uint64), np.array(counts, np.int64)
    src = np.frombuffer(g, np.uint8) if g else np.zeros(1, np.uint8)
    cap = min(n, MAX_DISTINCT, max(65536, 8 * len(g)))  # grown below for streams under a bit a point
    while True:
        okey = np.empty(cap + 1, np.uint64)
        ocnt = np.empty(cap + 1, np.int64)
        r = _LIB.oct_geom_decode(D, n, _ptr(src), len(g), cap, _ptr(okey), _ptr(ocnt))
        if r >= 0:
            return okey[:r], ocnt[:r]
        if r == -2:
            raise MemoryError("octree coder")
        if r == -3 and cap < min(n, MAX_DISTINCT):
            cap = min(n, MAX_DISTINCT, cap * 8)
            continue
        raise OctreeError("malformed octree stream")


def _k_encode(cells, K, python, coder=2):
    return (_py_attrs2 if coder == 2 else _py_attrs)(True, cells.tolist(), K.tolist())  # compiled: _encode_c


def _k_decode(cells, kb, python, coder=2):
    n = len(cells)
    if _LIB is None or python:
        return np.array((_py_attrs2 if coder == 2 else _py_attrs)(False, cells.tolist(), [0] * n, kb), np.int64)
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    K = np.zeros(n, np.int64)
    src = np.frombuffer(kb, np.uint8) if kb else np.zeros(1, np.uint8)
    r = _LIB.oct_k_decode(coder, n, _ptr(cells), _ptr(K), _ptr(src), len(kb))
    if r == -2:
        raise MemoryError("octree coder")
    if r < 0:
        raise OctreeError("malformed attribute stream")
    return K


# --------------------------------------------------------------------------- reference
class _RC(AdaptiveCoder):
    """The shared adaptive binary coder with the octree's mixed bits."""

    error = OctreeError

    def mix(self, ks, w, bit: int = 0) -> int:
        """One bit under the models ks mixed in the logistic domain by the weights w (``mbit``)."""
        pa, pb = self.pa, self.pb
        st = []
        dot = 0
        for j, k in enumerate(ks):
            p1 = (65536 - ((pa[k] + pb[k]) >> 1)) >> 4
            s = _STRETCH[min(max(p1, 1), 4095)]
            st.append(s)
            dot += w[j] * s
        dot >>= 16
        p1 = _squash(min(max(dot, -2047), 2047))
        bit = self.chance((4096 - p1) << 4, bit)
        err = (bit << 12) - p1
        for j, k in enumerate(ks):
            w[j] = min(max(w[j] + ((st[j] * err) >> 11), -WMAX), WMAX)
            self.adapt(k, bit)
        return bit

    def overrun(self) -> bool:
        return not self.enc and self.pos > len(self.buf) + 8


O_PART = N_OCC
O_NBO = O_PART + N_PART
O_SFL = O_NBO + 3 * N_NBO
O_SPF = O_SFL + 128
O_SPN = O_SPF + 2 * 64 * 8
O_DFLAG = O_SPN + 3 * 257 * 8
O_TWO, O_DUPF, O_DUP = O_DFLAG + 12, O_DFLAG + 13, O_DFLAG + 15
_SQ = (1, 2, 3, 6, 10, 16, 27, 45, 73, 120, 194, 310, 488, 747, 1101, 1546, 2047, 2549, 2994, 3348, 3607, 3785, 3901,
       3975, 4024, 4050, 4068, 4079, 4085, 4089, 4092, 4093, 4094)


def _squash(x: int) -> int:
    if x > 2047:
        return 4095
    if x < -2047:
        return 1
    w, k = x & 127, (x >> 7) + 16
    return (_SQ[k] * (128 - w) + _SQ[k + 1] * w + 64) >> 7


def _make_stretch():
    out, pi = [2047] * 4096, 0
    for x in range(-2047, 2048):
        v = _squash(x)
        for i in range(pi, v + 1):
            out[i] = x
        pi = v + 1
    return out


_STRETCH = _make_stretch()


def _py_dup(rc, prev, cnt, left):
    """Mirrors ``code_dup``: (flag, count)."""
    f = rc.bit(O_DUPF + prev, int(cnt > 1))
    if not f:
        if left < 1:
            raise OctreeError("more points than expected")
        return 0, 1
    u = rc.uint(O_DUP, cnt - 2)
    if u > left - 2:
        raise OctreeError("more points than expected")
    return 1, u + 2


def _child_at(occ, dr, fc, q, c):
    if q < 0 or dr[q] or not (occ[q] >> c) & 1:
        return -1
    return fc[q] + bin(occ[q] & ((1 << c) - 1)).count("1")


def _py_geom(enc, D, U, C, n, buf=None):
    """The reference of ``geom`` in _octree.c: the stream (enc), or (keys, counts) decoded."""
    rc = _RC(O_DUP + NBITS, None if enc else bytes(buf))
    okey, ocnt = [], []
    W = [[65536 // NIN] * NIN for _ in range(6)]
    WS = [[65536 // 4] * 4 for _ in range(2)]
    WP = [[65536 // 4] * 4 for _ in range(3)]
    total = prevdup = 0
    key, ppc, nbs, st, en = [0], [1], [[-1] * 6], [0], [len(U) if enc else 0]
    for lv in range(D + 1):
        r = D - lv
        cnt = len(key)
        if r == 0:
            for i in range(cnt):
                prevdup, c = _py_dup(rc, prevdup, C[st[i]] if enc else 0, n - total)
                total += c
                okey.append(key[i])
                ocnt.append(c)
            break
        shift = 3 * (r - 1)
        rb = int(r > 1)
        occ, dr = [0] * cnt, [0] * cnt
        for i in range(cnt):
            if rc.overrun():
                raise OctreeError("truncated stream")
            nb = nbs[i]
            n6 = sum(1 << k for k in range(6) if nb[k] >= 0)
            if r >= 2 and n6 == 0:
                s = st[i] if enc else 0
                ndi = en[i] - s if enc else 0
                if rc.bit(O_DFLAG + (min(ppc[i], 3) - 1) * 4 + min(r - 2, 3), int(ndi <= DMAX)):
                    two = rc.bit(O_TWO, int(ndi == 2))
                    vocc, prev = 0, 0
                    for p in range(two + 1):
                        rel = rc.direct(U[s + p] if enc else 0, 3 * r) & ((1 << (3 * r)) - 1)
                        if p and rel <= prev:
                            raise OctreeError("direct points out of order")
                        prev = rel
                        vocc |= 1 << (rel >> shift)
                        prevdup, c = _py_dup(rc, prevdup, C[s + p] if enc else 0, n - total)
                        total += c
                        okey.append((key[i] << (3 * r)) | rel)
                        ocnt.append(c)
                    dr[i], occ[i] = 1, vocc
                    continue
            o = 0
            if enc:
                for j in range(st[i], en[i]):
                    o |= 1 << ((U[j] >> shift) & 7)
            base = ((rb * 3) * 64 + n6) * 64
            part = pc = 0
            ox, oy, oz = (occ[q] if q >= 0 else 256 for q in (nb[0], nb[2], nb[4]))
            ks = (O_SFL + rb * 64 + n6, O_NBO + ox * 256, O_NBO + N_NBO + oy * 256, O_NBO + 2 * N_NBO + oz * 256)
            if rc.mix(ks, WS[int(n6 == 0)], int(o != 0 and o & (o - 1) == 0)):
                tn2 = 1
                cc = (o & -o).bit_length() - 1 if enc else 0
                for j in range(3):
                    ks = (O_SPF + (rb * 64 + n6) * 8 + tn2, O_SPN + ox * 8 + tn2, O_SPN + 2056 + oy * 8 + tn2,
                          O_SPN + 4112 + oz * 8 + tn2)
                    tn2 = (tn2 << 1) | rc.mix(ks, WP[j], (cc >> (2 - j)) & 1)
                occ[i] = 1 << (tn2 & 7)
                continue
            for c in range(8):
                l3 = 0
                for a in range(3):
                    m = AX[a]
                    if c & m:
                        lo = (part >> (c ^ m)) & 1
                    else:
                        q = nb[2 * a]
                        lo = int(q >= 0 and (occ[q] >> (c | m)) & 1)
                    l3 |= lo << a
                bit = 1
                if pc >= 2 or 8 - c > 2 - pc:
                    tn = (1 << c) | part
                    ks = (base + min(pc, 2) * 4096 + c * 8 + l3, O_PART + tn * 8 + l3,
                          O_NBO + ox * 256 + tn, O_NBO + N_NBO + oy * 256 + tn, O_NBO + 2 * N_NBO + oz * 256 + tn)
                    bit = rc.mix(ks, W[min(pc, 2) * 2 + int(n6 == 0)], (o >> c) & 1)
                part |= bit << c
                pc += bit
            occ[i] = part
        fc, tot = [0] * cnt, 0
        for i in range(cnt):
            fc[i] = tot
            if not dr[i]:
                tot += bin(occ[i]).count("1")
        if tot > n:
            raise OctreeError("more cells than points")
        nkey, nppc, nnbs, nst, nen = [], [], [], [], []
        for i in range(cnt):
            if dr[i]:
                continue
            j = st[i] if enc else 0
            pcnt = bin(occ[i]).count("1")
            for c in range(8):
                if not (occ[i] >> c) & 1:
                    continue
                nkey.append((key[i] << 3) | c)
                nppc.append(pcnt)
                if enc:
                    nst.append(j)
                    while j < en[i] and (U[j] >> shift) & 7 == c:
                        j += 1
                    nen.append(j)
                bn = [0] * 6
                for a in range(3):
                    m = AX[a]
                    if c & m:
                        bn[2 * a] = _child_at(occ, dr, fc, i, c ^ m)
                        bn[2 * a + 1] = _child_at(occ, dr, fc, nbs[i][2 * a + 1], c ^ m)
                    else:
                        bn[2 * a] = _child_at(occ, dr, fc, nbs[i][2 * a], c | m)
                        bn[2 * a + 1] = _child_at(occ, dr, fc, i, c | m)
                nnbs.append(bn)
        key, ppc, nbs, st, en = nkey, nppc, nnbs, nst, nen
    if total != n:
        raise OctreeError("point count mismatch")
    if enc:
        return rc.finish()
    if rc.pos != len(rc.buf):
        raise OctreeError("stream length does not match")
    return okey, ocnt


def _neighbours(xyz, K, i, window: int, keep: int):
    """(the up to ``keep`` nearest of the previous ``window`` points by L1 cell distance as
    (distance, value), nearest first, a later point before an earlier one of equal distance;
    their prediction ⌊(Σ ω k + ⌊Σω/2⌋) / Σω⌋ with ω = ⌊65536/(1 + δ)⌋ + 1, 0 with none)."""
    px, py, pz = xyz[i]
    best = []
    for j in range(i - 1, max(-1, i - window - 1), -1):
        qx, qy, qz = xyz[j]
        dd = abs(px - qx) + abs(py - qy) + abs(pz - qz)
        s = len(best)
        while s > 0 and best[s - 1][0] > dd:
            s -= 1
        if s < keep:
            best.insert(s, (dd, K[j]))
            del best[keep:]
    sw = swk = 0
    for dd, k in best:
        w = 65536 // (1 + dd) + 1
        sw += w
        swk += w * k
    return best, ((swk + sw // 2) // sw if best else 0)


def _py_attrs(enc, xyz, K, buf=None):
    """The reference of ``attrs`` in _octree.c: the stream (enc), or the decoded values."""
    rc = _RC(N_KM * NBITS, None if enc else bytes(buf))
    pe = 0
    for i in range(len(K)):
        if rc.overrun():
            raise OctreeError("truncated stream")
        best, pred = _neighbours(xyz, K, i, KW, 3)
        ctx = 0
        if best:
            vals = [k for _, k in best]
            ctx = 1 + (min(_lg(best[0][0]), 5) * 8 + min(_lg(max(vals) - min(vals)), 7)) * 4 + min(_lg(pe), 3)
        r = rc.sint(ctx * NBITS, K[i] - pred if enc else 0)
        if not enc:
            if not 0 <= pred + r < K_LIMIT:
                raise OctreeError("attribute out of range")
            K[i] = pred + r
        pe = r
    if enc:
        return rc.finish()
    if rc.pos != len(rc.buf):
        raise OctreeError("stream length does not match")
    return K


KW2, NK2 = 64, 4
N_NODE2 = 42 + 16 * 40
KM2_C, KM2_F, N_KM2 = 49, 113, 178


def _level2(v: int) -> int:
    if v < 32:
        return v
    b = _lg(v)
    return 32 + min(4 * (b - 5) + (((v + 1) >> (b - 2)) & 3), 31)


def _sbin(v: int) -> int:
    return 2 * min(_lg(v), 3) + int(v < 0)


def _py_attrs2(enc, xyz, K, buf=None):
    """The reference of ``attrs2`` in _octree.c (attribute coder 2): the stream (enc), or the
    decoded values."""
    rc = _RC(N_KM2 * N_NODE2, None if enc else bytes(buf))
    W = [[65536 // 3] * 3 for _ in range(36)]
    for i in range(len(K)):
        if rc.overrun():
            raise OctreeError("truncated stream")
        best, pred = _neighbours(xyz, K, i, KW2, NK2)
        ca = cc = cf = 0
        if best:
            vals = [k for _, k in best]
            ca = 1 + min(_lg(best[0][0]), 5) * 8 + min(_lg(max(vals) - min(vals)), 7)
            cc = _level2(pred)
            cf = 1 + _sbin(vals[0] - pred) * 8 + _sbin(vals[1] - pred if len(vals) > 1 else 0)
        ms = (ca * N_NODE2, (KM2_C + cc) * N_NODE2, (KM2_F + cf) * N_NODE2)
        ws = 18 if best else 0
        r = K[i] - pred if enc else 0
        if rc.mix([m for m in ms], W[ws], int(r != 0)):
            neg = rc.mix([m + 1 for m in ms], W[ws + 1], int(r < 0))
            v = abs(r)
            nn = v.bit_length() - 1 if enc else 0
            q = 0
            while rc.mix([m + 2 + q for m in ms], W[ws + 2 + min(q, 7)], int(q < nn)):
                q += 1
                if q >= 40:
                    raise OctreeError("attribute residual too long")
            nn = q
            mb = min(nn, 4)
            u = 1
            for t in range(mb):
                node = 42 + 16 * nn + u
                u = 2 * u + rc.mix([m + node for m in ms], W[ws + 10 + min(nn, 7)], (v >> (nn - 1 - t)) & 1)
            if nn > mb:
                u = (u << (nn - mb)) | rc.direct(v, nn - mb)
            r = -u if neg else u
        else:
            r = 0
        if not enc:
            if not 0 <= pred + r < K_LIMIT:
                raise OctreeError("attribute out of range")
            K[i] = pred + r
    if enc:
        return rc.finish()
    if rc.pos != len(rc.buf):
        raise OctreeError("stream length does not match")
    return K


def _lg(v: int) -> int:
    return (abs(v) + 1).bit_length() - 1
