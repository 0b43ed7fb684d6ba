"""The default codec ``auto`` and the ring field: the every-point codec for every sensor (KITTI
included), range or recnet only when an option only they take asks for them; readers deliver
``ring`` to the fit."""

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from reccodec import api, sim
from reccodec.api.encode import AUTO_ORDER
from reccodec.cli import main
from reccodec.codecs import codec_ids
from reccodec.errors import CodecError
from reccodec.formats import read_points, write_points
from reccodec.sensor import get_sensor

DEFAULT = AUTO_ORDER[0]  # what auto picks when no option asks for another codec


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def assert_every_point_back(inp, inten_in, cloud, e=0.01):
    """Same count; every input point within e of an output point, every output point within e of
    an input point with its intensity."""
    inp, out = np.asarray(inp, np.float64), np.asarray(cloud.xyz, np.float64)
    assert len(out) == len(inp) and cloud.intensity is not None
    d, _ = cKDTree(out).query(inp)
    assert d.max() <= e
    balls = cKDTree(inp).query_ball_point(out, e)
    assert all(np.any(inten_in[b] == v) for b, v in zip(balls, cloud.intensity))
    assert np.array_equal(np.sort(inten_in), np.sort(cloud.intensity))


def write_bin(path, xyz):
    a = np.zeros((len(xyz), 4), dtype="<f4")
    a[:, :3] = xyz
    a.tofile(path)
    return path


@pytest.fixture(scope="module")
def sim_scans():
    """One simulated scan (firing order, as the simulator writes) per sensor."""
    scene = sim.build_scene(2)
    traj = sim.plan_trajectory(scene.layout, 3, 2)
    out = {}
    for name in ("vlp16", "hdl32", "os1-128"):
        s = sim.Simulator(scene, name, nthreads=2)
        out[name] = s.scan(traj.poses[1], np.random.default_rng(5), traj.poses[0], traj.poses[2])[:, :3]
    return out


def test_auto_order_starts_with_the_every_point_codec():
    assert api.DEFAULT_CODEC == "auto" and AUTO_ORDER == ("points", "range", "recnet")
    assert DEFAULT == "points" and "points" in codec_ids()


def test_choose_codec():
    every = "every point back within the bound, with intensity"
    for name in ("kitti-hdl64", "vlp16"):
        assert api.choose_codec(get_sensor(name)) == ("points", every)  # KITTI too: no recnet by default
        assert api.choose_codec(get_sensor(name), max_error=0.02) == ("points", every)
        assert api.choose_codec(get_sensor(name), level=3) == ("points", every)  # points has levels 1..9
    assert api.choose_codec(get_sensor("kitti-hdl64"), latent_bits=6)[0] == "recnet"
    codec, why = api.choose_codec(get_sensor("kitti-hdl64"), rate=1)
    assert codec == "recnet" and "--rate" in why and "recnet-kitti-v1" in why
    with pytest.raises(CodecError, match="--rate asks for recnet, but"):
        api.choose_codec(get_sensor("vlp16"), rate=1)  # no shipped RecNet model for a VLP-16


@pytest.mark.parametrize("name", ["vlp16", "hdl32", "os1-128"])
def test_auto_picks_points_on_simulated_scans(sim_scans, name, tmp_path):
    path = write_bin(tmp_path / f"{name}.bin", sim_scans[name])
    r = run("compress", path)
    assert r.exit_code == 0, r.output
    assert f"sensor auto -> {name}:" in r.stderr  # the fit recognises the simulated preset
    assert f"codec auto -> {DEFAULT} (every point back within the bound, with intensity)" in r.stderr
    c = api.decompress((tmp_path / f"{name}.rec").read_bytes())
    pts, header = c.xyz, c.header
    assert header["codec"] == DEFAULT and len(pts) > 0.5 * len(sim_scans[name]) and "place" in header
    # 128 rows: the latent of the scan re-projected into the HDL-64E model's grid; 16 and 32 rows: none
    assert ("latent" in header) == (name == "os1-128")
    if name == "os1-128":
        assert header["model"]["id"] == "recnet-kitti-v1"
    r = run("compress", "-f", "--codec", "recnet", path)
    assert r.exit_code == 1 and "no trained RecNet model for sensor" in r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.strip()]) == 1 and "Traceback" not in r.stderr


