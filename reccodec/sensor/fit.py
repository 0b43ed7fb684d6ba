"""``--sensor auto``: fit a laser table to a cloud.

Ring ids come, in this order, from a ring field (``ring``/``laser_id``/``channel``, which the
readers deliver as ``attrs["ring"]``), from the firing
order (KITTI ``.bin`` files list one ring after another, so the azimuth wraps once per ring;
organised clouds list one column after another), or from clustering elevations
(:mod:`.cluster`). The rings are then fitted by :func:`.refine.refine_rings`.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import SensorError
from .cluster import cluster
from .lasers import MAX_LASERS, LaserTable, rotate, tilt_matrix
from .refine import MIN_POINTS, LaserFit, Tilted, fit_cones, refine_rings

__all__ = ["LaserFit", "fit_lasers"]

LOOK_ROUNDS = 4  # rounds of cone fits and tilt of a first look (it only has to match a preset)


# --------------------------------------------------------------------------------------------
# entry point


def fit_lasers(points: np.ndarray, ring: np.ndarray | None = None, stride: int = 1) -> LaserFit:
    """Fit a laser table to an N×3 cloud (``ring``: optional per-point laser ids).

    ``stride`` > 1 is a first look: it fits every ``stride``-th point in file order only (the
    firing order survives it; rows of the points left out are −1, and the azimuth step is
    scaled back), and gives up (SensorError) where the firing order shows a sensor tilted by
    more than 0.5 deg."""
    xyz = np.asarray(points)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise SensorError("--sensor auto needs an N×3 point array")
    stride = max(1, int(stride))
    # a first look reads its points only (the finite test included)
    look = np.arange(0, len(xyz), stride) if stride > 1 else None
    sel = xyz[look, :3] if look is not None else xyz[:, :3]
    q = np.array(sel, dtype=np.float64, order="C")  # a copy
    with np.errstate(invalid="ignore", over="ignore"):
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        r2 = x * x + y * y + z * z
    idx = np.flatnonzero(np.isfinite(r2) & (r2 > 1e-6))
    p = q[idx] if len(idx) < len(sel) else q
    if look is not None:
        idx = look[idx]
    if len(idx) < MIN_POINTS:
        raise SensorError(f"--sensor auto needs at least {MIN_POINTS} valid points to estimate a sensor")
    notes: list[str] = []
    fit = None
    if ring is not None:
        labels = _labels_from_field(ring, idx, len(xyz), notes)
        if labels is not None:
            fit = refine_rings(p, labels, "ring field")
            if fit is None or fit.share < 0.5:
                notes.append("ring field inconsistent with elevations, ignored")
                fit = None
    gave_up = False
    rounds = LOOK_ROUNDS if stride > 1 else 10
    if fit is None:
        labels, how, phi = _labels_from_order(p, idx, 5.0 * stride ** 0.5 if stride > 1 else 5.0)
        if labels is not None:
            # a tilt over 0.5 deg: the table's tilt only, no points assigned (they are cut again)
            fit = refine_rings(p, labels, how, iterations=rounds, phi=phi, tilt_gate=0.5)
            tilted = isinstance(fit, Tilted)
            if tilted and stride > 1:
                fit, gave_up = None, True
            elif tilted:
                # a tilted sensor: cut the turns again with the tilt removed
                tilt = fit.table.tilt
                labels, how, _ = _labels_from_order(rotate(p, tilt_matrix(tilt)), idx)
                fit = None if labels is None else refine_rings(p, labels, how, tilt=tilt, phi=phi)
            if fit is not None and fit.share < 0.5:
                fit = None
    if fit is None and not gave_up:
        fit = cluster(p)
    if fit is None:
        raise SensorError("--sensor auto found no laser rings in this cloud")
    row = np.full(len(xyz), -1, dtype=np.int64)
    row[idx] = fit.row
    fit.row = row
    if stride > 1:
        t = fit.table
        fit.table = LaserTable(t.elevations, t.offsets, t.azimuth_step / stride, t.tilt)
        notes.append(f"fitted on 1 in {stride} points")
    fit.notes = notes + fit.notes
    return fit


# --------------------------------------------------------------------------------------------
# ring ids


def _labels_from_field(ring, idx, n, notes) -> np.ndarray | None:
    ring = np.asarray(ring)
    if ring.shape != (n,):
        notes.append("ring field has the wrong length, ignored")
        return None
    v = ring[idx]
    if not np.issubdtype(v.dtype, np.number) or not np.all(np.isfinite(v)):
        notes.append("ring field not finite, ignored")
        return None
    iv = np.round(v).astype(np.int64) if v.dtype.kind == "f" else v.astype(np.int64)
    if (v.dtype.kind == "f" and np.any(np.abs(v - iv) > 1e-3)) or iv.min() < 0 or iv.max() >= MAX_LASERS:
        notes.append(f"ring field out of range (0..{MAX_LASERS - 1} integers), ignored")
        return None
    return iv


def _labels_from_order(p, idx, gap: float = 5.0) -> tuple[np.ndarray | None, str, np.ndarray]:
    """(ring ids, how, azimuths in degrees) from the file order: ring after ring (azimuth
    wraps), or column after column; consecutive points of a ring lie within ``gap`` degrees of
    azimuth."""
    phi = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    d = np.diff(phi)
    cont = np.abs(d) < gap
    if len(d) and np.mean(cont) > 0.8:
        s = 1.0 if _median_at_least_zero(d[cont]) else -1.0
        # unwrapped azimuth along the file: one turn per ring
        wraps = (d > 180.0) if s < 0 else (d < -180.0)
        back = (d < -180.0) if s < 0 else (d > 180.0)
        turn = np.empty(len(phi), dtype=np.int64)
        turn[0] = 0
        np.cumsum(wraps.view(np.int8).astype(np.int64) - back, out=turn[1:])
        u = s * phi + 360.0 * turn
        if 4 <= (u.max() - u.min()) / 360.0 <= MAX_LASERS:
            # a point far in azimuth from both neighbours is no part of a ring's sweep (a stray)
            alone = ~np.concatenate([[False], cont]) & ~np.concatenate([cont, [False]])
            lone = bool(alone.any())
            lab = _cut_rings(p[~alone], u[~alone]) if lone else _cut_rings(p, u)
            cnt = np.bincount(lab)
            if 4 <= np.count_nonzero(cnt >= 20) <= MAX_LASERS:
                if not lone:
                    return lab, "firing order", phi
                full = np.full(len(p), -1, dtype=np.int64)
                full[~alone] = lab
                return full, "firing order", phi
        # organised clouds: one column of all lasers after another
        best = None
        el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
        span = max(float(np.ptp(el)), 1e-3)
        for k in (16, 32, 40, 64, 128):
            g = idx % k
            c = np.bincount(g, minlength=k)
            m = np.bincount(g, el, minlength=k) / np.maximum(c, 1)
            sdv = math.sqrt(np.mean((el - m[g]) ** 2))
            if sdv < 0.25 * span / k and (best is None or sdv < best[0]):
                best = (sdv, g)
        if best is not None:
            return best[1].astype(np.int64), "firing order (columns)", phi
    return None, "", phi


def _median_at_least_zero(v) -> bool:
    """``median(v) >= 0`` for finite ``v`` by counting: only a median between a negative and
    a non-negative middle value needs those two values."""
    n = len(v)
    neg = v < 0
    c = int(np.count_nonzero(neg))
    k = n // 2
    if n % 2 or c != k:
        return c <= k if n % 2 else c < k
    return (float(v[neg].max()) + float(v[~neg].min())) / 2 >= 0


def _cut_rings(p, u) -> np.ndarray:
    """Ring ids from the unwrapped azimuth ``u``: a ring is one turn, starting where the cones
    fit the rings best within 90 degrees before and 30 after the file's first point (the first
    firing starts a ring; a de-skewed cloud has a second jump where its sweep starts)."""
    sub = slice(None, None, max(1, len(p) // 12000))
    rho, z, uu = np.hypot(p[sub, 0], p[sub, 1]), p[sub, 2], u[sub] / 360.0
    irho = 1.0 / np.maximum(rho, 1e-9)
    prods = (rho, z, rho * rho, rho * z)

    def costs(cs, k=1):  # per cut (degrees) of ``cs``, how badly its rings fit; k: every k-th point
        uk, zk, ik = uu[::k], z[::k], irho[::k]
        a = (start + cs) / 360.0
        # floor(u − a) is monotonic in u: each cut's lowest and highest ring from the extremes
        lo = np.floor(uk.min() - a).astype(np.int64)
        n = np.floor(uk.max() - a).astype(np.int64) - lo + 1
        lab = np.floor(uk[None, :] - a[:, None]).astype(np.int64)
        lab += (np.cumsum(n) - n - lo)[:, None]  # one label space for all cuts
        t, o, _ = fit_cones([np.tile(v[::k], len(cs)) for v in prods], lab.ravel(), int(n.sum()))
        tl = t[lab]
        res = ((zk - o[lab]) * ik - tl) / (1.0 + tl * tl)  # elevation residual, to first order
        return np.mean(np.minimum(res * res, 1e-3), axis=1)

    start = float(u.min())
    cs = np.arange(-90.0, 31.0, 10.0)
    best = float(cs[int(np.argmin(costs(cs, 2)))])
    cs = best + np.arange(-8.0, 9.0, 2.0)
    c2 = costs(cs)
    i = int(np.argmin(c2))
    best = float(cs[i])
    # the last round's middle cut is this round's best: its cost is known
    cs = best + np.arange(-1.0, 2.0, 1.0)
    side = costs(cs[[0, 2]])
    best = float(cs[int(np.argmin(np.array([side[0], c2[i], side[1]])))])
    lab = np.floor((u - start - best) / 360.0).astype(np.int64)
    return lab - lab.min()
