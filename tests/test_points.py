"""The ``points`` codec: every finite point back once within the Euclidean bound, with intensity."""

from __future__ import annotations

import random
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from reccodec import api, sim
from reccodec.cli import main
from reccodec.codecs.points import PointsCodec, payload
from reccodec.codecs.points.ring import firing_rings
from reccodec.container import RecFile
from reccodec.errors import CodecError, RecError
from reccodec.sensor import LaserTable

ROOT = Path(__file__).resolve().parents[1]
SCAN90 = ROOT / "fixtures" / "kitti00_000090.bin"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def load(path):
    return np.fromfile(path, np.float32).reshape(-1, 4)


def assert_matched(inp, out, e, inten_in=None, inten_out=None):
    """Same count; every output point within e of an input point (with equal intensity), and the reverse."""
    inp = np.asarray(inp, np.float64)
    out = np.asarray(out, np.float64)
    assert len(out) == len(inp)
    if len(inp) == 0:
        return
    d, _ = cKDTree(out).query(inp)
    assert d.max() <= e
    balls = cKDTree(inp).query_ball_point(out, e)
    if inten_in is None:
        assert all(len(b) for b in balls)
    else:
        assert all(np.any(inten_in[b] == v) for b, v in zip(balls, inten_out))
        assert np.array_equal(np.sort(inten_in), np.sort(inten_out))


def roundtrip(xyz, inten=None, **kw):
    data, res = api.compress(xyz, intensity=inten, codec="points", latent=False, return_info=True, **kw)
    cloud = api.decompress(data)
    return cloud, cloud.header, res


# --------------------------------------------------------------------------- KITTI fixture
def test_cli_round_trip_every_point_with_intensity(tmp_path):
    src = tmp_path / "scan.bin"
    shutil.copy(SCAN90, src)
    res = run("compress", src, "--codec", "points", "--no-latent")
    assert res.exit_code == 0, res.stderr
    out = tmp_path / "back.bin"
    res = run("decompress", tmp_path / "scan.rec", "-o", out)
    assert res.exit_code == 0, res.stderr
    a, b = load(src), load(out)
    assert len(a) == len(b) == 120_965
    assert_matched(a[:, :3], b[:, :3], 0.01, a[:, 3], b[:, 3])
    assert np.array_equal(np.sort(a[:, 3]), np.sort(b[:, 3]))  # intensity lossless


@pytest.mark.parametrize("e", [0.002, 0.02])
def test_bound_holds_at_other_errors(e):
    a = load(SCAN90)[::3]
    cloud, header, _ = roundtrip(a[:, :3], a[:, 3], max_error=e, sensor="kitti-hdl64")
    assert header["codec_params"]["max_error"] == e
    assert_matched(a[:, :3], cloud.xyz, e)


def test_spinning_scan_is_ring_coded():
    a = load(SCAN90)
    _, header, _ = roundtrip(a[:, :3], a[:, 3], sensor="kitti-hdl64")
    p = header["codec_params"]
    assert p["ring_coded"] >= 0.99 * len(a)
    assert p["ring_coded"] + p["fallback"] + p["raw"] == len(a)


def test_shuffled_file_round_trips():
    a = load(SCAN90)
    perm = np.random.default_rng(0).permutation(len(a))
    b = a[perm]
    assert firing_rings(b[:, :3]) is None
    cloud, header, _ = roundtrip(b[:, :3], b[:, 3], sensor="auto")
    assert_matched(b[:, :3], cloud.xyz, 0.01, b[:, 3], cloud.intensity)
    assert header["codec_params"]["ring_coded"] > 0.5 * len(b)


def test_merged_two_scan_map_round_trips():
    a, b = load(ROOT / "fixtures" / "kitti00_000000.bin"), load(SCAN90)
    t = 0.3
    R = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    bw = (b[:, :3].astype(np.float64) @ R.T + [12.0, -3.0, 0.4]).astype(np.float32)
    m = np.concatenate([a[:, :3], bw])
    i = np.concatenate([a[:, 3], b[:, 3]])
    cloud, _, _ = roundtrip(m, i, sensor="auto")
    assert_matched(m, cloud.xyz, 0.01, i, cloud.intensity)


