"""Range-image quantization for the ``range`` codec: uniform scalar quantization with step 2·(e − δ) for a
user bound ``e`` on the range error, so every decoded pixel lies within e of the projected
range. δ = min(e/8, 50 µm) is a margin for the float32 output coordinates.
"""

from __future__ import annotations

import math

import numpy as np

from ...errors import CodecError

__all__ = ["range_step", "quantize_range", "dequantize_range", "MAX_ERROR_MIN", "MAX_ERROR_MAX"]

MAX_ERROR_MIN = 1e-4
MAX_ERROR_MAX = 10.0
_QMAX = (1 << 24) - 1


def range_step(max_error: float) -> float:
    """Quantization step for a maximum range error ``max_error`` (metres)."""
    e = float(max_error)
    if not (math.isfinite(e) and MAX_ERROR_MIN <= e <= MAX_ERROR_MAX):
        raise CodecError(f"--max-error must be between {MAX_ERROR_MIN:g} and {MAX_ERROR_MAX:g} m, got {max_error!r}")
    return 2.0 * (e - min(e / 8.0, 5e-5))


def quantize_range(img: np.ndarray, step: float) -> np.ndarray:
    """q = round(r/step) + 1 for pixels with a return, 0 for none (int32)."""
    r = np.asarray(img, dtype=np.float64)
    valid = r > 0
    q = np.rint(r / step)
    if valid.any() and q[valid].max() + 1 > _QMAX:
        raise CodecError("a range is too large for this --max-error (more than 2^24 steps)")
    return np.where(valid, q + 1, 0).astype(np.int32)


def dequantize_range(q: np.ndarray, step: float) -> np.ndarray:
    """Inverse of :func:`quantize_range`; float32, 0 where there is no return.

    A return nearer than step/2 decodes to step/4 (still within the bound), never to 0.
    """
    q = np.asarray(q)
    r = (q.astype(np.float64) - 1.0) * step
    r[q == 1] = step / 4.0
    r[q <= 0] = 0.0
    return r.astype(np.float32)
