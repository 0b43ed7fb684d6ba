"""The adaptive binary range coder of the points core in pure Python (the reference of _core.c's
coder: LZMA-style carry handling, two-rate probabilities, integers as zero flag, sign, unary
exponent and two modelled mantissa bits), shared by the level references (core, levels_rans,
levels_cm). docs/FORMAT.md ("Core stream") specifies it bit for bit.
"""

from __future__ import annotations

NEXP = 41
HALF = 32768
TOP = 1 << 24
NBITS = 2 + (NEXP + 1) + 3 * (NEXP + 1)  # zero, sign, exponent, mantissa nodes per model
LIMIT = 1 << 31  # columns, ranges and offsets
K_LIMIT = 1 << 33


class CoreError(Exception):
    """Internal: malformed stream."""


def lg(v: int) -> int:
    """floor(log2(1 + |v|))."""
    return (abs(v) + 1).bit_length() - 1


class RangeEncoder:
    def __init__(self):
        self.low, self.range, self.cache, self.csize = 0, 0xFFFFFFFF, 0, 1
        self.out = bytearray()

    def shift_low(self):
        if (self.low & 0xFFFFFFFF) < 0xFF000000 or (self.low >> 32) != 0:
            carry = self.low >> 32
            t = self.cache
            while True:
                self.out.append((t + carry) & 0xFF)
                t = 0xFF
                self.csize -= 1
                if self.csize == 0:
                    break
            self.cache = (self.low >> 24) & 0xFF
        self.csize += 1
        self.low = (self.low & 0x00FFFFFF) << 8

    def finish(self) -> bytes:
        for _ in range(5):
            self.shift_low()
        return bytes(self.out)


class RangeDecoder:
    def __init__(self, buf: bytes):
        self.buf, self.pos, self.range, self.code = buf, 0, 0xFFFFFFFF, 0
        for _ in range(5):
            self.code = ((self.code << 8) | self.byte()) & 0xFFFFFFFF

    def byte(self) -> int:
        p = self.pos
        self.pos += 1
        return self.buf[p] if p < len(self.buf) else 0


class AdaptiveCoder:
    """One object that encodes (``buf`` None) or decodes ``buf`` with the same range coder and the
    same two-rate binary models (``nbits`` of them), for the references that code their own
    symbols on top (the octree, the lossless stream): :meth:`decide` codes one binary decision
    of a given bound, :meth:`bit` one under model k, :meth:`norm` renormalises."""

    shift_low = RangeEncoder.shift_low
    finish = RangeEncoder.finish
    byte = RangeDecoder.byte

    def __init__(self, nbits: int, buf: bytes | None = None):
        self.pa, self.pb = [HALF] * nbits, [HALF] * nbits
        self.enc = buf is None
        self.range = 0xFFFFFFFF
        if self.enc:
            self.low, self.cache, self.csize, self.out = 0, 0, 1, bytearray()
        else:
            self.buf, self.pos, self.code = buf, 0, 0
            for _ in range(5):
                self.code = ((self.code << 8) | self.byte()) & 0xFFFFFFFF

    def norm(self) -> None:
        while self.range < TOP:
            self.range = (self.range << 8) & 0xFFFFFFFF
            if self.enc:
                self.shift_low()
            else:
                self.code = ((self.code << 8) | self.byte()) & 0xFFFFFFFF

    def decide(self, bound: int, bit: int = 0) -> int:
        """A 0 takes ``bound`` of the range, a 1 the rest; returns the bit (decoded when decoding)."""
        if self.enc:
            if bit:
                self.low += bound
                self.range -= bound
            else:
                self.range = bound
        elif self.code < bound:
            self.range, bit = bound, 0
        else:
            self.code -= bound
            self.range -= bound
            bit = 1
        self.norm()
        return bit

    def adapt(self, k: int, bit: int) -> None:
        a, b = self.pa[k], self.pb[k]
        if bit:
            self.pa[k], self.pb[k] = a - (a >> 4), b - (b >> 7)
        else:
            self.pa[k], self.pb[k] = a + ((65536 - a) >> 4), b + ((65536 - b) >> 7)

    def bit(self, k: int, bit: int = 0) -> int:
        bit = self.decide((self.range >> 16) * ((self.pa[k] + self.pb[k]) >> 1), bit)
        self.adapt(k, bit)
        return bit


