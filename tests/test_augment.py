"""Augmentation pose bookkeeping: yaw column shifts, moved viewpoints, flips, pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reccodec.learn import augment as aug
from reccodec.projection import project, unproject
from reccodec.sensor import get_sensor

S = get_sensor("kitti-hdl64")


def _pose():
    c, s = math.cos(0.7), math.sin(0.7)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [12.0, -3.0, 1.73]
    return T


def _world(points, pose):
    return points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def _rz(a):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return T


@pytest.fixture(scope="module")
def centred(kitti_points):
    """The fixture scan re-sampled at pixel centres, so projection is exact."""
    img = project(kitti_points, S).range
    pts = unproject(img, S, dtype=np.float64)
    return np.c_[pts, np.zeros(len(pts))]


@pytest.mark.parametrize("k", [1, 37, 450, -5, 899, 1234])
def test_yaw_shift_is_rotation(centred, k):
    W = S.width
    pose = _pose()
    out = aug.yaw_shift(centred, k, S, pose)
    rolled = np.roll(project(centred, S).range, k, axis=1)
    np.testing.assert_array_equal(out.range_image.range, rolled)
    np.testing.assert_array_equal(project(out.points, S).range, rolled)  # the shifted image is the rotated cloud's
    assert math.isclose(aug.yaw_angle(k, W), -2 * math.pi * k / W)
    np.testing.assert_allclose(out.delta, _rz(2 * math.pi * k / W), atol=1e-12)
    np.testing.assert_allclose(out.pose, pose @ _rz(2 * math.pi * k / W), atol=1e-12)
    np.testing.assert_allclose(_world(out.points, out.pose), _world(centred, pose), atol=1e-9)


def test_yaw_shift_real_scan(kitti_points):
    k = 123
    out = aug.yaw_shift(kitti_points, k, S)
    rolled = np.roll(project(kitti_points, S).range, k, axis=1)
    got = project(out.points, S).range
    assert ((got > 0) == (rolled > 0)).mean() > 0.999  # float32 rounding at pixel borders only
    assert (np.abs(got - rolled) < 1e-4).mean() > 0.999
    assert out.points.dtype == np.float32
    np.testing.assert_array_equal(out.points[:, 3], kitti_points[:, 3])


def test_reproject_moved_viewpoint(kitti_points):
    pose = _pose()
    off = np.array([1.5, -0.8, 0.0])
    out = aug.reproject(kitti_points, off, S, pose)
    expect = pose.copy()
    expect[:3, 3] += pose[:3, :3] @ off
    np.testing.assert_allclose(out.pose, expect, atol=1e-12)
    np.testing.assert_allclose(out.delta[:3, 3], off)
    # kept points are original points, seen from the new origin
    w_new = _world(out.points, out.pose)
    d, _ = cKDTree(_world(kitti_points, pose)).query(w_new)
    assert d.max() < 1e-4
    # nearest wins: each pixel holds the nearest moved point that falls in it
    moved = kitti_points[:, :3].astype(np.float64) - off
    full = project(moved, S).range
    assert (np.abs(out.range_image.range - full) < 1e-4).mean() > 0.999  # float32 vs float64 borders
    assert np.all(out.range_image.index[out.range_image.range > 0] >= 0)
    assert len(out.points) == int((out.range_image.range > 0).sum())
    # occlusion holes: more empty pixels than the original view has
    assert (full == 0).mean() > (project(kitti_points, S).range == 0).mean()
    T = np.eye(4)
    T[:3, :3] = _rz(0.3)[:3, :3]
    T[:3, 3] = off
    out2 = aug.reproject(kitti_points, T, S, pose)
    np.testing.assert_allclose(out2.pose, pose @ T, atol=1e-12)
    d, _ = cKDTree(_world(kitti_points, pose)).query(_world(out2.points, out2.pose))
    assert d.max() < 1e-4


def test_flip(kitti_points):
    pose = _pose()
    out = aug.flip(kitti_points, pose)
    np.testing.assert_array_equal(out.points[:, 1], -kitti_points[:, 1])
    assert out.mirrored and np.isclose(np.linalg.det(out.pose[:3, :3]), 1.0)
    F = aug.FLIP_Y
    # the flipped scan sits in the mirrored world: F·(world point) = pose'·p'
    np.testing.assert_allclose(_world(out.points, out.pose), _world(kitti_points, pose) * [1, -1, 1], atol=1e-4)
    other = _pose() @ _rz(0.4)
    other[:3, 3] += [3.0, 4.0, 0.0]
    fo = F @ other @ F
    assert math.isclose(aug.pose_distance(out.pose, fo), aug.pose_distance(pose, other))
    np.testing.assert_allclose(aug.relative_pose(out.pose, fo), F @ aug.relative_pose(pose, other) @ F, atol=1e-12)
    same = np.abs(project(out.points, S).range - aug.flip_image(project(kitti_points, S).range)) < 1e-4
    assert same.mean() > 0.99


def test_dropout_and_compose(kitti_points):
    rng = np.random.default_rng(0)
    pose = _pose()
    d = aug.dropout(kitti_points, 0.3, rng, pose)
    assert abs(len(d.points) / len(kitti_points) - 0.7) < 0.01
    np.testing.assert_array_equal(d.pose, pose)
    a = aug.yaw_shift(kitti_points, 10, S, pose)
    b = aug.compose(a, aug.reproject(a.points, (1.0, 0.0, 0.0), S, a.pose))
    np.testing.assert_allclose(b.pose, pose @ b.delta, atol=1e-12)
    with pytest.raises(ValueError):
        aug.dropout(kitti_points, 1.0, rng)


def test_make_pair_relative_pose(kitti_points):
    rng = np.random.default_rng(3)
    pose = _pose()
    for _ in range(3):
        pr = aug.make_pair(kitti_points, pose, rng, S, max_offset=3.0, flip_p=0.5)
        np.testing.assert_allclose(pr.relative, np.linalg.inv(pr.a.pose) @ pr.b.pose, atol=1e-12)
        assert 0 <= pr.distance <= 3.0 + 1e-9
        assert math.isclose(pr.distance, aug.pose_distance(pr.a.pose, pr.b.pose), abs_tol=1e-9)
        # b's points, moved by T_a_b, are among a's points (same underlying scan)
        pb_in_a = pr.b.points[:, :3].astype(np.float64) @ pr.relative[:3, :3].T + pr.relative[:3, 3]
        d, _ = cKDTree(pr.a.points[:, :3]).query(pb_in_a)
        assert np.median(d) < 1e-4 and d.max() < 1e-3
        assert pr.a.mirrored == pr.b.mirrored
        assert pr.b.range_image is not None and pr.b.range_image.range.shape == S.shape
