"""Lossless predictive coder for quantized range images (reccodec.predictive)."""

import struct
import zlib

import numpy as np
import pytest
import zstandard

from reccodec.codecs.range import predictive
from reccodec.codecs.varint import read_varint, write_varint
from reccodec.errors import CodecError
from reccodec.codecs.range.predictive import QMAX, decode_image, encode_image
from reccodec.projection import project
from reccodec.sensor import get_sensor

SENSOR = get_sensor("kitti-hdl64")


def _quantize(r: np.ndarray, step: float) -> np.ndarray:
    return np.where(r > 0, np.rint(r / step) + 1, 0).astype(np.int32)


@pytest.fixture(scope="module")
def kitti_range(kitti_points):
    return project(kitti_points[:, :3], SENSOR).range


@pytest.fixture(scope="module")
def kitti_q(kitti_range):
    return _quantize(kitti_range, 0.02)


def _roundtrip(q, level=3):
    data = encode_image(q, level=level)
    out = decode_image(data, q.shape)
    assert out.dtype == np.int32 and out.shape == q.shape
    np.testing.assert_array_equal(out, q)
    return data


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("step", [0.001, 0.005, 0.02, 0.1, 1.0])
def test_fixture_round_trip_at_several_steps(kitti_range, step):
    _roundtrip(_quantize(kitti_range, step))


def test_all_fixture_scans_round_trip():
    from conftest import KITTI_SCANS

    for path in KITTI_SCANS:
        pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        _roundtrip(_quantize(project(pts[:, :3], SENSOR).range, 0.02))


@pytest.mark.parametrize("level", [0, 1, 2, 3, 6, 9])
def test_every_level_round_trips(kitti_q, level):
    _roundtrip(kitti_q, level=level)


@pytest.mark.parametrize(
    "shape",
    [(1, 1), (1, 2), (2, 1), (1, 900), (900, 1), (3, 5), (4, 4), (7, 13), (16, 16), (31, 64), (64, 900), (130, 40)],
)
def test_random_images_round_trip(shape):
    rng = np.random.default_rng(hash(shape) % 2**32)
    for density in (0.0, 0.3, 0.9, 1.0):
        m = rng.random(shape) < density
        smooth = np.cumsum(rng.integers(-3, 4, size=shape), axis=1) + 5000
        noisy = rng.integers(1, 70000, size=shape)
        for vals in (smooth, noisy):
            q = np.where(m, np.clip(vals, 1, QMAX), 0).astype(np.int32)
            _roundtrip(q)


@pytest.mark.parametrize("shape", [(1, 1), (1, 57), (57, 1), (64, 900)])
def test_all_empty_and_all_valid(shape):
    _roundtrip(np.zeros(shape, dtype=np.int32))
    _roundtrip(np.full(shape, 1234, dtype=np.int32))
    _roundtrip(np.full(shape, QMAX, dtype=np.int32))
    _roundtrip(np.ones(shape, dtype=np.int32))


def test_zero_sized_images():
    for shape in [(0, 0), (0, 5), (5, 0)]:
        _roundtrip(np.zeros(shape, dtype=np.int32))


def test_large_values_and_extreme_jumps():
    rng = np.random.default_rng(1)
    for shape in [(64, 900), (9, 33), (1, 100), (100, 1)]:
        q = rng.integers(1, 2**20 + 1, size=shape)
        q[rng.random(shape) < 0.2] = 0
        _roundtrip(q.astype(np.int32))
        # the largest residuals: neighbours alternating between 1 and 2^24, with gaps
        ext = rng.choice(np.array([0, 1, QMAX, QMAX - 1, 2]), size=shape, p=[0.1, 0.4, 0.4, 0.05, 0.05])
        _roundtrip(ext.astype(np.int32))
    checker = np.where((np.add.outer(np.arange(20), np.arange(30)) % 2) == 0, 1, QMAX).astype(np.int32)
    _roundtrip(checker)
    stripes = np.tile(np.array([1, QMAX, 0, QMAX, 1], dtype=np.int32), (40, 12))
    _roundtrip(stripes)


