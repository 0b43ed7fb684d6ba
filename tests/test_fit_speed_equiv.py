"""The fast paths of the laser fit decide exactly as the plain formulas: the nearest-laser lookup
(grid and slope cells against a binary search of arctan2 angles), the ring tolerance test
(slope bound against arctan2), the given-ring fit, and the table estimate a no-table sensor
leaves for the points codec."""

import numpy as np
import pytest

from reccodec import sensor
from reccodec.codecs.points import ring
from reccodec.sensor import estimate, lasers


def _nearest_reference(el, off, rxy, z, iterations=2):
    """nearest_lasers as a binary search of the angles, every round on every point."""
    el, off = np.asarray(el, np.float64), np.asarray(off, np.float64)
    order = np.argsort(-el, kind="stable")
    e, o = el[order], off[order]
    asc = e[::-1]
    mids = 0.5 * (asc[1:] + asc[:-1])
    n = len(e)
    with np.errstate(invalid="ignore"):
        a = np.degrees(np.arctan2(z, rxy))
        k = n - 1 - np.searchsorted(mids, a)
        for _ in range(iterations if np.any(o) else 0):
            a = np.degrees(np.arctan2(z - o[k], rxy))
            k = n - 1 - np.searchsorted(mids, a)
        a = np.degrees(np.arctan2(z - o[k], rxy))
    return order[k], a


def _points_on_edges(table, n, rng):
    """Points whose angles fall on the tables' cell edges, to rounding, and some anywhere."""
    e = np.sort(np.asarray(table.elevations))
    mids = 0.5 * (e[1:] + e[:-1])
    rxy = rng.uniform(0.05, 120.0, n)
    m = rng.choice(mids, n)
    z = rxy * np.tan(np.radians(m)) * (1 + rng.normal(size=n) * 1e-15)
    off = table.offset_array()
    if np.any(off):
        z[: n // 2] += rng.choice(off, n // 2)  # edges seen from a laser's origin
    z[-n // 8:] = rng.normal(size=n // 8) * 5.0
    rxy[:6] = [0.0, np.nan, 1.0, np.inf, 0.0, 1e-300]
    z[:6] = [0.0, 1.0, np.nan, 1.0, -1.0, 1.0]
    return rxy, z


@pytest.mark.parametrize("name", sorted(sensor.PRESETS))
def test_nearest_lasers_match_the_binary_search(name):
    rng = np.random.default_rng(3)
    t = sensor.PRESETS[name].lasers
    rxy, z = _points_on_edges(t, 40000, rng)
    el, off = np.asarray(t.elevations), t.offset_array()
    shuffled = rng.permutation(len(el))
    cases = [(el, off), (el, np.zeros(len(el))), (el[shuffled], rng.normal(size=len(el)) * 0.1),
             (np.r_[el, el[2]], np.r_[off, 0.0]), (el[:1], off[:1])]
    on_edge = np.isin(np.degrees(np.arctan2(z, rxy)), 0.5 * (np.sort(el)[1:] + np.sort(el)[:-1]))
    assert on_edge.sum() > 100  # the draw does test the edges
    for e, o in cases:
        for it in (0, 1, 2, 3):
            k0, a0 = _nearest_reference(e, o, rxy, z, it)
            k1, a1 = lasers.nearest_lasers(e, o, rxy, z, it)
            assert np.array_equal(k0, k1)
            assert np.array_equal(a0, a1, equal_nan=True)
            k2, r2 = lasers.nearest_laser_angles(e, o, rxy, z, it, angles=False)
            assert np.array_equal(k0, k2) and r2 is None


def test_cells_count_as_searchsorted():
    rng = np.random.default_rng(1)
    mids = np.sort(rng.uniform(-30, 10, 63))
    a = np.concatenate([rng.uniform(-40, 20, 20000), mids, np.nextafter(mids, np.inf), np.nextafter(mids, -np.inf),
                        [np.nan, np.inf, -np.inf, -1e300, 1e300]])
    c = lasers._Cells(mids)
    assert c.lut is not None
    assert np.array_equal(c.count(a), np.searchsorted(mids, a))
    j, unsure = c.count(a, 1e-9)
    assert np.array_equal(j[~unsure], np.searchsorted(mids, a)[~unsure])
    assert unsure[20000:20000 + len(mids)].all()  # the mids themselves are left to the caller


def _within_reference(el, off, tilt, rg, rxy, x, y, z, tol):
    with np.errstate(divide="ignore", invalid="ignore"):
        c, s = np.where(rxy > 0, x / rxy, 1.0), np.where(rxy > 0, y / rxy, 0.0)
    res = np.arctan2(z - off[rg], rxy) - el[rg] - tilt[0] * c - tilt[1] * s
    tol = np.asarray(tol)
    return (np.abs(res) <= (tol[rg] if tol.ndim else tol)) & (rxy > 1e-3)


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (0.004, -0.01), (0.05, 0.03)])
def test_ring_tolerance_test_matches_arctan2(tilt):
    rng = np.random.default_rng(7)
    L, n = 32, 60000
    el = np.radians(np.linspace(-25, 3, L))
    off = rng.normal(size=L) * 0.05
    rg = rng.integers(0, L, n)
    x, y = rng.normal(size=n) * 20, rng.normal(size=n) * 20
    x[:3], y[:3] = 0.0, 0.0
    rxy = np.hypot(x, y)
    tol = np.full(L, np.radians(0.3))
    tol[::3] = np.radians(3.0)
    # residuals spread across the tolerance, many right at it
    want = rng.choice([-1, 1], n) * tol[rg] * rng.choice([0.2, 1.0, 1.0 + 1e-12, 1.5], n)
    with np.errstate(divide="ignore", invalid="ignore"):
        c, s = np.where(rxy > 0, x / rxy, 1.0), np.where(rxy > 0, y / rxy, 0.0)
    z = np.tan(el[rg] + tilt[0] * c + tilt[1] * s + want) * rxy + off[rg]
    t = np.asarray(tilt)
    ref = _within_reference(el, off, t, rg, rxy, x, y, z, tol)
    assert 0.2 < ref.mean() < 0.9
    got = ring._within(el, off, t, rg, rxy, z, tol, lambda i: ring._direction(rxy[i], x[i], y[i]))
    assert np.array_equal(ref, got)
    ref3 = _within_reference(el, off, t, rg, rxy, x, y, z, ring.GIVEN_TOL)
    got3 = ring._within(el, off, t, rg, rxy, z, ring.GIVEN_TOL, lambda i: ring._direction(rxy[i], x[i], y[i]))
    assert np.array_equal(ref3, got3)


