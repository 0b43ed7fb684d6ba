"""Latent quantization for the ``recnet`` codec (and the descriptor in other frames).

16 bits: float16. 8, 6 or 4 bits: per-channel symmetric integers with float16 scales.
"""

from __future__ import annotations

import numpy as np

from ...errors import CodecError

__all__ = ["LATENT_BITS", "quantize_latent", "dequantize_latent"]

LATENT_BITS = (16, 8, 6, 4)


def quantize_latent(latent: np.ndarray, bits: int) -> tuple[dict, np.ndarray]:
    """β (C×W float32) → (params, array to pack).

    16 bits: float16. 8, 6 or 4 bits: per-channel symmetric integers, q = round(β_c / s_c)
    with s_c = max|β_c| / L, L = 2^(bits−1) − 1, stored as float16 (rounded up, so |q| ≤ L).
    """
    z = np.asarray(latent, dtype=np.float32)
    if bits == 16:
        return {"dtype": "f2", "shape": list(z.shape)}, z.astype(np.float16)
    if bits in LATENT_BITS:
        levels = (1 << (bits - 1)) - 1
        amax = np.abs(z).max(axis=1)
        s = (amax / levels).astype(np.float16)
        low = s.astype(np.float32) * levels < amax
        s[low] = np.nextafter(s[low], np.float16(np.inf))
        s = np.where(s > 0, s, np.float16(1.0)).astype(np.float16)
        q = np.clip(np.rint(z / s.astype(np.float32)[:, None]), -levels, levels).astype(np.int8)
        return {"dtype": "i1", "bits": int(bits), "shape": list(z.shape), "scale": s.tobytes()}, q
    raise CodecError(f"--latent-bits must be one of {', '.join(map(str, LATENT_BITS))}, got {bits}")


def dequantize_latent(params: dict, arr: np.ndarray) -> np.ndarray:
    if params.get("dtype") == "f2":
        return arr.astype(np.float32)
    s = np.frombuffer(params["scale"], dtype=np.float16).astype(np.float32)
    if len(s) != arr.shape[0]:
        raise CodecError("corrupt latent (scale length)")
    return arr.astype(np.float32) * s[:, None]
