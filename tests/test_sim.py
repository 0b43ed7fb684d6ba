"""The simulator: KITTI layout, determinism, pose/geometry consistency, loops, CLI."""

from __future__ import annotations

import hashlib
import math
import os

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from reccodec import sim
from reccodec.sensor import get_sensor
from reccodec.learn.datasets import KittiSequence
from reccodec.errors import RecError


@pytest.fixture(scope="module")
def scene():
    return sim.build_scene(1)


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory, scene):
    out = tmp_path_factory.mktemp("sim")
    sim.write_sequence(str(out), 6, seed=1, scene=scene)
    return out


def _digest(root) -> dict[str, str]:
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def _world(scan, pose=None):
    T = scan.pose if pose is None else pose
    return scan.points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def test_kitti_layout(sim_dir):
    velo = sim_dir / "sequences" / "00" / "velodyne"
    assert sorted(os.listdir(velo)) == [f"{i:06d}.bin" for i in range(6)]
    assert len((sim_dir / "poses" / "00.txt").read_text().splitlines()) == 6
    assert len((sim_dir / "sequences" / "00" / "times.txt").read_text().splitlines()) == 6
    assert (sim_dir / "sequences" / "00" / "calib.txt").read_text() == sim.KITTI00_CALIB
    ds = KittiSequence(str(sim_dir))
    assert len(ds) == 6
    np.testing.assert_allclose(ds.Tr, sim.KITTI00_TR)
    np.testing.assert_allclose(np.diff(ds.scan_times), 0.1, atol=1e-9)
    s = ds.read(3)
    assert s.index == 3 and s.sequence == "00"
    assert s.points.dtype == np.float32 and s.points.shape[1] == 4
    assert 90_000 < len(s.points) < 135_000  # KITTI scans hold ~124k points
    assert s.points[:, 3].min() >= 0 and s.points[:, 3].max() <= 1
    r = np.linalg.norm(s.points[:, :3], axis=1)
    assert r.max() <= sim.HDL64E.max_range + 0.5
    # the scanner rides ~1.73 m above the road
    assert abs(np.median(s.points[r < 8, 2][s.points[r < 8, 2] < -1.3]) + 1.73) < 0.1