def _fit_given_reference(rg_all, rxy, z, cphi, sphi):
    """The given-ring fit with arctan2 on every point."""
    L = int(rg_all.max()) + 1
    sub = slice(None, None, 4) if len(rg_all) >= 4096 else slice(None)
    rg, rx, zs, cs, ss = rg_all[sub], rxy[sub], z[sub], cphi[sub], sphi[sub]
    w = (rx > 1.0).astype(np.float64)
    el, off = ring._refit(rg, L, rx, zs, w)
    el = np.radians(el)
    bad = ~np.isfinite(el) | ~(np.abs(off) < 2.0)
    if bad.any():
        th = np.arctan2(z, np.maximum(rxy, 1e-9))
        cnt = np.maximum(np.bincount(rg_all, minlength=L), 1)
        el = np.where(bad, np.clip(np.bincount(rg_all, weights=th, minlength=L) / cnt, -1.5, 1.5), el)
        off = np.where(bad, 0.0, off)
    tilt = np.zeros(2)
    res = ring._res(el, off, tilt, rg, rx, zs, cs, ss)
    w = w * (np.abs(res) < ring.GIVEN_TOL)
    if w.sum() > 250:
        tilt = ring._fit_tilt_cs(res, cs, ss, w)
        zc = zs - rx * np.tan(tilt[0] * cs + tilt[1] * ss)
        e2, o2 = ring._refit(rg, L, rx, zc, w)
        good = np.isfinite(e2) & (np.abs(o2) < 2.0)
        el = np.where(good, np.radians(np.where(good, e2, 0.0)), el)
        off = np.where(good, o2, off)
        el = np.clip(el, -1.55, 1.55)
    el = np.radians(np.degrees(el).astype(np.float32).astype(np.float64))
    off = off.astype(np.float32).astype(np.float64)
    res = ring._res(el, off, tilt, rg_all, rxy, z, cphi, sphi)
    ok = (np.abs(res) <= ring.GIVEN_TOL) & (rxy > 1e-3)
    if ok.mean() < 0.8:
        return None
    return np.where(ok, rg_all, -1), el, off, tilt


