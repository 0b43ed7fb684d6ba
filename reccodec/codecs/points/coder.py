"""Entropy-coding primitives of the ``points`` codec: integer tokens, static context tables, ANS.

An integer residual is zigzagged and split into a token (0..15 literal, then exponent and one
mantissa bit) plus uniform low bits. Tokens of each context class use one static table, sent in
the stream as quantised levels (:mod:`reccodec.codecs.tables`, shared with the range coder), so the
decoder builds exactly the encoder's models from integers.
"""

from __future__ import annotations

import constriction
import numpy as np

from ..tables import quantize_table, table_model

SPLIT = 16  # zigzag values below this are literal tokens
NBITS = 40  # zigzag values stay below 2^40
MB = 1  # mantissa bits in a token
NTOK = SPLIT + ((NBITS - 4) << MB)
RAWCHUNK = 16  # low bits are pushed in chunks of at most 16 bits


def _token_tables():
    base = np.zeros(NTOK, dtype=np.int64)
    nraw = np.zeros(NTOK, dtype=np.int64)
    base[:SPLIT] = np.arange(SPLIT)
    for n in range(4, NBITS):
        for mant in range(1 << MB):
            t = SPLIT + ((n - 4) << MB) + mant
            base[t] = (1 << n) | (mant << (n - MB))
            nraw[t] = n - MB
    return base, nraw


TBASE, TNRAW = _token_tables()
UNIFORM = constriction.stream.model.Uniform()


class CodingError(Exception):
    """Internal: malformed stream."""


def zigzag(e: np.ndarray) -> np.ndarray:
    e = e.astype(np.int64)
    return (e << 1) ^ (e >> 63)


def unzigzag(u: np.ndarray) -> np.ndarray:
    u = u.astype(np.int64)
    return (u >> 1) ^ -(u & 1)