def test_deterministic():
    a = load(SCAN90)[::2]
    r1 = api.compress(a[:, :3], intensity=a[:, 3], codec="points", sensor="kitti-hdl64")
    r2 = api.compress(a[:, :3].copy(), intensity=a[:, 3].copy(), codec="points", sensor="kitti-hdl64")
    assert r1 == r2


def test_intensity_options():
    a = load(SCAN90)[::4]
    c8, h8, _ = roundtrip(a[:, :3], a[:, 3], intensity_bits=4)
    levels = np.unique(c8.intensity)
    assert 2 < len(levels) <= 16
    span = a[:, 3].max() - a[:, 3].min()
    assert abs(np.sort(c8.intensity) - np.sort(a[:, 3])).max() <= span / 15 / 2 + 1e-6
    c0, h0, r0 = roundtrip(a[:, :3], a[:, 3], no_intensity=True)
    assert c0.intensity is None and h0["codec_params"]["intensity"] is False
    full = api.compress(a[:, :3], intensity=a[:, 3], codec="points", latent=False)
    assert r0.size < len(full)


@pytest.mark.parametrize("bits", [7, 8, 16])
def test_intensity_bits_keep_a_grid_of_no_more_levels_losslessly(bits):
    a = load(SCAN90)[::4]  # KITTI reflectance: 0.01 steps in [0, 0.99], 100 levels
    c, h, r = roundtrip(a[:, :3], a[:, 3], intensity_bits=bits)
    full = api.compress(a[:, :3], intensity=a[:, 3], codec="points", latent=False)
    assert r.size <= len(full) and "intensity_bits" not in h["codec_params"]
    assert_matched(a[:, :3], c.xyz, 0.01, a[:, 3], c.intensity)
    c6, h6, r6 = roundtrip(a[:, :3], a[:, 3], intensity_bits=6)  # fewer levels than the grid: lossy
    assert h6["codec_params"]["intensity_bits"] == 6 and len(np.unique(c6.intensity)) <= 64


# --------------------------------------------------------------------------- simulated presets
@pytest.fixture(scope="module")
def scene_pose():
    scene = sim.build_scene(1)
    return scene, sim.plan_trajectory(scene.layout, 3, 1).poses[1]


@pytest.mark.parametrize("preset", ["hdl64", "hdl32", "vlp16", "os1-32", "os1-64", "os1-128"])
def test_simulated_presets_round_trip(scene_pose, preset):
    scene, pose = scene_pose
    pts = sim.Simulator(scene, beams=preset, nthreads=1).scan(pose, np.random.default_rng(3))
    pts = pts[::2]  # keeps the firing order; small scans keep the test fast
    cloud, header, _ = roundtrip(pts[:, :3], pts[:, 3], sensor="auto", max_error=0.005)
    assert_matched(pts[:, :3], cloud.xyz, 0.005, pts[:, 3], cloud.intensity)
    assert header["codec_params"]["ring_coded"] >= 0.99 * len(pts)


def test_ring_field_is_used_and_given_back():
    a = load(SCAN90)[::3]
    ring = firing_rings(a[:, :3])
    cloud, header, _ = roundtrip(a[:, :3], a[:, 3], attrs={"ring": ring.astype(np.uint16)}, sensor="kitti-hdl64")
    assert_matched(a[:, :3], cloud.xyz, 0.01)
    got = cloud.attrs["ring"]
    coded = got >= 0
    assert coded.mean() > 0.99
    # a decoded point's ring is the ring of the input point it came from
    _, j = cKDTree(a[:, :3]).query(cloud.xyz[coded])
    assert np.mean(ring[j] == got[coded]) > 0.99


@pytest.mark.parametrize("kind", ["out_of_range", "inconsistent", "fractional"])
def test_bad_ring_field_still_round_trips(kind):
    a = load(SCAN90)[::5]
    n = len(a)
    ring = {"out_of_range": np.full(n, 5000), "inconsistent": np.random.default_rng(1).integers(0, 64, n),
            "fractional": np.linspace(0, 10, n)}[kind]
    cloud, _, _ = roundtrip(a[:, :3], a[:, 3], attrs={"ring": ring}, sensor="kitti-hdl64")
    assert_matched(a[:, :3], cloud.xyz, 0.01, a[:, 3], cloud.intensity)