def test_input_dtypes_and_layouts_give_identical_bytes(kitti_q):
    ref = encode_image(kitti_q)
    assert encode_image(kitti_q.astype(np.int64)) == ref
    assert encode_image(kitti_q.astype(np.uint16)) == ref
    assert encode_image(np.asfortranarray(kitti_q)) == ref
    wide = np.zeros((64, 1800), dtype=np.int32)
    wide[:, ::2] = kitti_q
    assert encode_image(wide[:, ::2]) == ref
    b = np.random.default_rng(0).random((10, 20)) < 0.5
    assert decode_image(encode_image(b), b.shape).tolist() == b.astype(np.int32).tolist()


def test_deterministic(kitti_q):
    a = encode_image(kitti_q)
    b = encode_image(kitti_q.copy())
    assert a == b
    assert encode_image(kitti_q, level=6) == encode_image(kitti_q.copy(), level=6)


# --------------------------------------------------------------------------- size
def test_smaller_than_png16_and_column_delta_zstd(kitti_q):
    import imagecodecs  # a test dependency: a missing install must fail, not skip

    ours = len(encode_image(kitti_q))
    png = len(imagecodecs.png_encode(kitti_q.astype(np.uint16), level=9))
    d = np.diff(kitti_q.astype(np.int32), axis=1, prepend=0)
    delta = len(zstandard.ZstdCompressor(level=3).compress(d.astype(np.int32).tobytes()))
    assert ours < png, (ours, png)
    assert ours < delta, (ours, delta)


# --------------------------------------------------------------------------- header and errors
def test_header_is_versioned(kitti_q):
    data = encode_image(kitti_q)
    assert data[:3] == predictive.MAGIC and data[3] == predictive.VERSION
    bad = bytearray(data)
    bad[3] = 99
    with pytest.raises(CodecError, match="version"):
        decode_image(bytes(bad), kitti_q.shape)


def test_wrong_shape_and_bad_arguments(kitti_q):
    data = encode_image(kitti_q)
    for shape in [(64, 899), (65, 900), (900, 64), (1, 1), (-1, 900), ("a", 2), None, (1,)]:
        with pytest.raises(CodecError):
            decode_image(data, shape)
    for junk in [b"", b"RPQ", b"\x00" * 50, "not bytes", None, 12]:
        with pytest.raises(CodecError):
            decode_image(junk, (64, 900))


def test_bad_encoder_input():
    for bad in [
        np.array([[-1, 2]]),
        np.array([[QMAX + 1]]),
        np.zeros((2, 2), dtype=np.float32),
        np.zeros((2, 2, 2), dtype=np.int32),
        np.zeros(5, dtype=np.int32),
    ]:
        with pytest.raises(CodecError):
            encode_image(bad)
    for level in [-1, 10, 2.5, "3", True]:
        with pytest.raises(CodecError):
            encode_image(np.ones((2, 2), dtype=np.int32), level=level)


def _small_blob():
    rng = np.random.default_rng(7)
    q = np.where(rng.random((20, 40)) < 0.8, np.cumsum(rng.integers(-40, 41, (20, 40)), axis=1) + 3000, 0)
    q[3, 5:9] = QMAX  # large residuals, so raw bits and big tokens are present
    q = np.clip(q, 0, QMAX).astype(np.int32)
    return q, encode_image(q)


def _fix_crc(blob: bytearray) -> bytes:
    """Recompute the checksum so a mutation reaches the parser and entropy decoder."""
    pos = 6
    try:
        for _ in range(6):
            _, pos = read_varint(bytes(blob), pos, **predictive._HEAD_VARINT)
    except predictive._Err:
        return bytes(blob)
    if pos + 4 <= len(blob):
        blob[pos : pos + 4] = struct.pack("<I", zlib.crc32(bytes(blob[pos + 4 :])))
    return bytes(blob)


def _decodes_or_codec_error(fn, data, shape):
    try:
        out = fn(data, shape)
    except CodecError:
        return False
    assert isinstance(out, np.ndarray) and out.dtype == np.int32 and out.shape == shape
    return True


