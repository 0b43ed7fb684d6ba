"""Pre-quantised coordinates: whether every value of an axis is ``offset + k·q`` for integers k.

A cloud that was rounded to a grid before it reached the codec (a map voxelised at 5 mm, a
format that stores millimetres as integers) loses nothing when its coordinates are coded as the
integers k: :func:`detect_grid` finds such a grid per axis, exactly. A value is on the grid when
:func:`grid_values` gives it back bit for bit in the input's own dtype (float32 inputs: the
float32 rounding of ``offset + k·q`` computed in float64), so a decoder that evaluates the same
expression restores the input exactly.

The step is proposed on a sample (:data:`SAMPLE` values): the gaps between its sorted distinct
values are integer multiples of q, so q is the smallest gap over a small integer; least squares
over the sample's multiples refines it, and the shortest decimal that rounds to it is tried
first (a 5 mm grid is found as 0.005, not 0.0049999…). Every candidate is checked on the sample,
then the first that holds there on every value, vectorised. Grids finer than a few units in the
last place of the largest value are refused: every float within one binade lies on such a grid,
which says nothing about the data.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["detect_grid", "detect_axis", "grid_values", "grid_indices", "SAMPLE", "MIN_ULPS", "MAX_DIVISOR"]

#: Values the step is proposed on.
SAMPLE = 4096
#: The least step, in units in the last place of the axis's largest magnitude.
MIN_ULPS = 4
#: The smallest gap of the sample is tried as up to this many steps.
MAX_DIVISOR = 12
#: Largest |k| (the integers must fit an int64 with room to spare).
MAX_INDEX = float(1 << 52)


def grid_values(k: np.ndarray, q: float, offset: float, dtype=np.float64) -> np.ndarray:
    """The values of grid indices ``k``: ``offset + k·q`` in float64, cast to ``dtype``. The one
    formula encoder and decoder share."""
    return (float(offset) + np.asarray(k, dtype=np.float64) * float(q)).astype(dtype)


def grid_indices(values: np.ndarray, q: float, offset: float) -> np.ndarray:
    """The nearest grid index (int64) of every value."""
    return np.round((np.asarray(values, dtype=np.float64) - float(offset)) / float(q)).astype(np.int64)


def detect_grid(values: np.ndarray, min_step: float = 0.0):
    """Per axis, ``(q, offset)`` where every value is exactly on the grid ``offset + k·q``
    (:func:`grid_values` in the input's dtype), else None. ``values``: an (N,) array (one
    result) or an (N, D) array (a list of D results). ``min_step``: see :func:`detect_axis`."""
    a = np.asarray(values)
    if a.ndim == 2:
        return [detect_axis(a[:, j], min_step) for j in range(a.shape[1])]
    return detect_axis(a, min_step)


def _decimals(x: float) -> list[float]:
    """``x`` and the shortest decimals near it (1 to 15 significant digits), shortest first."""
    if x == 0 or not math.isfinite(x):
        return [x]
    out = []
    for d in range(1, 16):
        v = float(f"{x:.{d}g}")
        if v not in out:
            out.append(v)
    if x not in out:
        out.append(x)
    return out


def detect_axis(v: np.ndarray, min_step: float = 0.0):
    """``(q, offset)`` for one axis (float32 or float64 values; others are taken as float64),
    or None: too few distinct values (fewer than 2), non-finite values, no grid, or a grid no
    coarser than :data:`MIN_ULPS` units in the last place. Candidate steps below half of
    ``min_step`` (for a caller that refuses grids finer than it) are not searched: the answer
    differs only where the search would have ended on a grid finer than ``min_step``."""
    v = np.asarray(v)
    if v.ndim != 1 or len(v) < 2:
        return None
    dtype = np.float32 if v.dtype == np.float32 else np.float64
    v = v.astype(dtype, copy=False)
    x = v.astype(np.float64)
    if not np.all(np.isfinite(x)):
        return None
    n = len(x)
    s = x if n <= SAMPLE else x[np.random.default_rng(n).integers(0, n, SAMPLE)]
    u = np.unique(s)
    if len(u) < 2:
        return None
    big = float(np.max(np.abs(x)))
    floor_q = MIN_ULPS * float(np.spacing(dtype(big)))
    d = np.diff(u)
    dmin = float(d.min())
    # the gaps carry the values' own rounding: a few ulps of the largest
    atol = 4.0 * float(np.spacing(dtype(big)))
    q0 = None
    # the smallest gap over a small integer; for sparse values (gaps of many steps) the
    # approximate gcd of the smallest gaps
    tries = [dmin / j for j in range(1, MAX_DIVISOR + 1)]
    small = np.sort(d)[:4]
    for b in small[1:]:
        g = _float_gcd(float(small[0]), float(b), max(256.0 * atol, 1e-4 * float(small[0])))
        if g is not None and g < dmin / MAX_DIVISOR:
            tries.append(g)
    for c in tries:
        if c < floor_q or c < 0.5 * min_step:  # a step refined from it stays below min_step
            continue
        # the step refined on the gaps of up to 64, 10^4 steps, then all (their rounding averages out), then
        # every gap must be a whole number of steps
        for lim in (64.0, 1e4, np.inf):
            sel = d <= lim * c
            if not np.any(sel):
                continue
            r = np.round(d[sel] / c)
            if np.any(r < 1):
                break
            c = float(d[sel].sum() / r.sum())
        else:
            r = np.round(d / c)
            if np.all(r >= 1) and float(np.max(np.abs(d - r * c))) <= atol + 1e-9 * c:
                q0 = c
                break
    if q0 is None:
        return None
    # least squares over the sample's multiples of the step
    k = np.round((u - u[0]) / q0)
    km, um = k.mean(), u.mean()
    den = float(np.sum((k - km) ** 2))
    q_ls = float(np.sum((k - km) * (u - um)) / den) if den > 0 else q0
    if not q_ls > 0 or abs(q_ls - q0) > 0.01 * q0:
        q_ls = q0
    for q in _decimals(q_ls):
        if q < floor_q or abs(q - q_ls) > 1e-3 * q_ls:
            continue
        if float(np.max(np.abs(x))) / q > MAX_INDEX:
            continue
        off0 = float(u[0] - np.round(u[0] / q) * q)
        for off in [0.0] + _decimals(off0):
            if abs(off - off0) > 0.5 * q and off != 0.0:
                continue
            if not _holds(s, s.astype(dtype), q, off, dtype):
                continue
            if _holds(x, v, q, off, dtype):
                return (q, off)
    return None


def _float_gcd(a: float, b: float, tol: float):
    """The largest step (within ``tol``) that divides both ``a`` and ``b``: Euclid's algorithm
    with symmetric remainders, stopped where one falls below ``tol`` (the values' rounding,
    grown by the quotients); None where the step itself falls below ``tol``. Two gaps only: a
    third would multiply the step's error by its quotient."""
    for _ in range(200):
        if b <= tol:
            break
        a, b = b, abs(a - round(a / b) * b)
    return a if a > tol else None


def _holds(x: np.ndarray, v: np.ndarray, q: float, off: float, dtype) -> bool:
    """Whether every value (``x`` float64, ``v`` in its dtype) is its grid point, exactly."""
    with np.errstate(invalid="ignore", over="ignore"):
        k = np.round((x - off) / q)
        return bool(np.array_equal((off + k * q).astype(dtype), v))
