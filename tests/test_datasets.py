"""The KITTI-layout loader: calib applied to poses, missing frames, registry, errors."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from reccodec.learn.datasets import KittiSequence, available_datasets, get_dataset, read_calib, register_dataset, scan_times
from reccodec.errors import RecError

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"



def _pose(yaw: float, t) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # camera frame: rotation about y (down)
    T[:3, 3] = t
    return T


# a known, non-trivial velodyne -> camera transform (axes swapped as in KITTI, plus an offset)
TR = np.array([[0.0, -1.0, 0.0, 0.1], [0.0, 0.0, -1.0, -0.2], [1.0, 0.0, 0.0, -0.3], [0, 0, 0, 1]])


def _write_layout(root, frames, n_poses, scans=None, calib=True, tr=TR):
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    rng = np.random.default_rng(0)
    cams = [_pose(0.1 * i, (0.5 * i, 0.0, 1.0 * i)) for i in range(n_poses)]
    with open(root / "poses" / "00.txt", "w") as f:
        for T in cams:
            f.write(" ".join(f"{v:.12e}" for v in T[:3].ravel()) + "\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n_poses)))
    if calib:
        (seq / "calib.txt").write_text(
            "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12e}" for v in tr[:3].ravel()) + "\n")
    pts = {}
    for k, fr in enumerate(frames):
        if scans is not None:
            shutil.copy(scans[k], seq / "velodyne" / f"{fr:06d}.bin")
            pts[fr] = np.fromfile(scans[k], dtype=np.float32).reshape(-1, 4)
        else:
            p = rng.normal(size=(50 + fr, 4)).astype(np.float32)
            p.tofile(seq / "velodyne" / f"{fr:06d}.bin")
            pts[fr] = p
    return cams, pts


def test_calib_applied_and_gaps(tmp_path):
    cams, pts = _write_layout(tmp_path, [0, 2, 5], 7)
    ds = KittiSequence(str(tmp_path), "00")
    assert len(ds) == 3 and list(ds.frames) == [0, 2, 5]
    np.testing.assert_allclose(ds.Tr, TR)
    seen = []
    for points, pose, seq, idx in ds:
        seen.append(idx)
        assert seq == "00"
        np.testing.assert_array_equal(points, pts[idx])
        np.testing.assert_allclose(pose, cams[idx] @ TR, atol=1e-9)  # T_world_velo = T_world_cam · Tr
    assert seen == [0, 2, 5]
    np.testing.assert_allclose(ds.scan_times, [0.0, 0.2, 0.5])
    np.testing.assert_allclose(scan_times(str(tmp_path)), [0.0, 0.2, 0.5])
    assert ds[1].index == 2 and ds.read(5).index == 5
    with pytest.raises(RecError):
        ds.read(1)
    # a velodyne point maps to the world as T_world_cam · Tr · p
    p = np.array([1.0, 2.0, 3.0, 1.0])
    np.testing.assert_allclose(ds.pose(2) @ p, cams[2] @ (TR @ p))
    rel = KittiSequence(str(tmp_path), relative=True)
    np.testing.assert_allclose(rel.pose(0), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(rel.pose(5), np.linalg.inv(cams[0] @ TR) @ cams[5] @ TR, atol=1e-9)


def test_real_fixture_scans_with_kitti_calib(tmp_path):
    from reccodec.sim import KITTI00_TR

    scans = sorted(FIXTURES.glob("kitti00_*.bin"))
    frames = [int(p.stem.split("_")[1]) for p in scans]
    cams, pts = _write_layout(tmp_path, frames, 200, scans=scans, tr=KITTI00_TR)
    ds = get_dataset("kitti", str(tmp_path), "00")
    assert list(ds.frames) == [0, 90, 199]
    s = ds.read(90)
    assert s.points.shape == pts[90].shape and len(s.points) > 100_000
    np.testing.assert_allclose(s.pose, cams[90] @ KITTI00_TR, atol=1e-9)
    # KITTI's Tr maps velodyne x (forward) to camera z (forward)
    assert ds.Tr[2, 0] > 0.99


def test_errors(tmp_path):
    a = tmp_path / "a"
    _write_layout(a, [0, 9], 5)  # frame 9 has no pose line
    with pytest.raises(RecError, match="poses"):
        KittiSequence(str(a))
    b = tmp_path / "b"
    _write_layout(b, [0], 3, calib=False)
    with pytest.raises(RecError, match="calib"):
        KittiSequence(str(b))
    with pytest.raises(RecError):
        KittiSequence(str(tmp_path / "nothing"))
    c = tmp_path / "c"
    _write_layout(c, [0], 3)
    (c / "sequences" / "00" / "velodyne" / "000001.bin").write_bytes(b"\0" * 10)
    with pytest.raises(RecError, match="multiple of 16"):
        KittiSequence(str(c)).read(1)
    with pytest.raises(RecError):
        get_dataset("nope", str(c))


def test_registry_and_calib_reader(tmp_path):
    assert "kitti" in available_datasets()

    @register_dataset("tiny-test")
    class Tiny:
        def __init__(self, n):
            self.n = n

    assert get_dataset("TINY-test", 3).n == 3
    with pytest.raises(RecError):
        register_dataset("kitti")(Tiny)
    p = tmp_path / "calib.txt"
    p.write_text("Tr: 1 0 0 1 0 1 0 2 0 0 1 3\nK: 1 2 3\n")
    c = read_calib(str(p))
    np.testing.assert_allclose(c["Tr"][:3, 3], [1, 2, 3])
    assert c["K"].shape == (3,)
