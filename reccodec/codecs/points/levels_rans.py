"""Levels 1-4 of the ``points`` coding core, pure-Python reference of ``_rans.h``: static per-frame
tables and four interleaved rANS states (12-bit frequencies, byte renormalisation).

The traversal and predictions are level 5's; each value becomes a token (the value below 16, else
16 + 2 (n - 4) + the bit under the leading one, n = floor(log2 u)) coded with its context's table
by state (value index mod 4), and n - 1 raw bits in a separate bit stream. ``_rans.h`` describes
the stream.
"""

from __future__ import annotations

from .rangecoder import LIMIT, K_LIMIT, BitCoder, CoreError, dc_ctx, lg, nearest

BITS, M, L, NS, ALPH, TM = 12, 1 << 12, 1 << 23, 4, 78, 24
#: per level: first context of dc, R, X, Y, intensity base, intensity lifting, other intensity; total
OFF = {1: (0, 2, 5, 7, 9, 10, 11, 12), 2: (0, 5, 17, 23, 29, 31, 40, 42),
       3: (0, 5, 57, 69, 81, 85, 109, 111), 4: (0, 5, 105, 129, 153, 161, 221, 223)}


def zigzag(e: int) -> int:
    return 2 * e if e >= 0 else -2 * e - 1


def unzigzag(u: int) -> int:
    return -(u >> 1) - 1 if u & 1 else u >> 1


def token(u: int) -> int:
    if u < 16:
        return u
    n = u.bit_length() - 1
    return 16 + 2 * (n - 4) + ((u >> (n - 1)) & 1)


def precision(total: int) -> int:
    """Bits of a context's table: the bit length of its count, within 7..12."""
    return min(12, max(7, total.bit_length()))


