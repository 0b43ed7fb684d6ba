"""Levels of the ``points`` coding core: every level round-trips, the compiled core and the
pure-Python reference write the same bytes, and every decoder rejects damaged streams (truncated,
bit-flipped, garbage, absurd tables) with CoreError, without crashing."""

from __future__ import annotations

import random
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

import reccodec
from reccodec.codecs.points import core, levels_rans

SCAN90 = Path(__file__).resolve().parents[1] / "fixtures" / "kitti00_000090.bin"
LEVELS = list(core.LEVELS)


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


@lru_cache(maxsize=None)
def _kitti(stride):
    """The arrays the points payload gives the core for a KITTI scan (every stride-th point), its
    calls joined into one."""
    a = np.fromfile(SCAN90, np.float32).reshape(-1, 4)[::stride]
    got = []
    real = core.encode

    def capture(counts, dtyp, treset, *arrays, **kw):
        got.append((counts.copy(), dtyp, treset) + tuple(None if v is None else np.array(v) for v in arrays))
        return real(counts, dtyp, treset, *arrays, **kw)

    core.encode = capture
    try:
        reccodec.compress(a, codec="points")
    finally:
        core.encode = real
    assert got and got[0][7] is not None, "the points codec did not call the core with intensity"
    join = [np.concatenate([g[k] for g in got]) for k in (0, 3, 4, 5, 6, 7)]
    krest = np.concatenate([g[8] for g in got if g[8] is not None] or [np.zeros(0, np.int64)])
    return (join[0], got[0][1], got[0][2], *join[1:], krest)


def _decode(blob, args, level, python=False):
    counts, dtyp, treset, _, _, _, _, K, Kr = args
    return core.decode(blob, counts, dtyp, treset, K is not None, 0 if Kr is None else len(Kr), python=python,
                       level=level)


def _same(out, args):
    return all((g is None and w is None) or np.array_equal(g, w) for g, w in zip(out, args[3:]))


def test_levels_api():
    assert list(core.LEVELS) == list(range(1, 10)) and core.DEFAULT_LEVEL == 5
    counts, dtyp, treset, c, R, X, Y, K, Kr = _toy()
    for bad in (0, 10, -1, 2.5, "5", True, None):
        with pytest.raises(ValueError, match="level"):
            core.encode(counts, dtyp, treset, c, R, X, Y, K, Kr, level=bad)
        with pytest.raises(ValueError, match="level"):
            core.decode(b"", counts, dtyp, treset, True, len(Kr), level=bad)
    assert core.encode(counts, dtyp, treset, c, R, X, Y, K, Kr) == core.encode(
        counts, dtyp, treset, c, R, X, Y, K, Kr, level=np.int64(5))


@pytest.mark.parametrize("level", LEVELS)
def test_every_level_round_trips(level):
    for args in (_toy(), _kitti(8)):
        blob = core.encode(*args, level=level)
        assert _same(_decode(blob, args, level), args)
        counts, dtyp, treset, c, R, X, Y, _, _ = args
        geo = core.encode(counts, dtyp, treset, c, R, X, Y, level=level)
        out = core.decode(geo, counts, dtyp, treset, False, 0, level=level)
        assert out[4] is None and out[5] is None
        assert all(np.array_equal(g, w) for g, w in zip(out[:4], args[3:7]))


@pytest.mark.parametrize("level", LEVELS)
def test_reference_writes_the_compiled_bytes(level):
    for args in (_toy(), _kitti(48)):
        fast = core.encode(*args, level=level)
        assert core.encode(*args, level=level, python=True) == fast
        assert _same(_decode(fast, args, level, python=True), args)