def test_given_ring_fit_matches_reference_on_a_scan():
    from pathlib import Path

    scans = sorted((Path(__file__).resolve().parents[1] / "fixtures").glob("kitti00_*.bin"))
    if not scans:
        pytest.skip("no KITTI fixture scans")
    pts = np.fromfile(scans[0], np.float32).reshape(-1, 4)[:, :3].copy()
    pts[::97, 2] += 3.0  # strays off their rings
    for p in (pts, pts.astype(np.float64)):
        from reccodec.codecs.points import path

        phi = path.azimuth(np.ascontiguousarray(p))
        given = ring.firing_rings(p, phi=phi)
        assert given is not None
        q = p.astype(np.float64)
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        rxy = np.sqrt(x * x + y * y)
        cphi, sphi = ring._direction(rxy, x, y)
        ref = _fit_given_reference(given.copy(), rxy, z, cphi, sphi)
        r, tab, tilt = ring.assign(p, None, phi=phi)
        assert ref is not None
        assert np.array_equal(ref[0], r)
        assert np.array_equal(np.degrees(ref[1]).astype(np.float32).astype(np.float64), np.asarray(tab.elevations))
        assert np.array_equal(ref[2], np.asarray(tab.offsets))
        assert np.array_equal(ref[3], tilt)
        assert 0 < np.count_nonzero(r < 0) < len(r) // 50


def _rings_cloud(lasers, spacing, noise, n=60000, seed=11):
    """An unordered cloud of ``lasers`` rings ``spacing`` degrees apart, elevations blurred by ``noise``."""
    rng = np.random.default_rng(seed)
    el = np.radians(rng.choice(10.0 - spacing * np.arange(lasers), n) + rng.normal(size=n) * noise)
    r = rng.uniform(3.0, 60.0, n)
    az = rng.uniform(-np.pi, np.pi, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1).astype(np.float32)


@pytest.mark.parametrize("lasers,spacing,noise,min_share", [(120, 0.3, 0.05, 0.95), (60, 0.5, 0.12, None)])
def test_no_table_sensor_leaves_the_table_estimate_table_fits(monkeypatch, lasers, spacing, noise, min_share):
    if min_share is not None:
        monkeypatch.setattr(estimate, "MIN_SHARE", min_share)  # a fitted table too weak for rows
    pts = _rings_cloud(lasers, spacing, noise)
    monkeypatch.setattr(estimate, "_LAST", None)
    s = sensor.estimate_sensor(pts)
    assert not s.laser_rows
    kept = estimate._recall(pts, None)
    assert kept is not estimate._MISS
    assert sensor.estimate_table(pts) == kept
    monkeypatch.setattr(estimate, "_LAST", None)
    fresh = sensor.estimate_table(pts)  # fitted anew
    assert fresh == kept
    assert (fresh is None) == (min_share is None)


def test_table_estimate_is_kept_for_its_cloud_only(monkeypatch):
    pts = _rings_cloud(13, 3.0, 0.01, n=5000)
    monkeypatch.setattr(estimate, "_LAST", None)
    t = sensor.PRESETS["vlp16"].lasers
    estimate._remember(pts, t)
    assert estimate._recall(pts, None) == t
    assert sensor.estimate_table(pts) is t
    moved = pts.copy()
    moved[0, 2] += 1.0
    assert estimate._recall(moved, None) is estimate._MISS
    assert estimate._recall(pts.astype(np.float64), None) is estimate._MISS
    assert estimate._recall(pts, np.zeros(len(pts), np.int64)) is estimate._MISS
    assert sensor.estimate_table(moved) != t  # fitted on its own: 13 rings, not the VLP-16's 16


