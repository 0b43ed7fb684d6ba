"""Context coding of ring-ordered points and their intensity (``points`` payload v2 and later).

One pass over the rings in coding order codes, per point: the column step, the range residual,
the elevation and azimuth offset residuals, then the intensity residual, under contexts built from
already coded neighbours: the previous point of the ring and the nearest-column point of the ring
coded before it. ``level`` (1..9, :data:`LEVELS`; the caller records it) picks the coder:

- 1-4: static per-frame tables and four interleaved rANS states (``_rans.h``, reference
  levels_rans.py), more contexts at the higher of them; the fastest.
- 5 (:data:`DEFAULT_LEVEL`): an adaptive binary range coder (LZMA-style carry handling, two-rate
  probabilities); integers are binarised as zero flag, sign, unary exponent and two modelled
  mantissa bits, the other mantissa bits raw. docs/FORMAT.md specifies it bit for bit.
- 6-9: level 5's geometry, and intensity from 3, 4, 6 or 10 context models per binary decision
  mixed in the logistic domain (``_rans_cm.h``, reference levels_cm.py); the smallest.

The compiled core (``_core.c`` and the headers it includes, built at install time) and the
pure-Python reference give the same bytes at every level; the reference runs when the compiled
core is missing (about 100x slower). Only integer arithmetic decides anything.
"""

from __future__ import annotations

import ctypes

import numpy as np

from .native import native_library

from .rangecoder import (HALF, K_LIMIT, LIMIT, NBITS, NEXP, TOP, BitCoder, CoreError,  # noqa: F401
                         dc_ctx, lg, nearest)

N_DC, N_R, N_O, N_IB, N_IR = 5, 8 * 3 * 3 * 6 + 6, 8 * 4 * 3, 6 * 8 * 4, 8
N_I = N_IB + 8 * 4
LEVELS = range(1, 10)
DEFAULT_LEVEL = 5


# --------------------------------------------------------------------------- compiled core
def _load():
    lib = native_library("_core")
    if lib is None:
        return None
    P, I = ctypes.c_void_p, ctypes.c_int64
    for name, last in (("rpt_encode", [P, I]), ("rpt_decode", [P, I])):
        f = getattr(lib, name)
        f.argtypes = [I, P, I, I, P, P, P, P, P, I, P] + last
        f.restype = I
    for name, last in (("rpt_encode_level", [P, I]), ("rpt_decode_level", [P, I])):
        f = getattr(lib, name)
        f.argtypes = [I, I, P, I, I, P, P, P, P, P, I, P] + last
        f.restype = I
    return lib


_LIB = _load()


def compiled() -> bool:
    """Whether the compiled core is loaded (else the pure-Python reference runs)."""
    return _LIB is not None


class SlowCoreWarning(UserWarning):
    """The ``points`` codec runs its pure-Python reference: the compiled core was not built."""


_WARNED = [False]
SLOW_CORE_MESSAGE = ("the points codec's compiled core is not built (no C compiler at install?): points runs about "
                     "100x slower in pure Python, with the same bytes; install a C compiler and reinstall reccodec")


def warn_if_slow() -> None:
    """Warn once per process (:class:`SlowCoreWarning`) when the pure-Python reference stands in
    for the compiled core."""
    if _LIB is None and not _WARNED[0]:
        _WARNED[0] = True
        import warnings

        warnings.warn(SLOW_CORE_MESSAGE, SlowCoreWarning, stacklevel=3)


def check_level(level) -> int:
    """The level as an int, or ValueError when it is not one of :data:`LEVELS`."""
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or int(level) not in LEVELS:
        raise ValueError(f"points coder level must be an integer from {LEVELS.start} to {LEVELS.stop - 1}, "
                         f"got {level!r}")
    return int(level)


def _ptr(a):
    return None if a is None else a.ctypes.data


def _i64(a):
    return np.ascontiguousarray(a, dtype=np.int64)


_I32 = np.iinfo(np.int32)


def _i32(a):
    """``a`` as contiguous int32 (as it is when it is one); ValueError for a value beyond 32 bits."""
    a = np.asarray(a)
    if a.dtype != np.int32:
        if a.size and (a.min() < _I32.min or a.max() > _I32.max):
            raise ValueError("points coder: a value out of range (columns must not decrease within a ring)")
        a = a.astype(np.int32)
    return np.ascontiguousarray(a)


