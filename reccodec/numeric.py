"""Small numeric helpers shared by the sensor fit and the codecs."""

from __future__ import annotations

import numpy as np


def median(v) -> float:
    """``np.median`` of a non-empty 1-d array, by partition (several times faster than np.median
    on the 10^4–10^5 element arrays of a scan); the same value."""
    v = np.asarray(v)
    k = len(v) // 2
    if len(v) % 2:
        return float(np.partition(v, k)[k])
    part = np.partition(v, (k - 1, k))
    return (float(part[k - 1]) + float(part[k])) / 2


def median_int(v) -> float:
    """:func:`median` of non-negative integers (column steps and the like) by counting; the same value."""
    v = np.asarray(v)
    if len(v) == 0 or not np.issubdtype(v.dtype, np.integer) or v.min() < 0 or v.max() > max(4 * len(v), 1 << 16):
        return median(v)
    cnt = np.cumsum(np.bincount(v))
    k = len(v) // 2
    hi = int(np.searchsorted(cnt, k, side="right"))  # the value at sorted index k
    if len(v) % 2:
        return float(hi)
    return (int(np.searchsorted(cnt, k - 1, side="right")) + hi) / 2


def finite_rows(a: np.ndarray) -> np.ndarray:
    """Per row of an N×k array, whether every value is finite (``np.isfinite(a).all(axis=1)``
    without the slow reduction over a short axis)."""
    m = np.isfinite(a)
    if m.ndim != 2 or m.shape[1] == 0:
        return m.all(axis=-1) if m.ndim else m
    out = m[:, 0].copy()
    for j in range(1, m.shape[1]):
        out &= m[:, j]
    return out
