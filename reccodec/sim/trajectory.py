"""Loop drives over a scene's block network: :func:`plan_trajectory` and :func:`loop_summary`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import RecError
from .kitti import FRAME_PERIOD, MOUNT_HEIGHT
from .scene import CityLayout


# Trajectory

# The route over the grid nodes (i, j), driven cyclically: a loop around the first block,
# then the same block the other way round (opposite-direction revisits), then wider loops.
_ROUTE = [
    (0, 0), (1, 0), (1, 1), (0, 1),
    (0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2), (0, 1), (1, 1), (1, 0),
    (0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (2, 1), (2, 0), (1, 0), (1, 1), (0, 1),
    (0, 0), (1, 0), (2, 0), (3, 0), (3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (0, 3), (0, 2), (0, 1),
]


@dataclass
class Trajectory:
    """Poses ``T_world_velo`` (n, 4, 4), timestamps (s) and headings (rad) of a drive."""

    poses: np.ndarray
    times: np.ndarray
    headings: np.ndarray

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def __len__(self) -> int:
        return len(self.poses)


def _lane_path(lay: CityLayout, n_nodes: int, ds: float = 0.05):
    """Dense (x, y) samples of the driven lane (right-hand traffic) with rounded corners."""
    nodes = [lay.node(*_ROUTE[k % len(_ROUTE)]) for k in range(n_nodes)]
    off = lay.lane_offset
    right = lambda d: np.array([d[1], -d[0]])  # noqa: E731
    W = []
    dirs = [(nodes[k + 1] - nodes[k]) / np.linalg.norm(nodes[k + 1] - nodes[k]) for k in range(n_nodes - 1)]
    W.append(nodes[0] + off * right(dirs[0]))
    for k in range(1, n_nodes - 1):
        di, do = dirs[k - 1], dirs[k]
        if abs(di @ do) > 0.99:
            W.append(nodes[k] + off * right(di))
        else:
            W.append(nodes[k] + off * (right(di) + right(do)))
    W.append(nodes[-1] + off * right(dirs[-1]))
    pts = [W[0][None]]
    arcs = [np.zeros(1, bool)]
    cur = W[0]
    for k in range(1, len(W) - 1):
        di, do = dirs[k - 1], dirs[k]
        turn = di[0] * do[1] - di[1] * do[0]
        if abs(di @ do) > 0.99:
            continue
        r = 9.0 if turn > 0 else 6.0
        t1 = W[k] - r * di
        t2 = W[k] + r * do
        seg = _sample_line(cur, t1, ds)
        pts.append(seg)
        arcs.append(np.zeros(len(seg), bool))
        s = 1.0 if turn > 0 else -1.0
        cen = t1 + r * s * np.array([-di[1], di[0]])
        a1 = math.atan2(t1[1] - cen[1], t1[0] - cen[0])
        na = max(2, int(r * np.pi / 2 / ds))
        ang = a1 + s * np.linspace(0, np.pi / 2, na + 1)[1:]
        arc = cen + r * np.stack([np.cos(ang), np.sin(ang)], 1)
        pts.append(arc)
        arcs.append(np.ones(len(arc), bool))
        cur = t2
    seg = _sample_line(cur, W[-1], ds)
    pts.append(seg)
    arcs.append(np.zeros(len(seg), bool))
    return np.concatenate(pts), np.concatenate(arcs)


def _sample_line(a, b, ds):
    L = float(np.linalg.norm(b - a))
    n = max(1, int(L / ds))
    t = np.arange(1, n + 1) / n
    return a + (b - a) * t[:, None]


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_log(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Axis (unit 3-vector) and angle (radians) of a rotation matrix; the inverse of :func:`rot_exp`
    (the z axis and 0 for the identity)."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(w) / 2
    c = (np.trace(R) - 1) / 2
    ang = math.atan2(s, c)
    if s < 1e-12:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return w / (2 * s), ang


def rot_exp(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotations about one unit axis by many angles (radians; Rodrigues), (n, 3, 3); the inverse of
    :func:`rot_log`. The simulator's rolling shutter interpolates poses with the pair."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.asarray(angles, float)[:, None, None]
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


def plan_trajectory(layout: CityLayout, n_frames: int, seed: int | None = None,
                    mount_height: float = MOUNT_HEIGHT) -> Trajectory:
    """Drive the route at ~0.8-0.9 m per frame (10 Hz), slower in turns; poses follow the terrain."""
    if n_frames < 1:
        raise RecError("a trajectory needs at least one frame")
    rng = np.random.default_rng([int(layout.seed if seed is None else seed), 2])
    base = rng.uniform(0.82, 0.9)
    need = n_frames * 1.0 + 50.0
    n_nodes = 3
    while True:
        xy, arc = _lane_path(layout, n_nodes)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        if s[-1] >= need:
            break
        n_nodes += 4
    # speed per metre of path: slower in turns, smoothed, with a slow random drift
    grid = np.arange(0.0, s[-1], 1.0)
    in_arc = np.interp(grid, s, arc.astype(float))
    k = np.ones(15) / 15
    slow = np.convolve(in_arc, k, mode="same")
    drift = np.convolve(rng.normal(0, 1, len(grid)), np.ones(40) / 40, mode="same") * 0.25
    v = base * (1 - 0.16 * slow) * (1 + 0.25 * drift)
    sp = np.empty(n_frames)
    sp[0] = 5.0
    for i in range(1, n_frames):
        sp[i] = sp[i - 1] + float(np.interp(sp[i - 1], grid, v))
    x = np.interp(sp, s, xy[:, 0])
    y = np.interp(sp, s, xy[:, 1])
    xa = np.interp(sp + 1.0, s, xy[:, 0]) - np.interp(sp - 1.0, s, xy[:, 0])
    ya = np.interp(sp + 1.0, s, xy[:, 1]) - np.interp(sp - 1.0, s, xy[:, 1])
    yaw = np.arctan2(ya, xa)
    # the car rests on the (cambered) road: slope from the wheel contact points
    cy, sy = np.cos(yaw), np.sin(yaw)
    rh = layout.road_height
    gf = (rh(x + 1.3 * cy, y + 1.3 * sy) - rh(x - 1.3 * cy, y - 1.3 * sy)) / 2.6
    gl = (rh(x - 0.8 * sy, y + 0.8 * cy) - rh(x + 0.8 * sy, y - 0.8 * cy)) / 1.6
    z = rh(x, y)
    wob = np.radians(0.15) * rng.normal(size=(n_frames, 2))
    # the scanner sits slightly tilted on the car (KITTI's ground plane leans ~1.4 deg left and
    # ~0.6 deg forward in the velodyne frame)
    roll0, pitch0 = np.radians(rng.normal(0.9, 0.25)), np.radians(rng.normal(0.6, 0.2))
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        f = np.array([cy[i], sy[i], gf[i]])
        f /= np.linalg.norm(f)
        left = np.array([-sy[i], cy[i], gl[i]])
        left -= (left @ f) * f
        left /= np.linalg.norm(left)
        up = np.cross(f, left)
        Rv = np.stack([f, left, up], 1)
        Rm = _rot_x(roll0 + wob[i, 0]) @ _rot_y(pitch0 + wob[i, 1])
        T = np.eye(4)
        T[:3, :3] = Rv @ Rm
        T[:3, 3] = np.array([x[i], y[i], z[i]]) + mount_height * up
        poses[i] = T
    times = np.arange(n_frames) * FRAME_PERIOD
    return Trajectory(poses, times, yaw)


def loop_summary(positions: np.ndarray, headings: np.ndarray, times: np.ndarray,
                 radius: float = 3.0, min_gap: float = 30.0) -> dict:
    """Frames that revisit a place: within ``radius`` m (in the plane) of a frame at least
    ``min_gap`` s earlier; a revisit is opposite if the headings differ by more than 90 deg
    (measured against the nearest such earlier frame)."""
    from scipy.spatial import cKDTree

    p = np.asarray(positions, float)[:, :2]
    t = np.asarray(times, float)
    h = np.asarray(headings, float)
    tree = cKDTree(p)
    revisit = np.zeros(len(p), bool)
    opposite = np.zeros(len(p), bool)
    pairs = tree.query_ball_point(p, radius)
    for j, cand in enumerate(pairs):
        cand = [i for i in cand if t[j] - t[i] >= min_gap]
        if not cand:
            continue
        revisit[j] = True
        i = min(cand, key=lambda i: float(np.sum((p[i] - p[j]) ** 2)))
        opposite[j] = math.cos(h[j] - h[i]) < 0
    closure = None
    if len(p) > 1:
        far = np.flatnonzero(np.cumsum(np.r_[0, np.linalg.norm(np.diff(p, axis=0), axis=1)]) > 50.0)
        near = far[np.linalg.norm(p[far] - p[0], axis=1) <= radius] if len(far) else far
        if len(near):
            closure = int(near[0])
    return {
        "frames": int(len(p)),
        "revisits": int(revisit.sum()),
        "opposite": int(opposite.sum()),
        "revisit_mask": revisit,
        "opposite_mask": opposite,
        "radius": radius,
        "min_gap": min_gap,
        "closes_at": closure,
        "duration": float(t[-1] - t[0]) if len(t) else 0.0,
        "length": float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0,
    }
