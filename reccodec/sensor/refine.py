"""Fitting a laser table to ring labels, shared by every way ``--sensor auto`` finds rings
(:mod:`.fit`: a ring field or the firing order; :mod:`.cluster`: the elevation histogram).

:func:`refine_rings` fits each labelled ring as the cone ``z = ρ·tan e_k + o_k`` (elevation and
vertical origin offset), a sensor tilt as the sinusoid ``α sin φ + β cos φ`` every ring's
elevation shares, and assigns the points to the nearest laser; points farther from every laser
than the tolerance (:data:`TOL` of the laser's neighbour spacing, clipped to
:data:`TOL_MIN`..:data:`TOL_MAX` degrees) stay unassigned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..numeric import median
from .lasers import LaserTable, LaserTableError, rotate, tilt_matrix

__all__ = ["LaserFit", "Tilted", "refine_rings", "fit_cones", "sinusoid", "ring_tolerance", "MIN_POINTS", "SUBSAMPLE", "TOL", "TOL_MIN",
           "TOL_MAX"]

#: Fewest valid points a fit is tried on.
MIN_POINTS = 100
#: Points the iterations fit on; every point is assigned at the end.
SUBSAMPLE = 20000
#: A point is on a laser within this share of the laser's neighbour spacing ...
TOL = 0.3
#: ... clipped to these bounds (degrees).
TOL_MIN, TOL_MAX = 0.02, 0.6


def ring_tolerance(table: LaserTable) -> np.ndarray:
    """Per laser, how far (degrees) a point may lie from it and still be on it."""
    return np.clip(TOL * table.spacing(), TOL_MIN, TOL_MAX)


@dataclass
class LaserFit:
    """A fitted table and, per input point, its row (top first) or −1 (non-finite, stray)."""

    table: LaserTable
    row: np.ndarray
    method: str
    valid: int
    assigned: int
    notes: list[str] = field(default_factory=list)
    ranges: np.ndarray | None = None  # per laser, the median horizontal range of its points (m)

    @property
    def share(self) -> float:
        """Share of the valid points assigned to a laser."""
        return self.assigned / max(self.valid, 1)

    @property
    def rings(self) -> int:
        return len(self.table)

    def summary(self) -> str:
        top, bottom = self.table.elevations[0], self.table.elevations[-1]
        s = (f"{self.rings} rings from {self.method}, lasers {top:+.2f}..{bottom:+.2f} deg, "
             f"{self.table.columns} azimuth steps ({self.table.azimuth_step:.3f} deg), "
             f"{100 * self.share:.1f}% of points on a ring")
        if self.table.tilt is not None:
            s += f", tilt {self.table.tilt[0]:+.2f}/{self.table.tilt[1]:+.2f} deg"
        if self.table.offsets is not None:
            s += ", laser offsets"
        return s + "".join(f"; {n}" for n in self.notes)



@dataclass
class Tilted:
    """:func:`refine_rings`' answer for rings whose fitted tilt passes its ``tilt_gate``: the
    table (its tilt fitted), no points assigned."""

    table: LaserTable


# --------------------------------------------------------------------------------------------
# fitting rings to labels


def fit_cones(sums, lab, n, w=None, prior=0.05):
    """Per label, least squares z = t·ρ + o (closed form) from ``sums`` = (ρ, z, ρ², ρz) per
    point, with unit weights or 0/1 weights ``w`` (so w·ρ² is w·ρ·ρ exactly); returns (t, o, count).

    ``prior`` adds that share of the ring's weight as pseudo-points z = 0 at ρ = 0, pulling
    the offset towards 0 where the ring's ranges do not tell elevation and offset apart (a
    ground ring seen at one range)."""
    if w is None:
        S = np.bincount(lab, minlength=n).astype(np.float64)
        Sr, Sz, Srr, Srz = (np.bincount(lab, v, n) for v in sums)
    else:
        S = np.bincount(lab, w, n)
        Sr, Sz, Srr, Srz = (np.bincount(lab, w * v, n) for v in sums)
    S0 = S * (1.0 + prior)
    den = S0 * Srr - Sr * Sr
    good = den > 1e-9 * np.maximum(S0 * Srr, 1e-300)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(good, (S0 * Srz - Sr * Sz) / np.where(good, den, 1), Srz / np.maximum(Srr, 1e-300))
        o = np.where(good, (Sz - t * Sr) / np.maximum(S0, 1e-300), 0.0)
    return t, o, S


def refine_rings(p, labels, method, authoritative=True, tilt=None, min_pts=None, iterations=10,
                 phi=None, tilt_gate=None) -> "LaserFit | Tilted | None":
    """Fit a cone per label (−1: no ring) of the N×3 cloud ``p``, then the shared tilt, and
    assign points; None when too few rings. ``method`` names the labels' source in the fit's
    summary; ``tilt`` starts the tilt search; ``min_pts`` is the fewest points a ring needs;
    ``phi`` is the points' azimuths (degrees) where known.

    With ``authoritative`` labels (a ring field, the firing order) a point stays on its own
    ring unless it lies beyond 3 σ of it (σ: the ring's spread after clipping); otherwise
    points go to the nearest laser within ``TOL`` of its spacing.

    With ``tilt_gate`` (degrees), a fitted tilt beyond it returns :class:`Tilted` (the table)
    before any point is assigned: the caller cuts the rings again.
    """
    full_p, full_lab = p, np.asarray(labels, dtype=np.int64)
    k = max(1, len(p) // SUBSAMPLE)
    p, lab = full_p[::k], full_lab[::k]
    need = 1 if method == "ring field" else 4
    use_offsets = True
    for it in range(iterations):
        q = rotate(p, tilt_matrix(tilt)) if tilt is not None else p
        rho, z = np.hypot(q[:, 0], q[:, 1]), q[:, 2]
        has = lab >= 0
        if not has.any():
            return None
        n = int(lab.max()) + 1
        ll = np.where(has, lab, n)
        cnt = np.bincount(ll, minlength=n + 1)[:n]
        floor = min_pts if min_pts is not None else max(8, int(0.02 * median(cnt[cnt > 0])))
        live = cnt >= floor
        if np.count_nonzero(live) < need:
            return None
        w = (has & np.concatenate((live, [False]))[ll]).astype(np.float64)
        # start from points near their ring's median elevation (a few strays in a ring's ids
        # would otherwise lever its cone fit)
        if it == 0 or not authoritative:
            el = np.degrees(np.arctan2(z, rho))
            med, mad = _median_mad(ll, el, n + 1)
            near_med = np.abs(el - med[ll]) <= 6.0 * mad[ll] + 0.5
        w *= near_med
        sums = (rho, z, rho * rho, rho * z)  # w stays 0/1
        for _ in range(3):  # clip outliers at 2.5 sigma of each ring's elevation residual
            t, o = fit_cones(sums, ll, n + 1, w)[:2] if use_offsets else _no_offset(rho, z, ll, n + 1, w)
            res = _resid(rho, z, t[ll], o[ll])
            res[~has] = 0.0
            sw = np.bincount(ll, w, n + 1)
            sig = np.maximum(np.sqrt(np.bincount(ll, w * res * res, n + 1) / np.maximum(sw, 1)), 0.005)
            w = w * (np.abs(res) <= 2.5 * sig[ll] + 0.005)
        elev, offs = np.degrees(np.arctan(t[:n])), o[:n]
        keep = live & np.isfinite(elev) & np.isfinite(offs) & (np.abs(elev) < 89.0) & (sw[:n] >= max(3, floor // 2))
        keys = np.flatnonzero(keep)
        if len(keys) < need:
            return None
        if use_offsets and it == 0:
            # offsets only where they explain the rings: 10 % less spread than a common origin
            t0, _ = _no_offset(rho, z, ll, n + 1, w)
            r0 = _resid(rho, z, t0[ll], 0.0)
            r1 = _resid(rho, z, t[ll], o[ll])
            if np.sum(w * r0 * r0) < 1.21 * np.sum(w * r1 * r1) or np.percentile(np.abs(offs[keys]), 90) < 0.02:
                use_offsets = False
                continue
        order = keys[np.argsort(-elev[keys], kind="stable")]
        # split rings (one laser under two ids) come back as duplicates: one row for both
        e_s, o_s = elev[order], offs[order]
        new = np.concatenate([[True], (-np.diff(e_s) >= 0.03) | (np.abs(np.diff(o_s)) >= 0.05)])
        grp = np.cumsum(new) - 1
        wk = sw[order]
        ng = int(grp[-1]) + 1
        e_g = np.bincount(grp, wk * e_s, ng) / np.maximum(np.bincount(grp, wk, ng), 1e-12)
        o_g = np.bincount(grp, wk * o_s, ng) / np.maximum(np.bincount(grp, wk, ng), 1e-12)
        if ng < need or np.any(np.diff(e_g) >= 0):
            return None
        try:
            table = LaserTable(tuple(np.round(e_g, 4).tolist()),
                               tuple(np.round(o_g, 4).tolist()) if use_offsets else None, 0.2, tilt)
        except LaserTableError:
            return None
        spacing = table.spacing()
        if authoritative:
            rowmap = np.full(n + 1, -1)
            rowmap[order] = grp
            row = rowmap[ll]
            okr = row >= 0
            resid = np.full(len(p), np.nan)
            oa, ea = table.offset_array(), np.asarray(table.elevations)
            resid[okr] = np.degrees(np.arctan2(z[okr] - oa[row[okr]], rho[okr])) - ea[row[okr]]
            sig_row = np.zeros(ng)
            np.maximum.at(sig_row, grp, sig[order])
            thr = np.clip(np.maximum(3.0 * sig_row, TOL * spacing), TOL_MIN, 2.0)
        else:
            a = table.assign_rho(p, ranges=False)[0]
            row, resid = a.row, a.residual
            thr = np.clip(TOL * spacing, TOL_MIN, TOL_MAX)
        with np.errstate(invalid="ignore"):
            on = (row >= 0) & (np.abs(resid) <= thr[np.maximum(row, 0)])
        if not authoritative:
            lab = np.where(on, row, -1)
        # tilt: the sinusoid in azimuth that every ring shares (fitted on every point near its
        # ring, not only those within the tolerance, which would clip the sinusoid's peaks)
        with np.errstate(invalid="ignore"):
            near = (row >= 0) & (np.abs(resid) <= np.maximum(thr, 2.0)[np.maximum(row, 0)])
        if it < iterations - 1 and np.count_nonzero(near) > 50:
            ab = sinusoid(q[:, 0][near], q[:, 1][near], rho[near], resid[near])
            if ab is not None and math.hypot(*ab) > 0.01:
                roll, pitch = tilt if tilt is not None else (0.0, 0.0)
                tilt = (roll - float(ab[0]), pitch + float(ab[1]))
                continue
        break
    if tilt is not None and math.hypot(*tilt) < 0.05:
        table = table.with_tilt(None)
    if tilt_gate is not None and table.tilt is not None and math.hypot(*table.tilt) > tilt_gate:
        return Tilted(table)
    # every point: its own ring within 3 σ (authoritative labels) or the nearest laser
    if authoritative:
        q = rotate(full_p, tilt_matrix(table.tilt)) if table.tilt is not None else full_p
        rho, z = np.hypot(q[:, 0], q[:, 1]), q[:, 2]
        ll = np.where(full_lab >= 0, full_lab, n)
        row = rowmap[np.minimum(ll, n)]
        okr = row >= 0
        ta = np.tan(np.radians(ea))
        rs = np.maximum(row, 0)
        # _resid of each point to its own ring, in place, with 1 + t² per ring
        with np.errstate(invalid="ignore", divide="ignore"):
            resid = z - oa[rs] if np.any(oa) else z.copy()
            resid /= rho
            resid -= ta[rs]
            resid /= (1.0 + ta * ta)[rs]
            np.degrees(resid, out=resid)
            np.abs(resid, out=resid)
            on = okr & (resid <= thr[rs])
    else:
        row, rho, q = table.within(full_p, thr)
        on = row >= 0
    row = np.where(on, row, -1)
    order_lab = full_lab if method.startswith("firing order") else None
    phi = phi if table.tilt is None and q is full_p else None  # azimuths of the unrotated points only
    table = LaserTable(table.elevations, table.offsets, _azimuth_step(q, row, order_lab, phi), table.tilt)
    ranges = np.full(len(table), 20.0)
    sub = slice(None, None, k)  # each ring's median range, from the subsample
    on_s = on[sub]
    if np.any(on_s):
        # sorted by row, then range (lexsort's order: a stable sort by row of the range order)
        rr, rw = rho[sub][on_s], row[sub][on_s]
        o2 = np.argsort(rr)
        o2 = o2[np.argsort(rw[o2].astype(np.int16 if len(table) < 32768 else np.int64), kind="stable")]
        rr, rw = rr[o2], rw[o2]
        first = np.searchsorted(rw, np.arange(len(table)))
        last = np.searchsorted(rw, np.arange(len(table)), side="right")
        has_r = last > first
        ranges[has_r] = rr[((first + last - 1) // 2)[has_r]]
    return LaserFit(table, row, method, len(full_p), int(np.count_nonzero(on)), ranges=ranges)


def sinusoid(x, y, h, v):
    """Least squares v ≈ α sin φ + β cos φ over the azimuths φ of points (x, y), h = hypot(x, y)
    (normal equations)."""
    ok = h > 0
    if not ok.all():
        x, y, h, v = x[ok], y[ok], h[ok], v[ok]
    s, c = y / h, x / h
    ss, sc, cc = float(s @ s), float(s @ c), float(c @ c)
    det = ss * cc - sc * sc
    if not det > 1e-9 * max(ss + cc, 1e-30) ** 2:
        return None
    bs, bc = float(s @ v), float(c @ v)
    return ((cc * bs - sc * bc) / det, (ss * bc - sc * bs) / det)


def _resid(rho, z, t, o):
    """Apparent minus laser elevation (degrees) to first order: ((z − o)/ρ − t) / (1 + t²)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.degrees(((z - o) / rho - t) / (1.0 + t * t))


def _median_mad(lab, v, n):
    """Per label, the median of ``v`` (elevations in degrees) and the median absolute deviation
    from it; one sort of label·512 + value per statistic (exact to ~1e-10 degrees)."""
    cnt = np.bincount(lab, minlength=n)
    last = np.cumsum(cnt)
    first = last - cnt
    mid = np.clip((first + last - 1) // 2, 0, max(len(v) - 1, 0))
    base = lab * 512.0
    ks = np.sort(base + (v + 256.0))
    med = np.where(cnt > 0, ks[mid] - np.arange(n) * 512.0 - 256.0, 0.0) if len(v) else np.zeros(n)
    dev = np.abs(v - med[lab])
    ds = np.sort(base + dev)
    mad = np.where(cnt > 0, ds[mid] - np.arange(n) * 512.0, 0.0) if len(v) else np.zeros(n)
    return med, np.maximum(mad, 0.0)


def _median(v: np.ndarray) -> float:
    """:func:`~reccodec.numeric.median` of a long array of finite values: the middle values are
    picked from the values between two quantiles of a sample, where they lie (else from all)."""
    n = len(v)
    if n < 4096:
        return median(v)
    s = np.sort(v[:: n // 1024])
    lo, hi = float(s[int(0.4 * (len(s) - 1))]), float(s[int(0.6 * (len(s) - 1))])
    below = int(np.count_nonzero(v < lo))
    band = v[(v >= lo) & (v <= hi)]
    k = n // 2
    first = k - 1 if n % 2 == 0 else k
    if not (below <= first and k < below + len(band)):
        return median(v)
    if n % 2:
        return float(np.partition(band, k - below)[k - below])
    part = np.partition(band, (k - 1 - below, k - below))
    return (float(part[k - 1 - below]) + float(part[k - below])) / 2


def _no_offset(rho, z, lab, n, w):
    S = np.bincount(lab, w * rho * rho, n)
    t = np.bincount(lab, w * rho * z, n) / np.maximum(S, 1e-300)
    return t, np.zeros(n)


def _azimuth_step(q, row, order_lab=None, phi=None) -> float:
    """Degrees per firing: the mean single-step azimuth gap between consecutive returns of one
    turn in file order (``order_lab``: the turn of each point), else the median gap between
    azimuth-sorted returns of the fullest rings. ``phi``: the azimuths of ``q`` (degrees), when known."""
    on = row >= 0
    if np.count_nonzero(on) < 10:
        return 0.2
    if order_lab is not None:
        if phi is None:
            phi = np.degrees(np.arctan2(q[:, 1], q[:, 0]))
        d = np.abs(np.diff(phi))
        same = on[1:] & on[:-1] & (order_lab[1:] == order_lab[:-1]) & (d > 1e-4) & (d < 5.0)
        if np.count_nonzero(same) >= 10:
            d = d[same]
            d = d[d < 1.5 * _median(d)]  # mean over single steps (KITTI: six long, one half)
            return float(min(max(np.mean(d), 0.001), 10.0))
    cnt = np.bincount(row[on])
    full = np.argsort(-cnt, kind="stable")[:6]
    pick = np.zeros(max(len(cnt), int(row.max()) + 1), dtype=bool)
    pick[full] = True
    on &= pick[np.maximum(row, 0)]
    phi = np.degrees(np.arctan2(q[on, 1], q[on, 0])) if phi is None else phi[on]
    r = row[on]
    # sorted by ring, then azimuth (lexsort's order: a stable sort by ring of the azimuth order)
    o = np.argsort(phi)
    o = o[np.argsort(r[o].astype(np.int16 if len(pick) < 32768 else np.int64), kind="stable")]
    d = np.diff(phi[o])
    same = (r[o][1:] == r[o][:-1]) & (d > 1e-4)
    if not same.any():
        return 0.2
    step = median(d[same])
    return float(min(max(step, 0.001), 10.0))
