"""Point-cloud quality metrics: correspondence, Chamfer, D1 PSNR, Hausdorff and PointSSIM.

Definitions (see REFERENCE.md, "Metric definitions"):

* **Corr@τ** — the fraction of the points of A with a neighbour in B within τ (inclusive).
  :func:`evaluate` reports both directions; the headline is ``corr_ref_to_test`` (how much of
  the original is reproduced), the figure the paper calls Corr@0.5m.
* **Chamfer** — mean nearest-neighbour distance A→B and B→A, averaged. Distances are *not*
  squared, so the value is in metres.
* **D1 PSNR** — the MPEG pc_error point-to-point (D1) convention: MSE_A and MSE_B are the means
  of the squared NN distances A→B and B→A, MSE = max(MSE_A, MSE_B), and
  PSNR = 10·log10(3·p²/MSE) with peak p (59.70 for KITTI). PSNR is +inf when MSE = 0.
* **Hausdorff** — the larger of the two directed maxima of the NN distances.
* **PointSSIM** — Alexiou & Ebrahimi, "Towards a point cloud structural similarity metric",
  ICMEW 2020; geometry, normal and curvature features, see :func:`pointssim`.

Empty clouds never raise. The distance from a point to an empty set is taken as +inf, so any
empty cloud yields the worst value of every metric: Corr 0, Chamfer/Hausdorff/MSE +inf,
PSNR −inf, and PointSSIM similarities 0.

All k-d trees use ``workers=1`` and every metric is computed in float64.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "nn_distances",
    "correspondence",
    "chamfer",
    "d1_psnr",
    "hausdorff",
    "pointssim",
    "evaluate",
    "merge_duplicates",
    "normals_and_curvature",
    "KITTI_PEAK",
]

KITTI_PEAK = 59.70  # D1 PSNR peak used for KITTI (RENO and others)

_EPS = float(np.finfo(np.float64).eps)  # ε in the PointSSIM relative error
_MIN_FIT = 6  # a quadric has six coefficients
_CHUNK = 2048  # rows per batch in the quadric fit (cache-sized)


# ----------------------------------------------------------------------------- helpers


def _points(a) -> np.ndarray:
    """An (N, 3) float64 C-contiguous copy/view of ``a``; extra columns are ignored."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 3), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"points must be an N×3 array, got shape {arr.shape}")
    if arr.shape[1] > 3:
        arr = arr[:, :3]
    arr = np.ascontiguousarray(arr)
    if not np.isfinite(arr).all():
        raise ValueError("points must be finite")
    return arr


def _tree(p: np.ndarray) -> cKDTree | None:
    return cKDTree(p) if len(p) else None


