"""The laser table the ``points`` codec codes against (:func:`table_for`), assigning points to
its lasers and refining the table on the cloud.

Tables are the sensor's :class:`~reccodec.sensor.LaserTable` (per laser an elevation and a
vertical origin offset, one nominal azimuth step, as in G-PCC's predictive geometry); they
travel in the payload, so any table decodes: a sensor preset's, one fitted to the cloud, or one
given by the user. A valid ``ring`` field (integers within the table, elevations consistent
with it) is used as given. Otherwise each point goes to the laser whose elevation, seen from
that laser's origin (vertical offset), is nearest (:func:`~reccodec.sensor.nearest_lasers`). Both ways the per-laser elevation and offset are then refitted by
least squares (z = ρ·tan θ + o per ring) and a common head tilt (θ + a·cos φ + b·sin φ) is
fitted, so the residuals the codec sees are small. Points too far from every laser get ring -1
(the general fallback).
"""

from __future__ import annotations

import math

import numpy as np

from ...errors import SensorError
from ...numeric import median
from ...sensor import LaserTable, estimate_table, get_sensor
from ...sensor.lasers import MAX_LASERS, nearest_laser_angles, neighbour_gaps
from . import path

#: Fewest points a table is fitted to when the cloud comes without one.
MIN_FIT_POINTS = 64


def table_for(cloud, sensor=None) -> LaserTable | None:
    """The laser table to code ``cloud`` with: the sensor's own table, a preset's, or one the
    sensor fit finds in the cloud (:func:`~reccodec.sensor.estimate_table`: ring field, firing
    order or elevation clustering, snapped to a preset that agrees).

    ``cloud`` is a Cloud or an N×3 array; ``sensor`` a Sensor, a table, a preset name or None.
    None means no table fits, and every point goes through the general fallback.
    """
    xyz = getattr(cloud, "xyz", cloud)
    for obj in (sensor, getattr(sensor, "lasers", None)):
        if obj is not None and hasattr(obj, "elevations"):
            return LaserTable.coerce(obj, ordered=False)
    name = getattr(sensor, "name", sensor)
    if isinstance(name, str) and name.strip().lower() != "auto":
        try:
            t = get_sensor(name).lasers
        except SensorError:
            t = None
        if t is not None:
            return t
    if len(xyz) < MIN_FIT_POINTS:
        return None
    attrs = getattr(cloud, "attrs", None) or {}
    return estimate_table(np.asarray(xyz)[:, :3], attrs.get("ring"))


def _refit(ring, L, rxy, z, w, python: bool = False):
    """Per-ring least squares z = rxy·t + o (weights w 0/1); rings with too few points keep NaN."""
    sums = None if python or len(ring) != len(w) else path.ring_sums(ring, L, rxy, z, w)  # compiled: the same sums
    if sums is not None:
        n, sx, sxx, sz, sxz = sums
    else:
        wr = w * rxy  # (w·rxy)·rxy and (w·rxy)·z are w·rxy·rxy and w·rxy·z, bit for bit
        n = np.bincount(ring, weights=w, minlength=L)
        sx = np.bincount(ring, weights=wr, minlength=L)
        sxx = np.bincount(ring, weights=wr * rxy, minlength=L)
        sz = np.bincount(ring, weights=w * z, minlength=L)
        sxz = np.bincount(ring, weights=wr * z, minlength=L)
    det = n * sxx - sx * sx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (n * sxz - sx * sz) / det
        o = (sz - t * sx) / n
        ok = (n >= 8) & (det > 1e-9 * np.maximum(n * sxx, 1e-30))
    return np.where(ok, np.degrees(np.arctan(t)), np.nan), np.where(ok, o, np.nan)


def _spacing(el: np.ndarray) -> np.ndarray:
    """Per laser: the angle to its nearest neighbour (radians, at least 0.05 degrees), for the
    fallback threshold."""
    if len(el) < 2:
        return np.full(len(el), np.radians(2.0))
    return np.maximum(neighbour_gaps(el), np.radians(0.05))


def lookup_tolerance(table: LaserTable) -> np.ndarray:
    """Per laser, how far (radians) a point may sit from the laser's elevation and still be coded
    on its ring against a fixed table: three quarters of the gap to the nearest laser, at least
    0.02 degrees (the refitted tables' threshold)."""
    el = np.radians(np.asarray(table.elevations, dtype=np.float64))
    return np.maximum(0.75 * _spacing(el), np.radians(0.02))


GIVEN_TOL = np.radians(3.0)  # a given ring may stray this far from its laser's fitted elevation


