"""The points codec's small stream: single points, a few points, many copies of one point."""

import numpy as np
import pytest

from reccodec import api
from reccodec.codecs.points import small
from reccodec.container import unpack_frame
from reccodec.errors import RecError

E = 0.01


def _frame(xyz, inten=None, **kw):
    kw.setdefault("latent", False)
    data = api.compress(np.asarray(xyz, np.float32), intensity=None if inten is None else np.asarray(inten, np.float32),
                        codec="points", max_error=E, **kw)
    return data, unpack_frame(data)[0].header


def _matched(src, src_i, out, out_i):
    """Every source point has its own decoded point within E, with the same intensity bits:
    decoded points go to their nearest distinct source point, and each distinct point gets
    back its copies' intensities."""
    assert len(out) == len(src)
    if not len(src):
        return
    uniq, inv = np.unique(src, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    d = np.sqrt(((out[:, None, :].astype(np.float64) - uniq[None].astype(np.float64)) ** 2).sum(axis=2))
    near = d.argmin(axis=1)
    assert d[np.arange(len(out)), near].max() <= E
    assert np.array_equal(np.bincount(near, minlength=len(uniq)), np.bincount(inv, minlength=len(uniq)))
    if src_i is not None:
        for u in range(len(uniq)):
            a = np.sort(src_i[inv == u].view(np.uint32))
            assert np.array_equal(a, np.sort(out_i[near == u].view(np.uint32))), u


@pytest.mark.parametrize("case", ["single", "equal", "equal_varying", "few", "empty"])
def test_small_frames_round_trip(case):
    rng = np.random.default_rng(3)
    if case == "single":
        xyz, it = [[1.5, -2.25, 0.75]], [0.5]
    elif case == "equal":
        xyz, it = np.tile([[3.0, 4.0, -1.0]], (10_000, 1)), np.full(10_000, 0.25)
    elif case == "equal_varying":
        xyz, it = np.tile([[3.0, 4.0, -1.0]], (300, 1)), rng.random(300)
    elif case == "few":
        xyz = np.concatenate([rng.normal(0, 20, (40, 3)), np.tile([[1.0, 2.0, 3.0]], (5, 1))])
        it = rng.integers(0, 255, 45)
    else:
        xyz, it = np.zeros((0, 3)), np.zeros(0)
    xyz, it = np.asarray(xyz, np.float32), np.asarray(it, np.float32)
    data, h = _frame(xyz, it)
    assert h["codec_params"]["small"] is True and "stats" not in h
    assert data == _frame(xyz, it)[0]  # deterministic
    back = api.decompress(data)
    _matched(xyz, it, back.xyz, back.intensity)


def test_small_beats_the_general_payload_on_degenerate_clouds():
    one, h1 = _frame([[1.5, -2.25, 0.75]], [0.5])
    many, h2 = _frame(np.tile([[3.0, 4.0, -1.0]], (10_000, 1)), np.full(10_000, 0.25))
    assert len(one) < 200 and len(many) < 210  # a DracoPy frame of one point: about 180 bytes


def test_general_payload_where_it_is_smaller():
    """A few hundred points of a real scan: the general payload, with its stats."""
    pts = np.fromfile("fixtures/kitti00_000000.bin", np.float32).reshape(-1, 4)[::500]
    data, h = _frame(pts[:, :3], pts[:, 3])
    assert "small" not in h["codec_params"] and "stats" in h
    assert small.encode(pts[:, :3], pts[:, 3], E) is not None  # a candidate, but larger


def test_far_points_fall_back():
    """Cells whose float32 centre misses the bound (near 1e5 m, float32 steps of 7.8 mm on each
    axis) leave the small stream; the general payload keeps those points."""
    xyz = np.random.default_rng(0).uniform(70_000, 130_000, (50, 3)).astype(np.float32)
    assert small.encode(xyz, None, E) is None
    data, h = _frame(xyz)
    assert "small" not in h["codec_params"]
    _matched(xyz, None, api.decompress(data).xyz, None)
    far = np.array([[3.1e6, 1.0, 2.0], [0.0, -5e6, 0.0]], np.float32)  # float32 steps far above s: exact there
    back = small.decode(small.encode(far, None, E))[0]
    _matched(far, None, back, None)
    assert sorted(back[:, 0]) == [0.0, 3.1e6] and sorted(back[:, 1])[0] == -5e6


def test_nonfinite_points_keep_stats():
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0]], np.float32)
    data, h = _frame(xyz)
    assert h["codec_params"]["small"] is True and h["stats"]["nonfinite"] == 1 and h["points"] == 2
    assert len(api.decompress(data)) == 1