class BitCoder:
    """Bit and integer coding over flat probability arrays (model k's bits at k·NBITS)."""

    def __init__(self, enc: RangeEncoder | None, dec: RangeDecoder | None, nmodels: int):
        self.e, self.d = enc, dec
        self.pa = [HALF] * (nmodels * NBITS)
        self.pb = [HALF] * (nmodels * NBITS)

    def decide(self, p: int, bit: int = 0) -> int:
        """One binary decision with a 0 of chance ``p``/65536: encodes bit, or decodes and returns it."""
        if self.e is not None:
            e = self.e
            bound = (e.range >> 16) * p
            if not bit:
                e.range = bound
            else:
                e.low += bound
                e.range -= bound
            while e.range < TOP:
                e.range = (e.range << 8) & 0xFFFFFFFF
                e.shift_low()
            return bit
        d = self.d
        bound = (d.range >> 16) * p
        if d.code < bound:
            d.range, bit = bound, 0
        else:
            d.code -= bound
            d.range -= bound
            bit = 1
        while d.range < TOP:
            d.range = (d.range << 8) & 0xFFFFFFFF
            d.code = ((d.code << 8) | d.byte()) & 0xFFFFFFFF
        return bit

    def bit(self, k: int, bit: int = 0) -> int:
        pa, pb = self.pa, self.pb
        a, b = pa[k], pb[k]
        bit = self.decide((a + b) >> 1, bit)
        if bit:
            pa[k], pb[k] = a - (a >> 4), b - (b >> 7)
        else:
            pa[k], pb[k] = a + ((65536 - a) >> 4), b + ((65536 - b) >> 7)
        return bit

    def direct(self, v: int, n: int) -> int:
        out = 0
        for k in range(n - 1, -1, -1):
            if self.e is not None:
                e = self.e
                e.range >>= 1
                bit = (v >> k) & 1
                if bit:
                    e.low += e.range
                while e.range < TOP:
                    e.range = (e.range << 8) & 0xFFFFFFFF
                    e.shift_low()
            else:
                d = self.d
                d.range >>= 1
                bit = int(d.code >= d.range)
                if bit:
                    d.code -= d.range
                while d.range < TOP:
                    d.range = (d.range << 8) & 0xFFFFFFFF
                    d.code = ((d.code << 8) | d.byte()) & 0xFFFFFFFF
            out = (out << 1) | bit
        return out

    def uint(self, m: int, v: int = 0) -> int:
        base = m * NBITS
        ex, mt = base + 2, base + 2 + NEXP + 1
        if self.e is not None:
            w = v + 1
            n = w.bit_length() - 1
            for k in range(n):
                self.bit(ex + k, 1)
            self.bit(ex + n, 0)
            if n >= 1:
                b1 = (w >> (n - 1)) & 1
                self.bit(mt + 3 * n, b1)
                if n >= 2:
                    self.bit(mt + 3 * n + 1 + b1, (w >> (n - 2)) & 1)
                    self.direct(w, n - 2)
            return v
        n = 0
        while self.bit(ex + n):
            n += 1
            if n >= NEXP:
                raise CoreError("integer too long")
        w = 1
        if n >= 1:
            b1 = self.bit(mt + 3 * n)
            w = (w << 1) | b1
            if n >= 2:
                w = (w << 1) | self.bit(mt + 3 * n + 1 + b1)
                w = (w << (n - 2)) | self.direct(0, n - 2)
        return w - 1

    def sint(self, m: int, v: int = 0) -> int:
        base = m * NBITS
        if self.e is not None:
            self.bit(base, int(v != 0))
            if v:
                self.bit(base + 1, int(v < 0))
                self.uint(m, abs(v) - 1)
            return v
        if not self.bit(base):
            return 0
        neg = self.bit(base + 1)
        u = self.uint(m) + 1
        return -u if neg else u

    def value(self, m: int, arr: list, i: int, pred: int, lo: int, hi: int) -> int:
        """arr[i] = pred + e with e signed under model m (``code_value`` in _core.c): encoding
        reads arr[i], decoding writes it and requires lo <= arr[i] < hi. Returns e."""
        if self.e is not None:
            return self.sint(m, arr[i] - pred)
        e = self.sint(m)
        if not lo <= pred + e < hi:
            raise CoreError("decoded value out of range")
        arr[i] = pred + e
        return e


def dc_ctx(t, pdc, dtyp, treset):
    if t == 0:
        return 4
    if pdc == dtyp:
        return 0
    if pdc < dtyp:
        return 1
    return 2 if pdc <= treset else 3


def nearest(cl, pend, j, ci):
    """(j, jr): the walk position and the reference point of the previous ring (ending at pend) nearest
    to column ci (ties: the left one), as ``nearest`` in _core.c."""
    while j + 1 < pend and cl[j + 1] <= ci:
        j += 1
    return j, (j + 1 if j + 1 < pend and abs(cl[j + 1] - ci) < abs(cl[j] - ci) else j)