def test_auto_picks_points_on_kitti(tmp_path):
    from conftest import KITTI_SCANS

    for src in KITTI_SCANS:
        path = tmp_path / src.name
        path.write_bytes(src.read_bytes())
        r = run("compress", path)
        assert r.exit_code == 0 and "sensor auto -> kitti-hdl64" in r.stderr
        assert "codec auto -> points (every point back within the bound, with intensity)" in r.stderr
        cloud = api.decompress(path.with_suffix(".rec").read_bytes())
        assert cloud.codec == "points"
        a = np.fromfile(src, np.float32).reshape(-1, 4)
        assert_every_point_back(a[:, :3], a[:, 3], cloud, 0.01)  # every KITTI point within 1 cm, with its intensity
    r = run("compress", "-q", "-f", path)
    assert r.exit_code == 0 and r.stderr == ""
    # recnet only when asked for: --rate (auto) or --codec recnet
    r = run("compress", "-f", "--rate", "1", path)
    assert r.exit_code == 0
    assert "codec auto -> recnet (--rate given (model recnet-kitti-v1 fits sensor kitti-hdl64))" in r.stderr
    assert api.decompress(path.with_suffix(".rec").read_bytes()).codec == "recnet"
    r = run("compress", "-f", "--codec", "recnet", path)
    assert r.exit_code == 0 and "codec auto" not in r.stderr
    cloud = api.decompress(path.with_suffix(".rec").read_bytes())
    assert cloud.codec == "recnet" and cloud.header["model"]["id"] == "recnet-kitti-v1"


def test_stray_points_above_3_degrees_keep_the_kitti_fit(tmp_path, kitti_points):
    rng = np.random.default_rng(7)
    n = int(0.003 * len(kitti_points))
    az, el, r = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(4, 6, n)), rng.uniform(5, 50, n)
    s = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    xyz = np.concatenate([kitti_points[:, :3], s])
    path = write_bin(tmp_path / "stray.bin", xyz)
    r = run("compress", path)
    assert r.exit_code == 0 and "sensor auto -> kitti-hdl64" in r.stderr and "codec auto -> points" in r.stderr
    c = api.decompress((tmp_path / "stray.rec").read_bytes())
    assert c.codec == "points" and len(c) == len(xyz) and c.header["stats"]["out_of_fov"] == 0  # the stray points too
    r = run("compress", "-f", "--rate", "1", path)
    assert r.exit_code == 0 and "sensor auto -> kitti-hdl64" in r.stderr and "codec auto -> recnet" in r.stderr
    h = api.decompress((tmp_path / "stray.rec").read_bytes()).header
    assert h["codec"] == "recnet" and h["stats"]["out_of_fov"] >= 0.9 * n


def test_descriptor_kept_whenever_a_model_fits(kitti_points):
    _, res = api.compress(kitti_points[:, :3], codec="range", sensor="auto", return_info=True)
    assert res.header["sensor"]["name"] == "kitti-hdl64" and "latent" in res.header


def test_archive_resolves_auto_once(tmp_path, kitti_path):
    d = tmp_path / "scans"
    d.mkdir()
    for i in range(2):
        (d / f"{i:06d}.bin").write_bytes(kitti_path.read_bytes())
    r = run("compress", "-r", d, "-o", tmp_path / "a.rec")
    assert r.exit_code == 0, r.output
    assert "codec auto -> points" in r.stderr and ", points," in r.stderr


# --------------------------------------------------------------------------- ring field

def ring_cloud(n_rings=16, columns=900):
    e = np.radians(np.linspace(15, -15, n_rings))
    az = np.arange(columns) * 2 * np.pi / columns
    E, A = np.meshgrid(e, az, indexing="ij")
    rho = np.where(E < 0, np.minimum(1.7 / np.maximum(-np.tan(E), 1e-3), 30.0), 30.0)
    xyz = np.stack([rho * np.cos(A), rho * np.sin(A), rho * np.tan(E)], -1).reshape(-1, 3)
    ring = np.repeat(np.arange(n_rings)[::-1], columns)  # ring 0 at the bottom, as ROS drivers number them
    perm = np.random.default_rng(0).permutation(len(xyz))
    return xyz[perm].astype(np.float32), ring[perm].astype(np.uint16)


