"""Dataset augmentation with exact pose bookkeeping (numpy).

RecNet's place-recognition loss (eq. 5) regresses C = exp(−d/m) from the distance d between two
scans' poses, so every transform here reports how the sensor frame moved. Conventions:

* ``pose`` is ``T_world_sensor`` (4x4); the transformed scan's pose is ``pose @ delta``;
* ``delta`` is ``T_old_new``: it maps coordinates in the new sensor frame to the old one;
* points are (N, 3+) arrays; extra columns (reflectance) travel unchanged.

Transforms: :func:`yaw_shift` (a circular column shift of the range image, eq. 1, which is a
rotation about z by −2πk/W), :func:`reproject` (the viewpoint moved by a known offset, then
re-projected with nearest-wins so occlusion holes appear), :func:`flip` (y → −y, a mirrored
world), :func:`dropout`, and :func:`make_pair` for training pairs with their relative pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..projection import RangeImage, project
from ..sensor import Sensor, get_sensor

__all__ = [
    "Augmented",
    "Pair",
    "yaw_angle",
    "yaw_shift_image",
    "flip_image",
    "rotate_yaw",
    "yaw_shift",
    "reproject",
    "flip",
    "dropout",
    "compose",
    "relative_pose",
    "pose_distance",
    "make_pair",
    "FLIP_Y",
]

#: The mirror y -> -y as a 4x4 matrix (its own inverse).
FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])


@dataclass
class Augmented:
    """A transformed scan: points in the new sensor frame, its pose (``None`` if the input had
    none), ``delta`` = T_old_new, and the range image where the transform made one.
    ``mirrored`` marks a scan of the mirrored world (see :func:`flip`)."""

    points: np.ndarray
    pose: np.ndarray | None
    delta: np.ndarray
    range_image: RangeImage | None = None
    mirrored: bool = False


@dataclass
class Pair:
    """Two views with their exact relative pose ``relative`` = T_a_b and origin distance (m)."""

    a: Augmented
    b: Augmented
    relative: np.ndarray
    distance: float


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _new_pose(pose, delta):
    return None if pose is None else np.asarray(pose, dtype=np.float64) @ delta


def _apply(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``T`` (4x4) applied to the xyz columns; other columns are kept."""
    p = np.asarray(points)
    out = np.array(p, copy=True)
    xyz = p[:, :3].astype(np.float64)
    out[:, :3] = (xyz @ T[:3, :3].T + T[:3, 3]).astype(p.dtype, copy=False)
    return out


def yaw_angle(k: int, width: int) -> float:
    """The rotation about z (radians) that moves every point ``k`` columns to the right in a
    ``width``-column range image: u = ½(1 − atan2(y, x)/π)·W, so Δu = k needs Δyaw = −2πk/W."""
    return -2.0 * math.pi * k / width


def yaw_shift_image(image: np.ndarray, k: int) -> np.ndarray:
    """Circular shift of a range image (…, H, W) by ``k`` columns (``np.roll`` along W)."""
    return np.roll(image, int(k), axis=-1)


def flip_image(image: np.ndarray) -> np.ndarray:
    """The range image of the y-mirrored cloud: column u goes to W − 1 − u."""
    return np.ascontiguousarray(np.asarray(image)[..., ::-1])


def rotate_yaw(points: np.ndarray, angle: float, pose: np.ndarray | None = None) -> Augmented:
    """Rotate the cloud by ``angle`` about z (the sensor turned by −angle)."""
    R = _rz(angle)
    delta = _rz(-angle)
    return Augmented(_apply(points, R), _new_pose(pose, delta), delta)


def yaw_shift(points: np.ndarray, k: int, sensor: "Sensor | str" = "kitti-hdl64",
              pose: np.ndarray | None = None) -> Augmented:
    """Yaw augmentation: the range image rolled by ``k`` columns and the points rotated by the
    matching angle (:func:`yaw_angle`), so ``project(result.points)`` equals the rolled image."""
    sensor = get_sensor(sensor)
    ri = project(points, sensor)
    out = rotate_yaw(points, yaw_angle(k, sensor.width), pose)
    ri.range = yaw_shift_image(ri.range, k)
    ri.index = yaw_shift_image(ri.index, k)
    out.range_image = ri
    return out