def tokenize(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """0 <= u < 2^40 -> (token, raw low bits)."""
    tok = u.astype(np.int64)
    raw = np.zeros(len(tok), dtype=np.int64)
    big = np.flatnonzero(tok >= SPLIT)
    if len(big):
        ub = tok[big]
        n = np.frexp(ub.astype(np.float64))[1].astype(np.int64) - 1  # floor(log2 u), exact below 2^53
        sh = n - MB
        tok[big] = SPLIT + ((n - 4) << MB) + ((ub >> sh) & ((1 << MB) - 1))
        raw[big] = ub & ((np.int64(1) << sh) - 1)
    return tok, raw


class _Models:
    """Entropy models built on first use (most context classes of a small cloud are never used)."""

    def __init__(self, levels):
        self.levels = levels
        self.cache: dict = {}

    def __len__(self) -> int:
        return len(self.levels)

    def __getitem__(self, k: int):
        m = self.cache.get(k)
        if m is None:
            m = self.cache[k] = table_model(self.levels[k])
        return m


class Tables:
    """A set of static token tables (one per context class) and their models."""

    def __init__(self, levels: list[np.ndarray]):
        self.levels = levels
        self.models = _Models(levels)

    @classmethod
    def fit(cls, tok: np.ndarray, ctx: np.ndarray, K: int) -> "Tables":
        hist = np.bincount(ctx * NTOK + tok, minlength=K * NTOK).reshape(K, NTOK)
        return cls([quantize_table(h) for h in hist])

    def to_bytes(self) -> bytes:
        out = bytearray([len(self.levels)])
        for lv in self.levels:
            out.append(len(lv))
            out += lv.astype(np.uint8).tobytes()
        return bytes(out)

    @classmethod
    def read(cls, buf: bytes, pos: int, K: int) -> tuple["Tables", int]:
        if pos >= len(buf) or buf[pos] != K:
            raise CodingError("bad table count")
        pos += 1
        lvs = []
        for _ in range(K):
            if pos >= len(buf):
                raise CodingError("table section truncated")
            T = buf[pos]
            if not 2 <= T <= NTOK or pos + 1 + T > len(buf):
                raise CodingError("bad token table")
            lv = np.frombuffer(buf, dtype=np.uint8, count=T, offset=pos + 1).astype(np.int64)
            if lv.max() > 63 or not lv.any():
                raise CodingError("bad token table")
            lvs.append(lv)
            pos += 1 + T
        return cls(lvs), pos


class Encoder:
    """Collects (symbols, model) chunks in decoding order; ``finish`` pushes them reversed (ANS is a stack)."""

    def __init__(self):
        self.chunks: list[tuple] = []

    def tokens(self, tok: np.ndarray, ctx: np.ndarray, tables: Tables) -> None:
        """Tokens grouped by class (stable), in class order, as the decoder reads them."""
        if len(tok) == 0:
            return
        K = len(tables.models)
        if K == 1:
            self.chunks.append((tok.astype(np.int32), tables.models[0], None))
            return
        order = np.argsort(ctx.astype(np.int16), kind="stable")  # radix sort
        t = tok[order].astype(np.int32)
        cnt = np.bincount(ctx, minlength=K)
        end = np.cumsum(cnt)
        for k in np.flatnonzero(cnt).tolist():
            self.chunks.append((t[end[k] - cnt[k] : end[k]], tables.models[k], None))

    def raw(self, tok: np.ndarray, raw: np.ndarray) -> None:
        big = tok >= SPLIT
        if not big.any():
            return
        nb = TNRAW[tok[big]]
        r = raw[big]
        lo = np.minimum(nb, RAWCHUNK)
        self.chunks.append(((r & ((1 << lo) - 1)).astype(np.int32), UNIFORM, (1 << lo).astype(np.int32)))
        hi = nb > RAWCHUNK
        if hi.any():
            self.chunks.append(((r[hi] >> RAWCHUNK).astype(np.int32), UNIFORM, (1 << (nb[hi] - RAWCHUNK)).astype(np.int32)))

    def values(self, e: np.ndarray, ctx: np.ndarray | None, tables: Tables) -> None:
        self.tokenized(tokenize(zigzag(e)), ctx, tables)

    def tokenized(self, tr: tuple[np.ndarray, np.ndarray], ctx: np.ndarray | None, tables: Tables) -> None:
        tok, raw = tr
        self.tokens(tok, np.zeros(len(tok), np.int64) if ctx is None else ctx, tables)
        self.raw(tok, raw)

    def values_steps(self, tr, ctx: np.ndarray, tables: Tables, bounds: list[int]) -> None:
        """Tokenized values decoded step by step (point ranges ``bounds``): per step its class chunks, then its low bits."""
        tok, raw = tr
        K = len(tables.models)
        ns = len(bounds) - 1
        step = np.repeat(np.arange(ns), np.diff(bounds))
        key = step * K + ctx
        order = np.argsort(key.astype(np.int16 if ns * K < 32768 else np.int32), kind="stable")
        cnt = np.bincount(key, minlength=ns * K)
        ends = np.cumsum(cnt)
        t = tok[order].astype(np.int32)
        for s in range(ns):
            for k in np.flatnonzero(cnt[s * K : (s + 1) * K]).tolist():
                j = s * K + k
                self.chunks.append((t[ends[j] - cnt[j] : ends[j]], tables.models[k], None))
            self.raw(tok[bounds[s] : bounds[s + 1]], raw[bounds[s] : bounds[s + 1]])

    def finish(self) -> np.ndarray:
        enc = constriction.stream.stack.AnsCoder()
        for sym, model, sizes in reversed(self.chunks):
            if sizes is None:
                enc.encode_reverse(sym, model)
            else:
                enc.encode_reverse(sym, model, sizes)
        return enc.get_compressed()


class Decoder:
    def __init__(self, words: np.ndarray):
        self.ans = constriction.stream.stack.AnsCoder(words)

    def tokens(self, ctx: np.ndarray, tables: Tables) -> np.ndarray:
        n = len(ctx)
        K = len(tables.models)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        if K == 1:
            return self.ans.decode(tables.models[0], n).astype(np.int64)
        cnt = np.bincount(ctx, minlength=K)
        nz = np.flatnonzero(cnt).tolist()
        if len(nz) == 1:
            return self.ans.decode(tables.models[nz[0]], n).astype(np.int64)
        tok = np.empty(n, dtype=np.int64)
        tok[np.argsort(ctx.astype(np.int16), kind="stable")] = np.concatenate([self.ans.decode(tables.models[k], int(cnt[k])) for k in nz])
        return tok

    def raw(self, tok: np.ndarray) -> np.ndarray:
        if len(tok) and tok.max() >= NTOK:
            raise CodingError("bad token")
        u = TBASE[tok]
        big = np.flatnonzero(tok >= SPLIT)
        if len(big):
            nb = TNRAW[tok[big]]
            lo = np.minimum(nb, RAWCHUNK)
            r = self.ans.decode(UNIFORM, (1 << lo).astype(np.int32)).astype(np.int64)
            hi = nb > RAWCHUNK
            if hi.any():
                r[hi] |= self.ans.decode(UNIFORM, (1 << (nb[hi] - RAWCHUNK)).astype(np.int32)).astype(np.int64) << RAWCHUNK
            u[big] += r
        return u

    def values(self, ctx: np.ndarray | int, tables: Tables) -> np.ndarray:
        if isinstance(ctx, (int, np.integer)):
            ctx = np.zeros(int(ctx), dtype=np.int64)
        return unzigzag(self.raw(self.tokens(ctx, tables)))

    def done(self) -> bool:
        return self.ans.is_empty()