@pytest.mark.parametrize("level", LEVELS)
def test_extreme_values_and_empty_rings(level):
    counts = np.array([0, 3, 0, 4, 1], np.int64)
    c = np.array([0, 5, (1 << 31) - 1, 7, 8, 1 << 20, (1 << 31) - 1, 3])
    R = np.array([0, (1 << 31) - 1, 0, 12345, 1 << 30, 0, 7, (1 << 31) - 1])
    X = np.array([(1 << 31) - 1, 1 - (1 << 31), 0, -1, 1, 0, 1 << 25, -(1 << 25)])
    Y = -X
    K = np.array([0, (1 << 33) - 1, 0, 5, 1 << 32, 7, 0, 99])
    Kr = np.array([(1 << 33) - 1, 0, 1 << 20])
    args = (counts, 2, 8, c, R, X, Y, K, Kr)
    blob = core.encode(*args, level=level)
    assert _same(_decode(blob, args, level), args)
    assert core.encode(*args, level=level, python=True) == blob
    empty = (np.zeros(0, np.int64), 2, 8, *(np.zeros(0, np.int64) for _ in range(6)))
    assert _same(_decode(core.encode(*empty, level=level), empty, level), empty)


def test_sizes_follow_the_levels():
    args = _kitti(4)
    counts, dtyp, treset, c, R, X, Y, K, Kr = args
    size = {lv: len(core.encode(*args, level=lv)) for lv in LEVELS}
    geo = {lv: len(core.encode(counts, dtyp, treset, c, R, X, Y, level=lv)) for lv in (5, 9)}
    assert size[1] < 1.25 * size[5]
    assert size[9] < size[7] < size[5] and size[8] < size[6] < size[5]
    bpp = {lv: (size[lv] - geo[lv]) * 8 / (len(K) + len(Kr)) for lv in (5, 9)}
    assert bpp[9] < bpp[5] - 0.15


def _mutations(blob, rng, n):
    yield b""
    yield blob[: len(blob) // 2]
    yield blob[:-1]
    yield blob + b"\x00"
    yield bytes(rng.randrange(256) for _ in range(len(blob)))
    yield b"\xff" * len(blob)
    for _ in range(n):
        b = bytearray(blob)
        kind = rng.randrange(4)
        if kind == 0:
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif kind == 1:
            i = rng.randrange(len(b))
            b[i:i + rng.randrange(1, 9)] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        elif kind == 2:
            del b[rng.randrange(len(b)):]
        else:
            b[rng.randrange(min(len(b), 64))] = rng.randrange(256)  # the tables and the first states
        yield bytes(b)


@pytest.mark.parametrize("level", LEVELS)
def test_damaged_streams_fail_cleanly(level):
    args = _kitti(64)
    blob = core.encode(*args, level=level)
    rng = random.Random(level)
    rejected = 0
    for i, b in enumerate(_mutations(blob, rng, 300)):
        if b == blob:
            continue
        try:
            out = _decode(b, args, level)
        except core.CoreError:
            rejected += 1
            res = "error"
        else:
            assert len(out[0]) == len(args[3])
            res = [a.tolist() for a in out]
        if i < 8:  # the reference decides the same
            try:
                ref = [a.tolist() for a in _decode(b, args, level, python=True)]
            except core.CoreError:
                ref = "error"
            assert ref == res
    assert rejected > 150


def _tables(values):
    """A stream whose tables hold the given (model, integer) pairs."""
    tc = core.BitCoder(levels_rans.TM)
    for m, v in values:
        tc.uint(m, v)
    return tc.finish() + bytes(64)


@pytest.mark.parametrize("level", [1, 2, 3, 4])
def test_absurd_tables_are_rejected(level):
    args = _toy()
    for bad in ([(0, 200)],  # more symbols than the alphabet
                [(0, 1), (1, 6)],  # a precision above 12 bits
                [(0, 1), (1, 0), (2, 5)],  # frequencies that do not sum to 2^7
                [(0, 1), (1, 5), (2, 5000)]):  # a frequency above 4096
        for py in (False, True):
            with pytest.raises(core.CoreError):
                _decode(_tables(bad), args, level, python=py)
    blob = core.encode(*args, level=level)
    tables, rans, raw = levels_rans.sections(blob, level)
    assert tables + rans + raw == len(blob) and rans > 16
    for state in (b"\x00\x00\x00\x00", b"\xff\xff\xff\xff"):  # a state outside [2^23, 2^31)
        for py in (False, True):
            with pytest.raises(core.CoreError):
                _decode(blob[:tables] + state + blob[tables + 4:], args, level, python=py)
