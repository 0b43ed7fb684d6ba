"""LZF (liblzf) compress / decompress, as used by PCD ``binary_compressed``.

Pure Python + numpy: the decoder loops once per token (not per byte); the encoder finds
match candidates for every position with one numpy sort, then loops per token.
"""

from __future__ import annotations

import numpy as np

_MAX_OFF = 1 << 13  # back-reference distance limit (13-bit offset + 1)
_MAX_REF = 264  # longest match: 7 + 255 + 2
_MAX_LIT = 32


class LZFError(ValueError):
    """Malformed LZF stream."""


def decompress(data: bytes, out_len: int) -> bytes:
    """Decompress ``data``; the result must be exactly ``out_len`` bytes."""
    data = bytes(data)
    n = len(data)
    out = bytearray()
    ip = 0
    try:
        while ip < n:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                end = ip + ctrl + 1
                if end > n:
                    raise LZFError("literal run past end of input")
                out += data[ip:end]
                ip = end
            else:  # back reference
                ln = ctrl >> 5
                if ln == 7:
                    ln += data[ip]
                    ip += 1
                op = len(out)
                ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
                ip += 1
                ln += 2
                if ref < 0:
                    raise LZFError("back reference before start of output")
                if ref + ln <= op:
                    out += out[ref : ref + ln]
                else:  # overlapping copy repeats the last (op - ref) bytes
                    pat = out[ref:op]
                    out += (pat * (ln // len(pat) + 1))[:ln]
            if len(out) > out_len:
                raise LZFError(f"output exceeds the expected {out_len} bytes")
    except IndexError:
        raise LZFError("truncated input") from None
    if len(out) != out_len:
        raise LZFError(f"decompressed to {len(out)} bytes, expected {out_len}")
    return bytes(out)


def _emit_literals(out: bytearray, data: bytes, start: int, end: int) -> None:
    while start < end:
        k = end - start if end - start < _MAX_LIT else _MAX_LIT
        out.append(k - 1)
        out += data[start : start + k]
        start += k


def compress(data: bytes) -> bytes:
    """Compress ``data`` into a liblzf-compatible stream (greedy, most recent 3-byte match)."""
    data = bytes(data)
    n = len(data)
    out = bytearray()
    if n < 3:
        _emit_literals(out, data, 0, n)
        return bytes(out)
    b = np.frombuffer(data, dtype=np.uint8).astype(np.uint32)
    keys = (b[:-2] << 16) | (b[1:-1] << 8) | b[2:]
    # stable LSD radix sort of the 24-bit keys (numpy radix-sorts 16/8-bit keys)
    order = np.argsort((keys & 0xFFFF).astype(np.uint16), kind="stable")
    order = order[np.argsort((keys[order] >> 16).astype(np.uint8), kind="stable")]
    sk = keys[order]
    same = np.flatnonzero(sk[1:] == sk[:-1]) + 1
    prev = np.full(len(keys), -1, dtype=np.int64)
    prev[order[same]] = order[same - 1]  # previous occurrence of the same 3 bytes
    at = np.arange(len(keys))
    ok = (prev >= 0) & ((at - prev) <= _MAX_OFF)
    cand = np.flatnonzero(ok).tolist()
    refs = prev[ok].tolist()

    lit = 0  # start of pending literals
    k = 0
    nc = len(cand)
    while k < nc:
        p = cand[k]
        if p < lit:
            k += 1
            continue
        r = refs[k]
        maxlen = n - p if n - p < _MAX_REF else _MAX_REF
        ln = 3
        while ln + 8 <= maxlen and data[p + ln : p + ln + 8] == data[r + ln : r + ln + 8]:
            ln += 8
        while ln < maxlen and data[p + ln] == data[r + ln]:
            ln += 1
        _emit_literals(out, data, lit, p)
        off = p - r - 1
        m = ln - 2
        if m < 7:
            out.append((m << 5) | (off >> 8))
        else:
            out.append((7 << 5) | (off >> 8))
            out.append(m - 7)
        out.append(off & 0xFF)
        lit = p + ln
        k += 1
    _emit_literals(out, data, lit, n)
    return bytes(out)