def firing_rings(xyz: np.ndarray, max_rings: int = MAX_LASERS, phi: np.ndarray | None = None) -> np.ndarray | None:
    """Ring ids from firing order: a file written laser by laser (KITTI .bin) wraps its azimuth once
    per laser. None unless the azimuth runs one way between 2..max_rings wraps. ``phi``: the
    points' azimuths, when known."""
    if len(xyz) < 256:
        return None
    if phi is None:
        p = np.asarray(xyz, dtype=np.float64)
        phi = np.arctan2(p[:, 1], p[:, 0])
    d = np.diff(phi)
    up = np.count_nonzero(d > 0) - np.count_nonzero(d >= 0.5)  # steps in (0, 0.5)
    down = np.count_nonzero(d < 0) - np.count_nonzero(d <= -0.5)  # steps in (-0.5, 0)
    if max(up, down) < 0.9 * len(d):
        return None
    wrap = d < -np.pi if up >= down else d > np.pi
    del d
    starts = np.concatenate([[0], np.flatnonzero(wrap) + 1, [len(phi)]])
    del wrap
    seg = np.diff(starts)
    if len(seg) < 2:
        return None
    med = median(seg)
    # a wrap that ends a run of a few points is jitter at ±180°, not a new laser
    keep = np.concatenate([[True], seg[1:] >= max(8, med / 8)])
    ids = np.cumsum(keep) - 1
    if not 2 <= ids[-1] + 1 <= max_rings:
        return None
    return np.repeat(ids, seg).astype(np.int64, copy=False)


def assign(xyz: np.ndarray, table: LaserTable | None, ring_attr=None, iterations: int = 2, phi=None):
    """(ring id per point, -1 = fallback; refined table; tilt (a, b) radians).

    Ring ids come from ``ring_attr`` when usable, else from firing order, else from the
    nearest elevation of ``table`` (None: no table, no rings). ``phi``: the points' azimuths.
    """
    p = np.asarray(xyz)
    if p.dtype != np.float32:
        p = np.asarray(p, dtype=np.float64)
    # float32 columns stay as they are: every product and difference below takes them to float64
    # exactly (as a float64 copy of the cloud would), without the copy
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    given = valid_ring(ring_attr, len(p))
    if given is None:
        given = firing_rings(p, phi=phi)
    if given is not None:
        out = _fit_given(given, x, y, z)
        if out is not None:
            ring, el, off, tilt = out
            step = table.azimuth_step if table is not None else 0.1
            return ring, _table(el, off, step), tilt
    rxy = _horizontal(x, y, slice(None))
    if table is None:
        return np.full(len(p), -1, np.int64), None, np.zeros(2)
    cphi, sphi = _direction(rxy, x, y)
    return _assign_nearest(table, rxy, z, cphi, sphi, iterations)


def _horizontal(x, y, i):
    """sqrt(x² + y²) in float64 of the points ``i`` (the same bits for any selection)."""
    xi, yi = x[i], y[i]
    r = np.multiply(xi, xi, dtype=np.float64)
    r += np.multiply(yi, yi, dtype=np.float64)
    return np.sqrt(r, out=r)


