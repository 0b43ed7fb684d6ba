"""Golden vectors pin the `.rec` v1 byte layout (docs/FORMAT.md).

Regenerate after a deliberate format change with ``pytest tests/test_golden.py --regen-golden``.
"""

import hashlib
import io
import json

import numpy as np
import pytest

from reccodec import api
from reccodec import container
from reccodec.container import RecFile
from reccodec.search.place import place_code, unpack_place

from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
GOLDEN = FIXTURES / "golden"
KITTI_SCANS = sorted(FIXTURES.glob("kitti00_*.bin"))

SENSOR = {"name": "kitti-hdl64", "fov_up": 3.0, "fov_down": -25.0, "height": 64, "width": 900}


def _container_frame() -> bytes:
    header = {"codec": "golden-test", "sensor": SENSOR, "points": 2, "meta": {"timestamp": 12.25, "frame": 7}}
    return container.pack_frame(header, b"reccodec golden payload\x00\x01\x02")


def _archive() -> bytes:
    buf = io.BytesIO()
    w = container.ArchiveWriter(buf, meta={"sequence": "golden"})
    for i in range(2):
        hdr = {"codec": "golden-test", "sensor": SENSOR, "points": i, "meta": {"frame": i}}
        w.add(hdr, bytes([i]) * (5 + i), {"timestamp": 0.1 * i})
    w.close()
    return buf.getvalue()


def _small_cloud() -> np.ndarray:
    pts = np.fromfile(KITTI_SCANS[0], np.float32).reshape(-1, 4)
    return pts[::40, :3].copy()


def _range_frame() -> bytes:
    src = {"format": "bin", "name": "kitti00_000000.bin", "suffix": ".bin", "intensity": True}
    return api.compress(_small_cloud(), codec="range", sensor="kitti-hdl64", max_error=0.01, source=src, latent=False)


def _laser_sensor():
    from reccodec.sensor import LaserTable, Sensor

    table = LaserTable((2.0, 0.5, -1.0, -3.0, -6.0, -10.0, -15.0, -22.0), (0.2, 0.2, 0.2, 0.1, 0.1, 0.05, 0.0, 0.0),
                       0.4, (0.5, -1.0))
    top, bottom = table.edges
    return Sensor("auto", top, bottom, len(table), 900, lasers=table, laser_rows=True)


def _range_lasers_frame() -> bytes:
    """A fitted sensor (one row per laser, offsets, tilt): the sensor map's optional keys."""
    return api.compress(_small_cloud(), codec="range", sensor=_laser_sensor(), max_error=0.01, latent=False)


def _points_frame() -> bytes:
    pts = np.fromfile(KITTI_SCANS[0], np.float32).reshape(-1, 4)[::40]
    # points no laser takes (fallback grid) and far ones only float32 holds (raw), after the scan
    extra = np.array([[5.0 + 0.1 * i, -2.0, 20.0 + 0.05 * i, 0.5] for i in range(8)]
                     + [[1e6, 2e6, 3.0, 0.25], [-1e6, 5.0, 7.0, 0.75]], np.float32)
    pts = np.concatenate([pts, extra])
    src = {"format": "bin", "name": "kitti00_000000.bin", "suffix": ".bin", "intensity": True}
    return api.compress(pts[:, :3].copy(), intensity=pts[:, 3].copy(), codec="points", sensor="kitti-hdl64",
                        max_error=0.01, source=src, latent=False)


def _points_far_frame() -> bytes:
    """The same cloud and points near 1e5 m: far points whose float32 values the fallback grid
    gives back exactly are grid points; those it misses by float32 rounding (1e5 m) stay raw."""
    pts = np.fromfile(KITTI_SCANS[0], np.float32).reshape(-1, 4)[::40]
    extra = np.array([[5.0 + 0.1 * i, -2.0, 20.0 + 0.05 * i, 0.5] for i in range(8)]
                     + [[1e6, 2e6, 3.0, 0.25], [-1e6, 5.0, 7.0, 0.75]], np.float32)
    near = np.random.default_rng(1).uniform(70_000, 130_000, (6, 4)).astype(np.float32)
    near[:, 3] = 0.5
    pts = np.concatenate([pts, extra, near])
    return api.compress(pts[:, :3].copy(), intensity=pts[:, 3].copy(), codec="points", sensor="kitti-hdl64",
                        max_error=0.01, latent=False)


def _points_level_frame(level: int):
    """Level 1 against a fixed table (a stream's later frame), level 9 refitting it."""
    def make() -> bytes:
        from reccodec.codecs.points import fit_table, table_for

        pts = np.fromfile(KITTI_SCANS[0], np.float32).reshape(-1, 4)[::40]
        xyz = pts[:, :3].copy()
        kw = {"table": fit_table(xyz, table_for(xyz, "kitti-hdl64"))} if level == 1 else {}
        return api.compress(xyz, intensity=pts[:, 3].copy(), codec="points", sensor="kitti-hdl64",
                            max_error=0.01, level=level, latent=False, **kw)
    return make


