"""Bit-exact (lossless) coding of a point cloud: float32 xyz and any extra numeric per-point fields.

``encode(xyz, fields)`` gives bytes that ``decode`` turns back into the same bits (NaN payloads,
-0.0, infinities and denormals included), the same dtypes and shapes, and **the input order** of
the points: nothing is sorted, so the points come back in the order they went in.

xyz is coded in file order, which for LiDAR scans is the sensor's firing order. Each point is
predicted from the point K before it (K = 1 for files ring by ring such as KITTI's; the laser
count for organised files column by column; chosen per cloud, see :func:`lag`), rotated by the
median azimuth step between such points (an integer Q30 rotation stored in the header), in Q32
fixed point: the coordinate dominant in that point first, the other one from the ratio it
implies, z from the change of the horizontal L1 norm; after a point with a NaN or an infinity,
that point's bits as they are. Residuals are differences of monotone float32 ordinals (the float
bits with sign-magnitude flipped) between the actual value and the prediction, coded with an
adaptive binary range coder under contexts of the residuals' bit lengths.

Each extra field (and xyz too, when that is smaller) is coded as a column by the smallest of:
its integers (float bits as ordinals) predicted from the previous one or two values modulo
2^bits; a palette of its distinct values with the indices coded the same way (grids such as
KITTI's 0.01 intensity steps); byte planes compressed by zstd; the raw bytes. So a shuffled cloud
or random floats cost about what zstd does on byte planes.

The stream ends with the CRC-32 of the rest, checked before anything is decoded.

Every coding decision is integer arithmetic; the compiled core (``_lossless.c``) and the
pure-Python reference here give the same bytes (``python=True`` runs the reference, slowly).
Malformed input raises :class:`LosslessError`.
"""

from __future__ import annotations

import ctypes
import zlib

import numpy as np
import zstandard

from .native import native_library
from .rangecoder import AdaptiveCoder

MAGIC = b"RCLL"
VERSION = 1
MS = 2 + 64 + 64 * 3  # probabilities of one model: zero, sign, bit-length tree, mantissa
NCTX = 33  # xyz contexts: bit lengths 0..32 of a residual
LIM62 = 1 << 62
RAW, PLANES, INTS, PALETTE = 0, 1, 2, 3
XYZ_MODEL, XYZ_COLUMNS = 0, 1
# Above the best ratios the range coder can reach: a decision costs at least 0.00156 bits, a value
# takes one decision, a point three.
VALUES_PER_BYTE, POINTS_PER_BYTE = 8192, 2048
ZSTD_RATIO = 65536  # above zstd's best (a 128 kB block as 4 bytes)
MAX_VALUES = 1 << 36
MAX_FIELDS = 4096
INT_KINDS = "biumM"  # mapped to integers; floats of 2, 4 and 8 bytes too


class LosslessError(ValueError):
    """Malformed or truncated lossless stream."""


# --------------------------------------------------------------------------- compiled core
def _load():
    lib = native_library("_lossless")
    if lib is None:
        return None
    P, I = ctypes.c_void_p, ctypes.c_int64
    for name in ("rll_xyz_encode", "rll_xyz_decode"):
        getattr(lib, name).argtypes = [I, P, I, I, I, P, I]
        getattr(lib, name).restype = I
    for name in ("rll_ints_encode", "rll_ints_decode"):
        getattr(lib, name).argtypes = [I, P, I, I, P, I]
        getattr(lib, name).restype = I
    return lib


_LIB = _load()


def compiled() -> bool:
    """Whether the compiled core is loaded (else the pure-Python reference runs, with the same
    bytes, some 100 to 300 times slower)."""
    return _LIB is not None


