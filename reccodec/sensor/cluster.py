"""``--sensor auto`` without ring ids: rings from the peaks of the elevation histogram of an
unordered cloud.

A spinning LiDAR's elevation histogram has one peak per laser. It is taken on a subsample of
:data:`PEAK_POINTS` points, once per origin height in :data:`ORIGINS` (a laser mounted above the
sensor origin smears its near returns upwards; seen from its own height its peak is sharp), and
every elevation takes the origin whose histogram is sharpest there. A tilted mount shifts the
fan by ``a·sin φ + b·cos φ`` in azimuth φ: the shift of each azimuth sector's coarse histogram
against the whole cloud's gives it, and it is removed before the peaks are taken. The peaks'
table then labels the points for :func:`.refine.refine_rings` (cones, offsets, the exact tilt).
"""

from __future__ import annotations

import math

import numpy as np

from .lasers import LaserTable, LaserTableError, rotate, tilt_matrix
from .refine import SUBSAMPLE, LaserFit, refine_rings, ring_tolerance

__all__ = ["cluster", "PEAK_POINTS", "ORIGINS"]

#: Points the histograms are taken on.
PEAK_POINTS = 4000
#: Origin heights (metres above the sensor origin) the elevations are seen from.
ORIGINS = (0.0,)
#: Histogram bin (degrees).
BIN = 0.01
#: Smoothings (degrees) tried; the one that puts the most points on a ring wins.
SIGMAS = (0.03, 0.06, 0.12, 0.2)
#: Points the tilt is searched on.
TILT_POINTS = 4000
#: Tilts below this (degrees) are left to the cone fit.
MIN_TILT = 0.2
#: A peak stands out by this share of its height (its prominence).
PROMINENCE = 0.3
#: Points the share of each smoothing's table is measured on.
SHARE_POINTS = 2000
#: Histogram weight ~ horizontal range to this power, capped at RANGE_CAP metres (near returns
#: smear: origin offsets, motion in a de-skewed scan).
RANGE_POWER, RANGE_CAP = 1.0, 40.0


def _smooth(h: np.ndarray, sigma_bins: float) -> np.ndarray:
    """``h`` (1-D, or rows of a 2-D array) convolved with a Gaussian of ``sigma_bins`` bins."""
    r = max(1, int(math.ceil(3.0 * sigma_bins)))
    g = np.exp(-0.5 * (np.arange(-r, r + 1) / max(sigma_bins, 1e-9)) ** 2)
    g /= g.sum()
    if h.ndim == 1:
        return np.convolve(h, g, mode="same") if len(h) >= len(g) else h.astype(np.float64)
    return np.stack([_smooth(row, sigma_bins) for row in h])


def _find_peaks(y: np.ndarray, prominence: float) -> np.ndarray:
    """Indices of the local maxima of ``y`` that rise above the deeper of the valleys to their
    neighbouring maxima by ``prominence`` of their height (lower ones are dropped first, and the
    valleys taken again, until all stand out)."""
    d = np.diff(y)
    pk = np.flatnonzero((np.concatenate(([1.0], d)) > 0) & (np.concatenate((d, [-1.0])) <= 0) & (y > 0))
    ok = np.ones(len(pk), dtype=bool)
    for _ in range(8):
        if len(pk) < 2:
            break
        mins = np.minimum.reduceat(y, pk)  # from each maximum to the next (the last: to the end)
        left = np.concatenate(([y[: pk[0] + 1].min()], mins[:-1]))
        base = np.maximum(left, mins)
        ok = y[pk] - base >= prominence * y[pk]
        if ok.all():
            break
        # a failing maximum lower than a neighbour goes; the valleys are then taken again
        hy = y[pk]
        top = hy >= np.maximum(np.concatenate((hy[1:], [0.0])), np.concatenate(([0.0], hy[:-1])))
        pk, ok = pk[ok | top], ok[ok | top]
    return pk[ok]


def _subsample(p: np.ndarray, m: int) -> np.ndarray:
    """About ``m`` points of ``p``, the same ones for the same cloud (a fixed draw, so no
    period of the file's order aliases with it)."""
    if len(p) <= m:
        return p
    return p[np.sort(np.random.default_rng(len(p)).integers(0, len(p), m))]


_LAGS: dict = {}