def _points_octree_frame() -> bytes:
    """Points no laser fits (a shuffled, shifted merge): the octree rest mode."""
    pts = np.fromfile(KITTI_SCANS[1], np.float32).reshape(-1, 4)[::25]
    rng = np.random.default_rng(5)
    cloud = np.concatenate([pts, pts + np.array([3.0, 1.0, 0.5, 0.0], np.float32)])[rng.permutation(2 * len(pts))]
    return api.compress(cloud[:, :3].copy(), intensity=cloud[:, 3].copy(), codec="points", max_error=0.01, latent=False)


def _points_exact_frame() -> bytes:
    """A cloud already on a 5 mm grid that no laser fits: the exact-grid rest mode."""
    rng = np.random.default_rng(6)
    xyz = (rng.integers(-4000, 4000, (3000, 3)) * 0.005).astype(np.float32)
    return api.compress(xyz, intensity=rng.integers(0, 100, 3000).astype(np.float32), codec="points",
                        max_error=0.01, latent=False)


def _points_lossless_frame() -> bytes:
    pts = np.fromfile(KITTI_SCANS[0], np.float32).reshape(-1, 4)[::40]
    return api.compress(pts[:, :3].copy(), intensity=pts[:, 3].copy(), codec="points", max_error=0, latent=False)


def _points_palette_frame() -> bytes:
    """Intensity through a square-root table (101 values on no grid): the intensity palette."""
    pts = np.fromfile(KITTI_SCANS[0], np.float32).reshape(-1, 4)[::40]
    inten = np.sqrt(np.round(pts[:, 3] * 100) / 100.0).astype(np.float32)
    return api.compress(pts[:, :3].copy(), intensity=inten, codec="points", sensor="kitti-hdl64", max_error=0.01,
                        latent=False)


def _points_small_frame() -> bytes:
    """Eight points, one of them three times: the small stream, with cell counts."""
    xyz = np.array([[1.5, -2.25, 0.75], [12.0, 3.5, -1.25], [-40.125, 0.0, 2.0], [0.004, 0.004, 0.004],
                    [7.0, 7.0, 7.0], [-3.3, 8.8, -0.6], [1.5, -2.25, 0.75], [1.5, -2.25, 0.75]], np.float32)
    inten = np.array([0.5, 0.25, 1.0, 0.0, 3.0, 0.125, 0.75, 0.5], np.float32)
    return api.compress(xyz, intensity=inten, codec="points", sensor="kitti-hdl64", max_error=0.01, latent=False)


def _place_frame() -> bytes:
    """A frame with a place code and no latent (no RecNet model fits a VLP-16): the header's ``place`` map."""
    return api.compress(_small_cloud(), codec="range", sensor="vlp16", max_error=0.05)


VECTORS = {
    "frame_v1.rec": _container_frame,
    "archive_v1.rec": _archive,
    "range_v1.rec": _range_frame,
    "range_lasers_v1.rec": _range_lasers_frame,
    # points_v1.rec, points_writer_v1.rec (payload version 1), points_writer_v2.rec (version 2),
    # points_octree_v3.rec and points_exact_v3.rec (octree attribute coder 1) and points_writer_v3.rec
    # (far points raw that the grid now holds) stay reader vectors; these pin the writer's version 3:
    # three levels and both rest modes, octree attribute coder 2.
    "points_writer_far_v3.rec": _points_far_frame,
    "points_level1_v3.rec": _points_level_frame(1),
    "points_level9_v3.rec": _points_level_frame(9),
    "points_octree_attr2_v3.rec": _points_octree_frame,
    "points_exact_attr2_v3.rec": _points_exact_frame,
    "points_lossless_v1.rec": _points_lossless_frame,
    "points_small_v1.rec": _points_small_frame,
    "points_palette_v3.rec": _points_palette_frame,
    "place_v1.rec": _place_frame,
}


def _digest(points: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(points, dtype=np.float32).tobytes()).hexdigest()


@pytest.mark.parametrize("name", sorted(VECTORS))
def test_writer_reproduces_golden(name, regen_golden):
    data = VECTORS[name]()
    path = GOLDEN / name
    if regen_golden:
        GOLDEN.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    assert path.read_bytes() == data, f"{name}: writer output changed; bump the format version or regenerate"


