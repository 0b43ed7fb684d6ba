"""The adaptive binary range coder of the points core in pure Python (the reference of _core.c's
coder: LZMA-style carry handling, two-rate probabilities, integers as zero flag, sign, unary
exponent and two modelled mantissa bits): one coder object, :class:`AdaptiveCoder`, under the
octree and lossless references, and :class:`BitCoder`, its model layout of the level references
(core, levels_rans, levels_cm). docs/FORMAT.md ("Core stream") specifies it bit for bit.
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
    """One object that encodes (``buf`` None) or decodes ``buf`` with the range coder and the
    two-rate binary models (``nbits`` of them): :meth:`decide` codes one binary decision of a
    given bound, :meth:`bit` one under model k, :meth:`direct` raw bits, :meth:`uint` and
    :meth:`sint` the integers whose models start at a base offset (zero, sign, exponent,
    mantissa nodes), :meth:`norm` renormalises. A malformed integer raises ``error``."""

    shift_low = RangeEncoder.shift_low
    finish = RangeEncoder.finish
    byte = RangeDecoder.byte
    error = CoreError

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

    def chance(self, p: int, bit: int = 0) -> int:
        """One binary decision with a 0 of chance ``p``/65536."""
        return self.decide((self.range >> 16) * p, bit)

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

    def direct(self, v: int, n: int) -> int:
        """The n low bits of v, most significant first, at chance 1/2 (decoding: returns them)."""
        out = 0
        for k in range(n - 1, -1, -1):
            self.range >>= 1
            if self.enc:
                bit = (v >> k) & 1
                if bit:
                    self.low += self.range
            else:
                bit = int(self.code >= self.range)
                if bit:
                    self.code -= self.range
            self.norm()
            out = (out << 1) | bit
        return out

    def uint(self, m: int, v: int = 0) -> int:
        """v ≥ 0 (encoding) or the decoded value, under the integer models from offset m."""
        ex, mt = m + 2, m + 2 + NEXP + 1
        w = v + 1
        if self.enc:
            n = w.bit_length() - 1
            for k in range(n):
                self.bit(ex + k, 1)
            self.bit(ex + n, 0)
        else:
            n = 0
            while self.bit(ex + n):
                n += 1
                if n >= NEXP:
                    raise self.error("integer too long")
        r = 1
        if n >= 1:
            b1 = self.bit(mt + 3 * n, (w >> (n - 1)) & 1)
            r = (r << 1) | b1
            if n >= 2:
                r = (r << 1) | self.bit(mt + 3 * n + 1 + b1, (w >> (n - 2)) & 1)
                r = (r << (n - 2)) | self.direct(w, n - 2)
        return r - 1

    def sint(self, m: int, v: int = 0) -> int:
        """Signed v (encoding) or the decoded value: zero flag at m, sign at m + 1, then |v| − 1."""
        if not self.bit(m, int(v != 0)):
            return 0
        neg = self.bit(m + 1, int(v < 0))
        u = AdaptiveCoder.uint(self, m, abs(v) - 1) + 1
        return -u if neg else u


class BitCoder(AdaptiveCoder):
    """The points core's coder (``_core.c``): integer model k's nodes at k·NBITS."""

    def __init__(self, nmodels: int, buf: bytes | None = None):
        super().__init__(nmodels * NBITS, buf)

    def uint(self, m: int, v: int = 0) -> int:
        return super().uint(m * NBITS, v)

    def sint(self, m: int, v: int = 0) -> int:
        return super().sint(m * NBITS, v)

    def value(self, m: int, arr: list, i: int, pred: int, lo: int, hi: int) -> int:
        """arr[i] = pred + e with e signed under model m (``code_value`` in _core.c): encoding
        reads arr[i], decoding writes it and requires lo <= arr[i] < hi. Returns e."""
        if self.enc:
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
