"""Levels 6-9 of the ``points`` coding core, pure-Python reference of ``_rans_cm.h``: intensity with
several context models per binary decision, mixed in the logistic domain (integer arithmetic only).

Geometry and the range coder are level 5's (core.py); this module codes the ring intensities in
level 5's lifting order. ``_rans_cm.h`` describes the models.
"""

from __future__ import annotations

from .rangecoder import K_LIMIT, NEXP, CoreError, lg, nearest

NM = {6: 3, 7: 4, 8: 6, 9: 10}
NCTX = (6 * 8 * 4 * 4, 4 * 24 * 4, 4 * 24 * 24, 4 * 9 * 24, 4 * 9 * 13 * 3, 4 * 24 * 24, 128 * 4 * 3,
        4 * 8 * 6 * 3, 4 * 9 * 2 * 2 * 16, 128 * 24)
MB, C_NEXP, NMANT = 3, 16, 12
TREE = (1 << MB) - 1
NODES = 2 + C_NEXP + NMANT * TREE
NSETS = 10 * 16
LR, LIMIT, SH = 8, 30, 16
_T = (1, 2, 3, 6, 10, 16, 27, 45, 73, 120, 194, 310, 488, 747, 1101, 1546, 2047,
      2549, 2994, 3348, 3607, 3785, 3901, 3975, 4022, 4050, 4068, 4079, 4085, 4089, 4092, 4093, 4094)


def squash(d: int) -> int:
    """12-bit probability of ln odds d / 256 (``cm_squash``)."""
    if d > 2047:
        return 4095
    if d < -2047:
        return 1
    w, k = d & 127, (d >> 7) + 16
    return (_T[k] * (128 - w) + _T[k + 1] * w + 64) >> 7


def _stretch_table() -> list[int]:
    t, pi = [2047] * 4096, 0
    for x in range(-2047, 2048):
        v = squash(x)
        for i in range(pi, v + 1):
            t[i] = x
        pi = v + 1
    return t