def test_every_truncation_raises_codec_error():
    q, data = _small_blob()
    for k in range(len(data)):
        with pytest.raises(CodecError):
            decode_image(data[:k], q.shape)
        with pytest.raises(CodecError):
            predictive._decode(_fix_crc(bytearray(data[:k])), q.shape, verify=False)
    with pytest.raises(CodecError):
        decode_image(data + b"\x00", q.shape)


def test_random_mutations_never_raise_other_errors():
    q, data = _small_blob()
    rng = np.random.default_rng(123)
    decoded_some = 0
    for trial in range(3000):
        blob = bytearray(data)
        kind = trial % 4
        if kind == 0:  # flip bits
            for _ in range(rng.integers(1, 4)):
                i = int(rng.integers(len(blob)))
                blob[i] ^= 1 << int(rng.integers(8))
        elif kind == 1:  # overwrite bytes
            i = int(rng.integers(len(blob)))
            blob[i : i + int(rng.integers(1, 6))] = rng.integers(0, 256, 5, dtype=np.uint8).tobytes()
        elif kind == 2:  # insert or delete
            i = int(rng.integers(len(blob)))
            if rng.random() < 0.5:
                del blob[i : i + int(rng.integers(1, 4))]
            else:
                blob[i:i] = rng.integers(0, 256, int(rng.integers(1, 4)), dtype=np.uint8).tobytes()
        else:  # mutate only the payload after the header
            i = int(rng.integers(min(30, len(blob) - 1), len(blob)))
            blob[i] = int(rng.integers(256))
        assert not _decodes_or_codec_error(decode_image, bytes(blob), q.shape) or bytes(blob) == data
        decoded_some += _decodes_or_codec_error(
            lambda d, s: predictive._decode(d, s, verify=False), _fix_crc(blob), q.shape
        )
    assert decoded_some < 3000  # most mutations are rejected even without the checksum


def test_random_garbage_with_valid_header():
    rng = np.random.default_rng(5)
    shape = (20, 40)
    head = predictive.MAGIC + bytes([predictive.VERSION, 1, 1])
    for trial in range(300):
        vals = [20, 40, int(rng.integers(0, 801)), int(rng.integers(0, 802)), int(rng.integers(1, 80)), 0]
        raw = rng.integers(0, 64, int(rng.integers(5, 200)), dtype=np.uint8).tobytes()
        model = zstandard.ZstdCompressor().compress(raw)
        vals[4] = len(model)
        words = rng.integers(0, 2**32, int(rng.integers(1, 100)), dtype=np.uint64).astype("<u4").tobytes()
        vals[5] = len(words) // 4
        body = rng.integers(0, 256, 4, dtype=np.uint8).tobytes() + model + words
        blob = head + b"".join(write_varint(v) for v in vals) + struct.pack("<I", zlib.crc32(body)) + body
        _decodes_or_codec_error(decode_image, blob, shape)


def test_valid_model_with_random_entropy_stream():
    """A correct header and model section followed by random ANS words reach the pixel decoder."""
    q, data = _small_blob()
    pos = 6
    vals = []
    for _ in range(6):
        v, pos = read_varint(data, pos, **predictive._HEAD_VARINT)
        vals.append(v)
    nmodel = vals[4]
    model = data[pos + 4 : pos + 8 + nmodel]  # values checksum, then the model section
    rng = np.random.default_rng(11)
    decoded = 0
    for trial in range(400):
        nw = int(rng.integers(1, 2 * vals[5] + 2))
        words = rng.integers(1, 2**32, nw, dtype=np.uint64).astype("<u4").tobytes()
        head = bytearray(data[:6])
        for v in vals[:5] + [nw]:
            head += write_varint(v)
        body = model + words
        blob = bytes(head) + struct.pack("<I", zlib.crc32(body)) + body
        decoded += _decodes_or_codec_error(decode_image, blob, q.shape)
    assert decoded < 400