def reproject(points: np.ndarray, offset, sensor: "Sensor | str" = "kitti-hdl64",
              pose: np.ndarray | None = None) -> Augmented:
    """The scan seen from a moved viewpoint.

    ``offset`` is the new sensor origin in the old sensor frame (3 values; the orientation is
    kept) or a full 4x4 T_old_new. Points are expressed in the new frame and projected with
    nearest-wins: only the winning points are kept, so surfaces hidden from the new viewpoint
    drop out and the old viewpoint's shadows show as holes.
    """
    sensor = get_sensor(sensor)
    off = np.asarray(offset, dtype=np.float64)
    if off.shape == (4, 4):
        delta = off.copy()
    elif off.shape == (3,):
        delta = np.eye(4)
        delta[:3, 3] = off
    else:
        raise ValueError("offset must be 3 values or a 4x4 transform")
    moved = _apply(points, np.linalg.inv(delta))
    ri = project(moved, sensor)
    idx = ri.index[ri.index >= 0]
    keep = moved[idx]
    # re-index the image into the kept points
    lut = np.full(len(moved) + 1, -1, dtype=np.int64)
    lut[idx] = np.arange(len(idx))
    ri.index = lut[ri.index]
    return Augmented(keep, _new_pose(pose, delta), delta, ri)


def flip(points: np.ndarray, pose: np.ndarray | None = None) -> Augmented:
    """Mirror y -> -y. The result is a scan of the mirrored world (world y negated too), whose
    pose is F·T·F with F = diag(1, -1, 1): still a rotation, and distances between scan origins
    are kept, so flip both scans of a pair. ``delta`` is F itself (not a rigid motion)."""
    p = np.array(points, copy=True)
    p[:, 1] = -p[:, 1]
    new_pose = None if pose is None else FLIP_Y @ np.asarray(pose, dtype=np.float64) @ FLIP_Y
    return Augmented(p, new_pose, FLIP_Y.copy(), mirrored=True)


def dropout(points: np.ndarray, rate: float, rng: np.random.Generator,
            pose: np.ndarray | None = None) -> Augmented:
    """Drop each point with probability ``rate``; the pose is unchanged."""
    if not 0.0 <= rate < 1.0:
        raise ValueError("dropout rate must be in [0, 1)")
    keep = rng.random(len(points)) >= rate
    return Augmented(np.asarray(points)[keep], None if pose is None else np.array(pose, dtype=np.float64),
                     np.eye(4))


def compose(first: Augmented, second: Augmented) -> Augmented:
    """``second`` computed from ``first.points``/``first.pose``: the combined transform."""
    return Augmented(second.points, second.pose, first.delta @ second.delta, second.range_image,
                     first.mirrored != second.mirrored)


def relative_pose(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """T_a_b = T_world_a⁻¹ · T_world_b."""
    return np.linalg.inv(np.asarray(pose_a, dtype=np.float64)) @ np.asarray(pose_b, dtype=np.float64)


def pose_distance(pose_a: np.ndarray, pose_b: np.ndarray) -> float:
    """Distance between the two scan origins (metres), d(p1, p2) of eq. (5)."""
    return float(np.linalg.norm(np.asarray(pose_a)[:3, 3] - np.asarray(pose_b)[:3, 3]))


def make_pair(points: np.ndarray, pose: np.ndarray | None, rng: np.random.Generator,
              sensor: "Sensor | str" = "kitti-hdl64", max_offset: float = 3.0, flip_p: float = 0.5,
              drop: float = 0.05) -> Pair:
    """Two augmented views of one scan for the similarity loss.

    View a: a random yaw shift. View b: the viewpoint moved by up to ``max_offset`` metres in
    the ground plane (re-projected, so occlusions differ), its own yaw shift, and ``drop``
    point dropout. With probability ``flip_p`` both views are mirrored. The pair carries
    T_a_b and the distance between the two origins.
    """
    sensor = get_sensor(sensor)
    pose = np.eye(4) if pose is None else np.asarray(pose, dtype=np.float64)
    base = Augmented(np.asarray(points), pose, np.eye(4))
    if rng.random() < flip_p:
        base = flip(base.points, base.pose)
    W = sensor.width
    a = compose(base, yaw_shift(base.points, int(rng.integers(0, W)), sensor, base.pose))
    r = max_offset * math.sqrt(rng.random())
    th = rng.uniform(0, 2 * math.pi)
    b = compose(base, reproject(base.points, (r * math.cos(th), r * math.sin(th), 0.0), sensor, base.pose))
    b = compose(b, yaw_shift(b.points, int(rng.integers(0, W)), sensor, b.pose))
    if drop > 0:
        ri = b.range_image
        d = dropout(b.points, drop, rng, b.pose)
        b = compose(b, d)
        b.range_image = None if ri is None else project(b.points, sensor)
    rel = relative_pose(a.pose, b.pose)
    return Pair(a, b, rel, float(np.linalg.norm(rel[:3, 3])))
