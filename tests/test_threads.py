"""Codec calls run numpy's BLAS on one thread (the same sums on every machine, no thread hand-offs)."""

from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from reccodec import api
from reccodec.api import decode, encode

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def _blas_threads():
    return sorted({lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"})


def test_compress_and_decode_pin_blas_to_one_thread_and_restore_it(monkeypatch):
    a = np.fromfile(FIXTURES / "kitti00_000090.bin", np.float32).reshape(-1, 4)[::8]
    seen = []
    get_sensor, frame_codec = encode.get_sensor, decode._decoder

    def spy_sensor(*args, **kw):
        seen.append(("compress", _blas_threads()))
        return get_sensor(*args, **kw)

    def spy_frame(*args, **kw):
        seen.append(("decode", _blas_threads()))
        return frame_codec(*args, **kw)

    monkeypatch.setattr(encode, "get_sensor", spy_sensor)
    monkeypatch.setattr(decode, "_decoder", spy_frame)
    with threadpool_limits(limits=2, user_api="blas"):
        outside = _blas_threads()
        data = api.compress(a[:, :3], intensity=a[:, 3], codec="points")
        cloud = api.decompress(data)
        after = _blas_threads()
    assert len(cloud.xyz) == len(a)
    assert [s for s, _ in seen] == ["compress", "decode"]
    assert all(t == [1] for _, t in seen), seen
    assert after == outside  # the caller's setting comes back
