"""Intensity palette mode: few distinct values off every grid, or sparse on a wide one, lossless."""

import numpy as np
import pytest

from reccodec import api
from reccodec.codecs.points import intensity as inten
from reccodec.container import unpack_frame
from reccodec.errors import RecError

SCAN = np.fromfile("fixtures/kitti00_000090.bin", np.float32).reshape(-1, 4)[::3]


def _mode(it):
    return inten.to_ints(np.asarray(it, np.float32))[0]


def _lut(k):
    return np.sqrt(np.arange(101) / 100.0).astype(np.float32)[np.round(k * 100).astype(int)]


def _exact(it, level=5):
    data = api.compress(SCAN[:, :3].copy(), intensity=it, codec="points", max_error=0.01, latent=False, level=level)
    back = api.decompress(data)
    assert np.array_equal(np.sort(back.intensity.view(np.uint32)), np.sort(it.view(np.uint32)))
    return len(data)


def test_modes():
    k = SCAN[:, 3]
    assert _mode(k) == inten.GRID  # KITTI's 0.01 steps stay a grid
    assert _mode(_lut(k)) == inten.PALETTE  # 101 values off every grid
    assert _mode(np.round(k * 65535)) == inten.PALETTE  # 101 values on a 65535-step grid
    assert _mode(np.random.default_rng(0).integers(0, 65536, len(k))) == inten.GRID  # a dense wide grid
    assert _mode(np.random.default_rng(0).random(len(k))) == inten.FLOAT  # too many values


@pytest.mark.parametrize("level", [1, 5, 9])
def test_palette_is_lossless_and_costs_what_the_grid_costs(level):
    k = SCAN[:, 3].copy()
    grid = _exact(k, level)
    assert _exact(_lut(k), level) < grid * 1.01
    assert _exact(np.round(k * 65535).astype(np.float32), level) < grid * 1.01
    odd = _lut(k)
    odd[::40] = np.nan  # NaN and infinity among the values: their bit patterns in the palette
    odd[1::40] = -np.inf
    odd[2::40] = -0.0
    assert _exact(odd, level) < grid * 1.1


def test_palette_round_trip_of_the_pack():
    u = inten._sortable(np.array([-np.inf, -1.5, -0.0, 0.0, 1e-40, 2.5, np.nan], np.float32))
    u = np.unique(u)
    vals, pos = inten.unpack_palette(inten.pack_palette(u), 0, 100, ValueError)
    assert np.array_equal(inten._sortable(vals), u)


@pytest.mark.parametrize("blob", [b"\x00", b"\x05\x00\x00", b"\x03\xfe\xff\xff\xff\x1f\x00\x00",
                                  b"\x02\x00\xff\xff\xff\xff\x7f",
                                  b"\x02" + b"\xff" * 9 + b"\x01\x00"])  # a first ordinal of 2^63
def test_bad_palettes_are_errors(blob):
    with pytest.raises(ValueError):
        inten.unpack_palette(blob, 0, 4, ValueError)


def test_index_outside_the_palette_is_an_error():
    with pytest.raises(RecError):
        inten.from_ints(inten.PALETTE, 1.0, 0.0, np.array([0, 3]), np.zeros(3, np.float32))


def test_palette_frame_header():
    it = _lut(SCAN[:, 3])
    data = api.compress(SCAN[:, :3].copy(), intensity=it, codec="points", max_error=0.01, latent=False)
    assert unpack_frame(data)[0].header["codec_params"]["intensity"] is True
