"""The ``points`` coding core: compiled and pure-Python reference agree bit for bit; v1 payloads still decode."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from reccodec.codecs.points import core, payload
from reccodec.container import RecFile
from reccodec.sensor import LaserTable

ROOT = Path(__file__).resolve().parents[1]
SCAN90 = ROOT / "fixtures" / "kitti00_000090.bin"
GOLDEN = ROOT / "fixtures" / "golden"


def load(path):
    return np.fromfile(path, np.float32).reshape(-1, 4)


def test_compiled_core_is_built():
    # the install builds it (a C compiler is part of the supported set-up); without it every
    # points frame takes the pure-Python reference, ~100x slower
    assert core.compiled()


def _streams(stride=16):
    """Ring arrays in coding order, captured from the payload encoder on a KITTI scan."""
    a = load(SCAN90)[::stride]
    got = {}
    real = core.encode

    def capture(*args, **kw):
        got["args"] = args
        return real(*args, **kw)

    core.encode, saved = capture, core.encode
    try:
        payload.encode(a[:, :3], a[:, 3], 0.01, None)
    finally:
        core.encode = saved
    return got["args"]


@pytest.mark.skipif(not core.compiled(), reason="needs the compiled core to compare against")
@pytest.mark.parametrize("with_intensity", [True, False])
def test_reference_and_compiled_core_agree(with_intensity):
    counts, dtyp, treset, c, R, X, Y, K, Kr = _streams()
    if not with_intensity:
        K = Kr = None
    fast = core.encode(counts, dtyp, treset, c, R, X, Y, K, Kr)
    slow = core.encode(counts, dtyp, treset, c, R, X, Y, K, Kr, python=True)
    assert fast == slow and len(fast) > 100
    nrest = 0 if Kr is None else len(Kr)
    for py in (False, True):
        out = core.decode(fast, counts, dtyp, treset, K is not None, nrest, python=py)
        for got, want in zip(out, (c, R, X, Y, K, Kr)):
            assert (got is None and want is None) or np.array_equal(got, want)


def test_reference_rejects_what_the_core_rejects():
    counts, dtyp, treset, c, R, X, Y, K, Kr = _streams(32)
    blob = core.encode(counts, dtyp, treset, c, R, X, Y, K, Kr)
    rng = random.Random(3)
    for _ in range(20):
        b = bytearray(blob)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        res = []
        for py in (False, True):
            try:
                res.append([a.tolist() for a in core.decode(bytes(b), counts, dtyp, treset, True, len(Kr), python=py)])
            except core.CoreError:
                res.append("error")
        assert res[0] == res[1]


def test_payload_decodes_without_the_compiled_core(monkeypatch):
    a = load(SCAN90)[::24]
    blob, _ = payload.encode(a[:, :3], a[:, 3], 0.01, None)
    xyz, inten, _ = payload.decode(blob)
    monkeypatch.setattr(core, "_LIB", None)
    xyz2, inten2, _ = payload.decode(blob)
    assert np.array_equal(inten, inten2)
    assert np.abs(xyz.astype(np.float64) - xyz2).max() < 1e-5  # float32 rounding of one ulp at most
    assert payload.encode(a[:, :3], a[:, 3], 0.01, None)[0] == blob


def test_version_1_payloads_still_decode():
    with RecFile.open(GOLDEN / "points_writer_v1.rec") as rf:
        blob = rf.read_frame(0).payload
    assert blob[3] == 1
    xyz, inten, info = payload.decode(blob)
    assert len(xyz) == info["ring_coded"] + info["fallback"] + info["raw"] > 3000
    assert np.isfinite(xyz).all() and len(inten) == len(xyz)


def test_writer_emits_the_current_version_with_any_table():
    a = load(SCAN90)[::30]
    table = LaserTable.coerce({"elevations": list(np.linspace(2, -24, 64)), "azimuth_step": 0.09})
    blob, st = payload.encode(a[:, :3], a[:, 3], 0.01, table)
    assert blob[:4] == payload.MAGIC + bytes([payload.VERSION]) and payload.VERSION >= 2
    assert st["ring_coded"] > 0.9 * len(a)


def test_counting_median_matches_median():
    from reccodec.numeric import median, median_int

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 7, 10, 1001, 20000):
        for hi in (1, 3, 60, 5000):
            v = rng.integers(0, hi, n)
            assert median_int(v) == median(v), (n, hi)
    assert median_int(np.array([0, 10**9])) == median(np.array([0, 10**9]))  # too sparse to count: same value
    assert median_int(np.array([2.5, 1.0, 4.0])) == 2.5  # not integers: plain median
