"""Static entropy-coding tables shared by the ``range`` and ``points`` coders.

A table is a histogram quantised to half-bit levels: level 0 = absent, level L ≥ 1 weighs
2^(-(L-1)/2). Levels come from IEEE-exact constants (no libm calls), so encoder and decoder
build identical constriction models.
"""

from __future__ import annotations

import constriction
import numpy as np

__all__ = ["LEVEL_P", "quantize_table", "table_model"]

LEVEL_P = np.array(
    [0.0] + [np.ldexp(1.0 if (L - 1) % 2 == 0 else 0.7071067811865476, -((L - 1) // 2)) for L in range(1, 64)]
)
# level L - 1 = round(2 * log2(max / count))
_QT = np.array([2.0 ** (k // 2) * (1.4142135623730951 if k % 2 else 1.0) for k in range(64)]) / np.sqrt(np.sqrt(2.0))


def quantize_table(hist: np.ndarray) -> np.ndarray:
    """Counts -> levels (0 = absent, L >= 1 weighs 2^(-(L-1)/2)); at least 2 entries."""
    nz = np.flatnonzero(hist)
    T = max(int(nz[-1]) + 1 if len(nz) else 0, 2)
    h = hist[:T].astype(np.float64)
    lv = np.zeros(T, dtype=np.int64)
    pos = h > 0
    if pos.any():
        lv[pos] = np.minimum(np.searchsorted(_QT, h.max() / h[pos], side="right"), 63)
    else:
        lv[0] = 1
    return lv


def table_model(lv: np.ndarray):
    """The constriction model of a level table."""
    return constriction.stream.model.Categorical(LEVEL_P[lv], perfect=False)
