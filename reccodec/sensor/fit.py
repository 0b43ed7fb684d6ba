"""``--sensor auto``: fit a laser table to a cloud, and snap to a preset when the data agrees.

Ring ids come, in this order, from a ring field (``ring``/``laser_id``/``channel``, which the
readers deliver as ``attrs["ring"]``), from the firing
order (KITTI ``.bin`` files list one ring after another, so the azimuth wraps once per ring;
organised clouds list one column after another), or from clustering elevations. Each ring is
then fitted as the cone ``z = ρ·tan e_k + o_k`` (elevation and vertical origin offset), a sensor
tilt is fitted as the sinusoid ``α sin φ + β cos φ`` that every ring's elevation shares, points
are reassigned to the nearest laser, and points far from every laser (strays above or below the
fan, multipath) stay unassigned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import SensorError
from ..numeric import median
from .core import Sensor
from .lasers import MAX_LASERS, LaserTable, rotate, tilt_matrix

__all__ = ["LaserFit", "fit_lasers", "estimate_sensor"]

MIN_POINTS = 100
MIN_SHARE = 0.8  # a fitted table gives the range image its rows only when it holds this share
SUBSAMPLE = 20000  # points the iterations fit on; every point is assigned at the end
QUICK_POINTS = 8000  # about this many points, in file order, try the presets first
QUICK_SPAN = 2.0  # degrees of azimuth at most between two of them along a ring
TOL = 0.3  # a point is on a laser within this share of the laser's neighbour spacing
_TOL_MIN, _TOL_MAX = 0.02, 0.6  # degrees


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


# --------------------------------------------------------------------------------------------
# entry points


def fit_lasers(points: np.ndarray, ring: np.ndarray | None = None, stride: int = 1) -> LaserFit:
    """Fit a laser table to an N×3 cloud (``ring``: optional per-point laser ids).

    ``stride`` > 1 is a first look: it fits every ``stride``-th valid point in file order only
    (the firing order survives it; rows of the points left out are −1, and the azimuth step is
    scaled back), and gives up (SensorError) where the ring field and the file order do not
    give the rings, or where the sensor is tilted by more than 0.5 deg."""
    xyz = np.asarray(points)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise SensorError("--sensor auto needs an N×3 point array")
    xyz = xyz[:, :3].astype(np.float64, copy=False)
    with np.errstate(invalid="ignore", over="ignore"):
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        r2 = x * x + y * y + z * z
    ok = np.isfinite(r2) & (r2 > 1e-6)
    idx = np.flatnonzero(ok)
    stride = max(1, int(stride))
    if stride > 1:
        idx = idx[::stride]
    if len(idx) < MIN_POINTS:
        raise SensorError(f"--sensor auto needs at least {MIN_POINTS} valid points to estimate a sensor")
    p = xyz if len(idx) == len(xyz) else xyz[idx]
    notes: list[str] = []
    fit = None
    if ring is not None:
        labels = _labels_from_field(ring, idx, len(xyz), notes)
        if labels is not None:
            fit = _refine(p, labels, "ring field")
            if fit is None or fit.share < 0.5:
                notes.append("ring field inconsistent with elevations, ignored")
                fit = None
    if fit is None:
        labels, how = _labels_from_order(p, idx)
        if labels is not None:
            fit = _refine(p, labels, how)
            tilted = fit is not None and fit.table.tilt is not None and math.hypot(*fit.table.tilt) > 0.5
            if tilted and stride > 1:
                fit = None
            elif tilted:
                # a tilted sensor: cut the turns again with the tilt removed
                tilt = fit.table.tilt
                labels, how = _labels_from_order(rotate(p, tilt_matrix(tilt)), idx)
                fit = None if labels is None else _refine(p, labels, how, tilt=tilt)
            if fit is not None and fit.share < 0.5:
                fit = None
    if fit is None and stride == 1:
        from .cluster import cluster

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


def estimate_sensor(points: np.ndarray, ring: np.ndarray | None = None) -> Sensor:
    """The sensor of a cloud: a preset whose table agrees with the fit, else the fitted table
    with one range-image row per laser, else (no rings found) uniform rows over the FOV."""
    from .presets import PRESETS
    from .snap import matching_preset, uniform_estimate

    # a fit on every k-th point decides most scans (a preset agrees); the full fit runs only
    # when none does, since then its table becomes the sensor
    k = _quick_stride(points)
    if k >= 2:
        try:
            quick = fit_lasers(points, ring, stride=k)
        except SensorError:
            quick = None
        match = matching_preset(quick) if quick is not None else None
        if match is not None:
            return _preset(PRESETS[match], quick.summary())
    try:
        fit = fit_lasers(points, ring)
    except SensorError as exc:
        if "N×3" in str(exc):
            raise
        return uniform_estimate(points, str(exc))
    desc = fit.summary()
    match = matching_preset(fit)
    if match is not None:
        return _preset(PRESETS[match], desc)
    if fit.share < MIN_SHARE or fit.rings < 4:
        return uniform_estimate(points, desc)
    t = fit.table
    top, bottom = t.edges
    width = int(min(max(t.columns, 256), 4096))
    return Sensor("auto", round(float(top), 4), round(float(bottom), 4), t.lasers, width,
                  description=desc, lasers=t, laser_rows=True)


def _quick_stride(points) -> int:
    """Every how many points in file order the first fit looks: about QUICK_POINTS of them, but
    no more than QUICK_SPAN degrees of azimuth apart along a ring; 1 (no first fit) for a file
    not in firing order."""
    xyz = np.asarray(points)
    k = len(xyz) // QUICK_POINTS
    if k < 2 or xyz.ndim != 2 or xyz.shape[1] < 3:
        return 1
    head = xyz[:4096, :2].astype(np.float64)
    with np.errstate(invalid="ignore"):
        d = np.abs(np.diff(np.degrees(np.arctan2(head[:, 1], head[:, 0]))))
    d = d[d < 5.0]
    if len(d) < 0.8 * (len(head) - 1):
        return 1
    return max(1, min(k, int(QUICK_SPAN / max(median(d), 1e-6))))


def _preset(s: Sensor, desc: str) -> Sensor:
    return Sensor(s.name, s.fov_up, s.fov_down, s.height, s.width, s.max_range,
                  description=f"{desc}; matches preset {s.name}", lasers=s.lasers)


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


def _labels_from_order(p, idx) -> tuple[np.ndarray | None, str]:
    """Ring ids from the file order: ring after ring (azimuth wraps), or column after column."""
    phi = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    d = np.diff(phi)
    cont = np.abs(d) < 5.0
    if len(d) and np.mean(cont) > 0.8:
        s = 1.0 if median(d[cont]) >= 0 else -1.0
        sd = s * d
        # unwrapped azimuth along the file: one turn per ring
        u = s * phi + 360.0 * np.concatenate([[0], np.cumsum((sd < -180.0).astype(np.int64) - (sd > 180.0))])
        if 4 <= (u.max() - u.min()) / 360.0 <= MAX_LASERS:
            # a point far in azimuth from both neighbours is no part of a ring's sweep (a stray)
            alone = ~np.concatenate([[False], cont]) & ~np.concatenate([cont, [False]])
            lab = _cut_rings(p[~alone], u[~alone])
            cnt = np.bincount(lab)
            if 4 <= np.count_nonzero(cnt >= 20) <= MAX_LASERS:
                full = np.full(len(p), -1, dtype=np.int64)
                full[~alone] = lab
                return full, "firing order"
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
            return best[1].astype(np.int64), "firing order (columns)"
    return None, ""


def _cut_rings(p, u) -> np.ndarray:
    """Ring ids from the unwrapped azimuth ``u``: a ring is one turn, starting where the cones
    fit the rings best within 90 degrees before and 30 after the file's first point (the first
    firing starts a ring; a de-skewed cloud has a second jump where its sweep starts)."""
    sub = slice(None, None, max(1, len(p) // 12000))
    rho, z, uu = np.hypot(p[sub, 0], p[sub, 1]), p[sub, 2], u[sub] / 360.0
    irho = 1.0 / np.maximum(rho, 1e-9)
    prods = (rho, z, rho * rho, rho * z)

    def best_cut(cs, k=1):  # the cut (degrees) of ``cs`` whose rings fit best; k: every k-th point
        uk, zk, ik = uu[::k], z[::k], irho[::k]
        lab = np.floor(uk[None, :] - (start + cs)[:, None] / 360.0).astype(np.int64)
        lab -= lab.min(axis=1, keepdims=True)
        n = lab.max(axis=1) + 1
        lab += (np.cumsum(n) - n)[:, None]  # one label space for all cuts
        t, o, _ = _cones([np.tile(v[::k], len(cs)) for v in prods], lab.ravel(), int(n.sum()))
        tl = t[lab]
        res = ((zk - o[lab]) * ik - tl) / (1.0 + tl * tl)  # elevation residual, to first order
        cost = np.mean(np.minimum(res * res, 1e-3), axis=1)
        return float(cs[int(np.argmin(cost))])

    start = float(u.min())
    best = best_cut(np.arange(-90.0, 31.0, 10.0), 2)
    best = best_cut(best + np.arange(-8.0, 9.0, 2.0))
    best = best_cut(best + np.arange(-1.0, 2.0, 1.0))
    lab = np.floor((u - start - best) / 360.0).astype(np.int64)
    return lab - lab.min()


# --------------------------------------------------------------------------------------------
# fitting rings to labels


def _cones(sums, lab, n, w=None, prior=0.05):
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


def _refine(p, labels, method, authoritative=True, tilt=None, min_pts=None) -> LaserFit | None:
    """Fit a cone per label, then the shared tilt, and assign points; None when too few rings.

    With ``authoritative`` labels (a ring field, the firing order) a point stays on its own
    ring unless it lies beyond 3 σ of it (σ: the ring's spread after clipping); otherwise
    points go to the nearest laser within ``TOL`` of its spacing.
    """
    full_p, full_lab = p, np.asarray(labels, dtype=np.int64)
    k = max(1, len(p) // SUBSAMPLE)
    p, lab = full_p[::k], full_lab[::k]
    need = 1 if method == "ring field" else 4
    use_offsets = True
    for it in range(10):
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
        w = (has & np.r_[live, False][ll]).astype(np.float64)
        # start from points near their ring's median elevation (a few strays in a ring's ids
        # would otherwise lever its cone fit)
        if it == 0 or not authoritative:
            el = np.degrees(np.arctan2(z, rho))
            med, mad = _median_mad(ll, el, n + 1)
            near_med = np.abs(el - med[ll]) <= 6.0 * mad[ll] + 0.5
        w *= near_med
        sums = (rho, z, rho * rho, rho * z)  # w stays 0/1
        for _ in range(3):  # clip outliers at 2.5 sigma of each ring's elevation residual
            t, o = _cones(sums, ll, n + 1, w)[:2] if use_offsets else _no_offset(rho, z, ll, n + 1, w)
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
        except SensorError:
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
            thr = np.clip(np.maximum(3.0 * sig_row, TOL * spacing), _TOL_MIN, 2.0)
        else:
            a = table.assign(p)
            row, resid = a.row, a.residual
            thr = np.clip(TOL * spacing, _TOL_MIN, _TOL_MAX)
        with np.errstate(invalid="ignore"):
            on = (row >= 0) & (np.abs(resid) <= thr[np.maximum(row, 0)])
        if not authoritative:
            lab = np.where(on, row, -1)
        # tilt: the sinusoid in azimuth that every ring shares (fitted on every point near its
        # ring, not only those within the tolerance, which would clip the sinusoid's peaks)
        with np.errstate(invalid="ignore"):
            near = (row >= 0) & (np.abs(resid) <= np.maximum(thr, 2.0)[np.maximum(row, 0)])
        if it < 9 and np.count_nonzero(near) > 50:
            ab = _sinusoid(q[:, 0][near], q[:, 1][near], rho[near], resid[near])
            if ab is not None and math.hypot(*ab) > 0.01:
                roll, pitch = tilt if tilt is not None else (0.0, 0.0)
                tilt = (roll - float(ab[0]), pitch + float(ab[1]))
                continue
        break
    if tilt is not None and math.hypot(*tilt) < 0.05:
        table = table.with_tilt(None)
    # every point: its own ring within 3 σ (authoritative labels) or the nearest laser
    if authoritative:
        q = rotate(full_p, tilt_matrix(table.tilt)) if table.tilt is not None else full_p
        rho, z = np.hypot(q[:, 0], q[:, 1]), q[:, 2]
        ll = np.where(full_lab >= 0, full_lab, n)
        row = rowmap[np.minimum(ll, n)]
        okr = row >= 0
        ta = np.tan(np.radians(ea))
        rs = np.maximum(row, 0)
        resid = np.where(okr, _resid(rho, z, ta[rs], oa[rs]), np.nan)
    else:
        a = table.assign(full_p)
        row, resid, q = a.row, a.residual, a.xyz
        rho = np.hypot(q[:, 0], q[:, 1])
    with np.errstate(invalid="ignore"):
        on = (row >= 0) & (np.abs(resid) <= thr[np.maximum(row, 0)])
    row = np.where(on, row, -1)
    order_lab = full_lab if method.startswith("firing order") else None
    table = LaserTable(table.elevations, table.offsets, _azimuth_step(q, row, order_lab), table.tilt)
    ranges = np.full(len(table), 20.0)
    sub = slice(None, None, k)  # each ring's median range, from the subsample
    on_s = on[sub]
    if np.any(on_s):
        o2 = np.lexsort((rho[sub][on_s], row[sub][on_s]))
        rr, rw = rho[sub][on_s][o2], row[sub][on_s][o2]
        first = np.searchsorted(rw, np.arange(len(table)))
        last = np.searchsorted(rw, np.arange(len(table)), side="right")
        has_r = last > first
        ranges[has_r] = rr[((first + last - 1) // 2)[has_r]]
    return LaserFit(table, row, method, len(full_p), int(np.count_nonzero(on)), ranges=ranges)


def _sinusoid(x, y, h, v):
    """Least squares v ≈ α sin φ + β cos φ over the azimuths φ of points (x, y), h = hypot(x, y)
    (normal equations)."""
    ok = h > 0
    s, c, v = y[ok] / h[ok], x[ok] / h[ok], v[ok]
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


def _no_offset(rho, z, lab, n, w):
    S = np.bincount(lab, w * rho * rho, n)
    t = np.bincount(lab, w * rho * z, n) / np.maximum(S, 1e-300)
    return t, np.zeros(n)


def _azimuth_step(q, row, order_lab=None) -> float:
    """Degrees per firing: the mean single-step azimuth gap between consecutive returns of one
    turn in file order (``order_lab``: the turn of each point), else the median gap between
    azimuth-sorted returns of the fullest rings."""
    on = row >= 0
    if np.count_nonzero(on) < 10:
        return 0.2
    if order_lab is not None:
        phi = np.degrees(np.arctan2(q[:, 1], q[:, 0]))
        d = np.abs(np.diff(phi))
        same = on[1:] & on[:-1] & (order_lab[1:] == order_lab[:-1]) & (d > 1e-4) & (d < 5.0)
        if np.count_nonzero(same) >= 10:
            d = d[same]
            d = d[d < 1.5 * median(d)]  # mean over single steps (KITTI: six long, one half)
            return float(min(max(np.mean(d), 0.001), 10.0))
    cnt = np.bincount(row[on])
    full = np.argsort(-cnt, kind="stable")[:6]
    on &= np.isin(row, full)
    phi = np.degrees(np.arctan2(q[on, 1], q[on, 0]))
    r = row[on]
    o = np.lexsort((phi, r))
    d = np.diff(phi[o])
    same = (r[o][1:] == r[o][:-1]) & (d > 1e-4)
    if not same.any():
        return 0.2
    step = median(d[same])
    return float(min(max(step, 0.001), 10.0))