def encode(counts, dtyp: int, treset: int, c, R, X, Y, K=None, Krest=None, python: bool = False, *,
           level: int = DEFAULT_LEVEL) -> bytes:
    """The coded stream of ring points (coding order, rings of ``counts`` points) and intensities,
    at ``level`` (1 fastest .. 9 smallest, see :data:`LEVELS`); decode with the same level.
    c, R, X and Y go to the compiled core as int32 (no copy when they are)."""
    level = check_level(level)
    counts = _i64(counts)
    c, R, X, Y = map(_i32, (c, R, X, Y))
    K = None if K is None else _i64(K)
    Krest = None if Krest is None else _i64(Krest)
    if _LIB is None or python:
        if not python:
            warn_if_slow()
        return _py_level(level).run(True, counts, dtyp, treset, c, R, X, Y, K, Krest)
    nrest = 0 if Krest is None else len(Krest)
    nv = len(c) * (5 if K is not None else 4) + nrest
    args = (level, len(counts), counts.ctypes.data, int(dtyp), int(treset), c.ctypes.data, R.ctypes.data,
            X.ctypes.data, Y.ctypes.data, _ptr(K), nrest, _ptr(Krest))
    for cap in (3 * nv // 2 + 65536, 100 * nv + 65536):  # 1.5 B a value first (streams take 0.25-0.85)
        out = np.empty(cap, np.uint8)
        n = _LIB.rpt_encode_level(*args, out.ctypes.data, cap)
        if n >= 0:
            return out[:n].tobytes()
        if n == -5:
            raise ValueError("points coder: a value out of range (columns must not decrease within a ring)")
        if n != -3:
            raise MemoryError("points coder")
    raise AssertionError("points coder output bound")


def decode(buf: bytes, counts, dtyp: int, treset: int, has_k: bool, nrest: int, python: bool = False, *,
           level: int = DEFAULT_LEVEL):
    """(c, R, X, Y as int32, K or None, Krest or None as int64) from a stream of :func:`encode` at ``level``."""
    level = check_level(level)
    counts = _i64(counts)
    nr = int(counts.sum())
    if _LIB is None or python:
        if not python:
            warn_if_slow()
        c, R, X, Y = (np.zeros(nr, np.int32) for _ in range(4))
        K = np.zeros(nr, np.int64) if has_k else None
        Kr = np.zeros(nrest, np.int64) if has_k else None
        _py_level(level).run(False, counts, dtyp, treset, c, R, X, Y, K, Kr, buf)
        return c, R, X, Y, K, Kr
    # one block for every output, c, R, X, Y as int32 first (a decoded stream writes each value,
    # a failed one is not returned)
    nk, nkr = (nr, nrest) if has_k else (0, 0)
    out = np.empty(2 * nr + nk + nkr, np.int64)
    p = out.ctypes.data
    if isinstance(buf, bytes) and buf:
        src = buf
    else:
        src = np.frombuffer(buf, np.uint8) if len(buf) else np.zeros(1, np.uint8)
        src = src.ctypes.data
    n = _LIB.rpt_decode_level(level, len(counts), counts.ctypes.data, int(dtyp), int(treset), p, p + 4 * nr,
                              p + 8 * nr, p + 12 * nr, p + 16 * nr if has_k else None, nkr,
                              p + 8 * (2 * nr + nk) if has_k else None, src, len(buf))
    if n == -2:
        raise MemoryError("points coder")
    if n < 0:
        raise CoreError("malformed ring stream")
    if n != len(buf):
        raise CoreError("ring stream length does not match")
    v = out[:2 * nr].view(np.int32)
    c, R, X, Y = v[:nr], v[nr:2 * nr], v[2 * nr:3 * nr], v[3 * nr:]
    if not has_k:
        return c, R, X, Y, None, None
    return c, R, X, Y, out[2 * nr:3 * nr], out[3 * nr:]


# --------------------------------------------------------------------------- reference
def _r_ctx(hasB, B, Bp, reset, dc, dtyp, peR):
    q = min(lg(peR), 5)
    if not hasB:
        return 8 * 3 * 3 * 6 + q
    act = min(lg(B - Bp), 7)
    dcb = 2 if reset else int(dc > dtyp)
    rb = int(B >= 512) + int(B >= 2048)
    return ((act * 3 + dcb) * 3 + rb) * 6 + q


def _o_ctx(eR, reset, R, prev):
    rb = min(max(lg(R) - 8, 0), 3)
    return ((min(lg(eR), 3) + 4 * reset) * 4 + rb) * 3 + min(lg(prev), 2)


def _py_intensity(cd, counts, Kl, g, oI):
    """Mirrors ``intensity`` in _core.c: base points along the ring, then three lifting levels."""
    start = 0
    for n in counts.tolist():
        prev = pd = 0
        for t in range(0, n, 8):
            i = start + t
            pd = cd.value(oI + N_IB + g[i] * 4 + min(lg(pd), 3), Kl, i, prev, 0, K_LIMIT)
            prev = Kl[i]
        for h in (4, 2, 1):
            for t in range(h, n, 2 * h):
                i = start + t
                ka = Kl[i - h]
                kb = Kl[i + h] if t + h < n else ka
                pk = (ka + kb) >> 1
                m = oI + (min(lg(ka - kb), 5) * 8 + min(lg(pk), 7)) * 4 + (g[i] >> 2) * 2 + int((g[i] & 3) != 0)
                cd.value(m, Kl, i, pk, 0, K_LIMIT)
        start += n


def _py_run(enc_mode, counts, dtyp, treset, c, R, X, Y, K, Krest, buf=b"", level=5):
    """The reference: mirrors ``run`` in _core.c. Encodes from, or decodes into, the arrays; level 5,
    or 6-9 with levels_cm.py's intensity."""
    dtyp, treset = int(dtyp), int(treset)
    cd = BitCoder(N_DC + N_R + 2 * N_O + N_I + N_IR, None if enc_mode else bytes(buf))
    oR, oX = N_DC, N_DC + N_R
    oY, oI = oX + N_O, oX + 2 * N_O
    oIR = oI + N_I
    cl, Rl, Xl, Yl = (a.tolist() for a in (c, R, X, Y))
    Kl = K.tolist() if K is not None else None
    g = [0] * len(cl)
    start, pstart, pend = 0, -1, -1
    for n in counts.tolist():
        end, j = start + n, pstart
        hasref = pstart >= 0
        pdc, Bp, peR, peX = dtyp, 0, 0, 0
        for i in range(start, end):
            t = i - start
            md = dc_ctx(t, pdc, dtyp, treset)
            if enc_mode:
                dc = cl[i] - cl[i - 1] if t else cl[i]
                cd.uint(md, dc)
            else:
                dc = cd.uint(md)
                cl[i] = cl[i - 1] + dc if t else dc
                if cl[i] >= LIMIT:
                    raise CoreError("column out of range")
            reset = int(t == 0 or dc > treset)
            j, jr = nearest(cl, pend, j, cl[i]) if hasref else (j, -1)
            B = Rl[jr] if hasref else 0
            if t == 0:
                Bp = B
            pred = B if reset else Rl[i - 1]
            eR = cd.value(oR + _r_ctx(hasref, B, Bp, reset, dc, dtyp, peR), Rl, i, pred, 0, LIMIT)
            px, py = (0, 0) if reset else (Xl[i - 1], Yl[i - 1])
            eX = cd.value(oX + _o_ctx(eR, reset, Rl[i], peX), Xl, i, px, 1 - LIMIT, LIMIT)
            cd.value(oY + _o_ctx(eR, reset, Rl[i], eX), Yl, i, py, 1 - LIMIT, LIMIT)
            if Kl is not None:
                g[i] = min(lg(eR), 3) + 4 * reset
            pdc, Bp, peR, peX = (dc if t else dtyp), B, eR, eX
        if n:
            pstart, pend = start, end
        start = end
    if Kl is not None and level >= 6:
        from . import levels_cm

        levels_cm.intensity(cd, level, counts.tolist(), Kl, g, Rl, cl)
    elif Kl is not None:
        _py_intensity(cd, counts, Kl, g, oI)
    if Krest is not None:
        kr = Krest.tolist()
        prev = pd = 0
        for i in range(len(kr)):
            pd = cd.value(oIR + min(lg(pd), N_IR - 1), kr, i, prev, 0, K_LIMIT)
            prev = kr[i]
        if not enc_mode:
            Krest[:] = kr
    if enc_mode:
        return cd.finish()
    for a, lst in ((c, cl), (R, Rl), (X, Xl), (Y, Yl)) + (((K, Kl),) if K is not None else ()):
        a[:] = lst
    if cd.pos != len(cd.buf):
        raise CoreError("ring stream length does not match")
    return None


class _Adaptive:
    def __init__(self, level: int):
        self.level = level

    def run(self, *args):
        return _py_run(*args, level=self.level)


def _py_level(level: int):
    """The pure-Python reference of a level: a module or object with ``run(enc_mode, counts, dtyp,
    treset, c, R, X, Y, K, Krest, buf=b"")``."""
    if level <= 4:
        from . import levels_rans

        return levels_rans.Level(level)
    return _Adaptive(level)
