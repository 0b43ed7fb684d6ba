"""The numpy engine's phase-gathered convolutions equal the direct strided ones, bit for bit."""

import numpy as np
import pytest

from reccodec.codecs.recnet.engine import _conv, _conv_t, _prelu


def _ref_conv(x, w, b, stride):
    cout, cin, kh, kw = w.shape
    win = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(1, 2))[:, :: stride[0], :: stride[1]]
    ho, wo = win.shape[1], win.shape[2]
    cols = np.ascontiguousarray(win.transpose(0, 3, 4, 1, 2)).reshape(cin * kh * kw, ho * wo)
    return (w.reshape(cout, -1) @ cols + b[:, None]).reshape(cout, ho, wo)


def _ref_conv_t(x, w, b, stride, out_pad):
    cin, cout, kh, kw = w.shape
    _, h, wd = x.shape
    sh, sw = stride
    ho, wo = (h - 1) * sh + kh + out_pad[0], (wd - 1) * sw + kw + out_pad[1]
    cols = (w.reshape(cin, -1).T @ x.reshape(cin, -1)).reshape(cout, kh, kw, h, wd)
    y = np.zeros((cout, ho, wo), dtype=np.float32)
    for i in range(kh):
        for j in range(kw):
            y[:, i : i + sh * (h - 1) + 1 : sh, j : j + sw * (wd - 1) + 1 : sw] += cols[:, i, j]
    return y + b[:, None, None]


CASES = [((2, 2), (5, 15), 1, 16, (33, 71)), ((2, 1), (2, 13), 32, 32, (7, 40)), ((1, 1), (1, 5), 8, 4, (1, 30)),
         ((3, 2), (3, 4), 3, 5, (11, 17))]


@pytest.mark.parametrize("stride,kernel,cin,cout,hw", CASES)
def test_conv_and_conv_t_bit_identical(stride, kernel, cin, cout, hw):
    rng = np.random.default_rng(sum(hw))
    x = rng.normal(size=(cin, *hw)).astype(np.float32)
    w = rng.normal(size=(cout, cin, *kernel)).astype(np.float32)
    b = rng.normal(size=cout).astype(np.float32)
    y = _conv(x, w, b, stride)
    assert y.shape == _ref_conv(x, w, b, stride).shape and np.array_equal(y, _ref_conv(x, w, b, stride))
    wt = rng.normal(size=(cout, cin, *kernel)).astype(np.float32)  # ConvTranspose2d: (in, out, kh, kw)
    bt = rng.normal(size=cin).astype(np.float32)
    for pad in ((0, 0), (stride[0] - 1, stride[1] - 1)):
        got = _conv_t(y, wt, bt, stride, pad)
        assert np.array_equal(got, _ref_conv_t(y, wt, bt, stride, pad))
        assert got.shape[1:] == ((y.shape[1] - 1) * stride[0] + kernel[0] + pad[0], (y.shape[2] - 1) * stride[1] + kernel[1] + pad[1])


def test_prelu_in_place_matches_where():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 3, 7)).astype(np.float32)
    a = rng.uniform(0, 0.5, size=(4, 1, 1)).astype(np.float32)
    want = np.where(x >= 0, x, x * a)
    assert np.array_equal(_prelu(x.copy(), a), want)