def test_nearest_lasers_broadcast_as_before():
    t = sensor.PRESETS["hdl64"].lasers
    el, off = np.asarray(t.elevations), t.offset_array()
    for rxy, z in [(10.0, np.linspace(-5, 1, 50)), (np.linspace(1, 50, 50), 0.3), (5.0, -1.0),
                   (np.full((4, 5), 7.0), np.linspace(-3, 1, 20).reshape(4, 5))]:
        k0, a0 = _nearest_reference(el, off, rxy, z)
        k1, a1 = lasers.nearest_lasers(el, off, rxy, z)
        assert np.shape(k1) == np.shape(k0) and np.array_equal(k0, k1) and np.array_equal(a0, a1)


def _azimuth_step_reference(ring_ids, phi, default_deg):
    from reccodec.numeric import median

    L = int(ring_ids.max()) + 1 if len(ring_ids) and ring_ids.max() >= 0 else 0
    if L == 0:
        return default_deg
    cnt = np.bincount(ring_ids[ring_ids >= 0], minlength=L)
    top = np.argsort(cnt)[::-1][:8]
    top = top[cnt[top] >= 64]
    if len(top) == 0:
        return default_deg
    slot = np.full(L + 1, -1, np.int64)
    slot[top] = np.arange(len(top))
    rs = slot[ring_ids]
    sel = np.flatnonzero(rs >= 0)
    ks = np.sort(rs[sel] * 8.0 + (phi[sel] + 4.0))
    d = np.diff(ks)
    d = d[(d > 1e-6) & (d < 1.0)]
    if len(d) < 64:
        return default_deg
    m = median(d)
    if not 1e-5 < m < 0.2:
        return default_deg
    near = d[(d > 0.7 * m) & (d < 1.3 * m)]
    m = float(np.mean(near)) if len(near) else m
    if np.count_nonzero((d > 0.35 * m) & (d < 0.65 * m)) > 0.05 * len(d):
        m /= 2
    return float(np.float32(np.degrees(m)))


@pytest.mark.parametrize("order", ["runs", "shuffled"])
def test_azimuth_step_matches_reference(order):
    rng = np.random.default_rng(4)
    L, per = 40, 1800
    ids = np.repeat(np.arange(L), per)
    ids[rng.choice(len(ids), 200, replace=False)] = -1  # points left to the fallback
    phi = np.tile(np.linspace(-np.pi, np.pi, per, endpoint=False), L) + rng.normal(size=L * per) * 1e-4
    if order == "shuffled":
        o = rng.permutation(len(ids))
        ids, phi = ids[o], phi[o]
    xyz = np.zeros((len(ids), 3))
    assert ring.azimuth_step(xyz, ids, 0.2, phi) == _azimuth_step_reference(ids, phi, 0.2)
    short = ids.copy()
    short[short > 3] = -1  # too few points per ring: the default
    assert ring.azimuth_step(xyz, short, 0.25, phi) == _azimuth_step_reference(short, phi, 0.25)


# --------------------------------------------------------------------------------------------
# the fit's fast paths against the straightforward formulas they replace


def _kitti(i=0):
    from pathlib import Path

    scans = sorted((Path(__file__).resolve().parents[1] / "fixtures").glob("kitti00_*.bin"))
    if not scans:
        pytest.skip("no KITTI fixture scans")
    return np.fromfile(scans[i], np.float32).reshape(-1, 4)[:, :3].copy()


def _rows_within_reference(table, xyz, tol):
    a = table.assign(xyz)
    tol = np.broadcast_to(np.asarray(tol, np.float64), (len(table),))
    with np.errstate(invalid="ignore"):
        on = (a.row >= 0) & (np.abs(a.residual) <= tol[np.maximum(a.row, 0)])
    return np.where(on, a.row, -1)