def _lags(nf: int, max_deg: float, coarse: float):
    """The lags of an ``nf``-point correlation, those beyond ``max_deg`` degrees, the others,
    the squared angular frequencies, and the Gaussians' |G|² by sigma (filled in as used)."""
    key = (nf, max_deg, coarse)
    c = _LAGS.get(key)
    if c is None:
        if len(_LAGS) >= 16:
            _LAGS.clear()
        lag = np.fft.fftfreq(nf, 1.0 / nf)
        far = np.abs(lag) > max_deg / coarse
        c = _LAGS[key] = (lag, far, np.flatnonzero(~far), (2 * math.pi * np.fft.rfftfreq(nf)) ** 2, {})
    return c


def search_tilt(rho, z, phi, sectors: int = 12, max_deg: float = 15.0, min_tilt: float = MIN_TILT,
                sigmas: tuple = (0.3,), el=None):
    """The tilt (roll, pitch) whose removal lines the sectors' elevation histograms up, or None
    below ``min_tilt`` degrees: the shift of each sector's coarse histogram against the cloud's, a
    sinusoid fitted to the shifts, up to four rounds. The histograms are smoothed in the Fourier
    domain, where they are correlated, by ``sigmas`` degrees in the rounds in turn (a wide one
    first sees the fan's envelope rather than a comb of lasers). The shift is first order in the tilt; past a few degrees
    rotating by it and searching again (:func:`cluster` does) takes the rest."""
    if el is None:
        el = np.degrees(np.arctan2(z, rho))
    s, c = np.sin(phi), np.cos(phi)
    sec = np.minimum(((phi + math.pi) / (2 * math.pi) * sectors).astype(np.int64), sectors - 1)
    cnt = np.bincount(sec, minlength=sectors)
    if np.count_nonzero(cnt >= 50) < 6:
        return None
    ms = np.bincount(sec, s, sectors) / np.maximum(cnt, 1)
    mc = np.bincount(sec, c, sectors) / np.maximum(cnt, 1)
    w = (cnt >= 50).astype(np.float64)
    A = np.stack([ms, mc], 1) * w[:, None]
    AtA = A.T @ A
    if abs(np.linalg.det(AtA)) < 1e-9:
        return None
    AtA_inv = np.linalg.inv(AtA)
    coarse = 0.1
    lo = float(el.min()) - max_deg - 1.0
    nb = int(math.ceil((float(el.max()) + max_deg + 1.0 - lo) / coarse))
    nf = 1 << int(math.ceil(math.log2(2 * nb)))
    lag, far, near, f2, g2s = _lags(nf, max_deg, coarse)  # near: the lags searched, in order
    rows = np.arange(sectors)
    a = b = 0.0
    with np.errstate(invalid="ignore", divide="ignore"):  # the parabola's 0/0, once for all rounds
        for it in range(4):
            # |G|^2 of a Gaussian, both histograms smoothed by it
            sigma = sigmas[min(it, len(sigmas) - 1)]
            g2 = g2s.get(sigma)
            if g2 is None:
                g2 = g2s[sigma] = np.exp(-f2 * (sigma / coarse) ** 2)
            e = el - a * s - b * c
            k = np.minimum(np.maximum((e - lo) * (1.0 / coarse), 0.0), nb - 1.0).astype(np.int64)
            h = np.bincount(sec * nb + k, minlength=sectors * nb).reshape(sectors, nb).astype(np.float64)
            fh = np.fft.rfft(h, nf, axis=1)
            xc = np.fft.irfft(fh * (np.conj(fh.sum(axis=0)) * g2)[None], nf, axis=1)
            i = near[np.argmax(xc[:, near], axis=1)]
            # parabola through the peak and its neighbours (-inf beyond the lags searched): the
            # shift to a fraction of a bin
            y0, y1, y2 = (np.where(far[j], -np.inf, xc[rows, j]) for j in ((i + d) % nf for d in (-1, 0, 1)))
            frac = np.where(np.isfinite(y0 + y2) & (y0 - 2 * y1 + y2 < 0), 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2), 0.0)
            shift = (lag[i] + np.clip(frac, -0.5, 0.5)) * coarse
            sol = AtA_inv @ (A.T @ (shift * w))
            a, b = a + float(sol[0]), b + float(sol[1])
            if math.hypot(*sol) < 0.02 and it >= len(sigmas) - 1:
                break
    if math.hypot(a, b) < min_tilt or math.hypot(a, b) > 2 * max_deg:
        return None
    if min_tilt <= 0:
        return (-a, b)
    # kept only where it sharpens the histogram (a scene's content shifts sectors too)
    def sharpness(e):
        h = np.bincount(np.clip(((e - lo) / 0.05).astype(np.int64), 0, int(nb * coarse / 0.05)), minlength=1)
        return float(np.sum(h.astype(np.float64) ** 2))

    if sharpness(el - a * s - b * c) < 1.1 * sharpness(el):
        return None
    return (-a, b)  # apparent a·sin φ + b·cos φ → the rotation removing it (first order)