# --------------------------------------------------------------------------- odd clouds
@pytest.mark.parametrize("case", ["empty", "one", "identical", "duplicates", "far", "tiny", "line"])
def test_odd_clouds(case):
    rng = np.random.default_rng(2)
    a = load(SCAN90)[::50]
    xyz = {
        "empty": np.zeros((0, 3), np.float32),
        "one": np.array([[1.5, -2.0, 0.25]], np.float32),
        "identical": np.tile(np.array([[3.0, 4.0, -1.0]], np.float32), (1000, 1)),
        "duplicates": np.concatenate([a[:, :3], a[:200, :3]]),
        "far": (rng.normal(size=(500, 3)) * 10 + [1e6, -1e6, 5e5]).astype(np.float32),
        "tiny": (rng.normal(size=(300, 3)) * 1e-4).astype(np.float32),
        "line": np.stack([np.linspace(0, 50, 700), np.zeros(700), np.zeros(700)], 1).astype(np.float32),
    }[case]
    inten = rng.integers(0, 256, len(xyz)).astype(np.float32)
    cloud, header, _ = roundtrip(xyz, inten)
    assert_matched(xyz, cloud.xyz, 0.01, inten, cloud.intensity)
    assert header["points"] == len(xyz)


def test_nan_points_are_dropped_and_counted():
    a = load(SCAN90)[::20].copy()
    a[::7, 1] = np.nan
    cloud, header, res = roundtrip(a[:, :3], a[:, 3])
    fin = np.isfinite(a[:, :3]).all(axis=1)
    assert res.stats.nonfinite == int((~fin).sum())
    assert_matched(a[fin, :3], cloud.xyz, 0.01, a[fin, 3], cloud.intensity)


def test_huge_coordinates_mixed_with_a_scan():
    a = load(SCAN90)[::10]
    xyz = a[:, :3].copy()
    xyz[:50] += np.float32(1e6)
    cloud, header, _ = roundtrip(xyz, a[:, 3])
    assert_matched(xyz, cloud.xyz, 0.01, a[:, 3], cloud.intensity)


@pytest.mark.parametrize("bad", ["-1", "1e-7", "nan", "inf", "1e9"])  # 0 is lossless
def test_bad_max_error_is_one_line(tmp_path, bad):
    src = tmp_path / "scan.bin"
    shutil.copy(SCAN90, src)
    res = run("compress", src, "--codec", "points", "--max-error", bad)
    assert res.exit_code != 0
    lines = [l for l in res.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and "max-error" in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "scan.rec").exists()


def test_bad_options_rejected():
    with pytest.raises(CodecError):
        PointsCodec(intensity_bits=0)
    with pytest.raises(CodecError):
        PointsCodec(intensity_bits=17)
    with pytest.raises(CodecError):
        api.compress(np.ones((5, 3), np.float32), codec="range", sensor="kitti-hdl64", intensity_bits=8)


def test_laser_table_travels_as_a_dict():
    t = LaserTable((2.0, 0.0, -2.0), (0.1, 0.1, 0.0), 0.2)
    assert LaserTable.from_dict(t.to_dict()) == t

    class Fitted:
        elevations, offsets, azimuth_step = [1.0, -1.0], None, 0.1

    assert LaserTable.coerce(Fitted()).elevations == (1.0, -1.0)
    with pytest.raises(CodecError):
        LaserTable((95.0,), None, 0.1)