def test_deterministic_per_seed(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    sim.write_sequence(str(a), 2, seed=7, sensor="vlp16")
    sim.write_sequence(str(b), 2, seed=7, sensor="vlp16")
    sim.write_sequence(str(c), 2, seed=8, sensor="vlp16")
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert da == db
    bins = [k for k in da if k.endswith(".bin")]
    assert len(bins) == 2 and all(da[k] != dc[k] for k in bins)
    assert da[os.path.join("poses", "00.txt")] != dc[os.path.join("poses", "00.txt")]


def test_same_scene_same_scan(scene):
    traj = sim.plan_trajectory(scene.layout, 3, 1)
    s1 = sim.Simulator(scene, nthreads=1).scan(traj.poses[1], np.random.default_rng(5), traj.poses[0], traj.poses[2])
    s2 = sim.Simulator(scene, nthreads=0).scan(traj.poses[1], np.random.default_rng(5), traj.poses[0], traj.poses[2])
    assert s1.tobytes() == s2.tobytes()


def test_poses_match_scan_geometry(sim_dir, scene):
    """Written poses (camera poses + Tr, read back) put points on the scene's surfaces, and two
    overlapping scans align in the world frame while a wrong pose does not."""
    ds = KittiSequence(str(sim_dir))
    a, b = ds.read(3), ds.read(4)
    wa, wb = _world(a), _world(b)
    d = scene.distance(wb.astype(np.float32))  # range noise 2 cm, ground bumps ~1.5 cm
    assert np.median(d) < 0.03 and d.mean() < 0.06
    shifted = b.pose.copy()
    shifted[:3, 3] += 0.2 * b.pose[:3, 1] + 0.2 * b.pose[:3, 2]
    assert np.median(scene.distance(_world(b, shifted).astype(np.float32))) > 0.1

    tree = cKDTree(wa)
    near = np.linalg.norm(b.points[:, :3], axis=1) < 20

    def nn(pose):
        return tree.query(_world(b, pose)[near])[0].mean()

    good = nn(b.pose)
    assert good < 0.1
    c, s = math.cos(math.radians(3)), math.sin(math.radians(3))
    yawed = b.pose.copy()
    yawed[:3, :3] = b.pose[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    for wrong in (a.pose, yawed):  # the previous frame's pose; 3 degrees of yaw
        assert nn(wrong) > 0.1 and nn(wrong) > 1.5 * good


def test_loops_revisited_both_directions():
    lay = sim.CityLayout.generate(1)
    traj = sim.plan_trajectory(lay, 3000, 1)
    step = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
    assert 0.6 < step.min() and step.max() < 1.05 and 0.8 < step.mean() < 0.95
    s = sim.loop_summary(traj.positions, traj.headings, traj.times, radius=3.0, min_gap=30.0)
    assert s["revisits"] > 200 and s["opposite"] > 50
    j = int(np.flatnonzero(s["opposite_mask"])[0])
    d = np.linalg.norm(traj.positions[:j, :2] - traj.positions[j, :2], axis=1)
    i = int(np.argmin(np.where(traj.times[:j] <= traj.times[j] - 30, d, np.inf)))
    assert d[i] < 3.0 and traj.times[j] - traj.times[i] >= 30
    assert math.cos(traj.headings[j] - traj.headings[i]) < 0
    # the first block is small: even a 200-scan drive closes its loop
    short = sim.plan_trajectory(lay, 200, 1)
    assert sim.loop_summary(short.positions, short.headings, short.times)["closes_at"] is not None


def test_beam_models():
    hdl = sim.beam_model("kitti-hdl64")
    assert hdl is sim.HDL64E and hdl.beams == 64 and 2000 <= hdl.azimuth_steps <= 2200
    e = np.asarray(hdl.elevations)
    assert np.all(np.diff(e) < 0)
    # one table for the simulator and the preset, fitted to KITTI's rings
    assert hdl.elevations == get_sensor("kitti-hdl64").lasers.elevations
    assert 1.5 < e[0] < 2.5 and -24.5 < e[-1] < -23.0
    up, lo = -np.diff(e[:32]), -np.diff(e[32:])
    assert abs(up.mean() - 1 / 3) < 0.05 and abs(lo.mean() - 0.5) < 0.05
    assert sim.beam_model("hdl64") is sim.HDL64E
    for name, n in (("vlp16", 16), ("hdl32", 32), ("os1-128", 128), ("os1-32", 32)):
        b = sim.beam_model(name)
        assert b.beams == n
        assert np.allclose(np.diff(b.elevations), np.diff(b.elevations)[0], atol=1e-3)
    assert sim.beam_model("vlp16").elevations == tuple(float(v) for v in range(15, -16, -2))
    assert abs(sim.beam_model("hdl32").elevations[-1] + 30.67) < 1e-6
    with pytest.raises(RecError):
        sim.beam_model("nope")


def test_cli_writes_loop_drive(tmp_path):
    from reccodec.cli.sim_cmd import sim as sim_cmd

    out = tmp_path / "drive"
    r = CliRunner().invoke(sim_cmd, ["--out", str(out), "--scans", "200", "--seed", "1", "--sensor", "vlp16", "-q"])
    assert r.exit_code == 0, r.output
    assert "wrote 200 scans" in r.output and "loops:" in r.output and "back within 3 m" in r.output
    ds = KittiSequence(str(out))
    assert len(ds) == 200 and list(ds.frames[:3]) == [0, 1, 2]
    p = ds.poses[:, :3, 3]
    assert np.linalg.norm(p[-1] - p[0]) < 15 and np.linalg.norm(np.diff(p, axis=0), axis=1).sum() > 140
    # no overwrite without -f, one-line errors for bad options
    r = CliRunner().invoke(sim_cmd, ["--out", str(out), "--scans", "2", "--sensor", "vlp16"])
    assert r.exit_code == 1 and "-f" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(sim_cmd, ["--out", str(out), "--scans", "2", "--sensor", "vlp16", "-f", "-q"])
    assert r.exit_code == 0 and len(KittiSequence(str(out))) == 2
    for bad in (["--sensor", "nope"], ["--scans", "0"], ["--sequence", "a/b"], ["--min-gap", "-1"]):
        r = CliRunner().invoke(sim_cmd, ["--out", str(tmp_path / "x"), "--scans", "2", *bad])
        assert r.exit_code != 0 and len(r.output.strip().splitlines()) == 1, (bad, r.output)