# --------------------------------------------------------------------------- reference coder
class _Coder(AdaptiveCoder):
    """The range coder of _lossless.c (the shared adaptive binary coder, ``MS`` models a context)
    with its 16-bit direct chunks and residuals: encodes when ``buf`` is None, else decodes."""

    def __init__(self, nmodels: int, buf: bytes | None = None):
        super().__init__(nmodels * MS, buf)

    def direct(self, v: int, n: int) -> int:
        out = 0
        while n > 0:
            k = min(n, 16)
            n -= k
            c = (v >> n) & ((1 << k) - 1)
            self.range >>= k
            if self.enc:
                self.low += c * self.range
            else:
                c = min(self.code // self.range, (1 << k) - 1)
                self.code -= c * self.range
            self.norm()
            out = (out << k) | c
        return out

    def res(self, m: int, v: int = 0) -> tuple[int, int]:
        """code_res of _lossless.c: (the residual, its bit length)."""
        base = m * MS
        if not self.bit(base, int(v != 0)):
            return 0, 0
        neg = self.bit(base + 1, int(v < 0))
        mag = abs(v)
        n = mag.bit_length() - 1 if self.enc else 0
        node = 1
        for k in range(5, -1, -1):
            node = 2 * node + self.bit(base + 2 + node, (n >> k) & 1)
        n = node - 64
        w = 1
        if n >= 1:
            mt = base + 66 + 3 * n
            b1 = self.bit(mt, (mag >> (n - 1)) & 1)
            w = (w << 1) | b1
            if n >= 2:
                w = (w << 1) | self.bit(mt + 1 + b1, (mag >> (n - 2)) & 1)
                w = (w << (n - 2)) | self.direct(mag, n - 2)
        return (-w if neg else w), n + 1



def _clamp62(v: int) -> int:
    return LIM62 if v > LIM62 else (-LIM62 if v < -LIM62 else v)


def _ord_fix(s: int) -> int:
    u = s if s >= 0 else (-(s + 1)) | 0x80000000
    E, m = (u >> 23) & 255, (u & 0x7FFFFF) | (1 << 23)
    if E == 255 or E - 118 > 38:
        mag = LIM62
    elif E == 0:
        mag = 0
    elif E >= 118:
        mag = m << (E - 118)
    else:
        mag = 0 if 118 - E >= 24 else m >> (118 - E)
    return -mag if s < 0 else mag


def _fix_ord(v: int) -> int:
    mag = abs(v)
    if not mag:
        return 0
    bl = mag.bit_length()
    m = mag >> (bl - 24) if bl >= 24 else mag << (24 - bl)
    u = ((bl + 94) << 23) | (m & 0x7FFFFF)
    return -u - 1 if v < 0 else u


def _ratio(a: int, b: int, den: int) -> int:
    if not den:
        return a
    q = abs(a * b) // abs(den)
    return _clamp62(q if (a * b < 0) == (den < 0) else -q)


def _wrap(v: int, w: int) -> int:
    v &= (1 << w) - 1
    return v - (1 << w) if v >> (w - 1) else v


def _py_coord(rc: _Coder, m: int, col: list, i: int, p: int) -> int:
    """code_coord of _lossless.c: col[i] predicted by the ordinal p under model m; returns the
    residual's bit length (at most NCTX - 1)."""
    r, bl = rc.res(m, _wrap(col[i] - p, 32) if rc.enc else 0)
    if not rc.enc:
        col[i] = _wrap(p + r, 32)
    return min(bl, NCTX - 1)


def _finite(s: int) -> bool:
    u = s if s >= 0 else -(s + 1)
    return (u >> 23) & 255 != 255


def _py_xyz(o: list, K: int, C: int, S: int, buf: bytes | None = None):
    """xyz of _lossless.c over ordinal lists o = [ox, oy, oz]: bytes, or decodes into o."""
    rc = _Coder(3 * NCTX, buf)
    c1 = 0
    ox, oy, oz = o
    for i in range(len(ox)):
        if not rc.enc and rc.pos > len(buf):
            return -1
        j = i - K if i >= K else i - 1
        if j >= 0 and not (_finite(ox[j]) and _finite(oy[j]) and _finite(oz[j])):
            b1 = _py_coord(rc, c1, ox, i, ox[j])
            _py_coord(rc, NCTX + b1, oy, i, oy[j])
            _py_coord(rc, 2 * NCTX + b1, oz, i, oz[j])
            c1 = b1
            continue
        A, B, Z = (_ord_fix(ox[j]), _ord_fix(oy[j]), _ord_fix(oz[j])) if j >= 0 else (0, 0, 0)
        RA = _clamp62((C * A - S * B) >> 30)
        RB = _clamp62((S * A + C * B) >> 30)
        dom = abs(A) >= abs(B)
        f, g = (ox, oy) if dom else (oy, ox)
        Rf, Rg = (RA, RB) if dom else (RB, RA)
        b1 = _py_coord(rc, c1, f, i, _fix_ord(Rf))
        Vf = _ord_fix(f[i])
        _py_coord(rc, NCTX + b1, g, i, _fix_ord(_ratio(Rg, Vf, Rf)))
        Vg = _ord_fix(g[i])
        _py_coord(rc, 2 * NCTX + b1, oz, i, _fix_ord(_ratio(Z, abs(Vf) + abs(Vg), abs(RA) + abs(RB))))
        c1 = b1
    return rc.finish() if rc.enc else rc.pos


def _py_ints(s: list, w: int, pred: int, buf: bytes | None = None):
    """ints of _lossless.c over the list s: bytes, or decodes into s."""
    rc = _Coder(65, buf)
    p1 = p2 = ctx = 0
    for i in range(len(s)):
        if not rc.enc and rc.pos > len(buf):
            return -1
        p = 0 if pred == 0 else (p1 if pred == 1 else 2 * p1 - p2)
        r, ctx = rc.res(ctx, _wrap(s[i] - p, w) if rc.enc else 0)
        if not rc.enc:
            s[i] = _wrap(p + r, w)
        p2, p1 = p1, s[i]
    return rc.finish() if rc.enc else rc.pos


# --------------------------------------------------------------------------- core calls
def _run_encode(fn, n_values: int, args: list) -> bytes:
    for cap in (2 * 8 * n_values + 4096, 24 * n_values + 4096):
        out = np.empty(cap, np.uint8)
        n = fn(*args, out.ctypes.data, cap)
        if n >= 0:
            return out[:n].tobytes()
        if n != -3:
            raise MemoryError("lossless coder")
    raise AssertionError("lossless coder output bound")


def _check_consumed(n: int, length: int):
    if n == -2:
        raise MemoryError("lossless coder")
    if n == -1:
        raise LosslessError("coded stream ends early")
    if n != length:
        raise LosslessError("coded stream length does not match")


def _check_count(count: int, length: int, per_byte: int = VALUES_PER_BYTE):
    if count > per_byte * length:
        raise LosslessError("more values than the coded stream can hold")


def xyz_encode(xyz: np.ndarray, K: int, C: int, S: int, python: bool = False) -> bytes:
    """The coded stream of float32 points ``xyz`` (N × 3), each predicted from the point ``K``
    before it under the rotation (C, S)."""
    bits = np.ascontiguousarray(xyz, np.float32).view(np.uint32)
    if _LIB is None or python:
        o = to_ints(np.ascontiguousarray(bits.T).reshape(-1).view(np.float32)).reshape(3, -1)
        return _py_xyz([r.tolist() for r in o], K, C, S)
    return _run_encode(_LIB.rll_xyz_encode, bits.size, [len(bits), bits.ctypes.data, K, C, S])


def xyz_decode(buf: bytes, n: int, K: int, C: int, S: int, python: bool = False) -> np.ndarray:
    """The float32 points (n × 3) of an :func:`xyz_encode` stream."""
    _check_count(n, len(buf), POINTS_PER_BYTE)
    if _LIB is None or python:
        o = [[0] * n for _ in range(3)]
        _check_consumed(_py_xyz(o, K, C, S, buf), len(buf))
        f = from_ints(np.array(o, np.int64).reshape(-1), np.dtype(np.float32)).reshape(3, n)
        return np.ascontiguousarray(f.T)
    out = np.zeros((n, 3), np.float32)
    src = np.frombuffer(buf, np.uint8) if buf else np.zeros(1, np.uint8)
    _check_consumed(_LIB.rll_xyz_decode(n, out.ctypes.data, K, C, S, src.ctypes.data, len(buf)), len(buf))
    return out


def ints_encode(s: np.ndarray, w: int, pred: int, python: bool = False) -> bytes:
    """The coded stream of w-bit integers ``s`` (int64), each predicted by ``pred`` (0: zero,
    1: the previous one, 2: linear from the previous two)."""
    s = np.ascontiguousarray(s, np.int64)
    if _LIB is None or python:
        return _py_ints(s.tolist(), w, pred)
    return _run_encode(_LIB.rll_ints_encode, len(s), [len(s), s.ctypes.data, w, pred])


def ints_decode(buf: bytes, n: int, w: int, pred: int, python: bool = False) -> np.ndarray:
    """The n int64 values of an :func:`ints_encode` stream."""
    _check_count(n, len(buf))
    if _LIB is None or python:
        s = [0] * n
        _check_consumed(_py_ints(s, w, pred, buf), len(buf))
        return np.array(s, np.int64)
    s = np.zeros(n, np.int64)
    src = np.frombuffer(buf, np.uint8) if buf else np.zeros(1, np.uint8)
    _check_consumed(_LIB.rll_ints_decode(n, s.ctypes.data, w, pred, src.ctypes.data, len(buf)), len(buf))
    return s


# --------------------------------------------------------------------------- byte streams
class _Reader:
    def __init__(self, buf: bytes):
        self.buf, self.pos = memoryview(buf), 0

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.buf):
            raise LosslessError("truncated lossless stream")
        self.pos += n
        return bytes(self.buf[self.pos - n:self.pos])

    def u8(self) -> int:
        return self.take(1)[0]

    def uvar(self) -> int:
        v = 0
        for k in range(10):
            b = self.u8()
            v |= (b & 0x7F) << (7 * k)
            if not b & 0x80:
                return v
        raise LosslessError("overlong integer")

    def svar(self) -> int:
        v = self.uvar()
        return (v >> 1) ^ -(v & 1)

    def block(self) -> bytes:
        return self.take(self.uvar())


