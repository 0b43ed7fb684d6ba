import numpy as np
import pytest

from reccodec.errors import CodecError
from reccodec.codecs.recnet.pack import pack_latent, unpack_latent


@pytest.fixture
def latent():
    rng = np.random.default_rng(3)
    # smooth along the width, different scale per channel, like an encoder output
    base = np.cumsum(rng.normal(0, 0.3, (256, 64)), axis=1)
    return (base * rng.uniform(0.2, 5.0, (256, 1))).astype(np.float32)


@pytest.mark.parametrize("bits", [16, 8, 6, 4])
def test_round_trip_error_bound(latent, bits):
    params, blob = pack_latent(latent, bits)
    back = unpack_latent(params, blob)
    assert back.shape == latent.shape and back.dtype == np.float32
    if bits == 16:
        assert np.allclose(back, latent, rtol=1e-3, atol=1e-3)
    else:
        levels = 2 ** (bits - 1) - 1
        step = np.abs(latent).max(axis=1, keepdims=True) / levels
        assert np.all(np.abs(back - latent) <= 0.5 * step * 1.01 + 1e-6)


def test_sizes_shrink_with_bits(latent):
    sizes = [len(pack_latent(latent, b)[1]) for b in (16, 8, 6, 4)]
    assert sizes == sorted(sizes, reverse=True)
    assert sizes[1] < latent.size  # 8-bit: under one byte per value after the column deltas


def test_deterministic(latent):
    assert pack_latent(latent, 8) == pack_latent(latent, 8)


def test_zero_channel_and_bad_params(latent):
    z = latent.copy()
    z[5] = 0
    params, blob = pack_latent(z, 8)
    assert np.all(unpack_latent(params, blob)[5] == 0)
    with pytest.raises(CodecError):
        pack_latent(z, 3)
    with pytest.raises(CodecError):
        unpack_latent(dict(params, shape=[256, 65]), blob)
    with pytest.raises(CodecError):
        unpack_latent(dict(params, scale=b"12"), blob)
    with pytest.raises(CodecError):
        unpack_latent(params, blob[:-3])
