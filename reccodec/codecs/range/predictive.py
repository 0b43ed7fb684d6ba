"""Lossless coder for quantized range images (integer H×W, 0 = no return).

``encode_image(q, level)`` / ``decode_image(blob, shape)``. Blob layout (little-endian;
varints are unsigned LEB128)::

    b"RPQ" | version u8 | layout u8 | flags u8 (bit 0: predictor selection)
    | H, W, n_valid, n_runs, n_model, n_words (varints) | crc32 u32 of the rest
    | crc32 u32 of the decoded values (int32, decoding order) | model section (zstd)
    | ANS stream (n_words × u32)

The second checksum catches a decoder that disagrees with the encoder (for instance another
entropy-coder build quantising probabilities differently) instead of returning wrong pixels.

The model section holds the integer context-score weights, the class thresholds and one
token table per class (probabilities quantised to half-bit levels). The ANS stream carries,
in decoding order, the validity mask as alternating run lengths (empty, valid, empty, ...)
of the row-major pixels, then the valid pixels batch by batch.

Rows are decoded in steps ("batches"); each row has a reference row decoded in the step
before (layout 2: two seed rows without a reference, each growing one lane up and one down,
so four rows per step). A valid pixel is predicted from the previous valid pixel of its row
plus 0, ½ or 1 times the step between the same two columns of the reference row, the weight
chosen per pixel as the candidate with the smallest clipped errors around that column of the
reference row; a row therefore decodes with one cumulative sum. Residuals are zigzagged and
split into a token (0..15 literal, then exponent and mantissa bits) plus uniform low bits.
Tokens are coded with one static table per context class: a quantile bin of an integer score
of reference-row error activity, reference-row step, a mask gap before the pixel and the
number of valid reference pixels around it (seed rows have a class of their own). Every
decision the decoder repeats is integer arithmetic, so both sides agree bit for bit.
"""

from __future__ import annotations

import struct
import zlib

import constriction
import numpy as np
import zstandard

from ...errors import CodecError
from ..varint import read_varint, write_varint
from ..tables import LEVEL_P as _LEVEL_P
from ..tables import quantize_table as _quantize_table
from ..tables import table_model as _model

__all__ = ["encode_image", "decode_image", "QMAX"]

MAGIC = b"RPQ"
VERSION = 1
QMAX = 1 << 24  # largest pixel value
_MAX_PIXELS = (1 << 26) - 1  # keeps run lengths and residuals inside the token alphabet

_SPLIT = 16  # zigzag values below this are literal tokens
_NTOK = 64
_CAP = 6  # per-pixel error cap for predictor selection (window sums fit 5 bits)
_WIN = 2  # selection / activity window: columns j-2..j+2 of the reference row
_NLOG = 49  # _LOG4 saturates at 48
_ACTCAP = 4095  # per-pixel cap of the activity term (sums of 5 stay in int16)
_DEFAULT_K = 10  # context classes below level 6 (plus the seed-row class)
_MAX_K = 32  # most classes a model section may declare
_XMASK = (1 << 26) - 1  # decoded values are kept modulo 2^26 (no effect on valid data)
_DEFAULT_W = (19, 21, 420, -105)  # score weights (activity, step, gap, valid refs) for tiny images
_COLD = 8  # context block of rows decoded without a reference row (one class of their own)

# floor(4 * log2(1 + v)), exact integer arithmetic
_LOG4 = np.array([((v + 1) ** 4).bit_length() - 1 for v in range(4096)], dtype=np.int64)
_LOG4x = _LOG4 * _NLOG


def _token_tables():
    base = np.zeros(_NTOK, dtype=np.int64)
    nraw = np.zeros(_NTOK, dtype=np.int64)
    base[:_SPLIT] = np.arange(_SPLIT)
    for n in range(4, 26):
        mb = 1 if n < 24 else 2
        t0 = _SPLIT + 2 * (n - 4) + 2 * max(n - 24, 0)
        for mant in range(1 << mb):
            base[t0 + mant] = (1 << n) | (mant << (n - mb))
            nraw[t0 + mant] = n - mb
    return base, nraw