def _query1(tree: cKDTree | None, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NN distance and index in ``tree`` for each row of ``q`` (inf / −1 against an empty tree)."""
    if tree is None:
        return np.full(len(q), np.inf), np.full(len(q), -1, dtype=np.int64)
    if len(q) == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    d, i = tree.query(q, k=1, workers=1)
    return np.asarray(d, dtype=np.float64), np.asarray(i, dtype=np.int64)


def merge_duplicates(p) -> np.ndarray:
    """``p`` with exactly repeated coordinates merged (first occurrence kept, order preserved).

    The tolerance is zero: points merge only when all three float64 coordinates are equal
    (−0.0 equals 0.0). Returns the input array itself when there is nothing to merge.
    """
    p = _points(p)
    if len(p) < 2:
        return p
    q = p + 0.0  # −0.0 → 0.0
    order = np.lexsort((q[:, 2], q[:, 1], q[:, 0]))
    s = q[order]
    dup = np.all(s[1:] == s[:-1], axis=1)
    if not dup.any():
        return p
    keep = np.ones(len(p), dtype=bool)
    # within a run of equal rows lexsort is stable, so the first row keeps the lowest index
    keep[order[1:][dup]] = False
    return p[keep]


# ----------------------------------------------------------------------------- distances


def nn_distances(a, b) -> np.ndarray:
    """For each point of ``a``, the Euclidean distance to its nearest neighbour in ``b``.

    +inf for every point when ``b`` is empty.
    """
    a, b = _points(a), _points(b)
    return _query1(_tree(b), a)[0]


def _corr(d: np.ndarray, tau: float) -> float:
    return float(np.count_nonzero(d <= tau)) / len(d) if len(d) else 0.0


def _chamfer(d_ab: np.ndarray, d_ba: np.ndarray) -> float:
    if len(d_ab) == 0 or len(d_ba) == 0:
        return math.inf
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def _mse(d: np.ndarray) -> float:
    return float(np.mean(d * d)) if len(d) else math.inf


def _psnr(mse_ab: float, mse_ba: float, peak: float) -> float:
    mse = max(mse_ab, mse_ba)
    if mse == 0.0:
        return math.inf
    if not math.isfinite(mse):
        return -math.inf
    return 10.0 * math.log10(3.0 * peak * peak / mse)


def _hausdorff(d_ab: np.ndarray, d_ba: np.ndarray) -> float:
    if len(d_ab) == 0 or len(d_ba) == 0:
        return math.inf
    return max(float(d_ab.max()), float(d_ba.max()))


def correspondence(a, b, tau: float = 0.5) -> float:
    """Corr@τ: the fraction of the points of ``a`` with a neighbour in ``b`` within ``tau``
    (distance ≤ τ). 0 when either cloud is empty."""
    return _corr(nn_distances(a, b), tau)


def chamfer(a, b) -> float:
    """Chamfer distance: ½·(mean NN distance a→b + mean NN distance b→a), in the units of the
    points. Distances are not squared. +inf when either cloud is empty."""
    a, b = _points(a), _points(b)
    return _chamfer(_query1(_tree(b), a)[0], _query1(_tree(a), b)[0])


def d1_psnr(a, b, peak: float = KITTI_PEAK) -> float:
    """MPEG pc_error D1 (point-to-point) PSNR: 10·log10(3·peak² / max(MSE_ab, MSE_ba)).

    +inf when both MSEs are 0 (identical clouds), −inf when either cloud is empty.
    """
    a, b = _points(a), _points(b)
    return _psnr(_mse(_query1(_tree(b), a)[0]), _mse(_query1(_tree(a), b)[0]), peak)


def hausdorff(a, b) -> float:
    """Symmetric Hausdorff distance: max of the two directed maximum NN distances
    (+inf when either cloud is empty)."""
    a, b = _points(a), _points(b)
    return _hausdorff(_query1(_tree(b), a)[0], _query1(_tree(a), b)[0])


# ----------------------------------------------------------------------------- PointSSIM


def _bbox_side(*clouds: np.ndarray) -> float:
    """Largest side of the bounding box of the union of ``clouds``."""
    ps = [c for c in clouds if len(c)]
    if not ps:
        return 0.0
    lo = np.min([c.min(axis=0) for c in ps], axis=0)
    hi = np.max([c.max(axis=0) for c in ps], axis=0)
    return float((hi - lo).max())


def _fit_quadrics(
    p: np.ndarray, idx: np.ndarray, dist: np.ndarray, radius: float, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals and |mean curvature| from a local quadric fit at every point of ``p``.

    ``idx``/``dist`` are the sorted nearest neighbours of each point (self first). The fit
    uses those within ``radius``, or the first ``k`` (the K-NN set) when fewer than six lie
    within it. In a PCA frame centred on the point (w along the eigenvector of the smallest
    eigenvalue of the neighbourhood covariance), w = a·u² + b·uv + c·v² + d·u + e·v + f is
    fitted by least squares through batched normal equations. The normal is the gradient
    normal (−d, −e, 1) at the point and the curvature the absolute mean curvature there,
    |H| = |(1+e²)·2a − 2de·b + (1+d²)·2c| / (2·(1+d²+e²)^{3/2}).

    Neighbourhoods are scaled to unit size and accumulated in float32 (covariances and the
    6×6 systems are solved in float64). The result is deterministic.
    """
    n, m = idx.shape
    normals = np.empty((n, 3))
    curv = np.empty(n)
    cols = np.arange(m)
    f32 = np.float32
    # float32 differences are accurate when the coordinates are float32 already
    lossless = bool(np.array_equal(p.astype(f32), p))
    gdt = f32 if lossless else np.float64
    pc = [np.ascontiguousarray(p[:, c], dtype=gdt) for c in range(3)]
    eye = np.eye(6)
    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        rows = np.arange(s, e)
        d = dist[s:e]
        # neighbours are sorted, so the fitted set is always a prefix of each row
        cnt = np.count_nonzero(d <= radius, axis=1)
        cnt[cnt < _MIN_FIT] = k
        scale = d[rows - s, cnt - 1]
        scale[~(scale > 0)] = 1.0
        # unused columns point at the point itself: they add zeros to every sum
        ii = np.where(cols[None, :] < cnt[:, None], idx[s:e], rows[:, None])
        inv = (1.0 / scale).astype(gdt)[:, None]
        r = np.empty((e - s, 3, m), dtype=f32)  # local coordinates, one row per axis
        for c in range(3):
            rc = np.take(pc[c], ii)
            rc -= pc[c][s:e, None]
            rc *= inv
            r[:, c, :] = rc
        cntf = cnt.astype(np.float64)
        mu = r.sum(axis=2, dtype=np.float64) / cntf[:, None]
        cov = np.matmul(r, r.transpose(0, 2, 1)).astype(np.float64) / cntf[:, None, None]
        cov -= mu[:, :, None] * mu[:, None, :]
        _, vec = np.linalg.eigh(cov)  # ascending eigenvalues: column 0 ≈ the normal
        loc = np.matmul(vec.transpose(0, 2, 1).astype(f32), r)  # rows: w, v, u
        q = np.empty((e - s, 7, m), dtype=f32)
        u, v = loc[:, 2], loc[:, 1]
        np.multiply(u, u, out=q[:, 0])
        np.multiply(u, v, out=q[:, 1])
        np.multiply(v, v, out=q[:, 2])
        q[:, 3] = u
        q[:, 4] = v
        q[:, 5] = 1.0
        q[:, 6] = loc[:, 0]
        ata = np.matmul(q[:, :6], q.transpose(0, 2, 1)).astype(np.float64)
        ata[:, 5, 5] = cntf  # the constant term counts only the fitted points
        # tiny ridge keeps degenerate (e.g. collinear) neighbourhoods solvable
        lhs = ata[:, :, :6] + (1e-6 * cntf)[:, None, None] * eye
        coef = np.linalg.solve(lhs, ata[:, :, 6:7])[..., 0]
        qa, qb, qc, qd, qe = (coef[:, j] for j in range(5))
        nl = vec[:, :, 0] - vec[:, :, 2] * qd[:, None] - vec[:, :, 1] * qe[:, None]
        normals[s:e] = nl / np.linalg.norm(nl, axis=1, keepdims=True)
        g = 1.0 + qd * qd + qe * qe
        h = ((1.0 + qe * qe) * qa - qd * qe * qb + (1.0 + qd * qd) * qc) / g**1.5
        curv[s:e] = np.abs(h) / scale
    return normals, curv


def normals_and_curvature(
    p, radius: float | None = None, radius_ratio: float = 0.01, k: int = 12, fit_max: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (unoriented) and absolute mean curvature of each point of ``p`` from a
    quadric fit over ``radius`` (default ``radius_ratio`` × the largest bounding-box side),
    using at most the ``fit_max`` nearest neighbours inside it and the K-NN set where fewer
    than six points lie within it."""
    p = _points(p)
    if len(p) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    if radius is None:
        radius = radius_ratio * _bbox_side(p)
    kq = min(max(k, fit_max), len(p))
    d, i = cKDTree(p).query(p, k=kq, workers=1)
    d, i = d.reshape(len(p), kq), i.reshape(len(p), kq)
    return _fit_quadrics(p, i, d, float(radius), min(k, len(p)))


def _ssim_features(
    p: np.ndarray, tree: cKDTree, k: int, radius: float, fit_max: int
) -> dict[str, np.ndarray]:
    """Per-point PointSSIM features (variance of each quantity over the K-neighbourhood)."""
    n = len(p)
    kq = min(max(k, fit_max), n)
    d, i = tree.query(p, k=kq, workers=1)
    d, i = d.reshape(n, kq), i.reshape(n, kq)
    kk = min(k, n)
    normals, curv = _fit_quadrics(p, i, d, radius, kk)
    nb = i[:, 1:kk]  # the K−1 neighbours (column 0 is the point itself)
    if kk > 1:
        geom = d[:, 1:kk].var(axis=1)
        cos = np.abs(np.einsum("nj,nkj->nk", normals, normals[nb]))
        ang = 1.0 - 2.0 * np.arccos(np.minimum(cos, 1.0)) / np.pi
        norm = ang.var(axis=1)
    else:
        geom = np.zeros(n)
        norm = np.zeros(n)
    curv_f = curv[i[:, :kk]].var(axis=1)
    return {"geom": geom, "norm": norm, "curv": curv_f}


def _similarity(f_ref: np.ndarray, f_deg: np.ndarray, nn_in_ref: np.ndarray) -> float:
    """1 − mean relative error, each degraded point paired with its NN in the reference."""
    fr = f_ref[nn_in_ref]
    err = np.abs(fr - f_deg) / (np.maximum(np.abs(fr), np.abs(f_deg)) + _EPS)
    return 1.0 - float(err.mean())


def _pointssim_trees(
    a: np.ndarray,
    b: np.ndarray,
    ta: cKDTree | None,
    tb: cKDTree | None,
    i_ab: np.ndarray | None,
    i_ba: np.ndarray | None,
    k: int,
    radius: float | None,
    radius_ratio: float,
    fit_max: int,
) -> dict[str, float]:
    """PointSSIM on deduplicated clouds with prebuilt trees and (optional) cross NN indices."""
    if len(a) == 0 or len(b) == 0:
        return {"geom": 0.0, "norm": 0.0, "curv": 0.0}
    if radius is None:
        radius = radius_ratio * _bbox_side(a, b)
    fa = _ssim_features(a, ta, k, float(radius), fit_max)
    fb = _ssim_features(b, tb, k, float(radius), fit_max)
    if i_ba is None:
        i_ba = _query1(ta, b)[1]
    if i_ab is None:
        i_ab = _query1(tb, a)[1]
    out = {}
    for key in ("geom", "norm", "curv"):
        s_a = _similarity(fa[key], fb[key], i_ba)  # A as reference
        s_b = _similarity(fb[key], fa[key], i_ab)  # B as reference
        out[key] = min(s_a, s_b)
    return out


def pointssim(
    a,
    b,
    k: int = 12,
    radius: float | None = None,
    radius_ratio: float = 0.01,
    fit_max: int = 32,
) -> dict[str, float]:
    """PointSSIM geometry, normal and curvature similarities (Alexiou & Ebrahimi 2020).

    1. Exact duplicate points are merged in each cloud (:func:`merge_duplicates`).
    2. Each point's neighbourhood is its ``k`` nearest neighbours in its own cloud, itself
       included.
    3. Quantities over the neighbourhood: geometry — the distances to the K−1 neighbours;
       normals — 1 − 2·acos(|cos θ|)/π between the point's normal and each of the K−1
       neighbours' normals; curvature — the curvature of all K points.
    4. Normals and curvature (absolute mean curvature) come from a quadric fit over
       ``radius``, by default ``radius_ratio`` (1 %) of the largest side of the bounding box of
       the union of both clouds (so the score is symmetric in its arguments); at most the
       ``fit_max`` nearest points within the radius are used, and the K-NN set where fewer
       than six lie within it. See :func:`normals_and_curvature`.
    5. The feature is the (population) variance of the quantity. With A as reference each
       point of B is paired with its NN in A, error = |fA − fB| / (max(|fA|, |fB|) + ε),
       ε = float64 machine epsilon, and the similarity is 1 − mean error.
    6. The symmetric score is the min over A and B as reference.

    Returns ``{"geom", "norm", "curv"}`` in [0, 1]; all 0 when either cloud is empty.
    """
    a = merge_duplicates(a)
    b = merge_duplicates(b)
    return _pointssim_trees(a, b, _tree(a), _tree(b), None, None, k, radius, radius_ratio, fit_max)


# ----------------------------------------------------------------------------- all at once


def evaluate(
    reference,
    test,
    tau: float = 0.5,
    peak: float = KITTI_PEAK,
    ssim: bool = True,
    k: int = 12,
    fit_max: int = 32,
) -> dict:
    """Every metric for a (reference, test) pair, one k-d tree per cloud.

    Keys: ``corr_ref_to_test`` (the headline Corr@τ: fraction of reference points reproduced
    within τ), ``corr_test_to_ref``, ``chamfer``, ``d1_psnr``, ``hausdorff``,
    ``mse_ref_to_test``, ``mse_test_to_ref``, ``geom_sim``, ``norm_sim``, ``curv_sim``
    (``None`` when ``ssim`` is False), ``n_ref``, ``n_test`` (input point counts, before
    duplicate merging). Empty clouds give the worst values, see the module docstring.
    """
    r, t = _points(reference), _points(test)
    tr, tt = _tree(r), _tree(t)
    d_rt, i_rt = _query1(tt, r)
    d_tr, i_tr = _query1(tr, t)
    mse_rt, mse_tr = _mse(d_rt), _mse(d_tr)
    out = {
        "corr_ref_to_test": _corr(d_rt, tau),
        "corr_test_to_ref": _corr(d_tr, tau),
        "chamfer": _chamfer(d_rt, d_tr),
        "d1_psnr": _psnr(mse_rt, mse_tr, peak),
        "hausdorff": _hausdorff(d_rt, d_tr),
        "mse_ref_to_test": mse_rt,
        "mse_test_to_ref": mse_tr,
        "geom_sim": None,
        "norm_sim": None,
        "curv_sim": None,
        "n_ref": int(len(r)),
        "n_test": int(len(t)),
    }
    if ssim:
        ru, tu = merge_duplicates(r), merge_duplicates(t)
        same = ru is r and tu is t
        if ru is not r:
            tr = _tree(ru)
        if tu is not t:
            tt = _tree(tu)
        s = _pointssim_trees(
            ru, tu, tr, tt, i_rt if same else None, i_tr if same else None, k, None, 0.01, fit_max
        )
        out["geom_sim"], out["norm_sim"], out["curv_sim"] = s["geom"], s["norm"], s["curv"]
    return out
