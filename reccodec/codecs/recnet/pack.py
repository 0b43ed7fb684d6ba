"""Byte packing: deterministic zstd framing and byte shuffling for float payloads."""

from __future__ import annotations

import numpy as np
import zstandard

from ...errors import CodecError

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


_LATENT_DTYPES = {"f2": np.float16, "i1": np.int8}


def pack_latent(latent: np.ndarray, bits: int, level: int = 19) -> tuple[dict, bytes]:
    """Quantize (:func:`reccodec.codecs.recnet.quantize.quantize_latent`) and zstd a C×W latent.

    float16: byte shuffle. Integers: modulo-256 differences along the width (the latent is
    smooth across columns), which roughly halves the zstd size of the raw integers.
    """
    from .quantize import quantize_latent

    params, arr = quantize_latent(latent, bits)
    if arr.dtype == np.int8:
        d = np.diff(arr.view(np.uint8), axis=1, prepend=np.uint8(0))  # wraps modulo 256
        return params, zstd_compress(d.tobytes(), level)
    return params, zstd_compress(shuffle_bytes(arr), level)


def unpack_latent(params: dict, data: bytes) -> np.ndarray:
    """Inverse of :func:`pack_latent` (or of :func:`reccodec.codecs.recnet.prior.pack_prior_latent`): C×W float32."""
    from .quantize import dequantize_latent

    if isinstance(params, dict) and params.get("coding") == "prior":
        from .prior import unpack_prior_latent

        return unpack_prior_latent(params, data)

    try:
        dt = np.dtype(_LATENT_DTYPES[params["dtype"]])
        shape = tuple(int(v) for v in params["shape"])
        if len(shape) != 2 or not (0 < shape[0] <= 4096 and 0 < shape[1] <= 4096):
            raise ValueError
        if dt == np.int8 and len(params["scale"]) != 2 * shape[0]:
            raise ValueError
    except (KeyError, TypeError, ValueError):
        raise CodecError("corrupt latent parameters") from None
    n = shape[0] * shape[1]
    raw = zstd_decompress(data, max_size=n * dt.itemsize)
    if len(raw) != n * dt.itemsize:
        raise CodecError("corrupt latent (wrong length)")
    if dt == np.int8:
        d = np.frombuffer(raw, dtype=np.uint8).reshape(shape)
        arr = np.cumsum(d, axis=1, dtype=np.uint8).view(np.int8)
    else:
        arr = unshuffle_bytes(raw, dt, n).reshape(shape)
    with np.errstate(invalid="ignore", over="ignore"):
        z = dequantize_latent(params, arr)
    if not np.isfinite(z).all():
        raise CodecError("corrupt latent (non-finite values)")
    return z