STRETCH = _stretch_table()
RT = [131072 // (2 * n + 3) for n in range(256)]


def kq(k: int) -> int:
    """Fine intensity bucket, 0..23 (``cm_kq``)."""
    if k < 64:
        return 0 if k < 0 else k >> 2
    return min(16 + lg(k) - 6, 23)


def _clamp(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


class Mixer:
    """The models, the mixer and the binarisation over a core.BitCoder."""

    def __init__(self, cd, level: int):
        self.cd, self.nm = cd, NM[level]
        self.p = [[32768] * (NCTX[i] * NODES) for i in range(self.nm)]
        self.n = [[0] * (NCTX[i] * NODES) for i in range(self.nm)]
        self.w = [[65536 // self.nm] * self.nm for _ in range(NSETS)]
        self.ctx, self.ws = [0] * self.nm, 0

    def bit(self, node: int, kind: int, bit: int = 0) -> int:
        w = self.w[kind * 16 + self.ws]
        idx = [self.ctx[i] * NODES + node for i in range(self.nm)]
        st = [STRETCH[self.p[i][idx[i]] >> 4] for i in range(self.nm)]
        dd = sum(w[i] * st[i] for i in range(self.nm)) >> 16
        p1 = squash(_clamp(dd, -2047, 2047))
        p0 = (4096 - p1) << 4
        bit = self.cd.chance(p0, bit)
        err = ((bit << 12) - p1) * LR
        for i in range(self.nm):
            w[i] = _clamp(w[i] + ((st[i] * err) >> SH), -(1 << 22), 1 << 22)
            pi, k = self.p[i], idx[i]
            r = RT[self.n[i][k]]
            pi[k] = pi[k] + (((65535 - pi[k]) * r) >> 16) if bit else pi[k] - ((pi[k] * r) >> 16)
            if self.n[i][k] < LIMIT:
                self.n[i][k] += 1
        return bit

    def sint(self, e: int = 0) -> int:
        """Codes e (encoding) or returns the decoded residual (``cm_sint``)."""
        enc = self.cd.enc
        if not self.bit(0, 0, int(e != 0)):
            return 0
        neg = self.bit(1, 1, int(e < 0))
        w = abs(e)
        if enc:
            n = w.bit_length() - 1
            for k in range(n):
                self.bit(2 + min(k, C_NEXP - 1), 2 + min(k, 6), 1)
            self.bit(2 + min(n, C_NEXP - 1), 2 + min(n, 6), 0)
        else:
            n = 0
            while self.bit(2 + min(n, C_NEXP - 1), 2 + min(n, 6)):
                n += 1
                if n >= NEXP:
                    raise CoreError("integer too long")
        v = 1
        nmb = min(n, MB) if n <= NMANT else 0
        base = 2 + C_NEXP + (n - 1) * TREE
        for k in range(nmb):
            b = self.bit(base + v - 1, 9, (w >> (n - 1 - k)) & 1 if enc else 0)
            v = (v << 1) | b
        if n > nmb:
            if enc:
                self.cd.direct(w, n - nmb)
            else:
                v = (v << (n - nmb)) | self.cd.direct(0, n - nmb)
        if enc:
            return e
        return -v if neg else v


def intensity(cd, level: int, counts: list, Kl: list, g: list, Rl: list, cl: list) -> None:
    """Codes (encoding) or decodes into Kl the ring intensities (``intensity_cm``)."""
    m = Mixer(cd, level)
    nm = m.nm
    enc = cd.enc
    el = [0] * len(Kl)
    start, pstart, pend = 0, -1, -1
    for a, n in enumerate(counts):
        prev = 0
        ring = min(a, 127)
        for hl in (3, 2, 1, 0):
            h = 8 if hl == 3 else 1 << hl
            step, t0 = (8, 0) if hl == 3 else (2 * h, h)
            j, pe = pstart, 0
            for t in range(t0, n, step):
                i = start + t
                if hl == 3:
                    ka = kb = pk = prev
                    dA = dB = abs(Rl[i] - Rl[i - 8]) if t else 0
                else:
                    ka = Kl[i - h]
                    kb = Kl[i + h] if t + h < n else ka
                    pk = (ka + kb) >> 1
                    dA = abs(Rl[i] - Rl[i - h])
                    dB = abs(Rl[i] - Rl[i + h]) if t + h < n else dA
                up, dup = pk, 1 << 20
                if pstart >= 0:
                    j, jr = nearest(cl, pend, j, cl[i])
                    up, dup = Kl[jr], abs(Rl[i] - Rl[jr])
                dn, du = min(dA, dB), up - pk
                edge = 1 if dA * 4 < dB else (2 if dB * 4 < dA else 0)
                gi, act, q = g[i], min(lg(ka - kb), 5), kq(pk)
                sp = 4 - min(lg(pe), 4) if pe < 0 else 4 + min(lg(pe), 4)
                m.ws = hl * 4 + min(act, 3)
                na = (el[i - 8] if t else 0) if hl == 3 else el[i - h]
                nb = na if hl == 3 else (el[i + h] if t + h < n else na)
                dub = 4 - min(lg(du), 4) if du < 0 else 4 + min(lg(du), 4)
                ctx = (((act * 8 + min(lg(pk), 7)) * 4 + hl) * 4 + (gi >> 2) * 2 + int((gi & 3) != 0),
                       (hl * 24 + q) * 4 + min(act, 3),
                       (hl * 24 + kq(Kl[i - step] if t >= step else pk)) * 24 + q,
                       (hl * 9 + sp) * 24 + q,
                       ((hl * 9 + sp) * 13 + min(na + nb, 12)) * 3 + min(act, 2),
                       (hl * 24 + kq(ka)) * 24 + kq(kb),
                       (ring * 4 + hl) * 3 + min(act, 2),
                       ((hl * 8 + _clamp(lg(Rl[i]) - 6, 0, 7)) * 6 + min(lg(dn), 5)) * 3 + edge,
                       (((hl * 9 + dub) * 2 + int(dup < 8)) * 2 + int((gi & 3) != 0)) * 16 + min(kq(up), 15),
                       ring * 24 + q)
                m.ctx = ctx[:nm]
                if enc:
                    e = m.sint(Kl[i] - pk)
                else:
                    e = m.sint()
                    if not 0 <= pk + e < K_LIMIT:
                        raise CoreError("decoded value out of range")
                    Kl[i] = pk + e
                if hl == 3:
                    prev = Kl[i]
                pe = e
                el[i] = min(lg(e), 6)
        if n:
            pstart, pend = start, start + n
        start += n
