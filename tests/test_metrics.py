"""Analytic tests of reccodec.metrics (Corr@τ, Chamfer, D1 PSNR, Hausdorff, PointSSIM)."""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reccodec.eval import metrics as M

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
KEYS = {
    "corr_ref_to_test",
    "corr_test_to_ref",
    "chamfer",
    "d1_psnr",
    "hausdorff",
    "mse_ref_to_test",
    "mse_test_to_ref",
    "geom_sim",
    "norm_sim",
    "curv_sim",
    "n_ref",
    "n_test",
}


def grid3(n=8, spacing=1.0):
    ax = np.arange(n) * spacing
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)


def grid2(n=60, spacing=0.1):
    ax = np.arange(n) * spacing
    return np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)


def wave(n=60, spacing=0.1):
    g = grid2(n, spacing)
    return np.c_[g, 0.2 * np.sin(g[:, 0]) * np.cos(g[:, 1])]


def sphere(n=5000, r=2.0):
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5**0.5) * i
    return r * np.c_[np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)]


def random_cloud(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-5, 5, (n, 3))


@pytest.fixture(scope="module")
def kitti():
    p = FIXTURES / "kitti00_000000.bin"
    return np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]


# ----------------------------------------------------------------------------- identity


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_identical_clouds_are_perfect(dtype):
    a = random_cloud().astype(dtype)
    r = M.evaluate(a, a.copy())
    assert set(r) == KEYS
    assert r["corr_ref_to_test"] == 1.0 and r["corr_test_to_ref"] == 1.0
    assert r["chamfer"] == 0.0 and r["hausdorff"] == 0.0
    assert r["mse_ref_to_test"] == 0.0 and r["mse_test_to_ref"] == 0.0
    assert r["d1_psnr"] == math.inf
    assert r["geom_sim"] == 1.0 and r["norm_sim"] == 1.0 and r["curv_sim"] == 1.0
    assert r["n_ref"] == r["n_test"] == len(a)


def test_identical_kitti_scan(kitti):
    s = M.pointssim(kitti[::4], kitti[::4].copy())
    assert s == {"geom": 1.0, "norm": 1.0, "curv": 1.0}


def test_perturbed_kitti_scan_is_imperfect(kitti):
    rng = np.random.default_rng(1)
    ref = kitti[::3]
    test = (ref + rng.normal(0, 0.02, ref.shape)).astype(np.float32)
    r = M.evaluate(ref, test)
    assert r["corr_ref_to_test"] == 1.0  # 2 cm noise is far below τ = 0.5 m
    assert 0.01 < r["chamfer"] < 0.05
    assert 60.0 < r["d1_psnr"] < 80.0
    for key in ("geom_sim", "norm_sim", "curv_sim"):
        assert 0.0 < r[key] < 1.0


# ----------------------------------------------------------------------------- known shift


D = 0.1
SHIFT = np.array([0.06, 0.08, 0.0])  # |SHIFT| = D, well under half the grid spacing of 1


def test_shifted_grid_distances():
    a = grid3()
    b = a + SHIFT
    d = M.nn_distances(a, b)
    assert d.shape == (len(a),)
    np.testing.assert_allclose(d, D, rtol=1e-12)
    assert M.chamfer(a, b) == pytest.approx(D, rel=1e-12)
    assert M.hausdorff(a, b) == pytest.approx(D, rel=1e-12)
    r = M.evaluate(a, b, ssim=False)
    assert r["mse_ref_to_test"] == pytest.approx(D * D, rel=1e-12)
    assert r["mse_test_to_ref"] == pytest.approx(D * D, rel=1e-12)
    expected = 10 * math.log10(3 * 59.70**2 / D**2)
    assert r["d1_psnr"] == pytest.approx(expected, rel=1e-12)
    assert M.d1_psnr(a, b) == pytest.approx(expected, rel=1e-12)
    assert M.d1_psnr(a, b, peak=1.0) == pytest.approx(10 * math.log10(3 / D**2), rel=1e-12)
    assert r["geom_sim"] is None and r["norm_sim"] is None and r["curv_sim"] is None


def test_correspondence_switches_at_the_offset():
    a = grid3()
    b = a + SHIFT
    assert M.correspondence(a, b, tau=0.99 * D) == 0.0
    assert M.correspondence(a, b, tau=1.01 * D) == 1.0
    assert M.evaluate(a, b, tau=0.99 * D, ssim=False)["corr_test_to_ref"] == 0.0
    assert M.evaluate(a, b, tau=1.01 * D, ssim=False)["corr_test_to_ref"] == 1.0