def test_reader_decodes_golden(regen_golden):
    manifest_path = GOLDEN / "manifest.json"
    with RecFile.open(GOLDEN / "frame_v1.rec") as rf:
        f = rf.read_frame(0)
        assert f.payload == b"reccodec golden payload\x00\x01\x02"
        assert f.header["meta"] == {"frame": 7, "timestamp": 12.25}
    with RecFile.open(GOLDEN / "archive_v1.rec") as rf:
        assert rf.archive and len(rf) == 2
        assert rf.read_frame(1).payload == b"\x01" * 6
    rc = api.decompress((GOLDEN / "range_v1.rec").read_bytes())
    points, header = rc.xyz, rc.header
    got = {"range_v1.rec": {"points": len(points), "sha256": _digest(points)}}
    lc = api.decompress((GOLDEN / "range_lasers_v1.rec").read_bytes())
    lp, lh = lc.xyz, lc.header
    got["range_lasers_v1.rec"] = {"points": len(lp), "sha256": _digest(lp)}
    assert lh["sensor"]["projection"] == "lasers" and lh["sensor"]["lasers"] == _laser_sensor().lasers.to_dict()
    cloud = api.decompress((GOLDEN / "points_v1.rec").read_bytes())
    pheader = cloud.header
    got["points_v1.rec"] = {"points": len(cloud), "sha256": _digest(cloud.xyz),
                            "intensity_sha256": hashlib.sha256(cloud.intensity.astype("<f4").tobytes()).hexdigest()}
    for name in ("points_writer_v1.rec", "points_writer_v2.rec", "points_writer_v3.rec", "points_writer_far_v3.rec",
                 "points_level1_v3.rec",
                 "points_level9_v3.rec", "points_octree_v3.rec", "points_exact_v3.rec", "points_octree_attr2_v3.rec",
                 "points_exact_attr2_v3.rec", "points_lossless_v1.rec", "points_small_v1.rec",
                 "points_palette_v3.rec"):
        wcloud = api.decompress((GOLDEN / name).read_bytes())
        got[name] = {"points": len(wcloud), "sha256": _digest(wcloud.xyz),
                     "intensity_sha256": hashlib.sha256(wcloud.intensity.astype("<f4").tobytes()).hexdigest()}
    plh = api.decompress((GOLDEN / "place_v1.rec").read_bytes()).header
    code = np.rint(unpack_place(plh["place"]) / plh["place"]["step"]).astype(np.int8)
    got["place_v1.rec"] = {"place_sha256": hashlib.sha256(code.tobytes()).hexdigest()}
    assert "latent" not in plh and np.array_equal(code, place_code(_small_cloud()))
    if regen_golden:
        manifest_path.write_text(json.dumps(got, indent=2) + "\n")
    manifest = json.loads(manifest_path.read_text())
    assert manifest == got
    assert header["codec"] == "range" and header["codec_params"]["max_error"] == 0.01
    p = pheader["codec_params"]
    assert pheader["codec"] == "points" and p["ring_coded"] + p["fallback"] + p["raw"] == len(cloud)
    assert p["ring_coded"] > 0 and p["fallback"] > 0 and p["raw"] > 0  # all three sections
    far = api.decompress((GOLDEN / "points_writer_far_v3.rec").read_bytes())
    fp = far.header["codec_params"]
    assert fp["ring_coded"] > 0 and fp["fallback"] > 0 and fp["raw"] > 0
    assert (np.abs(far.xyz[fp["ring_coded"] + fp["fallback"]:]) < 2e5).all()  # the 1e6 m points on the grid
    for name, level, rest in (("points_writer_v3.rec", 5, "grid"), ("points_writer_far_v3.rec", 5, "grid"),
                              ("points_level1_v3.rec", 1, None),
                              ("points_level9_v3.rec", 9, None), ("points_octree_v3.rec", 5, "octree"),
                              ("points_exact_v3.rec", 5, "octree, exact"), ("points_octree_attr2_v3.rec", 5, "octree"),
                              ("points_exact_attr2_v3.rec", 5, "octree, exact")):
        h = api.decompress((GOLDEN / name).read_bytes()).header
        assert h["codec_params"]["level"] == level and (rest is None or h["codec_params"]["rest"] == rest), name
    for old in ("points_octree_v3.rec", "points_exact_v3.rec"):  # the same clouds under both attribute coders
        new = old.replace("_v3", "_attr2_v3")
        assert got[new] == got[old], new
        assert (GOLDEN / new).stat().st_size < (GOLDEN / old).stat().st_size, new
    pal = api.decompress((GOLDEN / "points_palette_v3.rec").read_bytes())
    assert len(np.unique(pal.intensity)) <= 101 and not np.allclose(pal.intensity * 100, np.round(pal.intensity * 100))
    sm = api.decompress((GOLDEN / "points_small_v1.rec").read_bytes())
    assert sm.header["codec_params"]["small"] is True and "stats" not in sm.header and len(sm) == 8
    lossless = api.decompress((GOLDEN / "points_lossless_v1.rec").read_bytes())
    src = np.fromfile(KITTI_SCANS[0], np.float32).reshape(-1, 4)[::40]
    assert np.array_equal(lossless.xyz, src[:, :3]) and np.array_equal(lossless.intensity, src[:, 3])