def normalize(h: list[int], m: int) -> list[int]:
    """Frequencies summing to m (see ``rs_normalize``)."""
    tot = sum(h)
    f = [(x * m) // tot if x else 0 for x in h]
    f = [1 if x and not y else y for x, y in zip(h, f)]
    s = sum(f)
    while s != m:
        b = max(range(len(f)), key=lambda i: (f[i], -i))
        if s < m:
            f[b] += m - s
            s = m
        else:
            f[b] -= 1
            s -= 1
    return f


def r_ctx(lv, hasB, B, Bp, reset, dc, dtyp, peR):
    dcb = 2 if reset else int(dc > dtyp)
    q = min(lg(peR), 3)
    if lv == 1:
        return 2 if reset else int(lg(peR) >= 2)
    if lv == 2:
        return dcb * 4 + q
    if not hasB:
        return q
    act = min(lg(B - Bp), 3)
    if lv == 3:
        return 4 + (act * 3 + dcb) * 4 + q
    return 4 + ((act * 3 + dcb) * 2 + int(B >= 1024)) * 4 + q


def o_ctx(lv, eR, reset, prev):
    if lv == 1:
        return reset
    if lv == 2:
        return min(lg(eR), 2) + 3 * reset
    if lv == 3:
        return (min(lg(eR), 1) + 2 * reset) * 3 + min(lg(prev), 2)
    return (min(lg(eR), 3) + 4 * reset) * 3 + min(lg(prev), 2)


def kb_ctx(lv, g, pd):
    if lv == 1:
        return 0
    if lv == 2:
        return min(lg(pd), 1)
    if lv == 3:
        return (g >> 2) * 2 + min(lg(pd), 1)
    return g


def kl_ctx(lv, hl, g, ka, kb, pk):
    if lv == 1:
        return 0
    if lv == 2:
        return hl * 3 + min(lg(ka - kb), 2)
    if lv == 3:
        return (hl * 4 + min(lg(ka - kb), 3)) * 2 + int((g & 3) != 0)
    return (hl * 5 + min(lg(ka - kb), 4)) * 4 + min(max(lg(pk) - 3, 0), 3)


class _Values:
    """Encoding: collects (context, u)."""

    def __init__(self):
        self.items = []

    def code(self, ctx, u=0):
        self.items.append((ctx, u))
        return u


class _Reader:
    """Decoding: tables, then the interleaved states and the raw bits."""

    def __init__(self, buf: bytes, nctx: int):
        self.buf, self.end, self.bad, self.k = buf, len(buf), False, 0
        self.freq, self.cum, self.sym = [], [], []
        tc = BitCoder(TM, buf)
        for _ in range(nctx):
            ns = tc.uint(0)
            if ns > ALPH:
                raise CoreError("bad table")
            fr, cu, sy, acc = [0] * ALPH, [0] * ALPH, [0] * M, 0
            if ns:
                b = tc.uint(1)
                if b > 5:
                    raise CoreError("bad table")
                b += 7
                for s in range(ns):
                    f = tc.uint(2 + min(s, TM - 3))
                    if f > 1 << b or f << (12 - b) > M - acc:
                        raise CoreError("bad table")
                    f <<= 12 - b
                    fr[s], cu[s] = f, acc
                    sy[acc:acc + f] = [s] * f
                    acc += f
                if acc != M:
                    raise CoreError("bad table")
            else:
                fr[0] = 1
            self.freq.append(fr)
            self.cum.append(cu)
            self.sym.append(sy)
        if tc.pos > len(buf):
            raise CoreError("truncated tables")
        self.pos = tc.pos
        nb, sh = 0, 0
        while True:
            b = self.byte()
            if sh > 56:
                raise CoreError("bad length")
            nb |= (b & 127) << sh
            sh += 7
            if not b & 128:
                break
        if self.bad or nb > len(buf) - self.pos or nb < 4 * NS:
            raise CoreError("bad length")
        self.end = self.pos + nb
        self.raw = int.from_bytes(buf[self.end:], "little")
        self.rbits = 8 * (len(buf) - self.end)
        self.rpos = 0
        self.x = []
        for _ in range(NS):
            v = self.byte() | (self.byte() << 8) | (self.byte() << 16) | (self.byte() << 24)
            if not L <= v < L << 8:
                raise CoreError("bad state")
            self.x.append(v)

    def byte(self) -> int:
        if self.pos < self.end:
            self.pos += 1
            return self.buf[self.pos - 1]
        self.bad = True
        return 0

    def bits(self, nb: int) -> int:
        if self.rpos + nb > self.rbits:
            self.bad = True
        v = (self.raw >> self.rpos) & ((1 << nb) - 1)
        self.rpos += nb
        return v

    def code(self, ctx, u=0):
        s = self.k & (NS - 1)
        self.k += 1
        x = self.x[s]
        slot = x & (M - 1)
        t = self.sym[ctx][slot]
        x = self.freq[ctx][t] * (x >> BITS) + slot - self.cum[ctx][t]
        while x < L:
            x = ((x << 8) | self.byte()) & 0xFFFFFFFF
        self.x[s] = x
        if t < 16:
            return t
        nb = (t - 16) // 2 + 3
        return ((2 | ((t - 16) & 1)) << nb) | self.bits(nb)

    def finished(self) -> bool:
        """Every state back at 2^23, every byte used, the padding bits zero."""
        tail = self.rbits - self.rpos
        return (not self.bad and all(v == L for v in self.x) and self.pos == self.end and 0 <= tail < 8
                and self.raw >> self.rpos == 0)


def _value(cd, ctx, arr, i, pred, lo, hi):
    if isinstance(cd, _Values):
        e = arr[i] - pred
        cd.code(ctx, zigzag(e))
        return e
    e = unzigzag(cd.code(ctx))
    if not lo <= pred + e < hi:
        raise CoreError("decoded value out of range")
    arr[i] = pred + e
    return e


def _traverse(cd, lv, counts, dtyp, treset, cl, Rl, Xl, Yl, Kl, kr):
    o = OFF[lv]
    enc = isinstance(cd, _Values)
    g = [0] * len(cl)
    start, pstart, pend = 0, -1, -1
    for n in counts:
        end, j = start + n, pstart
        hasref = pstart >= 0
        pdc, Bp, peR, peX = dtyp, 0, 0, 0
        for i in range(start, end):
            t = i - start
            ctx = o[0] + (int(t != 0) if lv == 1 else dc_ctx(t, pdc, dtyp, treset))
            if enc:
                dc = cd.code(ctx, cl[i] - cl[i - 1] if t else cl[i])
            else:
                dc = cd.code(ctx)
                cl[i] = cl[i - 1] + dc if t else dc
                if dc >= LIMIT or cl[i] >= LIMIT:
                    raise CoreError("column out of range")
            reset = int(t == 0 or dc > treset)
            j, jr = nearest(cl, pend, j, cl[i]) if hasref else (j, -1)
            B = Rl[jr] if hasref else 0
            if t == 0:
                Bp = B
            pred = B if reset else Rl[i - 1]
            eR = _value(cd, o[1] + r_ctx(lv, hasref, B, Bp, reset, dc, dtyp, peR), Rl, i, pred, 0, LIMIT)
            px, py = (0, 0) if reset else (Xl[i - 1], Yl[i - 1])
            eX = _value(cd, o[2] + o_ctx(lv, eR, reset, peX), Xl, i, px, 1 - LIMIT, LIMIT)
            _value(cd, o[3] + o_ctx(lv, eR, reset, eX), Yl, i, py, 1 - LIMIT, LIMIT)
            g[i] = min(lg(eR), 3) + 4 * reset
            pdc, Bp, peR, peX = (dc if t else dtyp), B, eR, eX
        if n:
            pstart, pend = start, end
        start = end
    if Kl is not None:
        start = 0
        for n in counts:
            prev = pd = 0
            for t in range(0, n, 8):
                i = start + t
                pd = _value(cd, o[4] + kb_ctx(lv, g[i], pd), Kl, i, prev, 0, K_LIMIT)
                prev = Kl[i]
            for hl, h in enumerate((4, 2, 1)):
                for t in range(h, n, 2 * h):
                    i = start + t
                    ka = Kl[i - h]
                    kb = Kl[i + h] if t + h < n else ka
                    pk = (ka + kb) >> 1
                    _value(cd, o[5] + kl_ctx(lv, hl, g[i], ka, kb, pk), Kl, i, pk, 0, K_LIMIT)
            start += n
    if kr is not None:
        prev = pd = 0
        for i in range(len(kr)):
            pd = _value(cd, o[6] + (0 if lv == 1 else min(lg(pd), 1)), kr, i, prev, 0, K_LIMIT)
            prev = kr[i]


def _encode(lv, items) -> bytes:
    if any(u >> 35 for _, u in items):
        raise ValueError("points coder: a value out of range (columns must not decrease within a ring)")
    nctx = OFF[lv][7]
    hist = [[0] * ALPH for _ in range(nctx)]
    toks = [token(u) for _, u in items]
    for (ctx, _), t in zip(items, toks):
        hist[ctx][t] += 1
    tc = BitCoder(TM)
    freq, cum = [None] * nctx, [None] * nctx
    for x in range(nctx):
        used = [s for s in range(ALPH) if hist[x][s]]
        ns = used[-1] + 1 if used else 0
        tc.uint(0, ns)
        if not ns:
            continue
        b = precision(sum(hist[x]))
        tc.uint(1, b - 7)
        f = normalize(hist[x][:ns], 1 << b)
        acc, cu, f12 = 0, [], []
        for s, v in enumerate(f):
            tc.uint(2 + min(s, TM - 3), v)
            cu.append(acc)
            f12.append(v << (12 - b))
            acc += f12[-1]
        freq[x], cum[x] = f12, cu
    out = bytearray(tc.finish())
    raw, nraw = 0, 0
    for (_, u), t in zip(items, toks):
        if t >= 16:
            nb = (t - 16) // 2 + 3
            raw |= (u & ((1 << nb) - 1)) << nraw
            nraw += nb
    x = [L] * NS
    rev = bytearray()
    for k in range(len(items) - 1, -1, -1):
        ctx, t = items[k][0], toks[k]
        st, f = cum[ctx][t], freq[ctx][t]
        s = k & (NS - 1)
        v = x[s]
        xmax = ((L >> BITS) << 8) * f
        while v >= xmax:
            rev.append(v & 0xFF)
            v >>= 8
        x[s] = ((v // f) << BITS) + (v % f) + st
    for s in range(NS - 1, -1, -1):
        rev += bytes([(x[s] >> 24) & 0xFF, (x[s] >> 16) & 0xFF, (x[s] >> 8) & 0xFF, x[s] & 0xFF])
    n = len(rev)
    while True:
        if n < 128:
            out.append(n)
            break
        out.append(128 | (n & 127))
        n >>= 7
    return bytes(out) + bytes(rev[::-1]) + raw.to_bytes((nraw + 7) // 8, "little")


class Level:
    """``run`` of a level 1-4 (see ``_py_level`` in core.py)."""

    def __init__(self, level: int):
        self.level = level

    def run(self, enc_mode, counts, dtyp, treset, c, R, X, Y, K, Krest, buf=b""):
        lv, dtyp, treset = self.level, int(dtyp), int(treset)
        cl, Rl, Xl, Yl = (a.tolist() for a in (c, R, X, Y))
        Kl = K.tolist() if K is not None else None
        kr = Krest.tolist() if Krest is not None else None
        cd = _Values() if enc_mode else _Reader(bytes(buf), OFF[lv][7])
        _traverse(cd, lv, counts.tolist(), dtyp, treset, cl, Rl, Xl, Yl, Kl, kr)
        if enc_mode:
            return _encode(lv, cd.items)
        if not cd.finished():
            raise CoreError("ring stream does not end where it should")
        for a, lst in ((c, cl), (R, Rl), (X, Xl), (Y, Yl), (K, Kl), (Krest, kr)):
            if a is not None:
                a[:] = lst
        return None


def sections(buf: bytes, level: int) -> tuple[int, int, int]:
    """Bytes of a level 1-4 stream's tables (with the rANS length), rANS part and raw bits."""
    rd = _Reader(bytes(buf), OFF[level][7])
    return rd.end - (rd.end - rd.pos + 4 * NS), rd.end - rd.pos + 4 * NS, len(buf) - rd.end
