import time

import numpy as np
import pytest

from reccodec.codecs.points.grid import detect_axis, detect_grid, grid_indices, grid_values


def _cloud(n=50000, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), rng.uniform(-3, 10, n)], 1)


def _exact(values, res):
    """The grid found gives every value back bit for bit."""
    q, off = res
    k = grid_indices(values, q, off)
    return np.array_equal(grid_values(k, q, off, values.dtype), values)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("step", [0.005, 0.001, 0.02])
def test_finds_the_step_of_a_rounded_cloud(dtype, step):
    p = (np.round(_cloud() / step) * step).astype(dtype)
    res = detect_grid(p)
    assert len(res) == 3
    for j, r in enumerate(res):
        assert r is not None, (dtype, step, j)
        q, off = r
        assert q == pytest.approx(step, rel=1e-9) and abs(off) < step
        assert _exact(p[:, j], r)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_offset_grid(dtype):
    step, offset = 0.005, 0.0021
    v = (offset + np.round(_cloud()[:, 0] / step) * step).astype(dtype)
    r = detect_axis(v)
    assert r is not None and r[0] == pytest.approx(step, rel=1e-9)
    assert (r[1] - offset) / step == pytest.approx(round((r[1] - offset) / step), abs=1e-6)
    assert _exact(v, r)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_noisy_values_have_no_grid(dtype):
    p = _cloud().astype(dtype)
    assert detect_grid(p) == [None, None, None]
    # a grid with a little noise on a few values is no grid
    q = np.round(_cloud()[:, 0] / 0.005) * 0.005
    q[::997] += np.random.default_rng(2).normal(0, 1e-4, len(q[::997]))
    assert detect_axis(q.astype(dtype)) is None


def test_huge_extents():
    rng = np.random.default_rng(3)
    k = rng.integers(-10**10, 10**10, 20000)
    v = k * 0.001  # 1 mm over 2e7 m, float64
    r = detect_axis(v)
    assert r is not None and r[0] == pytest.approx(0.001) and _exact(v, r)
    # float32 cannot hold millimetres at 1e7 m: the values' only grid is their own rounding
    v32 = (rng.uniform(-1e7, 1e7, 20000)).astype(np.float32)
    r32 = detect_axis(v32)
    assert r32 is None or (_exact(v32, r32) and r32[0] >= 1.0)


def test_degenerate_axes():
    assert detect_axis(np.zeros(100)) is None  # all equal: no step to find
    assert detect_axis(np.array([1.0])) is None
    assert detect_axis(np.array([0.0, np.nan, 0.005])) is None
    r = detect_axis(np.array([0.0, 0.005], np.float32))
    assert r is not None and _exact(np.array([0.0, 0.005], np.float32), r)


def test_integer_millimetres_fast():
    # a million points on a 1 mm grid: proposal on a sample, one vectorised check of all
    rng = np.random.default_rng(1)
    v = (rng.integers(-200000, 200000, 1_000_000) / 1000.0).astype(np.float32)
    t0 = time.perf_counter()
    r = detect_axis(v)
    dt = time.perf_counter() - t0
    assert r is not None and r[0] == pytest.approx(0.001) and _exact(v, r)
    assert dt < 2.0
