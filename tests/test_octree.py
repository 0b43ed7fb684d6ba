"""The octree coder: exact round trips in the stated order, compiled core and pure-Python reference
give the same bytes, hostile streams raise OctreeError quickly."""

from __future__ import annotations

import time

import numpy as np
import pytest

from reccodec.codecs.points import octree
from reccodec.codecs.points.octree import OctreeError
from reccodec.codecs.varint import read_varint


def _planar(rng, n=400):
    xy = rng.integers(0, 200, (n, 2))
    return np.c_[xy, 7 + (xy[:, 0] // 50)]  # a staircase of flat steps


def _clouds():
    rng = np.random.default_rng(7)
    top = (1 << octree.MAX_DEPTH) - 1
    return {
        "random": rng.integers(0, 1000, (300, 3)),
        "duplicates": rng.integers(0, 3, (400, 3)),
        "single": np.array([[5, 9, 2]]),
        "all equal": np.full((60, 3), 123),
        "origin only": np.zeros((5, 3), np.int64),
        "planar": _planar(rng),
        "max depth": np.array([[top, top, top], [0, 0, 0], [top, 0, 1], [top - 1, top, top], [0, top, 0]]),
        "isolated pairs": np.r_[rng.integers(0, 1 << 18, (20, 3)), rng.integers(0, 1 << 18, (20, 3)) | 1],
        "line": np.c_[np.arange(0, 3000, 7), np.full(429, 40), np.arange(429) // 3],
    }


CLOUDS = _clouds()


def _attrs(cells, seed=1):
    rng = np.random.default_rng(seed)
    return (cells.sum(1) % 97 + rng.integers(0, 4, len(cells))).astype(np.int64)


def test_compiled_core_is_built():
    assert octree.compiled()


@pytest.mark.parametrize("name", list(CLOUDS))
@pytest.mark.parametrize("with_k", [False, True])
def test_round_trip_in_the_stated_order(name, with_k):
    cells = CLOUDS[name]
    K = _attrs(cells) if with_k else None
    buf, order = octree.encode(cells, K)
    assert sorted(order.tolist()) == list(range(len(cells)))
    got, gk = octree.decode(buf, len(cells), with_k)
    assert got.dtype == np.int64 and got.shape == cells.shape
    np.testing.assert_array_equal(got, cells[order])
    # the same multiset of rows, whatever the order
    np.testing.assert_array_equal(np.unique(got, axis=0, return_counts=True)[1],
                                  np.unique(cells, axis=0, return_counts=True)[1])
    if with_k:
        np.testing.assert_array_equal(gk, K[order])
    else:
        assert gk is None


@pytest.mark.parametrize("name", ["random", "duplicates", "planar", "max depth", "isolated pairs", "line", "single"])
def test_reference_and_compiled_core_agree(name):
    cells = CLOUDS[name]
    K = _attrs(cells, 3)
    for k in (None, K):
        fast, o1 = octree.encode(cells, k)
        slow, o2 = octree.encode(cells, k, python=True)
        assert fast == slow
        np.testing.assert_array_equal(o1, o2)
        for py in (False, True):
            got, gk = octree.decode(fast, len(cells), k is not None, python=py)
            np.testing.assert_array_equal(got, cells[o1])
            if k is not None:
                np.testing.assert_array_equal(gk, k[o1])


def _intensities(rng, n):
    """Attribute sets of every shape the coders meet: reflectance-like, flat, wide, at the limits."""
    base = rng.integers(0, 101, n)
    return {
        "reflectance": base,
        "smooth": (np.arange(n) // 7 + rng.integers(0, 3, n)) % 101,
        "constant": np.full(n, 42),
        "wide": rng.integers(0, 1 << 24, n),
        "limits": np.where(rng.integers(0, 2, n) == 1, (1 << 40) - 1, 0),
        "full range": rng.integers(0, 1 << 40, n),
    }


@pytest.mark.parametrize("coder", [1, 2])
def test_attribute_coders_reference_and_compiled_agree(coder):
    rng = np.random.default_rng(21)
    for cells in (rng.integers(0, 1000, (200, 3)), rng.integers(0, 6, (150, 3)), CLOUDS["planar"][:200],
                  CLOUDS["max depth"], CLOUDS["single"]):
        for name, K in _intensities(rng, len(cells)).items():
            fast, order = octree.encode(cells, K, attr_coder=coder)
            slow, _ = octree.encode(cells, K, python=True, attr_coder=coder)
            assert fast == slow, name
            assert (fast[0] & 0x80 != 0) == (coder == 2)
            for py in (False, True) if name in ("reflectance", "limits") else (False,):
                got, gk = octree.decode(fast, len(cells), True, python=py)
                np.testing.assert_array_equal(got, cells[order])
                np.testing.assert_array_equal(gk, K[order])


def test_attribute_coder_flag_and_reserved_bits():
    cells = CLOUDS["random"]
    K = _attrs(cells)
    v2, order = octree.encode(cells, K)
    v1, _ = octree.encode(cells, K, attr_coder=1)
    plain, _ = octree.encode(cells)
    assert v2[0] == 0x80 | 10 and v1[0] == 10 and plain[0] == 10
    assert v1[1:] != v2[1:] and v1[1:v1[1] + 2] == v2[1:v2[1] + 2]  # the same geometry, other attributes
    for buf in (v1, v2):  # both coders decode, whatever the writer's choice
        np.testing.assert_array_equal(octree.decode(buf, len(cells), True)[1], K[order])
    for bit in (0x20, 0x40):
        for buf, has_k in ((v1, True), (v2, True), (plain, False)):
            with pytest.raises(OctreeError, match="reserved"):
                octree.decode(bytes([buf[0] | bit]) + buf[1:], len(cells), has_k)
    with pytest.raises(OctreeError):
        octree.decode(bytes([plain[0] | 0x80]) + plain[1:], len(cells), False)  # coder 2 needs intensity
    with pytest.raises(ValueError):
        octree.encode(cells, K, attr_coder=3)
    for flipped in (bytes([v2[0] & 0x7F]) + v2[1:], bytes([v1[0] | 0x80]) + v1[1:]):  # the other coder's stream
        for py in (False, True):
            assert _expect_clean(flipped, len(cells), True, python=py) in (0, 1)


def test_attribute_coder_2_saves_bits_on_reflectance():
    # a reflectance-like field on a surface: coder 2 codes it in fewer bits than coder 1
    rng = np.random.default_rng(22)
    cells = _planar(rng, 4000)
    K = np.clip(30 + cells[:, 0] // 20 + rng.normal(0, 4, len(cells)).round(), 0, 100).astype(np.int64)
    geom = len(octree.encode(cells)[0])
    a1 = len(octree.encode(cells, K, attr_coder=1)[0]) - geom
    a2 = len(octree.encode(cells, K)[0]) - geom
    assert a2 < 0.97 * a1, (a1, a2)


def test_empty_cloud():
    buf, order = octree.encode(np.zeros((0, 3), np.int64), np.zeros(0, np.int64))
    assert buf == b"" and len(order) == 0
    cells, K = octree.decode(b"", 0, True)
    assert cells.shape == (0, 3) and K.shape == (0,)
    with pytest.raises(OctreeError):
        octree.decode(b"\x00", 0, False)


def test_duplicates_and_structure_are_cheap():
    many = np.full((100000, 3), 77)
    buf, _ = octree.encode(many)
    assert len(buf) < 40
    assert np.array_equal(octree.decode(buf, len(many), False)[0], many)
    rng = np.random.default_rng(2)
    sparse = rng.integers(0, 1 << 16, (2000, 3))
    dense = np.stack(np.meshgrid(*[np.arange(13)] * 3, indexing="ij"), -1).reshape(-1, 3)[:2000]
    assert len(octree.encode(dense)[0]) < len(octree.encode(sparse)[0]) / 10


def test_explicit_depth_and_invalid_input():
    cells = CLOUDS["random"]
    b10, _ = octree.encode(cells, depth=10)
    b21, _ = octree.encode(cells, depth=21)
    assert b10[0] == 10 and b21[0] == 21
    for b in (b10, b21):
        np.testing.assert_array_equal(np.unique(octree.decode(b, len(cells), False)[0], axis=0), np.unique(cells, axis=0))
    for bad in (np.array([[-1, 0, 0]]), np.array([[1 << 21, 0, 0]]), np.zeros((3, 2), np.int64), np.zeros((2, 3)) + 0.5):
        with pytest.raises(ValueError):
            octree.encode(bad)
    with pytest.raises(ValueError):
        octree.encode(cells, depth=9)  # 999 needs 10 bits
    with pytest.raises(ValueError):
        octree.encode(cells, np.full(len(cells), -1))
    with pytest.raises(ValueError):
        octree.encode(cells, np.zeros(len(cells) - 1, np.int64))


def test_estimate_bits_tracks_the_coded_size():
    rng = np.random.default_rng(4)
    for cells in (CLOUDS["planar"], rng.integers(0, 4096, (3000, 3)), _planar(rng, 3000)):
        actual = 8 * len(octree.encode(cells)[0])
        est = octree.estimate_bits(cells)
        assert 0.5 * actual < est < 2 * actual, (est, actual)
    assert octree.estimate_bits(np.zeros((0, 3), np.int64)) == 0.0


def _expect_clean(buf, n, has_k, python=False):
    """Decoding raises OctreeError or returns n points; 1 for an error, 0 for a decode."""
    try:
        cells, K = octree.decode(buf, n, has_k, python=python)
    except OctreeError:
        return 1
    assert cells.shape == (n, 3)
    assert (cells >= 0).all() and (cells < (1 << octree.MAX_DEPTH)).all()
    assert (K is not None) == has_k
    return 0


@pytest.mark.parametrize("has_k,coder", [(False, 2), (True, 1), (True, 2)])
def test_hostile_streams_raise_cleanly_and_quickly(has_k, coder):
    rng = np.random.default_rng(11)
    cells = np.r_[CLOUDS["planar"], CLOUDS["random"]]
    K = _attrs(cells) if has_k else None
    buf, _ = octree.encode(cells, K, attr_coder=coder)
    n = len(cells)
    t0 = time.perf_counter()
    errors = 0
    for cut in range(0, len(buf), max(1, len(buf) // 60)):
        assert _expect_clean(buf[:cut], n, has_k) == 1
    for _ in range(200):
        b = bytearray(buf)
        i = int(rng.integers(len(b)))
        b[i] ^= 1 << int(rng.integers(8))
        errors += _expect_clean(bytes(b), n, has_k)
    assert errors > 150  # nearly every flip is caught by the count and length checks
    for size in (1, 5, 40, 3000):
        for _ in range(10):
            _expect_clean(rng.integers(0, 256, size, dtype=np.uint8).tobytes(), n, has_k)
    assert _expect_clean(buf + b"\x00", n, has_k) == 1
    for wrong in (n - 1, n + 1, 1, 10**12, (1 << 40) - 1):
        assert _expect_clean(buf, wrong, has_k) == 1
    assert time.perf_counter() - t0 < 30


@pytest.mark.parametrize("coder", [1, 2])
def test_hostile_attribute_streams(coder):
    # a valid geometry followed by a damaged, absurd or random attribute stream: a clean
    # OctreeError or n values within [0, 2^40), from the compiled core and the reference alike
    rng = np.random.default_rng(13)
    cells = CLOUDS["random"][:120]
    K = _intensities(rng, len(cells))["reflectance"]
    buf, _ = octree.encode(cells, K, attr_coder=coder)
    glen, pos = read_varint(buf, 1)
    head, tail = buf[:pos + glen], buf[pos + glen:]
    bodies = [tail[:cut] for cut in range(0, len(tail), max(1, len(tail) // 12))]
    bodies += [b"\xff" * size for size in (1, 8, 64, 600)] + [b"\x00" * size for size in (1, 8, 600)]
    bodies += [rng.integers(0, 256, size, dtype=np.uint8).tobytes() for size in (3, 30, 300, 3000)]
    for _ in range(40):
        b = bytearray(tail)
        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        bodies.append(bytes(b))
    t0 = time.perf_counter()
    for body in bodies:
        for py in (False, True):
            try:
                _, got = octree.decode(head + body, len(cells), True, python=py)
            except OctreeError:
                continue
            assert got.shape == (len(cells),) and (got >= 0).all() and (got < (1 << 40)).all()
    assert _expect_clean(head + tail[:-1], len(cells), True) == 1
    assert time.perf_counter() - t0 < 60


def test_hostile_streams_in_the_reference():
    rng = np.random.default_rng(12)
    cells = CLOUDS["random"][:80]
    buf, _ = octree.encode(cells, _attrs(cells))
    for cut in (0, 1, 2, len(buf) // 2, len(buf) - 1):
        assert _expect_clean(buf[:cut], len(cells), True, python=True) == 1
    for _ in range(20):
        b = bytearray(buf)
        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        _expect_clean(bytes(b), len(cells), True, python=True)
        _expect_clean(rng.integers(0, 256, 64, dtype=np.uint8).tobytes(), len(cells), bool(rng.integers(2)), python=True)


def test_bad_counts_and_headers():
    buf, _ = octree.encode(CLOUDS["random"])
    for n in (-1, 1 << 41):
        with pytest.raises(OctreeError):
            octree.decode(buf, n, False)
    with pytest.raises(OctreeError):
        octree.decode(bytes([22]) + buf[1:], 300, False)
    with pytest.raises(OctreeError):
        octree.decode(b"", 5, False)
    kb, _ = octree.encode(CLOUDS["random"], _attrs(CLOUDS["random"]))
    with pytest.raises(OctreeError):
        octree.decode(kb[:1] + b"\xff\xff\xff\xff\x0f" + kb[2:], 300, True)  # geometry longer than the stream


def test_direct_nodes_of_two_points_decode(monkeypatch):
    # the encoder sends single points directly; the stream also allows pairs, which decode alike
    cells = CLOUDS["isolated pairs"]
    plain, _ = octree.encode(cells, python=True)
    monkeypatch.setattr(octree, "DMAX", 2)
    pairs, order = octree.encode(cells, python=True)
    assert pairs != plain
    for py in (False, True):
        np.testing.assert_array_equal(octree.decode(pairs, len(cells), False, python=py)[0], cells[order])


def test_dense_block_round_trip():
    # below a bit a point: the decoder grows its first guess of the distinct count
    cells = np.stack(np.meshgrid(*[np.arange(64)] * 3, indexing="ij"), -1).reshape(-1, 3)
    cells = np.r_[cells, cells[::4999]]
    buf, order = octree.encode(cells)
    assert 8 * len(buf) < 65536 < len(np.unique(cells, axis=0))
    np.testing.assert_array_equal(octree.decode(buf, len(cells), False)[0], cells[order])


def test_concurrent_calls_agree():
    from concurrent.futures import ThreadPoolExecutor

    cells = CLOUDS["planar"]
    K = _attrs(cells)
    want = octree.encode(cells, K)[0]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda _: octree.encode(cells, K)[0], range(16)))
        dec = list(pool.map(lambda b: octree.decode(b, len(cells), True)[1], got))
    assert all(b == want for b in got)
    assert all(np.array_equal(k, dec[0]) for k in dec)


def test_estimate_bits_compiled_and_numpy_agree(monkeypatch):
    rng = np.random.default_rng(11)
    clouds = list(CLOUDS.values()) + [
        rng.integers(0, 1 << 21, (3000, 3)),  # key pairs above bit 40: binned by numpy beside the core
        rng.integers(0, 1 << 21, (70000, 3)),  # too many such pairs: the numpy path
        np.repeat(rng.integers(0, 1 << 12, (500, 3)), 3, axis=0),
    ]
    fast = [octree.estimate_bits(c) for c in clouds]
    monkeypatch.setattr(octree, "_LIB", None)
    assert fast == [octree.estimate_bits(c) for c in clouds]


def test_encoder_traced_memory_is_the_order_and_the_stream():
    import tracemalloc

    rng = np.random.default_rng(12)
    n = 200_000
    cells = rng.integers(0, 1 << 14, (n, 3))
    K = rng.integers(0, 256, n)
    tracemalloc.start()
    try:
        buf, order = octree.encode(cells, K)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < order.nbytes + 3 * len(buf) + (1 << 20), (peak, order.nbytes, len(buf))


@pytest.mark.parametrize("name", ["random", "duplicates", "planar", "max depth", "line"])
def test_int32_cells_are_coded_as_int64_cells(name):
    cells = CLOUDS[name]
    K = _attrs(cells)
    want = octree.encode(cells, K)
    for py in (False, True):
        got = octree.encode(cells.astype(np.int32), K, python=py)
        assert got[0] == want[0]
        np.testing.assert_array_equal(got[1], want[1])
    assert octree.estimate_bits(cells.astype(np.int32)) == octree.estimate_bits(cells)