_TBASE, _TNRAW = _token_tables()
_TSIZE = (1 << _TNRAW).astype(np.int32)  # raw-bit alphabet sizes (2^3 .. 2^23)
_TBASE32 = _TBASE.astype(np.int32)
_TZIG = np.where(np.arange(_NTOK) < _SPLIT, (_TBASE >> 1) ^ -(_TBASE & 1), 0).astype(np.int32)
# probability weight of table level L >= 1 is 2^(-(L-1)/2); exact on any IEEE platform
_UNIFORM = constriction.stream.model.Uniform()
# window sums are packed: the three selection errors in bits 0-4, 5-9, 10-14, activity from bit 15;
# _SEL maps the low 15 bits to the candidate with the smallest sum (the first on ties)
_SB = 5
_SMASK = (1 << (3 * _SB)) - 1
_i = np.arange(1 << (3 * _SB))
_f = [(_i >> (_SB * w)) & ((1 << _SB) - 1) for w in range(3)]
_SEL = np.where(_f[2] < np.minimum(_f[0], _f[1]), 2, _f[1] < _f[0]).astype(np.uint8)
del _i, _f


class _Err(Exception):
    """Internal: malformed payload."""


# ----------------------------------------------------------------------------- helpers


# the header's varints: at most 6 bytes, canonical, malformed ones raise _Err
_HEAD_VARINT = dict(max_bytes=6, canonical=True, error=_Err, truncated="truncated header")


