"""Lossless points coding: bit-exact round trips, the pure-Python reference's bytes, hostile input."""

import time

import numpy as np
import pytest
import zstandard

from reccodec import sim
from reccodec.codecs.points import lossless
from reccodec.codecs.points.lossless import LosslessError


def bits(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(f"u{a.dtype.itemsize}") if a.dtype.itemsize in (1, 2, 4, 8) else a.view(np.uint8)


def assert_exact(xyz, fields, buf, python=False):
    x2, f2 = lossless.decode(buf, python=python)
    assert x2.dtype == np.float32 and x2.shape == xyz.shape
    assert np.array_equal(bits(x2), bits(xyz))
    assert set(f2) == set(fields or {})
    for name, a in (fields or {}).items():
        a = np.asarray(a)
        assert f2[name].dtype == a.dtype and f2[name].shape == a.shape, name
        assert np.array_equal(bits(f2[name]), bits(a)), name


def roundtrip(xyz, fields=None, python=False):
    buf = lossless.encode(xyz, fields, python=python)
    assert_exact(xyz, fields, buf, python)
    return buf


@pytest.fixture(scope="module")
def kitti(kitti_points):
    return np.ascontiguousarray(kitti_points[:, :3]), np.ascontiguousarray(kitti_points[:, 3])


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("siml")
    sim.write_sequence(str(out), 1, seed=7, sensor="os1-64")
    a = np.fromfile(out / "sequences" / "00" / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    return np.ascontiguousarray(a[:, :3]), np.ascontiguousarray(a[:, 3])


def test_compiled_core_is_built():
    assert lossless.compiled()


def test_kitti_exact_and_small(kitti):
    xyz, inten = kitti
    buf = roundtrip(xyz, {"intensity": inten})
    raw = np.column_stack([xyz, inten]).tobytes()
    assert len(buf) <= 0.8 * len(zstandard.ZstdCompressor(level=19).compress(raw))


def test_kitti_order_kept(kitti):
    xyz, _ = kitti
    x2, _ = lossless.decode(lossless.encode(xyz[:5000]))
    assert np.array_equal(bits(x2), bits(xyz[:5000]))  # the same rows in the same places


def test_simulated_exact_and_small(simulated):
    xyz, inten = simulated
    buf = roundtrip(xyz, {"intensity": inten})
    raw = np.column_stack([xyz, inten]).tobytes()
    assert len(buf) <= 0.8 * len(zstandard.ZstdCompressor(level=19).compress(raw))


def test_shuffled_kitti_not_worse_than_zstd(kitti):
    xyz, inten = kitti
    perm = np.random.default_rng(3).permutation(len(xyz))[:30000]
    x, i = xyz[perm], inten[perm]
    buf = roundtrip(x, {"intensity": i})
    assert len(buf) <= 1.02 * len(zstandard.ZstdCompressor(level=19).compress(np.column_stack([x, i]).tobytes()))


def test_random_bits_not_worse_than_zstd():
    rng = np.random.default_rng(1)
    xyz = rng.integers(0, 1 << 32, size=(20000, 3), dtype=np.uint64).astype(np.uint32).view(np.float32)
    buf = roundtrip(xyz, {"t": rng.normal(size=20000)})
    assert len(buf) <= xyz.nbytes + 20000 * 8 + 200


def test_random_floats_not_worse_than_zstd():
    rng = np.random.default_rng(2)
    xyz = rng.normal(scale=30, size=(20000, 3)).astype(np.float32)
    buf = roundtrip(xyz)
    assert len(buf) <= 1.02 * len(zstandard.ZstdCompressor(level=19).compress(xyz.tobytes()))


def special_values():
    sp = np.array([0x7FC00000, 0x7FC00001, 0xFFC12345, 0x7F800001, 0x7FBFFFFF, 0x7F800000, 0xFF800000,
                   0x80000000, 0x00000000, 0x00000001, 0x807FFFFF, 0x00400000, 0x7F7FFFFF, 0xFF7FFFFF,
                   0x00800000, 0x3F800000], np.uint32)
    return np.stack([sp, np.roll(sp, 5), np.roll(sp, 11)], axis=1).view(np.float32)


def test_special_values_exact():
    xyz = special_values()
    f64 = np.array([np.nan, -0.0, np.inf, -np.inf, 5e-324, 1.0, -1.0, 2.0**1023] * 2)
    f64.view(np.uint64)[0] = 0x7FF0000000000ABC  # a signalling NaN with a payload
    roundtrip(xyz, {"f64": f64, "f16": np.arange(16, dtype=np.float16) - np.float16(7.5)})
    roundtrip(xyz, python=True)
    big = np.tile(xyz, (500, 1))
    roundtrip(big, {"i": big[:, 0].copy()})


def test_runs_of_nan_and_inf_points_are_cheap(kitti):
    xyz = kitti[0][:20000].copy()
    plain = len(lossless.encode(xyz))
    xyz[3000:13000] = np.nan
    xyz[15000:15500] = -np.inf
    xyz[::101, 1] = np.float32(np.nan)
    buf = roundtrip(xyz)
    assert len(buf) < 0.75 * plain
    assert lossless.encode(xyz[2900:3300]) == lossless.encode(xyz[2900:3300], python=True)


def test_big_endian_xyz():
    xyz = organised(8, 64).astype(">f4")
    x2, _ = lossless.decode(lossless.encode(xyz))
    assert x2.dtype == np.float32 and np.array_equal(x2, xyz.astype(np.float32))


def test_empty_and_one_point():
    for n in (0, 1, 2):
        xyz = np.arange(3 * n, dtype=np.float32).reshape(n, 3) - 1.5
        roundtrip(xyz, {"ring": np.arange(n, dtype=np.uint16), "t": np.linspace(0, 1, n)})
        roundtrip(xyz, python=True)


def test_fields_of_many_dtypes(kitti):
    xyz, inten = kitti
    n = 4000
    rng = np.random.default_rng(4)
    fields = {
        "intensity": inten[:n], "ring": (np.arange(n) % 64).astype(np.uint16),
        "time": np.cumsum(rng.uniform(1e-6, 2e-6, n)) + 1.7e9, "flag": rng.integers(0, 2, n).astype(bool),
        "i8": rng.integers(-128, 128, n).astype(np.int8), "u64": rng.integers(0, 2**64 - 1, n, dtype=np.uint64),
        "i64": rng.integers(-2**63, 2**63 - 1, n, dtype=np.int64), "be": (np.arange(n) * 3).astype(">i4"),
        "c64": (rng.normal(size=n) + 1j * rng.normal(size=n)).astype(np.complex64),
        "normals": rng.normal(size=(n, 3)).astype(np.float32), "stamp": np.arange(n).astype("datetime64[ns]"),
        "f16": rng.normal(size=n).astype(np.float16), "lbl": np.full(n, 7, np.int32),
    }
    buf = roundtrip(xyz[:n], fields)
    assert len(buf) < xyz[:n].nbytes + sum(np.asarray(a).nbytes for a in fields.values())


def organised(lasers: int, cols: int, seed: int = 8) -> np.ndarray:
    """A synthetic organised scan, column by column (each column all lasers at one azimuth)."""
    rng = np.random.default_rng(seed)
    az = np.linspace(0, 2 * np.pi, cols, endpoint=False)[:, None]
    el = np.radians(np.linspace(-15, 15, lasers))[None, :]
    r = 8 + 3 * np.sin(3 * az) + 0.5 * np.cos(5 * el) + rng.normal(scale=0.01, size=(cols, lasers))
    p = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=-1)
    return p.reshape(-1, 3).astype(np.float32)


def test_column_by_column_files_use_the_laser_lag():
    xyz = organised(32, 512)
    assert lossless.lag(xyz) == 32
    buf = roundtrip(xyz)
    one = lossless.xyz_encode(xyz, 1, *lossless.rotation(xyz, 1))
    assert len(buf) < 0.9 * len(one)
    ring_by_ring = np.ascontiguousarray(xyz.reshape(512, 32, 3).transpose(1, 0, 2)).reshape(-1, 3)
    assert lossless.lag(ring_by_ring) == 1


def test_grid_intensity_is_cheap(kitti):
    xyz, inten = kitti
    a = lossless.encode(xyz[:20000])
    b = lossless.encode(xyz[:20000], {"intensity": inten[:20000]})
    assert (len(b) - len(a)) * 8 / 20000 < 6  # bits a point for KITTI's 0.01 reflectance grid


@pytest.mark.parametrize("n", [1, 37, 400])
def test_python_reference_gives_the_same_bytes(kitti, n):
    xyz, inten = kitti
    fields = {"intensity": inten[:n], "ring": (np.arange(n) // 7).astype(np.uint8), "t": np.arange(n) * 1e-5}
    c = lossless.encode(xyz[:n], fields)
    p = lossless.encode(xyz[:n], fields, python=True)
    assert c == p
    assert_exact(xyz[:n], fields, c, python=True)


def test_reference_core_streams_agree():
    rng = np.random.default_rng(5)
    xyz = np.cumsum(rng.normal(size=(300, 3)), axis=0).astype(np.float32) * 7
    for K in (1, 3):
        C, S = lossless.rotation(xyz, K)
        b = lossless.xyz_encode(xyz, K, C, S)
        assert b == lossless.xyz_encode(xyz, K, C, S, python=True)
        assert np.array_equal(bits(lossless.xyz_decode(b, len(xyz), K, C, S)), bits(xyz))
    s = rng.integers(-2**63, 2**63 - 1, 300, dtype=np.int64)
    for w, pred in ((64, 0), (64, 1), (64, 2), (16, 2), (8, 1)):
        v = ((s << (64 - w)) >> (64 - w)).astype(np.int64)
        b = lossless.ints_encode(v, w, pred)
        assert b == lossless.ints_encode(v, w, pred, python=True)
        assert np.array_equal(lossless.ints_decode(b, len(v), w, pred), v)


def test_bad_arguments():
    with pytest.raises(ValueError):
        lossless.encode(np.zeros((4, 3), np.float64))
    with pytest.raises(ValueError):
        lossless.encode(np.zeros((4, 2), np.float32))
    with pytest.raises(ValueError):
        lossless.encode(np.zeros((4, 3), np.float32), {"x": np.zeros(5)})
    with pytest.raises(ValueError):
        lossless.encode(np.zeros((4, 3), np.float32), {"x": np.array(["a"] * 4)})


def decode_or_error(buf, body=False):
    """Whether ``buf`` decodes; only LosslessError may stop it."""
    try:
        (lossless.decode_body if body else lossless.decode)(buf)
    except LosslessError:
        return False
    return True


def sample_stream(kitti, n=2000):
    xyz, inten = kitti
    rng = np.random.default_rng(9)
    fields = {"intensity": inten[:n], "ring": np.arange(n, dtype=np.uint16), "t": np.arange(n) * 1e-5,
              "c": (rng.normal(size=n) + 1j).astype(np.complex64), "flag": rng.integers(0, 2, n).astype(bool)}
    return lossless.encode(xyz[:n], fields)


def test_damage_is_caught_by_the_checksum(kitti):
    buf = sample_stream(kitti)
    rng = np.random.default_rng(6)
    for cut in [0, 1, 3, 4, 5, 6, 8, 12, 20, len(buf) - 1] + sorted(rng.integers(0, len(buf), 40).tolist()):
        assert not decode_or_error(buf[:cut])
    for _ in range(200):
        b = bytearray(buf)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
        assert not decode_or_error(bytes(b))
    assert not decode_or_error(buf + b"\x00")
    assert not decode_or_error(b"RCLX" + buf[4:])


def test_fuzzed_bodies_give_clean_errors_fast(kitti):
    body = sample_stream(kitti)[:-4]
    assert decode_or_error(body, body=True)
    rng = np.random.default_rng(7)
    t0 = time.perf_counter()
    decoded = 0
    for it in range(600):
        b = bytearray(body)
        op = it % 4
        if op == 0:
            b = b[: int(rng.integers(0, len(b)))]
        elif op == 1:
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
        elif op == 2:
            k = int(rng.integers(0, len(b)))
            b[k:k + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        else:
            b[int(rng.integers(5, 40))] = int(rng.integers(0, 256))  # the header and the first columns
        decoded += decode_or_error(bytes(b), body=True)
    assert decoded < 250  # most damage is caught even without the checksum (about 1 in 4 decodes)
    garbage = 0
    for _ in range(200):
        g = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        assert not decode_or_error(g)
        garbage += decode_or_error(lossless.MAGIC + bytes([lossless.VERSION]) + g, body=True)
    assert garbage < 10
    assert time.perf_counter() - t0 < 30


def test_hostile_counts_are_rejected_fast():
    head = lossless.MAGIC + bytes([lossless.VERSION])
    t0 = time.perf_counter()
    for body in (b"\xff\xff\xff\xff\x0f\x00\x00", b"\x80\x80\x80\x80\x80\x80\x80\x80\x80\x80\x01",
                 b"\x10\x01\x00" + b"\x00" * 20, b"\x02\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00",
                 b"\xff\xff\x07\x00\x00\x01\x00\x00\x00" + b"\x00" * 12):
        with pytest.raises(LosslessError):
            lossless.decode_body(head + body)
    good = lossless.encode(np.zeros((3, 3), np.float32), {"f": np.zeros(3)})[:-4]
    lossless.decode_body(good)
    with pytest.raises(LosslessError):
        lossless.decode_body(good + b"\x00")
    assert time.perf_counter() - t0 < 5
