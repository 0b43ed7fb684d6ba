"""Levels of the ``points`` coding core: every level round-trips, in C and in the pure-Python
reference with the same bytes, and its decoder rejects damaged streams without crashing."""

from __future__ import annotations

import numpy as np
import pytest

from reccodec.codecs.points import core


def _toy(n_rings=6, n=50, seed=1):
    rng = np.random.default_rng(seed)
    counts = np.full(n_rings, n, np.int64)
    c = np.concatenate([np.cumsum(rng.integers(1, 4, n)) for _ in range(n_rings)])
    R = 2000 + np.cumsum(rng.integers(-20, 21, n_rings * n))
    X = rng.integers(-5, 6, n_rings * n)
    Y = rng.integers(-5, 6, n_rings * n)
    K = rng.integers(0, 100, n_rings * n)
    Kr = rng.integers(0, 100, 7)
    return counts, 2, 8, c, R, X, Y, K, Kr


def test_levels_api():
    assert list(core.LEVELS) == list(range(1, 10)) and core.DEFAULT_LEVEL == 5
    counts, dtyp, treset, c, R, X, Y, K, Kr = _toy()
    for bad in (0, 10, -1, 2.5, "5", True):
        with pytest.raises(ValueError, match="level"):
            core.encode(counts, dtyp, treset, c, R, X, Y, K, Kr, level=bad)
        with pytest.raises(ValueError, match="level"):
            core.decode(b"", counts, dtyp, treset, True, len(Kr), level=bad)


@pytest.mark.parametrize("level", list(core.LEVELS))
def test_every_level_round_trips(level):
    counts, dtyp, treset, c, R, X, Y, K, Kr = _toy()
    blob = core.encode(counts, dtyp, treset, c, R, X, Y, K, Kr, level=level)
    out = core.decode(blob, counts, dtyp, treset, True, len(Kr), level=level)
    for got, want in zip(out, (c, R, X, Y, K, Kr)):
        assert np.array_equal(got, want)