def test_intensity_bit_patterns_and_no_intensity():
    it = np.array([0.0, -0.0, np.nan, np.inf, 1e-40], np.float32)
    xyz = np.arange(15, dtype=np.float32).reshape(5, 3)
    back = api.decompress(_frame(xyz, it)[0])
    _matched(xyz, it, back.xyz, back.intensity)
    data, h = _frame(xyz)
    assert h["codec_params"]["intensity"] is False and api.decompress(data).intensity is None


def _stream(n=4, dup=False, inten="vary"):
    xyz = np.array([[0.5 * i, -1.0, 2.0] for i in range(n)], np.float32)
    if dup:
        xyz = np.concatenate([xyz, xyz[:1], xyz[:1]])
    it = None if inten is None else (np.full(len(xyz), 7.0, np.float32) if inten == "const"
                                     else np.arange(len(xyz), dtype=np.float32))
    return small.encode(xyz, it, E)


@pytest.mark.parametrize("kw", [{}, {"dup": True}, {"dup": True, "inten": "const"}, {"inten": None}])
def test_damaged_small_streams_give_clean_errors(kw):
    good = _stream(**kw)
    small.decode(good)
    for cut in range(len(good)):
        with pytest.raises(small.SmallError):
            small.decode(good[:cut])
    with pytest.raises(small.SmallError):
        small.decode(good + b"\x00")
    rng = np.random.default_rng(0)
    for _ in range(300):
        b = bytearray(good)
        b[rng.integers(len(b))] ^= 1 << int(rng.integers(8))
        try:
            xyz, it = small.decode(bytes(b))
        except small.SmallError:
            continue
        assert xyz.dtype == np.float32 and xyz.shape[1] == 3 and len(xyz) <= small.MAX_POINTS


def test_reserved_flags_and_absurd_counts():
    good = bytearray(_stream(dup=True))
    for bit in range(3, 8):
        b = bytearray(good)
        b[3] |= 1 << bit
        with pytest.raises(small.SmallError, match="reserved"):
            small.decode(bytes(b))
    with pytest.raises(small.SmallError):  # a constant intensity without intensity
        small.decode(b"RPS\x04\x00" + b"\x00" * 4)
    for n in (1 << 26 + 1, 1 << 40):  # points beyond the limit
        with pytest.raises(small.SmallError):
            small.decode(b"RPS\x00" + small.write_varint(n) + b"\x00" * 8)
    with pytest.raises(small.SmallError, match="cells"):  # more cells than a small stream holds
        small.decode(b"RPS\x00" + small.write_varint(300) + b"\x00" * 2000)
    with pytest.raises(small.SmallError, match="add up"):  # counts that miss the point count
        small.decode(b"RPS\x02\x05\x01" + np.float32(0.01).tobytes() + b"\x00\x00\x00\x00")
    with pytest.raises(small.SmallError, match="float32"):
        small.decode(b"RPS\x00\x01" + np.float32(1e30).tobytes() + small.write_varints([1 << 40, 0, 0]))
    with pytest.raises(small.SmallError, match="step"):
        small.decode(b"RPS\x00\x01" + np.float32(-1).tobytes() + b"\x00\x00\x00")


def test_damaged_small_frame_is_a_clean_error_through_the_api():
    data, h = _frame([[1.0, 2.0, 3.0]], [1.0])
    with pytest.raises(RecError):
        api.decompress(data[:-9] + bytes([data[-9] ^ 0x10]) + data[-8:])


def test_kept_points_of_a_small_frame():
    from reccodec.container.archive import entry_for, kept_points

    _, h = _frame(np.tile([[3.0, 4.0, -1.0]], (50, 1)))
    assert "stats" not in h and kept_points(h) == 50 and entry_for(h, 100, 200)["kept"] == 50
    pts = np.fromfile("fixtures/kitti00_000000.bin", np.float32).reshape(-1, 4)[::500]
    _, g = _frame(pts[:, :3], pts[:, 3])
    assert kept_points(g) == g["stats"]["kept"] == g["points"]
    assert kept_points({"codec": "range", "points": 3}) is None


def test_ring_coded_clouds_keep_the_general_payload_and_their_rings():
    """A small spinning scan (a few hundred points with a ring field) keeps its rings: the small
    stream carries none."""
    pts = np.fromfile("fixtures/kitti00_000000.bin", np.float32).reshape(-1, 4)[::600]
    from reccodec.cloud import Cloud

    ring = np.arange(len(pts)) * 64 // len(pts)
    data = api.compress(Cloud(pts[:, :3], pts[:, 3], {"ring": ring.astype(np.int16)}), codec="points",
                        max_error=E, latent=False)
    h = unpack_frame(data)[0].header
    assert "small" not in h["codec_params"] and h["codec_params"]["ring_coded"] > 0
    assert "ring" in api.decompress(data).attrs