def _histogram(rho, z, origins, w=None):
    """(low edge, bins, histograms) of the elevations seen from ``origins`` (one row each), in
    bins of :data:`BIN` degrees weighted by ``w``."""
    els = [np.degrees(np.arctan2(z - o, rho)) for o in origins]
    lo = min(float(e.min()) for e in els) - 0.1
    hi = max(float(e.max()) for e in els) + 0.1
    nb = max(3, int(math.ceil((hi - lo) / BIN)))
    h = np.stack([np.bincount(np.clip(((e - lo) / BIN).astype(np.int64), 0, nb - 1), w, minlength=nb)
                  for e in els]).astype(np.float64)
    return lo, nb, h


def _histogram_peaks(hist, origins, sigma, min_count):
    """(elevations, origin heights) of the prominent peaks of the elevation histograms ``hist``
    (:func:`_histogram`) seen from ``origins``, smoothed by ``sigma`` degrees; each elevation
    from the sharpest origin there."""
    lo, nb, h = hist
    hs = _smooth(h, sigma / BIN)
    if len(origins) > 1:
        sharp = _smooth(hs * hs, max(0.3, 4 * sigma) / BIN)
        j = np.argmax(sharp, axis=0)
        comp = hs[j, np.arange(nb)]
    else:
        j = np.zeros(nb, dtype=np.int64)
        comp = hs[0]
    pk = _find_peaks(comp, PROMINENCE)
    if len(pk) == 0:
        return np.zeros(0), np.zeros(0)
    mass = comp[pk] * math.sqrt(2 * math.pi) * sigma / BIN
    keep = mass >= min_count
    pk = pk[keep][::-1]  # top first
    return lo + (pk + 0.5) * BIN, np.asarray(origins, dtype=np.float64)[j[pk]]


def cluster(p, tilt=None, search: bool = True, refine: bool = True) -> LaserFit | None:
    """Rings of the N×3 cloud ``p`` from its elevation histogram (tilt removed first), at the
    smoothing that puts the most points on a ring; then refined like ring ids. None when fewer
    than four rings stand out. The one elevation clusterer: ``--sensor auto`` and the ``points``
    codec (a cloud with no table) both use it. ``tilt`` (roll, pitch) is the mount's where
    known; else, with ``search``, it is searched for. Without ``refine`` the histogram's table is
    returned as it is (no rows: every point's row is −1; the share is the test points')."""
    p = np.asarray(p, dtype=np.float64)
    sub = _subsample(p, PEAK_POINTS)
    rho, z = np.hypot(sub[:, 0], sub[:, 1]), sub[:, 2]
    t = slice(None, None, max(1, len(sub) // TILT_POINTS))
    if tilt is None and search:
        tilt = search_tilt(rho[t], z[t], np.arctan2(sub[t, 1], sub[t, 0]))
    if tilt is not None:
        q = rotate(sub, tilt_matrix(tilt))
        rho, z = np.hypot(q[:, 0], q[:, 1]), q[:, 2]
    w = np.minimum(rho, RANGE_CAP) ** RANGE_POWER
    min_count = max(5, int(6e-4 * len(sub))) * float(np.mean(w))
    test = sub[:: max(1, len(sub) // SHARE_POINTS)]
    best = None
    hist = _histogram(rho, z, ORIGINS, w)  # one histogram, smoothed by each sigma in turn
    for sigma in SIGMAS:
        c, o = _histogram_peaks(hist, ORIGINS, sigma, min_count)
        if len(c) < 4 or np.any(np.diff(c) >= 0):
            continue
        try:
            table = LaserTable(tuple(c.tolist()), tuple(o.tolist()) if np.any(o) else None, 0.2, tilt)
        except LaserTableError:
            continue
        share = float(np.mean(table.within(test, ring_tolerance(table))[0] >= 0))
        if best is None or share > best[0] + 0.01:
            best = (share, table)
    if best is None:
        return None
    table = best[1]
    if not refine:
        n_on = int(round(best[0] * len(p)))
        return LaserFit(table, np.full(len(p), -1, dtype=np.int64), "clustering", len(p), n_on)
    # label the points refine_rings iterates on (every k-th); it assigns every point at the end
    k = max(1, len(p) // SUBSAMPLE)
    lab = np.full(len(p), -1, dtype=np.int64)
    lab[::k] = table.within(p[::k], ring_tolerance(table))[0]
    return refine_rings(p, lab, "clustering", authoritative=False, tilt=tilt, min_pts=max(10, int(3e-4 * len(p))))
