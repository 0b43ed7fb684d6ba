"""Byte packing: deterministic zstd framing and byte shuffling for float payloads."""

from __future__ import annotations

import numpy as np
import zstandard

from .errors import CodecError

__all__ = ["zstd_compress", "zstd_decompress", "shuffle_bytes", "unshuffle_bytes"]

MAX_DECOMPRESSED = 256 << 20


def zstd_compress(data: bytes, level: int = 19) -> bytes:
    """One zstd frame with its content size, single-threaded, so output is deterministic."""
    if not -7 <= int(level) <= 22:
        raise CodecError(f"zstd level must be between -7 and 22, got {level}")
    cctx = zstandard.ZstdCompressor(level=int(level), write_content_size=True, threads=0)
    return cctx.compress(bytes(data))


def zstd_decompress(data: bytes, max_size: int = MAX_DECOMPRESSED) -> bytes:
    try:
        params = zstandard.get_frame_parameters(data)
        if params.content_size > max_size:
            raise CodecError("corrupt payload (declared size too large)")
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=max_size)
    except zstandard.ZstdError as exc:
        raise CodecError(f"corrupt payload (zstd: {exc})") from None


def shuffle_bytes(arr: np.ndarray) -> bytes:
    """Group byte k of every element together (all high bytes, then all low bytes for float16)."""
    a = np.ascontiguousarray(arr)
    return a.view(np.uint8).reshape(-1, a.dtype.itemsize).T.copy().tobytes()


def unshuffle_bytes(data: bytes, dtype, count: int) -> np.ndarray:
    dt = np.dtype(dtype)
    if len(data) != count * dt.itemsize:
        raise CodecError("corrupt payload (wrong shuffled length)")
    b = np.frombuffer(data, dtype=np.uint8).reshape(dt.itemsize, count).T.copy()
    return b.view(dt).reshape(count)
