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
