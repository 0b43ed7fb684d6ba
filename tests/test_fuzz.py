"""Random mutations of real `.rec` files: only the project's own error type may escape."""

import random
import struct
import zlib

import numpy as np
import pytest

from reccodec import api
from reccodec import container
from reccodec.container import RecFile
from reccodec.errors import RecError


@pytest.fixture(scope="module", params=["range", "recnet", "points", "points-1", "points-9", "points-octree",
                                        "points-lossless", "points-small",
                                        "points-palette"])
def rec_bytes(request, kitti_points):
    """A frame of each codec, and of the points levels, rest modes, lossless and small streams and
    the intensity palette."""
    pts = kitti_points[::4, :3].copy()
    codec, _, kind = request.param.partition("-")
    kw = {}
    if kind.isdigit():
        kw["level"] = int(kind)
    elif kind == "octree":  # no laser fits a shuffled two-scan merge
        rng = np.random.default_rng(2)
        pts = np.concatenate([pts[::2], pts[1::2] + np.float32(4.0)])[rng.permutation(len(pts))]
    elif kind == "lossless":
        kw["max_error"] = 0
    elif kind == "small":  # a few points, one of them repeated
        pts = np.concatenate([pts[:40], np.repeat(pts[40:41], 8, axis=0)])
    inten = np.linspace(0, 1, len(pts), dtype=np.float32)
    if kind == "palette":  # 100 values on no grid
        inten = np.sqrt(np.arange(len(pts)) % 100 / 100.0).astype(np.float32)
    return api.compress(pts, codec=codec, sensor="kitti-hdl64", intensity=inten if codec == "points" else None, **kw)


def _mutate(b: bytearray, rng: random.Random) -> bytearray:
    kind = rng.random()
    if kind < 0.5:
        for _ in range(rng.randint(1, 6)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif kind < 0.7:
        del b[rng.randrange(len(b)):]
    elif kind < 0.85:
        pos = rng.randrange(len(b))
        b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 32)))
    else:
        a = rng.randrange(len(b))
        del b[a : a + rng.randint(1, 64)]
    return b


def _refresh_crcs(b: bytearray) -> bytes:
    """Recompute both CRCs so the mutation reaches the header parser and the codec."""
    if len(b) < 28:
        return bytes(b)
    hlen, plen = struct.unpack_from("<IQ", b, 8)
    hend = 20 + hlen
    end = hend + 4 + plen
    if end + 4 != len(b):
        return bytes(b)
    struct.pack_into("<I", b, hend, zlib.crc32(bytes(b[:hend])))
    struct.pack_into("<I", b, end, zlib.crc32(bytes(b[:end])))
    return bytes(b)


def _read_all(path):
    with RecFile.open(path) as rf:
        for i in range(len(rf)):
            pts = api.decompress(rf.read_frame(i)).xyz
            assert np.isfinite(pts).all()


def test_file_reader_mutations(rec_bytes, tmp_path):
    rng = random.Random(99)
    p = tmp_path / "m.rec"
    for _ in range(1500):
        p.write_bytes(bytes(_mutate(bytearray(rec_bytes), rng)))
        try:
            _read_all(p)
        except RecError:
            pass


def test_decoder_mutations_behind_valid_crcs(rec_bytes):
    rng = random.Random(7)
    hlen = struct.unpack_from("<I", rec_bytes, 8)[0]
    for _ in range(1500):
        b = bytearray(rec_bytes)
        # mutate header or payload only, keep the lengths, then make the CRCs match again
        lo = 20 if rng.random() < 0.4 else 24 + hlen
        hi = 20 + hlen if lo == 20 else len(b) - 4
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(lo, hi)] = rng.randrange(256)
        try:
            frame, _ = container.unpack_frame(_refresh_crcs(b))
            pts = api.decompress(frame).xyz
            assert np.isfinite(pts).all()
        except RecError:
            pass
