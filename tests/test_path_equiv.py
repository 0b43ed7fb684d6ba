"""The points codec's compiled per-point path (``_path.c``) against its numpy reference (path.py)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from reccodec import api
from reccodec.codecs.points import path, payload
from reccodec.codecs.points.ring import lookup_tolerance

pytestmark = pytest.mark.skipif(not path.compiled(), reason="the compiled path is not built")

SCAN90 = Path(__file__).resolve().parents[1] / "fixtures" / "kitti00_000090.bin"


def _scan(n=30000):
    return np.fromfile(SCAN90, np.float32).reshape(-1, 4)[:n, :3].copy()


def _ring_points_args(xyz):
    """The arguments the encoder passes to path.ring_points for ``xyz``."""
    seen = []
    orig = path.ring_points

    def rec(*a, **k):
        seen.append((a, k))
        return orig(*a, **k)

    path.ring_points = rec
    try:
        api.compress(xyz, codec="points", max_error=0.01, latent=False)
    finally:
        path.ring_points = orig
    assert seen
    return seen[0][0]


def _same_ring_points(p, phi, ring, rank, fr, e, out32, tol=0.0):
    got = path.ring_points(p, phi, ring, rank, fr, e, out32, None, tol)
    room = payload.slack(p, e, out32 == 2) if out32 else None
    ref = path.ring_points(p, phi, ring, rank, fr, e, out32, room, tol, python=True)
    assert len(got[0]) > 0.5 * np.count_nonzero(ring >= 0)
    for k, (a, b) in enumerate(zip(got, ref)):  # rp, c, R, X, Y int32; the counts int64
        assert a.dtype == b.dtype == (np.int32 if k < 5 else np.int64) and np.array_equal(a, b)


@pytest.fixture(scope="module")
def args():
    return _ring_points_args(_scan())


@pytest.mark.parametrize("variant", ["float32", "float64", "tilted", "norm", "float64_out", "tol", "odd"])
def test_ring_points_match_the_reference(args, variant):
    p, phi, ring, rank, fr, e, out32 = args[:7]
    p = np.asarray(p)
    if variant == "float64":
        p = p.astype(np.float64)
    elif variant == "tilted":
        fr = copy.deepcopy(fr)
        fr.tilt = np.array([0.02, -0.03])
    elif variant == "norm":
        out32 = 2
    elif variant == "float64_out":
        out32 = 0
    elif variant == "odd":  # an odd count of points, some off every ring
        p, phi, ring = p[:1001], phi[:1001], ring[:1001].copy()
        ring[::7] = -1
    tol = 0.01 if variant == "tol" else 0.0
    _same_ring_points(p, phi, ring, rank, fr, e, out32, tol)


def test_azimuth_matches_the_reference():
    rng = np.random.default_rng(1)
    p = np.concatenate([_scan(5001).astype(np.float64), rng.standard_normal((999, 3)) * 30,
                        [[0.0, 0.0, 1.0], [-0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [3.0, 3.0, 0.0]]])
    for q in (p, p.astype(np.float32)):
        assert path.azimuth(q).tobytes() == path.azimuth(q, python=True).tobytes()


def test_lookup_matches_the_reference():
    xyz = _scan()
    _, st = payload.encode(xyz, None, 0.01, None)
    t = st["table"]
    lk = path.Lookup(t.elevations, t.offset_array(), lookup_tolerance(t))
    for q, tilt in ((xyz, (0.0, 0.0)), (xyz.astype(np.float64), (0.01, -0.02))):
        got, ref = lk.rings(q, tilt), lk.rings(q, tilt, python=True)
        assert np.count_nonzero(got >= 0) > 0.5 * len(q)
        assert np.array_equal(got, ref)


def test_xyz_matches_the_reference(args):
    p, phi, ring, rank, fr, e, out32 = args[:7]
    for tilt in ((0.0, 0.0), (0.02, -0.03)):
        f = copy.deepcopy(fr)
        f.tilt = np.array(tilt)
        rp, c, R, X, Y, counts = path.ring_points(p, phi, ring, rank, f, e, 0)
        lasers = np.argsort(-f.el, kind="stable")
        for dt in (np.float64, np.float32):
            got, ref = np.empty((len(c), 3), dt), np.empty((len(c), 3), dt)
            path.xyz(f, counts, lasers, c, R, X, Y, got)
            path.xyz(f, counts, lasers, c, R, X, Y, ref, python=True)
            assert np.allclose(got, ref, rtol=0, atol=1e-5)
            assert np.all(np.linalg.norm(got - np.asarray(p, np.float64)[rp], axis=1) <= e * (1 + 1e-6) + 1e-5)


def test_rest_and_typical_step_match_the_reference():
    from reccodec.numeric import median_int

    rng = np.random.default_rng(5)
    for t in range(300):
        n = int(rng.integers(0, 3000))
        L = int(rng.integers(1, 40))
        cuts = np.sort(rng.integers(0, n + 1, L - 1))
        counts = np.diff(np.concatenate([[0], cuts, [n]]))
        scale = int(rng.choice([1, 2, 3, 50, 10 ** 6]))
        c = np.concatenate([np.cumsum(rng.integers(0, scale, k)) for k in counts]).astype(np.int32)
        if t % 7 == 0 and n > 3:
            c[rng.integers(0, n)] -= 5  # a negative step: median_int's fallback
        first = np.zeros(n, bool)
        first[(np.cumsum(counts) - counts)[counts > 0]] = True
        steps = np.diff(c.astype(np.int64), prepend=0)[~first]
        want = max(int(median_int(steps)) if len(steps) else 1, 1)
        assert path.typical_step(c, counts) == path.typical_step(c, counts, python=True) == want
        rp = rng.permutation(n)[:int(rng.integers(0, n + 1))].astype(np.int32)
        assert np.array_equal(path.rest(n, rp), path.rest(n, rp, python=True))


def test_intensity_grid_check_matches_the_reference(monkeypatch):
    from reccodec.codecs.points import intensity

    rng = np.random.default_rng(2)
    for t in range(400):
        s = float(rng.choice(intensity._SCALES))
        n = int(rng.integers(1, 3000))
        if t % 3 == 0:
            v = (rng.integers(0, 256, n) * s).astype(np.float32)
        elif t % 3 == 1:
            v = (np.round(rng.random(n) * 100, 2)).astype(np.float32)
        else:
            v = (rng.integers(-10 ** 6, 10 ** 6, n) * s + rng.choice([0.0, 1e-3, 1e5])).astype(np.float32)
        base = np.round(float(v.min()) / s)
        k1, k2 = np.zeros(n, np.int64), np.zeros(n, np.int64)
        got = intensity._on_grid(v, s, base, k1)
        with monkeypatch.context() as m:
            m.setattr(intensity, "_lib", lambda: None)
            want = intensity._on_grid(v, s, base, k2)
        assert got == want and (not got or np.array_equal(k1, k2))


def test_ring_refit_sums_match_the_reference():
    from reccodec.codecs.points import ring as ring_fit

    rng = np.random.default_rng(3)
    for t in range(60):
        n, L = int(rng.integers(0, 20000)), int(rng.integers(1, 130))
        r = rng.integers(0, L, n).astype(np.int64)
        rxy, z = rng.random(n) * 80, (rng.random(n) - 0.5) * 5
        w = (rng.random(n) > 0.2).astype(np.float64)
        got, want = ring_fit._refit(r, L, rxy, z, w), ring_fit._refit(r, L, rxy, z, w, python=True)
        assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(got, want))