def _direction(rxy, x, y):
    """(cos φ, sin φ) of the points' azimuths; (1, 0) on the axis."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rxy > 0, x / rxy, 1.0), np.where(rxy > 0, y / rxy, 0.0)


def _table(el, off, step) -> LaserTable:
    """The refitted table (float32-rounded), lasers in ring-id order."""
    return LaserTable(
        tuple(np.degrees(el).astype(np.float32).astype(np.float64).tolist()),
        tuple(off.astype(np.float32).astype(np.float64).tolist()),
        step,
        ordered=False,
    )


def _res(el, off, tilt, ring, rxy, z, cphi, sphi):
    return np.arctan2(z - off[ring], rxy) - el[ring] - tilt[0] * cphi - tilt[1] * sphi


def _fit_given(ring, x, y, z):
    """Lasers fitted to given ring ids (on every 4th point); None when the ids disagree with the elevations."""
    L = int(ring.max()) + 1
    sub = slice(None, None, 4) if len(ring) >= 4096 else slice(None)
    # contiguous: bincount copies strided input on every call
    rg, rx, zs = np.ascontiguousarray(ring[sub]), _horizontal(x, y, sub), np.ascontiguousarray(z[sub], np.float64)
    cs, ss = _direction(rx, x[sub], y[sub])
    w = (rx > 1.0).astype(np.float64)
    el, off = _refit(rg, L, rx, zs, w)
    el = np.radians(el)
    bad = ~np.isfinite(el) | ~(np.abs(off) < 2.0)
    if bad.any():  # too few points for a line: mean elevation from the sensor origin
        # the points of those rings only (bincount adds a bin's points in order: the same sums)
        sel = np.flatnonzero(bad[ring])
        th = np.arctan2(z[sel], np.maximum(_horizontal(x, y, sel), 1e-9))
        n = np.maximum(np.bincount(ring, minlength=L), 1)
        el = np.where(bad, np.clip(np.bincount(ring[sel], weights=th, minlength=L) / n, -1.5, 1.5), el)
        off = np.where(bad, 0.0, off)
    tilt = np.zeros(2)
    res = np.arctan2(zs - np.take(off, rg), rx) - np.take(el, rg)  # _res with no tilt yet
    w = w * (np.abs(res) < GIVEN_TOL)
    if w.sum() > 250:
        tilt = _fit_tilt_cs(res, cs, ss, w)
        del res
        zc = zs - rx * np.tan(tilt[0] * cs + tilt[1] * ss)
        del cs, ss
        e2, o2 = _refit(rg, L, rx, zc, w)
        del zc
        good = np.isfinite(e2) & (np.abs(o2) < 2.0)
        el = np.where(good, np.radians(np.where(good, e2, 0.0)), el)
        off = np.where(good, o2, off)
        el = np.clip(el, -1.55, 1.55)
    el = np.radians(np.degrees(el).astype(np.float32).astype(np.float64))
    off = off.astype(np.float32).astype(np.float64)
    del rg, rx, zs, w  # the subsample's arrays, before the full-size pass
    ok = _within(el, off, tilt, ring, lambda i: _horizontal(x, y, i), z, GIVEN_TOL,
                 lambda i: _direction(_horizontal(x, y, i), x[i], y[i]))
    if ok.mean() < 0.8:
        return None
    ring[~ok] = -1  # the caller's ids are its own copy (valid_ring, firing_rings)
    return ring, el, off, tilt


_CHUNK = 1 << 15  # points a pass of _within takes at a time: the temporaries stay small


def _within(el, off, tilt, ring, rxy, z, tol, direction, strict=False, min_rxy=1e-3):
    """:func:`_within_part` over chunks of the points (elementwise: the same answer as one pass);
    ``rxy`` an array or a function of a selection of the points."""
    n = len(ring)
    ok = np.empty(n, bool)
    for a in range(0, n, _CHUNK):
        b = min(a + _CHUNK, n)
        r = rxy(slice(a, b)) if callable(rxy) else rxy[a:b]
        ok[a:b] = _within_part(el, off, tilt, ring[a:b], r, z[a:b], tol, lambda i: direction(i + a), strict, min_rxy)
    return ok


def _within_part(el, off, tilt, ring, rxy, z, tol, direction, strict=False, min_rxy=1e-3):
    """|_res| <= ``tol`` (< with ``strict``; radians, one value or one per laser) and
    rxy > ``min_rxy`` per point, as :func:`_res` decides it, with arctan2 taken only where the
    bounds |u − v| / (1 + max(u², v²)) <= |atan u − atan v| <= |u − v| leave the answer open
    (u = (z − o)/ρ, the point's slope; v = tan(el), its laser's; the tilt moves the residual by
    |tilt| at most). ``direction(idx)`` gives (cos φ, sin φ) of points ``idx``."""
    d = np.subtract(z, np.take(off, ring), dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = d / rxy
    v = np.tan(el)
    u -= np.take(v, ring)
    np.abs(u, out=u)
    lim = np.asarray(tol, dtype=np.float64)
    t = math.hypot(float(tilt[0]), float(tilt[1]))
    inner = lim - t - 1e-7
    ok = u <= (inner[ring] if inner.ndim else inner)
    ok &= rxy > min_rxy
    rest = np.flatnonzero(~ok)
    if len(rest):
        r = ring[rest]
        with np.errstate(invalid="ignore", over="ignore"):
            s = d[rest] / rxy[rest]
            far = u[rest] / (1.0 + np.maximum(s * s, v[r] ** 2)) > (lim[r] if lim.ndim else lim) + t + 1e-7
        rest = rest[~far]  # surely beyond the tolerance
    if len(rest):
        rr = rxy[rest]
        cs, ss = direction(rest)
        r = ring[rest]
        res = np.abs(np.arctan2(d[rest], rr) - el[r] - tilt[0] * cs - tilt[1] * ss)
        lr = lim[r] if lim.ndim else lim
        ok[rest] = ((res < lr) if strict else (res <= lr)) & (rr > min_rxy)
    return ok


def _fit_tilt_cs(res, c, s, w):
    A = np.array([[np.sum(w * c * c), np.sum(w * c * s)], [np.sum(w * c * s), np.sum(w * s * s)]])
    y = np.array([np.sum(w * c * res), np.sum(w * s * res)])
    if np.linalg.det(A) <= 1e-9 * max(np.trace(A) ** 2, 1e-30):
        return np.zeros(2)
    t = np.linalg.solve(A, y)
    return t if np.all(np.abs(t) < 0.2) else np.zeros(2)


def _assign_nearest(table, rxy, z, cphi, sphi, iterations):
    L = len(table)
    el = np.radians(np.asarray(table.elevations, dtype=np.float64))
    off = table.offset_array().copy()
    tilt = np.zeros(2)
    zc = z  # the heights with the head tilt (first order in elevation) taken off; it is fitted once
    for it in range(iterations + 1):
        ring, raw = nearest_laser_angles(np.degrees(el), off, rxy, zc, angles=it == 0)
        if it == iterations:
            break
        sp = _spacing(el)
        if it == 0:  # no tilt yet: the residual is the nearest lasers' own angle less their elevation
            res = raw - el[ring]
            w = (np.abs(res) < 0.5 * sp[ring]).astype(np.float64) * (rxy > 1.0)
        else:
            w = _within(el, off, tilt, ring, rxy, z, 0.5 * sp, lambda i: (cphi[i], sphi[i]), strict=True,
                        min_rxy=1.0).astype(np.float64)
        if it == 0 and w.sum() > 1000:
            tilt = tilt + _fit_tilt_cs(res, cphi, sphi, w)
            res = res - tilt[0] * cphi - tilt[1] * sphi
        if it == 0:
            zc = z - rxy * np.tan(tilt[0] * cphi + tilt[1] * sphi)
        e2, o2 = _refit(ring, L, rxy, zc, w)
        good = np.isfinite(e2) & (np.abs(o2) < 2.0)
        el = np.where(good, np.radians(np.where(good, e2, 0)), el)
        off = np.where(good, o2, off)
    tol = np.maximum(0.75 * _spacing(el), np.radians(0.02))
    ok = _within(el, off, tilt, ring, rxy, z, tol, lambda i: (cphi[i], sphi[i]))
    ring[~ok] = -1
    return ring.astype(np.int64, copy=False), _table(el, off, table.azimuth_step), tilt


def valid_ring(ring_attr, n: int):
    """The ring field as int64 when it is usable (integers within 0..MAX_LASERS-1), else None."""
    if ring_attr is None:
        return None
    r = np.asarray(ring_attr)
    if r.shape != (n,) or n == 0:
        return None
    if not np.issubdtype(r.dtype, np.integer):
        if not np.isfinite(r).all() or not np.all(r == np.round(r)):
            return None
    r = r.astype(np.int64)
    if r.min() < 0 or r.max() >= MAX_LASERS:
        return None
    return r


def azimuth_step(xyz: np.ndarray, ring: np.ndarray, default_deg: float, phi: np.ndarray | None = None) -> float:
    """The azimuth grid step (degrees) seen in the data: the median step between neighbours of the
    fullest rings, halved when a share of the steps is half as long (HDL-64E's short firing steps).
    ``phi`` is the azimuth of every point, when known."""
    L = max(int(ring.max()) + 1, 0) if len(ring) else 0
    if L == 0:
        return default_deg
    # rings in runs (firing order): counted and picked run by run
    chg = np.flatnonzero(ring[1:] != ring[:-1]) + 1
    runs = len(chg) < len(ring) // 16
    if runs:
        starts = np.concatenate(([0], chg))
        lens = np.diff(np.concatenate((starts, [len(ring)])))
        vals = ring[starts]
        cnt = np.bincount(vals + 1, weights=lens, minlength=L + 1)[1:].astype(np.int64)
    else:
        cnt = np.bincount(ring + 1, minlength=L + 1)[1:]  # ring -1 counts in no ring
    top = np.argsort(cnt)[::-1][:8]
    top = top[cnt[top] >= 64]
    if len(top) == 0:
        return default_deg
    slot = np.full(L + 1, -1, np.int64)
    slot[top] = np.arange(len(top))
    if runs:
        rv = slot[vals]  # ring -1 maps to the last slot, -1
        keep = rv >= 0
        st, ln = starts[keep], lens[keep]
        sel = np.arange(int(ln.sum())) + np.repeat(st - (np.cumsum(ln) - ln), ln)
        rsel = np.repeat(rv[keep], ln)
    else:
        rs = slot[ring]
        sel = np.flatnonzero(rs >= 0)
        rsel = rs[sel]
    ph = np.arctan2(xyz[sel, 1], xyz[sel, 0]) if phi is None else phi[sel]
    key = rsel * 8.0 + (ph + 4.0)  # rings apart, azimuth in order within each
    ks = np.sort(key)
    d = np.diff(ks)
    d = d[(d > 1e-6) & (d < 1.0)]  # steps within one ring (rings lie 1.7 or more apart)
    if len(d) < 64:
        return default_deg
    m = median(d)
    if not 1e-5 < m < 0.2:
        return default_deg
    near = d[(d > 0.7 * m) & (d < 1.3 * m)]
    m = float(np.mean(near)) if len(near) else m
    half = np.count_nonzero((d > 0.35 * m) & (d < 0.65 * m))
    if half > 0.05 * len(d):
        m /= 2
    return float(np.float32(np.degrees(m)))
