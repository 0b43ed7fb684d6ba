"""Scan Context (Kim & Kim, IROS 2018): the hand-crafted baseline for place recognition.

A scan becomes a rings × sectors polar grid (20 × 60 over 80 m) holding the maximum point
height per cell (z + ``lidar_height`` so the ground is near 0; empty cells 0). Two descriptors
are compared by the mean cosine distance of their sector columns (columns empty in either are
left out), minimised over the 60 circular column shifts, so the distance is yaw-invariant and
the best shift estimates the yaw. The ring key (mean per ring) is a rotation-invariant
prefilter.

Shift convention. Sector k spans azimuths [k, k+1)·360°/sectors (counter-clockwise from +x);
rotating the points by +α about z moves their cells to higher sectors. ``sc_distance`` returns
shift s with ``a ≈ roll(b, s)``, and ``yaw_deg = −s·360/sectors`` (wrapped) is the heading of
a's sensor relative to b's, the convention of :mod:`reccodec.search.retrieve`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RINGS", "SECTORS", "MAX_RADIUS", "scan_context", "ring_key", "sc_distance", "sc_distance_matrix",
           "shift_to_yaw", "ScanContextDB"]

RINGS, SECTORS, MAX_RADIUS = 20, 60, 80.0
LIDAR_HEIGHT = 2.0


def scan_context(points: np.ndarray, rings: int = RINGS, sectors: int = SECTORS, max_radius: float = MAX_RADIUS,
                 lidar_height: float = LIDAR_HEIGHT, azimuth: np.ndarray | None = None) -> np.ndarray:
    """rings×sectors float32 descriptor of an N×≥3 scan (sensor frame); non-finite points and points
    outside (0, max_radius) are left out (binned to a spare cell, so nothing is gathered).
    ``azimuth``: atan2(y, x) of every point when the caller has it (the points coder's)."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError("points must be an N×3 array")
    x, y = p[:, 0].astype(np.float64), p[:, 1].astype(np.float64)
    z = p[:, 2] + np.float64(lidar_height)
    r = np.sqrt(x * x + y * y)
    ok = (r < max_radius) & (r > 0) & np.isfinite(z)
    with np.errstate(invalid="ignore"):
        ri = np.minimum((r * (rings / max_radius)).astype(np.int64), rings - 1)
        th = np.arctan2(y, x) if azimuth is None else np.array(azimuth, dtype=np.float64)
        th += (th < 0) * (2 * np.pi)
        si = np.minimum((th * (sectors / (2 * np.pi))).astype(np.int64), sectors - 1)
    n = rings * sectors
    desc = np.full(n + 1, -np.inf)
    np.maximum.at(desc, np.where(ok, ri * sectors + si, n), np.where(ok, z, -np.inf))
    desc = desc[:n]
    desc[~np.isfinite(desc)] = 0.0
    return desc.reshape(rings, sectors).astype(np.float32)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """Mean of each ring: (…, rings), invariant to yaw."""
    return np.asarray(desc, dtype=np.float32).mean(axis=-1)


def shift_to_yaw(shift, sectors: int = SECTORS):
    a = np.mod(-np.asarray(shift, dtype=np.float64) * 360.0 / sectors + 180.0, 360.0) - 180.0
    return np.where(a == -180.0, 180.0, a)


def _unit_columns(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-norm sector columns (zero for empty columns) and the non-empty mask."""
    d = np.asarray(d, dtype=np.float32)
    n = np.linalg.norm(d, axis=-2, keepdims=True)
    nz = n > 0
    return np.where(nz, d / np.where(nz, n, 1.0), 0.0).astype(np.float32), nz[..., 0, :].astype(np.float32)


def sc_distance_matrix(A: np.ndarray, B: np.ndarray, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Scan Context distance between every descriptor of A (Q×R×S) and B (M×R×S).

    Returns (distance Q×M in [0, 1], shift Q×M) where distance = min over shifts s of the mean
    cosine distance of the columns non-empty in both a and roll(b, s). Every shift is scored at
    once as a circular cross-correlation along the sectors (FFT, summed over rings)."""
    A = np.asarray(A, dtype=np.float32)
    B = np.asarray(B, dtype=np.float32)
    if A.ndim == 2:
        A = A[None]
    if B.ndim == 2:
        B = B[None]
    ua, ma = _unit_columns(A)
    ub, mb = _unit_columns(B)
    S = ua.shape[2]
    # c[s] = sum_k a[k] b[k - s] = irfft(rfft(a) · conj(rfft(b)))[s]
    fa, fb = np.fft.rfft(ua, axis=2), np.conj(np.fft.rfft(ub, axis=2))  # Q×R×F, M×R×F
    ga, gb = np.fft.rfft(ma, axis=1), np.conj(np.fft.rfft(mb, axis=1))  # Q×F, M×F
    fbt = np.ascontiguousarray(fb.transpose(2, 1, 0)).astype(np.complex64)  # F×R×M
    dist = np.empty((len(A), len(B)), np.float32)
    shift = np.empty((len(A), len(B)), np.int64)
    for q0 in range(0, len(A), chunk):
        fac = np.ascontiguousarray(fa[q0 : q0 + chunk].transpose(2, 0, 1)).astype(np.complex64)  # F×q×R
        cross = np.matmul(fac, fbt).transpose(1, 2, 0)  # q×M×F, summed over rings
        sim = np.fft.irfft(cross, n=S, axis=2)
        cnt = np.rint(np.fft.irfft(ga[q0 : q0 + chunk, None, :] * gb[None], n=S, axis=2))
        d = np.where(cnt > 0, 1.0 - sim / np.maximum(cnt, 1.0), 1.0)
        shift[q0 : q0 + chunk] = np.argmin(d, axis=2)
        dist[q0 : q0 + chunk] = np.take_along_axis(d, shift[q0 : q0 + chunk, :, None], axis=2)[..., 0]
    return np.clip(dist, 0.0, 2.0), shift


def sc_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, int]:
    """(distance, shift) of two descriptors, with a ≈ roll(b, shift) along the sectors."""
    d, s = sc_distance_matrix(a, b)
    return float(d[0, 0]), int(s[0, 0])


class ScanContextDB:
    """Scan Context descriptors with an optional ring-key prefilter (KD-tree, as the original)."""

    def __init__(self, descriptors=None):
        empty = np.zeros((0, RINGS, SECTORS), np.float32)
        self.desc = empty if descriptors is None else np.asarray(descriptors, np.float32)
        self._tree = None

    def __len__(self) -> int:
        return len(self.desc)

    def add(self, desc: np.ndarray) -> int:
        self.desc = np.concatenate([self.desc, np.asarray(desc, np.float32)[None]])
        self._tree = None
        return len(self.desc) - 1

    def search(self, desc: np.ndarray, k: int = 5, ring_candidates: int | None = 10, candidates=None):
        """[(index, distance, yaw_deg)] of the ``k`` nearest; ``ring_candidates`` nearest by ring
        key are compared in full (None: all)."""
        idx = np.arange(len(self.desc)) if candidates is None else np.asarray(candidates)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        if not len(idx):
            return []
        if ring_candidates and ring_candidates < len(idx):
            rk = ring_key(self.desc[idx])
            d = np.linalg.norm(rk - ring_key(desc)[None], axis=1)
            idx = idx[np.argsort(d, kind="stable")[: int(ring_candidates)]]
        dist, sh = sc_distance_matrix(desc, self.desc[idx])
        order = np.argsort(dist[0], kind="stable")[: int(k)]
        return [(int(idx[o]), float(dist[0, o]), float(shift_to_yaw(sh[0, o]))) for o in order]
