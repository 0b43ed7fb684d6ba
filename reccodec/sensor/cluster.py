"""``--sensor auto`` without ring ids: rings from the elevation histogram of an unordered cloud,
after searching the tilt that makes it sharpest."""

from __future__ import annotations

import math

import numpy as np

from .lasers import LaserTable, rotate, tilt_matrix
from .refine import SUBSAMPLE, LaserFit, refine_rings, ring_tolerance

__all__ = ["cluster"]


def _elev_hist(el, lo, hi, bin_deg):
    nb = max(1, int(math.ceil((hi - lo) / bin_deg)))
    h = np.bincount(np.clip(((el - lo) / bin_deg).astype(np.int64), 0, nb - 1), minlength=nb)
    return h


def _search_tilt(p, rng_deg=10.0) -> tuple[float, float] | None:
    """Tilt whose compensation makes the elevation histogram sharpest (coarse to fine)."""
    sub = p[:: max(1, len(p) // 6000)]
    rho = np.hypot(sub[:, 0], sub[:, 1])
    el = np.degrees(np.arctan2(sub[:, 2], rho))
    phi = np.arctan2(sub[:, 1], sub[:, 0])
    s, c = np.sin(phi), np.cos(phi)
    lo, hi = el.min() - rng_deg * 1.5, el.max() + rng_deg * 1.5

    def score(a, b, bin_deg):
        # elevation after removing a·sin φ + b·cos φ; sharpness = Σ h²
        out = np.empty(len(a))
        for i0 in range(0, len(a), 64):
            E = el[None, :] - a[i0:i0 + 64, None] * s[None] - b[i0:i0 + 64, None] * c[None]
            nb = int(math.ceil((hi - lo) / bin_deg))
            k = np.clip(((E - lo) / bin_deg).astype(np.int64), 0, nb - 1) + nb * np.arange(len(E))[:, None]
            h = np.bincount(k.ravel(), minlength=nb * len(E)).reshape(len(E), nb)
            out[i0:i0 + 64] = (h.astype(np.float64) ** 2).sum(axis=1)
        return out

    best = (0.0, 0.0)
    for half, step, bin_deg in ((rng_deg, 0.5, 0.25), (0.6, 0.1, 0.05), (0.12, 0.02, 0.02)):
        g = np.arange(-half, half + 1e-9, step)
        A, B = np.meshgrid(best[0] + g, best[1] + g, indexing="ij")
        sc = score(A.ravel(), B.ravel(), bin_deg)
        zero = score(np.zeros(1), np.zeros(1), bin_deg)[0] if best == (0.0, 0.0) else -1
        i = int(np.argmax(sc))
        if sc[i] > 1.02 * zero:
            best = (float(A.ravel()[i]), float(B.ravel()[i]))
    if math.hypot(*best) < 0.05:
        return None
    # apparent a·sin φ + b·cos φ → rotation removing it (first order)
    return (-best[0], best[1])


def _peaks(el, sigma, min_count) -> np.ndarray:
    """Ring elevations: prominent peaks of the elevation histogram smoothed by ``sigma`` deg."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import find_peaks

    bin_deg = 0.005
    lo, hi = float(el.min()) - 0.1, float(el.max()) + 0.1
    h = _elev_hist(el, lo, hi, bin_deg).astype(np.float64)
    hs = gaussian_filter1d(h, sigma / bin_deg)
    pk, prop = find_peaks(hs, prominence=0.0)
    if len(pk) == 0:
        return np.zeros(0)
    mass = hs[pk] * math.sqrt(2 * math.pi) * sigma / bin_deg
    keep = (prop["prominences"] >= 0.5 * hs[pk]) & (mass >= min_count)
    return np.sort(lo + (pk[keep] + 0.5) * bin_deg)[::-1]


def cluster(p) -> LaserFit | None:
    """Rings of the N×3 cloud ``p`` from its elevation histogram (tilt searched first), at the
    smoothing that puts the most points on a ring; then refined like ring ids. None when fewer
    than four rings stand out. The one elevation clusterer: ``--sensor auto`` and the ``points``
    codec (a cloud with no table) both use it."""
    tilt = _search_tilt(p)
    q = rotate(p, tilt_matrix(tilt)) if tilt is not None else p
    sub = q[:: max(1, len(q) // SUBSAMPLE)]
    el = np.degrees(np.arctan2(sub[:, 2], np.hypot(sub[:, 0], sub[:, 1])))
    min_count = max(10, int(3e-4 * len(sub)))
    best = None
    for sigma in (0.01, 0.02, 0.04, 0.08, 0.16):
        c = _peaks(el, sigma, min_count)
        if len(c) < 4 or np.any(np.diff(c) >= 0):
            continue
        table = LaserTable(tuple(c.tolist()), None, 0.2, None)
        a = table.assign(sub)
        tol = ring_tolerance(table)
        with np.errstate(invalid="ignore"):
            share = float(np.mean((a.row >= 0) & (np.abs(a.residual) <= tol[np.maximum(a.row, 0)])))
        if best is None or share > best[0] + 0.01:
            best = (share, table)
    if best is None:
        return None
    table = best[1]
    a = table.assign(q)
    tol = ring_tolerance(table)
    with np.errstate(invalid="ignore"):
        lab = np.where((a.row >= 0) & (np.abs(a.residual) <= tol[np.maximum(a.row, 0)]), a.row, -1)
    return refine_rings(p, lab, "clustering", authoritative=False, tilt=tilt, min_pts=max(10, int(3e-4 * len(p))))


