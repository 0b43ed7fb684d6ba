"""Unsigned LEB128 varints, the integer coding of the codecs' payload headers: seven bits a
byte, least significant group first, the high bit set on every byte but the last."""

from __future__ import annotations

import numpy as np

__all__ = ["VarintError", "write_varint", "read_varint", "write_varints", "read_varints"]


class VarintError(ValueError):
    """A varint that is truncated, longer than allowed or (when asked) not canonical."""


def write_varint(v: int) -> bytes:
    """The shortest LEB128 bytes of the non-negative integer ``v``."""
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        out.append(b | 0x80 if v else b)
        if not v:
            return bytes(out)


def read_varint(buf: bytes, pos: int, max_bytes: int = 10, canonical: bool = False, error: type = VarintError,
                truncated: str = "truncated") -> tuple[int, int]:
    """(value, position after it) of the varint at ``buf[pos]``, of at most ``max_bytes`` bytes.
    With ``canonical`` a zero final byte after the first (a longer form than needed) is refused.
    Failures raise ``error`` (the caller's payload error type): ``truncated`` when the buffer
    ends first, "varint too long", "non-canonical varint"."""
    v = 0
    for k in range(max_bytes):
        if pos >= len(buf):
            raise error(truncated)
        b = buf[pos]
        pos += 1
        v |= (b & 0x7F) << (7 * k)
        if not b & 0x80:
            if canonical and b == 0 and k:
                raise error("non-canonical varint")
            return v, pos
    raise error("varint too long")


def write_varints(values) -> bytes:
    """:func:`write_varint` of every non-negative integer of ``values``, concatenated (vectorised)."""
    z = np.asarray(values).ravel().astype(np.uint64)
    nb = np.ones(len(z), np.int64)  # 7-bit groups per varint
    t = z >> np.uint64(7)
    while t.any():
        nb += t > 0
        t >>= np.uint64(7)
    which = np.repeat(np.arange(len(z)), nb)
    k = np.arange(len(which)) - np.repeat(np.cumsum(nb) - nb, nb)
    b = (z[which] >> (7 * k).astype(np.uint64)) & np.uint64(0x7F)
    b |= np.where(k < nb[which] - 1, np.uint64(0x80), np.uint64(0))
    return b.astype(np.uint8).tobytes()


def read_varints(buf: bytes, pos: int, count: int, max_bits: int = 40, error: type = VarintError,
                 too_large: str = "varint too large") -> tuple[np.ndarray, int]:
    """(``count`` values as int64, position after them) of consecutive varints at ``buf[pos]``;
    a value of ``max_bits`` bits or more raises ``error(too_large)``, other failures as
    :func:`read_varint`. Vectorised where every varint is at most 5 bytes."""
    m = int(count)
    a = np.frombuffer(buf, np.uint8, count=min(len(buf) - pos, 5 * m), offset=pos) if pos < len(buf) else np.zeros(0, np.uint8)
    ends = np.flatnonzero(a < 0x80)[:m]
    starts = np.concatenate([[0], ends[:-1] + 1]) if len(ends) else ends
    if len(ends) < m or (ends - starts).max(initial=0) >= 5 or max_bits < 35:
        out = np.zeros(m, np.int64)  # truncated or long (non-canonical) varints
        for i in range(m):
            v, pos = read_varint(buf, pos, error=error)
            if v >= 1 << max_bits:
                raise error(too_large)
            out[i] = v
        return out, pos
    k = np.arange(ends[-1] + 1 if m else 0) - np.repeat(starts, ends - starts + 1)
    g = (a[: len(k)].astype(np.int64) & 0x7F) << (7 * k)
    u = np.add.reduceat(g, starts) if m else np.zeros(0, np.int64)  # below 2^35
    return u, pos + (int(ends[-1]) + 1 if m else 0)