# --------------------------------------------------------------------------- archives
def test_archive_and_merge(tmp_path):
    d = tmp_path / "scans"
    d.mkdir()
    for k, f in enumerate(["kitti00_000000.bin", "kitti00_000090.bin"]):
        load(ROOT / "fixtures" / f)[::4].tofile(d / f"{k:06d}.bin")
    out = tmp_path / "drive.rec"
    res = run("compress", "-r", d, "-o", out, "--codec", "points", "--no-latent", "-q")
    assert res.exit_code == 0, res.stderr
    with RecFile.open(out) as rf:
        assert len(rf) == 2 and rf.read_header(0)["codec"] == "points"
        c = api.decompress(rf.read_frame(1))
    src = load(d / "000001.bin")
    assert_matched(src[:, :3], c.xyz, 0.01, src[:, 3], c.intensity)
    ex = tmp_path / "ex"
    assert run("decompress", out, "-o", ex, "-q").exit_code == 0
    back = load(ex / "000001.bin")
    assert_matched(src[:, :3], back[:, :3], 0.01, src[:, 3], back[:, 3])
    poses = tmp_path / "poses.txt"
    np.savetxt(poses, np.tile(np.eye(4)[:3].reshape(1, 12), (2, 1)))
    mp = tmp_path / "map.npy"
    res = run("decompress", out, "--merge", "-o", mp, "--poses", poses, "--calib", "identity", "-q")
    assert res.exit_code == 0, res.stderr
    assert len(np.load(mp)) == len(src) + len(load(d / "000000.bin"))


# --------------------------------------------------------------------------- fuzz
def _fuzz_blob(kind):
    if kind in ("v1", "v2"):  # released reader vectors: the decoder keeps version 1 and 2 payloads
        with RecFile.open(ROOT / "fixtures" / "golden" / f"points_writer_{kind}.rec") as rf:
            return rf.read_frame(0).payload
    a = load(SCAN90)[::8]
    blob, _ = payload.encode(a[:, :3], a[:, 3], 0.01, LaserTable.coerce(
        {"elevations": list(np.linspace(2, -24, 64)), "azimuth_step": 0.09}), level=kind)
    return blob


@pytest.mark.parametrize("kind", ["v1", "v2", 1, 2, 3, 5, 7, 9])
def test_decoder_fuzz_only_recerror(kind):
    """Truncations, bit flips and insertions (behind a valid checksum too) of every payload
    version and of each level's stream give a clean error or finite points, quickly."""
    blob = _fuzz_blob(kind)
    assert blob[3] == (int(kind[1]) if isinstance(kind, str) else 3)
    if not isinstance(kind, str):
        assert blob[5] == kind
    rng = random.Random(7)
    import struct, zlib

    t0 = time.perf_counter()
    for it in range(300):
        b = bytearray(blob)
        kind = rng.random()
        if kind < 0.6:
            for _ in range(rng.randint(1, 6)):
                b[rng.randrange(len(b) - 4)] = rng.randrange(256)
        elif kind < 0.8:
            del b[rng.randrange(len(b)):]
        else:
            pos = rng.randrange(len(b))
            b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        if len(b) > 8 and rng.random() < 0.8:  # reach the parser behind a valid checksum
            struct.pack_into("<I", b, len(b) - 4, zlib.crc32(bytes(b[:-4])))
        try:
            xyz, inten, _ = payload.decode(bytes(b))
            assert np.isfinite(xyz).all()
        except RecError:
            pass
    assert time.perf_counter() - t0 < 120


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_decoded_files_carry_intensity(tmp_path, suffix):
    from reccodec.formats import read_points

    src = tmp_path / "scan.bin"
    load(SCAN90)[::6].tofile(src)
    assert run("compress", src, "--codec", "points", "--no-latent", "-q").exit_code == 0
    out = tmp_path / f"back{suffix}"
    res = run("decompress", tmp_path / "scan.rec", "-o", out, "-q")
    assert res.exit_code == 0, res.stderr
    a, back = load(src), read_points(out)
    assert back.intensity is not None
    assert_matched(a[:, :3], back.xyz, 0.01, a[:, 3], back.intensity)


def test_non_finite_intensity_is_kept_bit_exact():
    a = load(SCAN90)[::30].copy()
    inten = a[:, 3].copy()
    inten[::9] = np.nan
    inten[1] = np.inf
    cloud, _, _ = roundtrip(a[:, :3], inten)
    assert np.array_equal(np.sort(cloud.intensity.view(np.uint32)), np.sort(inten.view(np.uint32)))