def _uvar(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _svar(v: int) -> bytes:
    return _uvar((v << 1) ^ (v >> 63))


def _block(b: bytes) -> bytes:
    return _uvar(len(b)) + b


# --------------------------------------------------------------------------- columns
def _int_width(dt: np.dtype) -> int:
    """Bits of the integers a column of dtype ``dt`` maps to (0: byte planes only)."""
    if dt.kind in INT_KINDS and dt.itemsize in (1, 2, 4, 8):
        return 8 * dt.itemsize
    if dt.kind == "f" and dt.itemsize in (2, 4, 8):
        return 8 * dt.itemsize
    return 0


def to_ints(a: np.ndarray) -> np.ndarray:
    """The int64 integers of a flat native-order column: integers as they are (unsigned ones
    wrapped to signed), float bits as monotone ordinals (-0.0 is -1, +0.0 is 0)."""
    w = 8 * a.dtype.itemsize
    s = a.view(f"i{a.dtype.itemsize}").astype(np.int64)
    if a.dtype.kind == "f":
        s = np.where(s < 0, -(s & ((1 << (w - 1)) - 1)) - 1, s)
    return s


def from_ints(s: np.ndarray, dt: np.dtype) -> np.ndarray:
    """The inverse of :func:`to_ints` (``dt`` native order)."""
    w = 8 * dt.itemsize
    if dt.kind == "f":
        s = np.where(s < 0, (-(s + 1)) | np.int64(-1 << (w - 1)), s)
    return s.astype(f"i{dt.itemsize}").view(dt)


def _planes(a: np.ndarray, level: int) -> bytes:
    b = a.view(np.uint8).reshape(len(a), a.dtype.itemsize)
    return zstandard.ZstdCompressor(level=level).compress(np.ascontiguousarray(b.T).tobytes())


def _step_bits(d: np.ndarray) -> np.ndarray:
    """Bit lengths of the integers (exact in float64) ``d``, summed over the first axis."""
    e = (np.abs(d).view(np.int64) >> 52) - 1022  # zeros at -1022
    return np.maximum(e, 0).sum(axis=0)


TRIAL = 8192  # values of a column coded under each candidate model to choose one


def _trial(s: np.ndarray, w: int, python: bool) -> tuple[int, int]:
    """(bytes, predictor) of the predictor that codes the first TRIAL values smallest."""
    head = s[:TRIAL]
    return min((len(ints_encode(head, w, q, python)), q) for q in (0, 1, 2))


def encode_column(a: np.ndarray, python: bool = False, level: int = 19) -> bytes:
    """A column block for the flat native-order array ``a``: the integers or a palette of the
    distinct values, under the predictor that codes the first TRIAL values smallest (whichever
    of the two codes them smaller with the table), else zstd byte planes or the raw bytes,
    whichever is smallest."""
    raw = a.tobytes()
    if not len(a):
        return bytes([RAW]) + _block(b"")
    cands = [bytes([RAW]) + _block(raw)]
    w = _int_width(a.dtype)
    if w:
        s = to_ints(a)
        cost, pred = _trial(s, w, python)
        block = None
        n, m = len(s), min(len(s), TRIAL)
        if n >= 16 and len(np.unique(s[:TRIAL])) <= m // 8:
            uniq, idx = np.unique(s, return_inverse=True)
            idx = idx.reshape(-1)
            if len(uniq) <= n // 8:
                pc, pp = _trial(idx, 32, python)
                table = from_ints(uniq, a.dtype).tobytes()
                if pc * n // m + len(table) < cost * n // m:
                    coded = ints_encode(idx, 32, pp, python)
                    block = bytes([PALETTE]) + _uvar(len(uniq)) + table + bytes([pp]) + _block(coded)
        cands.append(block or bytes([INTS, pred]) + _block(ints_encode(s, w, pred, python)))
    fast = bytes([PLANES]) + _block(_planes(a, 3))
    if len(fast) < 1.1 * min(map(len, cands)):
        cands.append(fast)
        if len(fast) < 0.99 * len(raw):  # else the bytes are about incompressible
            cands.append(bytes([PLANES]) + _block(_planes(a, level)))
    return min(cands, key=len)


def decode_column(r: _Reader, dt: np.dtype, count: int, python: bool = False) -> np.ndarray:
    """The flat native-order array of ``count`` values of a column block."""
    mode, size = r.u8(), count * dt.itemsize
    if mode == RAW:
        b = r.block()
        if len(b) != size:
            raise LosslessError("raw column of the wrong length")
        return np.frombuffer(b, dt).copy()
    if mode == PLANES:
        z = r.block()
        if size > ZSTD_RATIO * len(z) + 4096:
            raise LosslessError("more bytes than the zstd column can hold")
        try:
            b = zstandard.ZstdDecompressor().stream_reader(z).read(size + 1)
        except zstandard.ZstdError as exc:
            raise LosslessError(f"bad zstd column: {exc}") from None
        if len(b) != size:
            raise LosslessError("zstd column of the wrong length")
        return np.ascontiguousarray(np.frombuffer(b, np.uint8).reshape(dt.itemsize, count).T).view(dt).reshape(-1)
    w = _int_width(dt)
    if mode == INTS and w:
        pred = r.u8()
        if pred > 2:
            raise LosslessError("unknown predictor")
        return from_ints(ints_decode(r.block(), count, w, pred, python), dt)
    if mode == PALETTE and w:
        nu = r.uvar()
        if not 1 <= nu <= count:
            raise LosslessError("bad palette size")
        table = np.frombuffer(r.take(nu * dt.itemsize), dt)
        pred = r.u8()
        if pred > 2:
            raise LosslessError("unknown predictor")
        idx = ints_decode(r.block(), count, 32, pred, python)
        if count and (idx.min() < 0 or idx.max() >= nu):
            raise LosslessError("palette index out of range")
        return table[idx]
    raise LosslessError(f"unknown column mode {mode}")


# --------------------------------------------------------------------------- xyz
MAX_LAG = 256  # the most lasers a column-by-column file may have


def lag(xyz: np.ndarray) -> int:
    """The reference lag K of the points, 1 to MAX_LAG: 1 for files ring by ring, the laser count
    for organised files column by column. The four lags after which z changes least over 512
    points, then of those and 1 the one after which x, y and z change least over 8192 points
    (summed bit lengths of the float32 ordinal steps: exact integers, the same everywhere)."""
    o = to_ints(np.ascontiguousarray(xyz[:8192 + MAX_LAG]).reshape(-1)).astype(np.float64).reshape(-1, 3)
    m = min(512, len(o) - MAX_LAG)
    if m < 64:
        return 1
    win = np.lib.stride_tricks.sliding_window_view(o[:m + MAX_LAG, 2], MAX_LAG + 1)[:m]
    first = np.argsort(_step_bits((win[:, 1:] - win[:, :1])), kind="stable")[:4] + 1
    m = len(o) - MAX_LAG
    cost = [(int(_step_bits(o[k:k + m] - o[:m]).sum()), int(k)) for k in sorted({1, *first.tolist()})]
    return min(cost)[1]


def _predictor(xyz: np.ndarray, python: bool) -> tuple[int, int, int]:
    """(K, C, S) for :func:`xyz_encode`: the lag of :func:`lag` or 1, whichever codes the first
    4096 points smaller, and its rotation."""
    K = lag(xyz)
    if K == 1:
        return (K, *rotation(xyz, K))
    head = np.ascontiguousarray(xyz[:4096])
    best = min((len(xyz_encode(head, k, *rotation(xyz, k), python)), k) for k in (1, K))[1]
    return (best, *rotation(xyz, best))


def rotation(xyz: np.ndarray, K: int = 1) -> tuple[int, int]:
    """(C, S): cos and sin of the median azimuth step from a point to the one ``K`` after it, in
    Q30, from IEEE-exact float64 arithmetic only (the same on every machine); (2^30, 0) with no
    steps."""
    step = max(1, (len(xyz) - K) // 32768)
    with np.errstate(all="ignore"):
        p = xyz.astype(np.float64)
        x0, y0, x1, y1 = p[:-K:step, 0], p[:-K:step, 1], p[K::step, 0], p[K::step, 1]
        cr, dt = x0 * y1 - y0 * x1, x0 * x1 + y0 * y1
        t = cr / dt
        t = t[np.isfinite(t) & (dt > 0) & (np.abs(t) < 0.05)]
    if len(t) < 8:
        return 1 << 30, 0
    t = float(np.median(t))
    c = 1.0 / np.sqrt(1.0 + t * t)
    return int(np.rint(c * (1 << 30))), int(np.rint(t * c * (1 << 30)))


def _encode_xyz(xyz: np.ndarray, python: bool, level: int) -> bytes:
    K, C, S = _predictor(xyz, python)
    model = bytes([XYZ_MODEL]) + _uvar(K) + _svar(C) + _svar(S) + _block(xyz_encode(xyz, K, C, S, python))
    if len(model) <= 0.6 * xyz.nbytes or (len(xyz) and len(_planes(xyz.reshape(-1), 3)) >= 1.1 * len(model)):
        return model  # zstd does not come near
    cols = bytes([XYZ_COLUMNS]) + b"".join(encode_column(np.ascontiguousarray(xyz[:, j]), python, level)
                                           for j in range(3))
    return min(model, cols, key=len)


def _decode_xyz(r: _Reader, n: int, python: bool) -> np.ndarray:
    kind = r.u8()
    if kind == XYZ_MODEL:
        K, C, S = r.uvar(), r.svar(), r.svar()
        if not 1 <= K <= max(n, 1) or abs(C) > 1 << 31 or abs(S) > 1 << 31:
            raise LosslessError("bad xyz predictor")
        return xyz_decode(r.block(), n, K, C, S, python)
    if kind == XYZ_COLUMNS:
        f32 = np.dtype(np.float32)
        return np.stack([decode_column(r, f32, n, python) for _ in range(3)], axis=1)
    raise LosslessError(f"unknown xyz mode {kind}")


# --------------------------------------------------------------------------- public API
def _native(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a if a.dtype.isnative else a.astype(a.dtype.newbyteorder("="))


def encode(xyz: np.ndarray, fields: dict | None = None, python: bool = False, level: int = 19) -> bytes:
    """Bit-exact coding of ``xyz`` (float32 of either byte order, N × 3; decoded as native
    float32) and ``fields`` (name -> array whose first dimension is N, of any bool, integer,
    float, complex, datetime or timedelta dtype; decoded with the same dtype and shape), the
    points in their input order. ``level`` is zstd's for the byte-plane fallback; ``python``
    runs the pure-Python reference (the same bytes). Raises ValueError for other input."""
    xyz = np.asarray(xyz)
    if xyz.dtype.kind != "f" or xyz.dtype.itemsize != 4 or xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be float32 N x 3, not {xyz.dtype} {xyz.shape}")
    xyz = _native(xyz).view(np.float32)
    n = len(xyz)
    fields = dict(fields or {})
    if len(fields) > MAX_FIELDS:
        raise ValueError("too many fields")
    out = [MAGIC, bytes([VERSION]), _uvar(n), _uvar(len(fields)), _encode_xyz(xyz, python, level)]
    for name, arr in fields.items():
        arr = np.asarray(arr)
        if not isinstance(name, str):
            raise ValueError("field names must be strings")
        if arr.dtype.kind not in "biufcmM" or arr.dtype.itemsize > 16:
            raise ValueError(f"field {name!r}: dtype {arr.dtype} is not numeric")
        if arr.ndim < 1 or arr.shape[0] != n:
            raise ValueError(f"field {name!r}: first dimension must be {n}, not {arr.shape}")
        out += [_block(name.encode()), _block(arr.dtype.str.encode()), _uvar(arr.ndim - 1)]
        out += [_uvar(d) for d in arr.shape[1:]]
        out.append(encode_column(_native(arr).reshape(-1), python, level))
    body = b"".join(out)
    return body + zlib.crc32(body).to_bytes(4, "little")


def _dtype(s: bytes) -> np.dtype:
    try:
        dt = np.dtype(s.decode("ascii"))
    except Exception:  # numpy parses dtype strings with its own grammar (SyntaxError and all)
        raise LosslessError("bad field dtype") from None
    if dt.kind not in "biufcmM" or dt.itemsize > 16 or dt.itemsize == 0 or dt.shape or dt.str.encode() != s:
        raise LosslessError("bad field dtype")
    return dt


def decode(buf: bytes, python: bool = False) -> tuple[np.ndarray, dict]:
    """(xyz float32 N × 3, fields) of an :func:`encode` stream, bit for bit, in the input order."""
    buf = bytes(buf)
    if buf[:4] != MAGIC:
        raise LosslessError("not a lossless point stream")
    if buf[4:5] != bytes([VERSION]):
        raise LosslessError("unknown lossless stream version")
    if len(buf) < 9 or zlib.crc32(buf[:-4]) != int.from_bytes(buf[-4:], "little"):
        raise LosslessError("lossless stream damaged (checksum)")
    return decode_body(buf[:-4], python)


def decode_body(buf: bytes, python: bool = False) -> tuple[np.ndarray, dict]:
    """:func:`decode` of a stream without its checksum (the same checks on everything else)."""
    r = _Reader(buf)
    if r.take(4) != MAGIC or r.u8() != VERSION:
        raise LosslessError("not a lossless point stream")
    n, nf = r.uvar(), r.uvar()
    if n > VALUES_PER_BYTE * len(buf) or nf > MAX_FIELDS:
        raise LosslessError("implausible point or field count")
    xyz = _decode_xyz(r, n, python)
    fields = {}
    for _ in range(nf):
        try:
            name = r.block().decode()
        except UnicodeDecodeError:
            raise LosslessError("bad field name") from None
        dt = _dtype(r.block())
        nd = r.uvar()
        if nd > 8:
            raise LosslessError("too many field dimensions")
        shape = (n, *(r.uvar() for _ in range(nd)))
        count = int(np.prod(shape, dtype=object))
        if count > MAX_VALUES or name in fields:
            raise LosslessError("implausible field")
        ndt = dt.newbyteorder("=")
        a = decode_column(r, ndt, count, python)
        if dt.kind == "b" and count and a.view(np.uint8).max() > 1:
            raise LosslessError("bool field out of range")
        fields[name] = a.astype(dt, copy=False).reshape(shape)
    if r.pos != len(r.buf):
        raise LosslessError("trailing bytes after the lossless stream")
    return xyz, fields