def _on_bounds(table, tol, n, rng):
    """Points at a laser's tolerance bounds and the fan's edges, to rounding, in the cloud frame."""
    e, off = np.asarray(table.elevations), table.offset_array()
    k = rng.integers(0, len(e), n)
    b = np.where(rng.random(n) < 0.5, e[k] - tol[k], e[k] + tol[k])
    b[: n // 10] = np.asarray(table.edges)[rng.integers(0, 2, n // 10)]
    rxy = rng.uniform(0.1, 80.0, n)
    z = rxy * np.tan(np.radians(b)) * (1 + rng.normal(size=n) * 1e-15) + off[k]
    az = rng.uniform(-np.pi, np.pi, n)
    q = np.stack([rxy * np.cos(az), rxy * np.sin(az), z], 1)
    q[:5] = [[0, 0, 0], [0, 0, 1.0], [np.nan, 1, 1], [1e-300, 0, 1e-300], [5.0, 0.0, -1.0]]
    return q @ lasers.tilt_matrix(table.tilt) if table.tilt is not None else q


@pytest.mark.parametrize("name", sorted(sensor.PRESETS))
def test_within_matches_the_assignment_residuals(name):
    from reccodec.sensor.refine import ring_tolerance

    rng = np.random.default_rng(8)
    t = sensor.PRESETS[name].lasers
    pts = _kitti()
    for table in (t, t.with_tilt((2.0, -3.0)), lasers.LaserTable((85.0, 10.0, 0.0))):
        tol = ring_tolerance(table)
        q = _on_bounds(table, tol, 20000, rng)
        for xyz in (pts, q):
            for tl in (tol, 0.3, np.full(len(table), 2.0)):
                row, rho, p = table.within(xyz, tl)
                assert np.array_equal(row, _rows_within_reference(table, xyz, tl))
                a = table.assign(xyz)
                assert np.array_equal(p, a.xyz, equal_nan=True)
                assert np.array_equal(rho, np.hypot(a.xyz[:, 0], a.xyz[:, 1]), equal_nan=True)


def test_median_helpers_match_the_median():
    from reccodec.numeric import median
    from reccodec.sensor.fit import _median_at_least_zero
    from reccodec.sensor.refine import _median

    rng = np.random.default_rng(2)
    for t in range(400):
        n = int(rng.integers(1, 60000)) if t % 2 else int(rng.integers(4090, 4200))
        v = [rng.normal(size=n), np.round(rng.normal(size=n), 1), rng.exponential(size=n),
             0.2 + (rng.random(n) < 0.2), np.sign(rng.normal(size=n)) * (rng.random(n) < 0.5)][t % 5]
        assert _median(v) == median(v)
        assert _median_at_least_zero(v) == (median(v) >= 0)
    for v in ([-1.0, 1.0], [-1.0, 2.0], [-2.0, 1.0], [-0.0, 0.0], [-1.0], [0.0, -1.0, -1.0]):
        assert _median_at_least_zero(np.array(v)) == (median(np.array(v)) >= 0)


def _cut_rings_reference(p, u):
    from reccodec.sensor.refine import fit_cones

    sub = slice(None, None, max(1, len(p) // 12000))
    rho, z, uu = np.hypot(p[sub, 0], p[sub, 1]), p[sub, 2], u[sub] / 360.0
    irho = 1.0 / np.maximum(rho, 1e-9)
    prods = (rho, z, rho * rho, rho * z)

    def best_cut(cs, k=1):
        uk, zk, ik = uu[::k], z[::k], irho[::k]
        lab = np.floor(uk[None, :] - (start + cs)[:, None] / 360.0).astype(np.int64)
        lab -= lab.min(axis=1, keepdims=True)
        n = lab.max(axis=1) + 1
        lab += (np.cumsum(n) - n)[:, None]
        t, o, _ = fit_cones([np.tile(v[::k], len(cs)) for v in prods], lab.ravel(), int(n.sum()))
        tl = t[lab]
        res = ((zk - o[lab]) * ik - tl) / (1.0 + tl * tl)
        cost = np.mean(np.minimum(res * res, 1e-3), axis=1)
        return float(cs[int(np.argmin(cost))])

    start = float(u.min())
    best = best_cut(np.arange(-90.0, 31.0, 10.0), 2)
    best = best_cut(best + np.arange(-8.0, 9.0, 2.0))
    best = best_cut(best + np.arange(-1.0, 2.0, 1.0))
    lab = np.floor((u - start - best) / 360.0).astype(np.int64)
    return lab - lab.min()


def test_ring_cut_matches_the_reference():
    from reccodec.sensor import fit

    for i in range(3):
        p = _kitti(i).astype(np.float64)
        for q in (p, p[: len(p) // 3], p @ lasers.tilt_matrix((3.0, -2.0)).T):
            phi = np.degrees(np.arctan2(q[:, 1], q[:, 0]))
            d = np.diff(phi)
            u = phi + 360.0 * np.concatenate([[0], np.cumsum((d < -180.0).astype(np.int64) - (d > 180.0))])
            assert np.array_equal(fit._cut_rings(q, u), _cut_rings_reference(q, u))


def _azimuth_fallback_reference(q, row):
    from reccodec.numeric import median

    on = row >= 0
    cnt = np.bincount(row[on])
    full = np.argsort(-cnt, kind="stable")[:6]
    on &= np.isin(row, full)
    phi = np.degrees(np.arctan2(q[on, 1], q[on, 0]))
    r = row[on]
    o = np.lexsort((phi, r))
    d = np.diff(phi[o])
    same = (r[o][1:] == r[o][:-1]) & (d > 1e-4)
    return float(min(max(median(d[same]), 0.001), 10.0))


def test_shuffled_fit_matches_the_plain_assignment():
    """The clusterer's rows (every point tested on slopes) and azimuth step (argsorts) against
    the assignment's residuals and a lexsort."""
    from reccodec.sensor import refine
    from reccodec.sensor.refine import ring_tolerance

    rng = np.random.default_rng(0)
    for i in (0, 2):
        p = _kitti(i)
        q = p[rng.permutation(len(p))]
        f = sensor.fit_lasers(q)
        assert f.method == "clustering"
        t = f.table
        assert np.array_equal(f.row, _rows_within_reference(t, q, ring_tolerance(t)))
        a = t.assign(q)
        assert refine._azimuth_step(a.xyz, f.row) == _azimuth_fallback_reference(a.xyz, f.row)


def test_ring_count_matches_the_lexsort():
    from reccodec.sensor import snap

    rng = np.random.default_rng(1)
    p = _kitti(1)[::9].astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    elev = np.degrees(np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0)))
    for width in (0.5, 4.5):
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        sl = np.floor((az + 180.0) / width).astype(np.int64)
        o = np.lexsort((elev, sl))
        s, e = sl[o], elev[o]
        new = np.ones(len(e), dtype=bool)
        new[1:] = (s[1:] != s[:-1]) | (np.diff(e) > 0.2)
        c = np.bincount(s, weights=new)
        want = int(round(float(np.percentile(c[c > 0], 95))))
        assert snap._count_rings(p, elev, width) == want
    del rng


def _refine_tilt_reference(p, tilt, name, rounds=3):
    from reccodec.sensor import quick
    from reccodec.sensor.refine import sinusoid

    roll, pitch = tilt
    e, off, g, lo, hi, lut = quick._tables()[name]
    for _ in range(rounds):
        q = lasers.rotate(p, lasers.tilt_matrix((roll, pitch)))
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        rho = np.hypot(x, y)
        el = np.degrees(np.arctan2(z, rho))
        k = lut[quick._cell(el)]
        if off is not None:
            el = el - off[k] * np.degrees(rho / np.maximum(rho * rho + z * z, 1e-12))
            k = lut[quick._cell(el)]
        res = el - e[k]
        near = np.flatnonzero((np.abs(res) <= 0.35 * g[k]) & (rho > quick.FAR) & (el > lo) & (el < hi))
        if len(near) < 50:
            break
        ab = sinusoid(x[near], y[near], rho[near], res[near])
        if ab is None:
            break
        roll, pitch = roll - float(ab[0]), pitch + float(ab[1])
        if np.hypot(*ab) < 0.01:
            break
    return (roll, pitch)


def _grid_tilt_reference(p, tilt, name, span=0.9, step=0.15, m=400):
    from reccodec.sensor import quick

    q = lasers.rotate(p, lasers.tilt_matrix(tilt))
    rho = np.hypot(q[:, 0], q[:, 1])
    far = np.flatnonzero(rho > quick.FAR)
    if len(far) < 100:
        far = np.arange(len(q))
    far = far[:: max(1, len(far) // m)]
    q, rho = q[far], rho[far]
    el = np.degrees(np.arctan2(q[:, 2], rho))
    s, c = q[:, 1] / rho, q[:, 0] / rho
    e, off, g, lo, hi, lut = quick._tables()[name]
    if off is not None:
        k0 = lut[quick._cell(el)]
        el = el - off[k0] * np.degrees(rho / (rho * rho + q[:, 2] ** 2))
    d = np.arange(-span, span + 1e-9, step)
    dr, dp = (v.ravel() for v in np.meshgrid(d, d, indexing="ij"))
    a = el[None, :] + dr[:, None] * s[None, :] - dp[:, None] * c[None, :]
    k = lut[quick._cell(a)]
    r = (a - e[k]) / g[k]
    inside = (a > lo) & (a < hi)
    score = np.sum(inside * (1.0 - 12.0 * np.minimum(r * r, 0.25)), axis=1)
    i = int(np.argmax(score))
    return quick.rotation_tilt(lasers.tilt_matrix((float(dr[i]), float(dp[i]))) @ lasers.tilt_matrix(tilt))


@pytest.mark.parametrize("tilt", [(10.0, -7.0), (2.0, -4.0)])
def test_first_look_tilt_steps_match_the_plain_ones(tilt):
    """The first look's shared rotations (far points only, each rotation once) and in-place grid
    give the tilts of the plain formulas."""
    from reccodec.sensor import quick

    p = _kitti() @ lasers.tilt_matrix(tilt).T.astype(np.float32)
    s = quick.sample(p)
    few = np.concatenate([s[np.linalg.norm(s, axis=1) < 10.0][:300], s[np.linalg.norm(s, axis=1) > 14.0][:60]])
    assert len(quick._Frames(few).far_idx) < 100  # too few far points: the grid takes all
    for pts in (s, few):
        frames = quick._Frames(pts)
        for name in quick._tables():
            for start in ((tilt[0] * -0.97, tilt[1] * 0.98), (0.0, 0.0)):
                want = _refine_tilt_reference(pts, start, name)
                assert quick.refine_tilt(pts, start, name) == want
                assert quick._refine_tilt(frames, start, name) == want
                g = _grid_tilt_reference(pts, start, name)
                assert quick.grid_tilt(pts, start, name) == g
                assert quick._grid_tilt(frames, start, name) == g
                v = frames.view(want)
                assert quick._scores(v, [name]) == quick.preset_scores(lasers.rotate(pts, lasers.tilt_matrix(want)), [name])


def test_tilt_gate_gives_the_full_fits_table():
    """A tilt past the gate comes back before the points are assigned, with the table the full
    refinement fits; below it the refinement is the same."""
    from reccodec.sensor import fit, refine

    straight = _kitti().astype(np.float64)
    for tilt in ((4.0, -3.0), (0.0, 0.0)):
        p = straight @ lasers.tilt_matrix(tilt).T
        labels, how, phi = fit._labels_from_order(p, np.arange(len(p)))
        full = refine.refine_rings(p, labels, how, phi=phi)
        gated = refine.refine_rings(p, labels, how, phi=phi, tilt_gate=0.5)
        if tilt[0]:
            assert isinstance(gated, refine.Tilted) and np.hypot(*gated.table.tilt) > 0.5
            t, g = full.table, gated.table
            assert (t.elevations, t.offsets, t.tilt) == (g.elevations, g.offsets, g.tilt)
        else:
            assert isinstance(gated, refine.LaserFit) and gated.table == full.table
            assert np.array_equal(gated.row, full.row)