def _tokenize(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hybrid integer split of 0 <= u < 2^26: (token, raw low bits)."""
    tok = u.astype(np.int64)
    raw = np.zeros(len(tok), dtype=np.int64)
    big = np.flatnonzero(tok >= _SPLIT)
    if len(big):
        ub = tok.take(big)
        n = np.frexp(ub.astype(np.float64))[1].astype(np.int64) - 1  # floor(log2 u), exact
        mb = np.where(n < 24, 1, 2)
        sh = n - mb
        tok[big] = _SPLIT + 2 * (n - 4) + 2 * np.maximum(n - 24, 0) + ((ub >> sh) & ((1 << mb) - 1))
        raw[big] = ub & ((np.int64(1) << sh) - 1)
    return tok, raw


def _table_bits(hist: np.ndarray, lv: np.ndarray) -> float:
    p = _LEVEL_P[lv]
    h = hist[: len(lv)]
    pos = h > 0
    return float(-(h[pos] * np.log2(p[pos] / p.sum())).sum()) + 5.0 * len(lv)


def _mask_runs(m: np.ndarray) -> np.ndarray:
    """Alternating run lengths (empty, valid, ...) of the row-major mask."""
    f = m.reshape(-1)
    if f.size == 0:
        return np.zeros(0, dtype=np.int64)
    ch = np.flatnonzero(f[1:] != f[:-1]) + 1
    runs = np.diff(np.concatenate([[0], ch, [f.size]])).astype(np.int64)
    return np.concatenate([[0], runs]) if f[0] else runs


# ----------------------------------------------------------------------------- layout


def _batches(H: int, layout: int) -> list[list[tuple[int, int]]]:
    """Decoding steps, each a list of (row, reference row or -1); a reference lies in the step before.

    layout 0: one lane, top to bottom. layout k >= 1: 2^(k-1) seed rows spread over the image,
    each growing one lane upwards and one downwards (2^k lanes).
    """
    if layout == 0:
        return [[(r, r - 1)] for r in range(H)]
    S = min(1 << (layout - 1), max(H // 4, 1))
    bounds = [(k * H) // S for k in range(S + 1)]
    seeds = [(bounds[k] + bounds[k + 1]) // 2 for k in range(S)]
    steps = [[(r, -1) for r in seeds]]
    chains = []
    for k, sd in enumerate(seeds):
        chains.append((sd, list(range(sd - 1, bounds[k] - 1, -1))))
        chains.append((sd, list(range(sd + 1, bounds[k + 1]))))
    for k in range(max(len(c) for _, c in chains)):
        steps.append([(c[k], c[k - 1] if k else sd) for sd, c in chains if k < len(c)])
    return steps


_LAYOUT = 2


def _layout_for(H: int) -> int:
    return _LAYOUT if H >= 16 else 1 if H >= 4 else 0


class _Layout:
    """What both sides derive from the mask: pixel order, neighbour indices, window slots."""

    def __init__(self, m: np.ndarray, layout: int):
        H, W = m.shape
        self.H, self.W = H, W
        steps = _batches(H, layout)
        self.nb = len(steps)
        self.L = L = max((len(s) for s in steps), default=1)
        ref = [-1] * H
        lane = [0] * H
        batch = [0] * H
        roworder, sstart = [], []
        for k, st in enumerate(steps):
            sstart.append(len(roworder))
            for li, (r, rf) in enumerate(st):
                ref[r], lane[r], batch[r] = rf, li, k
                roworder.append(r)
        self.ref = ref
        ro_ = np.array(roworder, dtype=np.int64)
        refrow = np.array([ref[r] if ref[r] >= 0 else H for r in roworder], dtype=np.int64)
        self.roworder = ro_
        self.batch_o = np.array([batch[r] for r in roworder], dtype=np.int64)
        cnto = np.count_nonzero(m, axis=1)[ro_].astype(np.int64)
        self.cnto = cnto
        f = np.flatnonzero(m[ro_])
        n = len(f)
        self.n = n
        cols = f - np.repeat(np.arange(H, dtype=np.int64) * W, cnto)
        self.cols = cols
        self.flat = f + np.repeat((ro_ - np.arange(H)) * W, cnto)
        self.boff = np.concatenate([[0], np.cumsum(np.add.reduceat(cnto, sstart))]).tolist() if H else [0]
        startso = np.cumsum(cnto) - cnto
        rowstart = np.zeros(H, dtype=np.int64)
        rowstart[ro_] = startso
        fidx = startso[cnto > 0]
        self.fidx = fidx
        # per batch: local start of every row segment, then the batch length
        fb = np.searchsorted(fidx, self.boff).tolist()
        self.segs = [
            (fidx[fb[k] : fb[k + 1]] - self.boff[k]).tolist() + [self.boff[k + 1] - self.boff[k]]
            for k in range(self.nb)
        ]
        pvc = np.empty(n, dtype=np.int64)  # previous valid column; own column on first pixels
        pvc[1:] = cols[:-1]
        pvc[fidx] = cols[fidx]
        # decode index of the nearest valid pixel at or left of each column (else the row's first)
        src = np.full((H + 1, W), n, dtype=np.int64)  # n: slot holding 0 (no reference)
        np.cumsum(m, axis=1, dtype=np.int64, out=src[:H])
        src[:H] += (rowstart - 1)[:, None]
        np.maximum(src[:H], rowstart[:, None], out=src[:H])
        for k in np.flatnonzero(cnto == 0).tolist():  # empty rows pass on their reference's fill
            src[roworder[k]] = src[refrow[k]]
        base = np.repeat(refrow * W, cnto)
        srcf = src.reshape(-1)
        self.ib = srcf.take(base + cols)
        self.ic = srcf.take(base + pvc)  # = ib on first pixels, so their step is 0
        # context base: gap before the pixel, valid reference pixels at j-1..j+1
        mp = np.zeros((H + 1, W + 2), dtype=np.int8)
        mp[:H, 1:-1] = m
        nvg = mp[:, :-2] + mp[:, 1:-1] + mp[:, 2:]
        self.nv = nvg.reshape(-1).take(base + cols)
        self.gap = cols - pvc > 1
        # context block: gap * 4 + nv, or _COLD for rows without a reference
        ctx = (self.gap << 2) + self.nv.astype(np.int64)
        for k in np.flatnonzero((refrow == H) & (cnto > 0)).tolist():
            ctx[startso[k] : startso[k] + cnto[k]] = _COLD
        self.ctx = ctx
        # per-lane window slots: pixel (lane, j) at lane*wpad + j + _WIN
        self.wpad = wpad = W + 2 * _WIN
        self.span = L * wpad
        lane_o = np.array([lane[r] for r in roworder], dtype=np.int64)
        laneref_o = np.array([lane[ref[r]] if ref[r] >= 0 else 0 for r in roworder], dtype=np.int64)
        self.put = np.repeat(lane_o * wpad + _WIN, cnto) + cols
        self.get = np.repeat(laneref_o * wpad, cnto) + cols


# ----------------------------------------------------------------------------- encoder


class _RowWindows:
    """Encoder side: sums over columns j-2..j+2 of each pixel's reference row, all rows at once."""

    def __init__(self, lay: _Layout):
        H, wpad = lay.H, lay.wpad
        refpos = np.full(H + 1, H, dtype=np.int64)  # row H of the grid stays zero
        pos = {r: k for k, r in enumerate(lay.roworder.tolist())}
        refpos[:H] = [pos[lay.ref[r]] if lay.ref[r] >= 0 else H for r in lay.roworder.tolist()]
        self.size = (H + 1) * wpad
        self.put = np.repeat(np.arange(H, dtype=np.int64) * wpad + _WIN, lay.cnto) + lay.cols
        self.get = np.repeat(refpos[:H] * wpad, lay.cnto) + lay.cols

    def __call__(self, vals: np.ndarray) -> np.ndarray:
        z = np.zeros(self.size, dtype=vals.dtype)
        z[self.put] = vals
        return _wsum(z, np.empty(self.size - 2 * _WIN, dtype=vals.dtype)).take(self.get)


def _wsum(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out[i] = z[i] + ... + z[i + 2*_WIN]."""
    n = len(out)
    np.add(z[:n], z[1 : n + 1], out=out)
    for k in range(2, 2 * _WIN + 1):
        out += z[k : n + k]
    return out


def _analyse(x: np.ndarray, lay: _Layout, select: bool):
    """Residuals, reference-row steps and activities of every pixel (decode order)."""
    xz = np.append(x, 0)
    b = xz.take(lay.ib)
    d = b - xz.take(lay.ic)
    prev = np.empty_like(x)
    prev[1:] = x[:-1]
    prev[lay.fidx] = b[lay.fidx]
    dx = x - prev
    win = _RowWindows(lay)
    if select:
        a0 = np.minimum(np.abs(dx), _CAP)
        a0 += np.minimum(np.abs(dx - (d >> 1)), _CAP) << _SB
        a0 += np.minimum(np.abs(dx - d), _CAP) << (2 * _SB)
        sel = _SEL.take(win(a0.astype(np.int16)))
        e = dx - ((d * sel) >> 1)
    else:
        e = dx - (d >> 1)
    act = win(np.minimum(np.abs(e), _ACTCAP).astype(np.int16))
    return e, d, act


def _solve(A: list[list[float]], y: list[float]) -> list[float] | None:
    """Gaussian elimination with partial pivoting in plain floats (reproducible everywhere)."""
    n = len(y)
    M = [row[:] + [v] for row, v in zip(A, y)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(M[r][c]))
        if abs(M[p][c]) < 1e-9 * max(1.0, abs(M[c][c])):
            return None
        M[c], M[p] = M[p], M[c]
        for r in range(c + 1, n):
            f = M[r][c] / M[c][c]
            for k in range(c, n + 1):
                M[r][k] -= f * M[c][k]
    out = [0.0] * n
    for r in range(n - 1, -1, -1):
        out[r] = (M[r][n] - sum(M[r][k] * out[k] for k in range(r + 1, n))) / M[r][r]
    return out


def _fit_weights(e, fa, fd, lay) -> tuple[int, int, int, int]:
    """Least-squares weights of the context score, in units of _LOG4 (so 4 per bit) times 64.

    Features and target are small integers, so the normal equations are exact in float64
    whatever the summation order; the tiny solve is done in plain Python floats.
    """
    if lay.n < 256:
        return _DEFAULT_W
    sl = np.arange(0, lay.n, max(1, lay.n // 8192))
    sl = sl[lay.ctx.take(sl) != _COLD]  # seed rows have a class of their own
    if len(sl) < 64:
        return _DEFAULT_W
    X = np.stack([fa[sl], fd[sl], lay.gap[sl], lay.nv[sl], np.ones(len(sl))], axis=1).astype(np.float64)
    y = _LOG4.take(np.abs(e[sl]), mode="clip").astype(np.float64)
    beta = _solve((X.T @ X).tolist(), (X.T @ y).tolist())
    if beta is None:
        return _DEFAULT_W
    return tuple(int(min(max(round(64.0 * b), -32767), 32767)) for b in beta[:4])


def _thresholds(sv, sw, K: int) -> np.ndarray:
    """Up to K-1 increasing thresholds splitting the weighted sorted scores into near-equal classes."""
    if sv is None or len(sv) == 0 or K <= 1:
        return np.zeros(0, dtype=np.int64)
    c = np.cumsum(sw)
    targets = (np.arange(1, K) * int(c[-1])) // K
    thr = np.unique(sv[np.minimum(np.searchsorted(c, targets, side="right"), len(sv) - 1)])
    return thr[thr > sv[0]].astype(np.int64)


_CELLS = np.arange(_COLD * _NLOG * _NLOG)
_CELL_FA, _CELL_FD, _CELL_BLK = (_CELLS // _NLOG) % _NLOG, _CELLS % _NLOG, _CELLS // (_NLOG * _NLOG)


def _class_lut(thr, wa, wd, wg, wn) -> np.ndarray:
    """Class of every (context block, log-activity, log-step) cell; the cold block is class len(thr)+1."""
    s = wa * _CELL_FA + wd * _CELL_FD + wg * (_CELL_BLK >> 2) + wn * (_CELL_BLK & 3)
    out = np.full((_COLD + 1) * _NLOG * _NLOG, len(thr) + 1, dtype=np.uint8)
    out[: len(s)] = np.searchsorted(thr, s, side="right")
    return out


def encode_image(q: np.ndarray, level: int = 3) -> bytes:
    """Losslessly encode a 2-D integer image with values in [0, 2^24] (0 = no return).

    ``level`` 0..9: below 2 the predictor weight is fixed at ½ (faster, larger); from 6 on
    several context-class counts are tried and the smallest kept.
    """
    arr = np.asarray(q)
    if arr.ndim != 2:
        raise CodecError(f"encode_image needs a 2-D array, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_):
        raise CodecError(f"encode_image needs an integer array, got {arr.dtype}")
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not 0 <= int(level) <= 9:
        raise CodecError(f"level must be an integer 0..9, got {level!r}")
    H, W = arr.shape
    if H * W > _MAX_PIXELS:
        raise CodecError(f"image of {H}x{W} pixels is too large")
    if arr.size and (int(arr.min()) < 0 or int(arr.max()) > QMAX):
        raise CodecError(f"pixel values must lie in [0, {QMAX}]")
    level = int(level)
    select = level >= 2
    layout = _layout_for(H)
    m = arr > 0
    lay = _Layout(m, layout) if arr.size else None
    n = lay.n if lay else 0

    runs = _mask_runs(m)
    rv = runs.copy()
    rv[1:] -= 1  # runs after the first are at least 1 long
    rtok, rraw = _tokenize(rv)
    rhist = [np.bincount(rtok[k::2], minlength=_NTOK) for k in (0, 1)]
    rlvs = [_quantize_table(h) for h in rhist]

    vcrc = 0
    if n:
        x = arr.reshape(-1).take(lay.flat).astype(np.int64)
        vcrc = zlib.crc32(x.astype("<i4"))
        e, d, act = _analyse(x, lay, select)
        fa = _LOG4.take(act, mode="clip")
        fd = _LOG4.take(np.abs(d), mode="clip")
        wa, wd, wg, wn = _fit_weights(e, fa, fd, lay)
        cidx = lay.ctx * (_NLOG * _NLOG) + fa * _NLOG + fd
        tok, raw = _tokenize((e << 1) ^ (e >> 63))
        Ks = [6, 8, 10, 12, 16] if level >= 6 else [_DEFAULT_K]
        if len(Ks) > 1 or lay.n > 64 * _DEFAULT_K:
            # class thresholds from the score distribution over the (non-cold) LUT cells in use
            cc = np.bincount(cidx, minlength=(_COLD + 1) * _NLOG * _NLOG)[: _COLD * _NLOG * _NLOG]
            used = np.flatnonzero(cc)
            blk = _CELL_BLK[used]
            cs = wa * _CELL_FA[used] + wd * _CELL_FD[used] + wg * (blk >> 2) + wn * (blk & 3)
            so = np.argsort(cs, kind="stable")
            sv, sw = cs[so], cc[used][so]
        else:
            sv = sw = None
        best = None
        for K in Ks:
            thr = _thresholds(sv, sw, K)
            cls = _class_lut(thr, wa, wd, wg, wn).take(cidx).astype(np.int64)
            Kc = len(thr) + 2
            hist = np.bincount(cls * _NTOK + tok, minlength=Kc * _NTOK).reshape(Kc, _NTOK)
            lvs = [_quantize_table(h) for h in hist]
            bits = sum(_table_bits(h, lv) for h, lv in zip(hist, lvs)) if len(Ks) > 1 else 0.0
            if best is None or bits < best[0]:
                best = (bits, thr, cls, lvs)
        _, thr, cls, lvs = best
    else:
        wa, wd, wg, wn = _DEFAULT_W
        thr = np.zeros(0, dtype=np.int64)
        lvs = [_quantize_table(np.zeros(_NTOK, dtype=np.int64))] * 2
    Kc = len(thr) + 2  # regular classes, then the cold class

    ms = bytearray(struct.pack("<B4h", Kc - 1, wa, wd, wg, wn))
    ms += np.asarray(thr, dtype="<i4").tobytes()
    for lv in rlvs + lvs:
        ms.append(len(lv))
        ms += lv.astype(np.uint8).tobytes()
    model = zstandard.ZstdCompressor(level=9).compress(bytes(ms))

    # ANS is a stack: push everything in reverse decoding order
    enc = constriction.stream.stack.AnsCoder()
    if n:
        models = [_model(lv) for lv in lvs]
        cls8 = cls.astype(np.uint8)
        bigi = np.flatnonzero(tok >= _SPLIT)
        braw = raw.take(bigi).astype(np.int32)
        bsize = _TSIZE.take(tok.take(bigi))
        bend = np.searchsorted(bigi, lay.boff).tolist()
        tok32 = tok.astype(np.int32)
        boff = lay.boff
        for bi in range(lay.nb - 1, -1, -1):
            if bend[bi + 1] > bend[bi]:
                enc.encode_reverse(braw[bend[bi] : bend[bi + 1]], _UNIFORM, bsize[bend[bi] : bend[bi + 1]])
            lo, hi = boff[bi], boff[bi + 1]
            if hi == lo:
                continue
            c = cls8[lo:hi]
            cnt = np.bincount(c, minlength=Kc).tolist()
            t = tok32[lo:hi].take(np.argsort(c, kind="stable"))
            end = hi - lo
            for k in range(Kc - 1, -1, -1):
                if cnt[k]:
                    enc.encode_reverse(t[end - cnt[k] : end], models[k])
                    end -= cnt[k]
    rbig = rtok >= _SPLIT
    if rbig.any():
        enc.encode_reverse(rraw[rbig].astype(np.int32), _UNIFORM, _TSIZE[rtok[rbig]])
    rmodels = [_model(lv) for lv in rlvs]
    if len(runs) > 1:
        enc.encode_reverse(rtok[1::2].astype(np.int32), rmodels[1])
    if len(runs):
        enc.encode_reverse(rtok[0::2].astype(np.int32), rmodels[0])
    words = enc.get_compressed().astype("<u4").tobytes()

    body = struct.pack("<I", vcrc) + model + words
    head = MAGIC + bytes([VERSION, layout, int(select)])
    for v in (H, W, n, len(runs), len(model), len(words) // 4):
        head += write_varint(v)
    return head + struct.pack("<I", zlib.crc32(body)) + body


# ----------------------------------------------------------------------------- decoder


def decode_image(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """Decode a blob from :func:`encode_image`; returns an int32 array of ``shape``."""
    return _decode(data, shape, verify=True)


def _decode(data, shape, verify: bool) -> np.ndarray:
    try:
        buf = bytes(data)
    except Exception:
        raise CodecError("range image payload must be bytes") from None
    try:
        H, W = (int(v) for v in shape)
    except Exception:
        raise CodecError(f"bad image shape {shape!r}") from None
    if H < 0 or W < 0 or H * W > _MAX_PIXELS:
        raise CodecError(f"bad image shape {shape!r}")
    try:
        return _decode_inner(buf, H, W, verify)
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except _Err as exc:
        raise CodecError(f"corrupt range image payload: {exc}") from None
    except BaseException as exc:  # constriction, zstd or numpy choking on garbage
        raise CodecError(f"corrupt range image payload ({type(exc).__name__})") from None


def _parse_model(ms: bytes):
    if len(ms) < 9:
        raise _Err("model section truncated")
    Kc, wa, wd, wg, wn = struct.unpack_from("<B4h", ms, 0)
    if not 1 <= Kc <= _MAX_K + 1 or 9 + 4 * (Kc - 1) > len(ms):
        raise _Err("bad model section")
    thr = np.frombuffer(ms, dtype="<i4", count=Kc - 1, offset=9).astype(np.int64)
    if np.any(np.diff(thr) <= 0):
        raise _Err("context thresholds not increasing")
    p = 9 + 4 * (Kc - 1)
    lvs = []
    for _ in range(Kc + 3):
        if p >= len(ms):
            raise _Err("model section truncated")
        T = ms[p]
        if not 2 <= T <= _NTOK or p + 1 + T > len(ms):
            raise _Err("bad token table")
        lv = np.frombuffer(ms, dtype=np.uint8, count=T, offset=p + 1).astype(np.int64)
        p += 1 + T
        if lv.max() > 63 or not lv.any():
            raise _Err("bad token table")
        lvs.append(lv)
    if p != len(ms):
        raise _Err("trailing bytes in model section")
    return Kc + 1, (wa, wd, wg, wn), thr, lvs


def _decode_inner(buf: bytes, H: int, W: int, verify: bool) -> np.ndarray:
    if len(buf) < 6 or buf[:3] != MAGIC:
        raise _Err("bad magic")
    if buf[3] != VERSION:
        raise _Err(f"unsupported version {buf[3]}")
    layout, flags = buf[4], buf[5]
    if layout > 6 or flags > 1:
        raise _Err("reserved layout or flag bits set")
    select = bool(flags)
    pos = 6
    vals = []
    for _ in range(6):
        v, pos = read_varint(buf, pos, **_HEAD_VARINT)
        vals.append(v)
    h, w, n, nruns, nmodel, nwords = vals
    if (h, w) != (H, W):
        raise _Err(f"payload holds a {h}x{w} image, expected {H}x{W}")
    if n > H * W or nruns > H * W + 1:
        raise _Err("inconsistent header")
    if pos + 4 > len(buf):
        raise _Err("truncated header")
    (crc,) = struct.unpack_from("<I", buf, pos)
    body = buf[pos + 4 :]
    if len(body) != 4 + nmodel + 4 * nwords:
        raise _Err("payload length does not match its header")
    if verify and zlib.crc32(body) != crc:
        raise _Err("checksum mismatch")
    (vcrc,) = struct.unpack_from("<I", body, 0)
    body = body[4:]
    ms = zstandard.ZstdDecompressor().decompress(body[:nmodel], max_output_size=1 << 16)
    Kc, (wa, wd, wg, wn), thr, lvs = _parse_model(ms)
    words = np.frombuffer(body[nmodel:], dtype="<u4").astype(np.uint32)
    dec = constriction.stream.stack.AnsCoder(words)

    # mask
    rmodels = [_model(lv) for lv in lvs[:2]]
    rt = np.zeros(nruns, dtype=np.int64)
    ne, nv = (nruns + 1) // 2, nruns // 2
    if ne:
        rt[0::2] = dec.decode(rmodels[0], ne)
    if nv:
        rt[1::2] = dec.decode(rmodels[1], nv)
    if rt.max(initial=0) >= _NTOK:
        raise _Err("bad run token")
    runs = _TBASE[rt]
    big = np.flatnonzero(rt >= _SPLIT)
    if len(big):
        runs[big] += dec.decode(_UNIFORM, _TSIZE[rt[big]])
    runs[1:] += 1
    if int(runs.sum()) != H * W:
        raise _Err("mask runs do not cover the image")
    out = np.zeros((H, W), dtype=np.int32)
    if H * W == 0:
        if n or vcrc or not dec.is_empty():
            raise _Err("trailing data")
        return out
    m = np.repeat((np.arange(nruns) & 1).astype(bool), runs).reshape(H, W)
    lay = _Layout(m, layout)
    if lay.n != n or (n == 0 and vcrc):
        raise _Err("valid pixel count mismatch")
    if n:
        xz = _decode_pixels(dec, lay, select, Kc, thr, (wa, wd, wg, wn), [_model(lv) for lv in lvs[2:]])
        if xz[:n].min() < 1 or xz[:n].max() > QMAX:
            raise _Err("decoded value out of range")
        if zlib.crc32(xz[:n].astype("<i4", copy=False)) != vcrc:
            raise _Err("decoded values fail their checksum")
        out.reshape(-1)[lay.flat] = xz[:n]
    if not dec.is_empty():
        raise _Err("trailing ANS data")
    return out


def _decode_pixels(dec, lay: _Layout, select, Kc, thr, weights, models) -> np.ndarray:
    """Values of all valid pixels in decoding order (int32, then a zero slot)."""
    n, span = lay.n, lay.span
    wa, wd, wg, wn = weights
    lut = _class_lut(thr, wa, wd, wg, wn)
    cbase = lay.ctx * (_NLOG * _NLOG)
    # int32 throughout: exact for valid data (|values| < 2^27); garbage merely wraps
    xz = np.zeros(n + 1, dtype=np.int32)
    z = np.zeros(span, dtype=np.int32)  # packed errors of the last batch, per lane
    win = np.zeros(span - 2 * _WIN, dtype=np.int32)  # their sums over the window
    boff = lay.boff
    ib, ic, put, get = lay.ib, lay.ic, lay.put, lay.get
    frange = range(Kc)
    for bi in range(lay.nb):
        lo, hi = boff[bi], boff[bi + 1]
        if lo == hi:
            win.fill(0)
            continue
        b = xz.take(ib[lo:hi])
        d = b - xz.take(ic[lo:hi])
        g = win.take(get[lo:hi])
        sel = _SEL.take(g & _SMASK) if select else 1
        cls = lut.take(cbase[lo:hi] + _LOG4x.take(g >> (3 * _SB), mode="clip") + _LOG4.take(np.abs(d), mode="clip"))
        cnt = np.bincount(cls, minlength=Kc).tolist()
        nz = [k for k in frange if cnt[k]]
        if len(nz) == 1:
            tok = dec.decode(models[nz[0]], cnt[nz[0]])
        else:
            tok = np.empty(hi - lo, dtype=np.int32)
            tok[np.argsort(cls, kind="stable")] = np.concatenate([dec.decode(models[k], cnt[k]) for k in nz])
        e = _TZIG.take(tok)  # the residual itself for literal tokens
        bg = np.flatnonzero(tok >= _SPLIT)
        if len(bg):
            tb = tok.take(bg)
            u = _TBASE32.take(tb) + dec.decode(_UNIFORM, _TSIZE.take(tb))
            e[bg] = (u >> 1) ^ -(u & 1)
        dx = e + ((d * sel) >> 1)
        # packed, clipped errors of every candidate plus the activity, for the next batch
        pk = np.minimum(np.abs(e), _ACTCAP) << (3 * _SB)
        if select:
            pk += np.minimum(np.abs(dx), _CAP)
            pk += np.minimum(np.abs(dx - (d >> 1)), _CAP) << _SB
            pk += np.minimum(np.abs(dx - d), _CAP) << (2 * _SB)
        segs = lay.segs[bi]
        f = segs[:-1]
        dx[f] += b[f]
        x = np.cumsum(dx, dtype=np.int32)
        for k in range(len(f) - 1, 0, -1):  # restart the sum at each row of the batch
            x[f[k] : segs[k + 1]] -= x[f[k] - 1]
        x &= _XMASK
        xz[lo:hi] = x
        z.fill(0)
        z[put[lo:hi]] = pk
        _wsum(z, win)
    return xz