def test_partial_correspondence_and_worst_direction():
    a = grid3()
    b = a.copy()
    far = np.arange(len(a)) % 4 == 0
    b[far] += [0.0, 0.0, 0.3]  # a quarter of the points move by 0.3
    assert M.correspondence(a, b, tau=0.2) == pytest.approx(0.75)
    r = M.evaluate(a, b, ssim=False)
    assert r["hausdorff"] == pytest.approx(0.3)
    assert r["mse_ref_to_test"] == pytest.approx(0.25 * 0.09)
    # MSE is the max of the two directions: a subset is perfect one way only
    sub = a[: len(a) // 2]
    r = M.evaluate(a, sub, ssim=False)
    assert r["mse_test_to_ref"] == 0.0 and r["mse_ref_to_test"] > 0.0
    assert r["d1_psnr"] == pytest.approx(10 * math.log10(3 * 59.70**2 / r["mse_ref_to_test"]))
    assert r["corr_test_to_ref"] == 1.0 and r["corr_ref_to_test"] < 1.0


# ----------------------------------------------------------------------------- PointSSIM


def test_geomsim_decreases_with_noise_on_a_plane():
    g = grid2()
    plane = np.c_[g, np.zeros(len(g))]
    rng = np.random.default_rng(2)
    z = rng.normal(0, 1, len(g))
    small = plane + np.c_[np.zeros_like(g), 0.002 * z]
    large = plane + np.c_[np.zeros_like(g), 0.02 * z]
    s_small, s_large = M.pointssim(plane, small), M.pointssim(plane, large)
    assert 1.0 > s_small["geom"] > s_large["geom"]


def test_normsim_decreases_with_noise_on_a_curved_surface():
    # On an exact plane every normal feature is 0, so any noise saturates the relative error
    # (|0 − fB| / |fB| = 1); a gently curved surface gives the reference non-zero features.
    ref = wave()
    rng = np.random.default_rng(3)
    z = rng.normal(0, 1, ref.shape)
    s_small = M.pointssim(ref, ref + 0.001 * z)
    s_large = M.pointssim(ref, ref + 0.01 * z)
    assert 1.0 > s_small["geom"] > s_large["geom"]
    assert 1.0 > s_small["norm"] > s_large["norm"]
    assert 1.0 > s_small["curv"] > s_large["curv"]


def test_pointssim_is_symmetric():
    ref = wave()
    rng = np.random.default_rng(4)
    test = ref[rng.permutation(len(ref))[: len(ref) // 2]] + rng.normal(0, 0.005, (len(ref) // 2, 3))
    assert M.pointssim(ref, test) == M.pointssim(test, ref)
    ab, ba = M.evaluate(ref, test), M.evaluate(test, ref)
    for key in ("chamfer", "d1_psnr", "hausdorff", "geom_sim", "norm_sim", "curv_sim"):
        assert ab[key] == ba[key]
    assert ab["corr_ref_to_test"] == ba["corr_test_to_ref"]
    assert ab["mse_ref_to_test"] == ba["mse_test_to_ref"]


def test_pointssim_is_min_over_both_directions():
    ref = wave()
    test = ref[::2]  # a subset: features differ, pairings differ by direction
    s = M.pointssim(ref, test)
    radius = 0.01 * M._bbox_side(ref, test)
    ta, tb = cKDTree(ref), cKDTree(test)
    fa = M._ssim_features(ref, ta, 12, radius, 32)
    fb = M._ssim_features(test, tb, 12, radius, 32)
    i_ba = ta.query(test)[1]
    i_ab = tb.query(ref)[1]
    for key in ("geom", "norm", "curv"):
        one = M._similarity(fa[key], fb[key], i_ba)
        two = M._similarity(fb[key], fa[key], i_ab)
        assert one != two
        assert s[key] == min(one, two)


def test_quadric_normals_and_curvature_on_a_sphere_and_cylinder():
    r = 2.0
    p = sphere(r=r)
    for radius in (None, 0.3):  # the 12-NN fallback and the radius neighbourhood
        n, c = M.normals_and_curvature(p, radius=radius)
        np.testing.assert_allclose(np.abs(np.sum(n * p / r, axis=1)), 1.0, atol=1e-6)
        np.testing.assert_allclose(c, 1 / r, rtol=0.01)  # |H| = 1/r
    t, z = np.meshgrid(np.linspace(0, 2 * np.pi, 120, endpoint=False), np.linspace(0, 5, 60))
    cyl = np.c_[r * np.cos(t).ravel(), r * np.sin(t).ravel(), z.ravel()]
    n, c = M.normals_and_curvature(cyl, radius=0.3)
    assert np.median(c) == pytest.approx(1 / (2 * r), rel=0.01)  # mean, not Gaussian (0)
    assert np.all(np.abs(n[:, 2]) < 1e-3)


def test_duplicates_are_merged():
    a = random_cloud(500)
    dup = np.vstack([a, a[:200], a[:50]])
    m = M.merge_duplicates(dup)
    np.testing.assert_array_equal(m, a)  # first occurrences kept, order preserved
    assert M.merge_duplicates(a) is a  # nothing to merge: no copy
    z = np.array([[0.0, 1.0, 2.0], [-0.0, 1.0, 2.0]])
    assert len(M.merge_duplicates(z)) == 1
    assert M.pointssim(a, dup) == {"geom": 1.0, "norm": 1.0, "curv": 1.0}
    r = M.evaluate(dup, a)
    assert r["n_ref"] == len(dup) and r["n_test"] == len(a)
    assert r["chamfer"] == 0.0
    assert r["geom_sim"] == r["norm_sim"] == r["curv_sim"] == 1.0


def test_float32_and_float64_agree():
    a = wave().astype(np.float32)
    rng = np.random.default_rng(5)
    b = (a + rng.normal(0, 0.005, a.shape)).astype(np.float32)
    r32 = M.evaluate(a, b)
    r64 = M.evaluate(a.astype(np.float64), b.astype(np.float64))
    for key in KEYS:
        assert r32[key] == pytest.approx(r64[key], rel=1e-9)
    # float64 coordinates not representable in float32 take the float64 path
    r = M.evaluate(a.astype(np.float64) + 1e-9, b.astype(np.float64))
    for key in ("geom_sim", "norm_sim", "curv_sim"):
        assert r[key] == pytest.approx(r64[key], abs=1e-3)


# ----------------------------------------------------------------------------- edge cases


def test_empty_clouds_give_worst_values():
    a = random_cloud(100)
    empty = np.zeros((0, 3), dtype=np.float32)
    for ref, test in ((a, empty), (empty, a), (empty, empty)):
        r = M.evaluate(ref, test)
        assert set(r) == KEYS
        assert r["corr_ref_to_test"] == 0.0 and r["corr_test_to_ref"] == 0.0
        assert r["chamfer"] == math.inf and r["hausdorff"] == math.inf
        assert r["d1_psnr"] == -math.inf
        assert r["geom_sim"] == r["norm_sim"] == r["curv_sim"] == 0.0
        assert r["n_ref"] == len(ref) and r["n_test"] == len(test)
    assert M.nn_distances(a, empty).tolist() == [math.inf] * len(a)
    assert M.nn_distances(empty, a).shape == (0,)
    assert M.correspondence(empty, a) == 0.0
    assert M.chamfer(a, empty) == math.inf
    assert M.d1_psnr(empty, a) == -math.inf
    assert M.hausdorff(empty, empty) == math.inf
    assert M.pointssim(a, []) == {"geom": 0.0, "norm": 0.0, "curv": 0.0}


@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 13])
def test_tiny_clouds_do_not_crash(n):
    a = random_cloud(n, seed=n)
    b = a + 0.01
    r = M.evaluate(a, b)
    assert r["chamfer"] == pytest.approx(0.01 * math.sqrt(3))
    for key in ("geom_sim", "norm_sim", "curv_sim"):
        assert 0.0 <= r[key] <= 1.0 and math.isfinite(r[key])
    assert M.evaluate(a, a)["geom_sim"] == 1.0


def test_degenerate_collinear_cloud():
    t = np.linspace(0, 10, 200)
    line = np.c_[t, 2 * t, -t]
    s = M.pointssim(line, line + [0.0, 0.0, 0.01])
    for v in s.values():
        assert 0.0 <= v <= 1.0 and math.isfinite(v)
    assert M.pointssim(line, line.copy()) == {"geom": 1.0, "norm": 1.0, "curv": 1.0}


def test_input_validation():
    a = random_cloud(50)
    r = M.evaluate(np.c_[a, np.ones(len(a))], a)  # extra columns (intensity) are ignored
    assert r["chamfer"] == 0.0
    with pytest.raises(ValueError):
        M.evaluate(a[:, :2], a)
    with pytest.raises(ValueError):
        M.chamfer(np.array([[0.0, np.nan, 0.0]]), a)
