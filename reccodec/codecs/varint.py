"""Unsigned LEB128 varints, the integer coding of the codecs' payload headers: seven bits a
byte, least significant group first, the high bit set on every byte but the last."""

from __future__ import annotations

__all__ = ["VarintError", "write_varint", "read_varint"]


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