@pytest.mark.parametrize("suffix", [".pcd", ".ply", ".npy"])
def test_readers_deliver_the_ring_field(tmp_path, suffix):
    xyz, ring = ring_cloud()
    path = tmp_path / f"scan{suffix}"
    if suffix == ".npy":
        a = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<u2")])
        a["x"], a["y"], a["z"], a["ring"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], ring
        np.save(path, a)
    elif suffix == ".pcd":
        head = ("VERSION 0.7\nFIELDS x y z ring\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\n"
                f"WIDTH {len(xyz)}\nHEIGHT 1\nPOINTS {len(xyz)}\nDATA binary\n")
        a = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<u2")])
        a["x"], a["y"], a["z"], a["ring"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], ring
        path.write_bytes(head.encode() + a.tobytes())
    else:
        head = ("ply\nformat binary_little_endian 1.0\n"
                f"element vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
                "property ushort laser_id\nend_header\n")
        a = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "<u2")])
        a["x"], a["y"], a["z"], a["r"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], ring
        path.write_bytes(head.encode() + a.tobytes())
    cloud = read_points(path)
    np.testing.assert_array_equal(cloud.attrs["ring"], ring)
    r = run("compress", "--codec", "range", path)
    assert r.exit_code == 0, r.output
    assert "sensor auto -> vlp16" in r.stderr  # the preset's lasers fit the elevations
    r = run("compress", "--codec", "points", "-f", path)
    assert r.exit_code == 0, r.output
    back = api.decompress(path.with_suffix(".rec").read_bytes())
    assert back.header["codec_params"]["ring_coded"] == len(xyz)  # the points codec codes the given rings


def test_bad_ring_field_is_reported_not_fatal(tmp_path):
    xyz, ring = ring_cloud()
    a = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<i4")])
    a["x"], a["y"], a["z"], a["ring"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], ring.astype(np.int32) - 40
    np.save(tmp_path / "neg.npy", a)
    r = run("compress", "--codec", "range", tmp_path / "neg.npy")
    assert r.exit_code == 0 and "sensor auto -> vlp16" in r.stderr  # the elevations still find the sensor
    a["ring"] = np.random.default_rng(1).integers(0, 16, len(a))
    np.save(tmp_path / "mixed.npy", a)
    r = run("compress", "--codec", "points", tmp_path / "mixed.npy")
    assert r.exit_code == 0, r.output
    back = api.decompress((tmp_path / "mixed.rec").read_bytes())
    assert len(back) == len(xyz)  # a ring field that contradicts the elevations is not used blindly


def test_writers_keep_working_with_attrs(tmp_path):
    xyz, ring = ring_cloud()
    from reccodec.cloud import Cloud

    write_points(str(tmp_path / "o.pcd"), Cloud(xyz, None, {"ring": ring}))
    assert len(read_points(tmp_path / "o.pcd")) == len(xyz)


@pytest.mark.parametrize("case", ["one", "fifty", "identical", "far", "nan"])
def test_bad_clouds_compress_by_default(tmp_path, kitti_points, case):
    rng = np.random.default_rng(0)
    xyz = {
        "one": np.array([[5.0, 1.0, -0.5]]),
        "fifty": rng.normal(size=(50, 3)) * 10,
        "identical": np.tile([[12.0, -3.0, 0.5]], (1000, 1)),
        "far": kitti_points[:, :3] * 1e5,  # coordinates of ~1e6 m
        "nan": np.where(rng.random((len(kitti_points), 1)) < 0.01, np.nan, kitti_points[:, :3]),
    }[case]
    path = write_bin(tmp_path / f"{case}.bin", xyz)
    r = run("compress", path)
    assert r.exit_code in (0, 2) and "Traceback" not in r.stderr, r.stderr
    assert "codec auto ->" in r.stderr
    c = api.decompress((tmp_path / f"{case}.rec").read_bytes())
    pts, header = c.xyz, c.header
    assert len(pts) >= 1 and np.isfinite(pts).all()
    assert header["codec"] == "points" and len(pts) == np.isfinite(xyz).all(1).sum()  # every finite point
    if case in ("far", "nan"):
        assert header["sensor"]["name"] == "kitti-hdl64"
