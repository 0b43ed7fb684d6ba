"""Procedural LiDAR simulator: outdoor street scenes, raycast scans, KITTI-layout output.

The paper trains RecNet on KITTI 03-10 and evaluates on 00 (Sec. IV); here only 60 real scans
exist, so training data is made by simulation. A scene is a closed block network (ground with
slopes, road camber and curbs, façades with recessed windows and doors, parked cars, poles,
trees, bushes and hedges, walls and fences) built as one open3d triangle mesh and raycast with
``open3d.t.geometry.RaycastingScene``, one scan per pose. The drive follows a fixed route over
the blocks that closes loops and revisits streets in both directions, so place-recognition
pairs (the similarity loss, eq. 5) exist at known distances.

Sensor model (:class:`BeamModel`, :class:`Simulator`): per-laser elevations and vertical origin
offsets (the HDL-64E table is fitted to KITTI 00), KITTI's firing azimuths, the sensor 1.73 m
above the road and slightly tilted on the car, the ego car's roof hiding the lowest beams,
2 cm range noise, ground unevenness, leaf penetration, dropouts on glass, dark and grazing
surfaces, no return into the sky or beyond 120 m, and a rolling shutter: each column is fired
from the pose at its own time and the cloud is de-skewed to the frame's pose, as in KITTI.

Output is the KITTI odometry layout, so one loader reads sim and real data alike:
``sequences/XX/velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance), ``poses/XX.txt`` (left
camera poses, ``T_world_cam = T_world_velo · Tr⁻¹``), ``sequences/XX/calib.txt`` (KITTI 00's
calibration) and ``sequences/XX/times.txt``. Everything is a pure function of the seed.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .errors import RecError, SensorError
from .sensor import Sensor, get_sensor

__all__ = [
    "BeamModel",
    "HDL64E",
    "beam_model",
    "CityLayout",
    "Scene",
    "build_scene",
    "plan_trajectory",
    "Trajectory",
    "Simulator",
    "loop_summary",
    "write_sequence",
    "check_target",
    "SimResult",
    "KITTI00_CALIB",
    "KITTI00_TR",
    "MATERIALS",
]

# --------------------------------------------------------------------------------------------
# KITTI conventions

#: KITTI odometry sequence 00 calibration (P0..P3 camera matrices, Tr velodyne -> left camera).
KITTI00_CALIB = (
    "P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 0.000000000000e+00\n"
    "P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 0.000000000000e+00\n"
    "P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 3.779761000000e-03\n"
    "P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 4.915215000000e-03\n"
    "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
    "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
    "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n"
)


def _tr_from_calib(text: str) -> np.ndarray:
    for line in text.splitlines():
        if line.startswith("Tr:"):
            tr = np.eye(4)
            tr[:3, :4] = np.array(line.split()[1:13], dtype=np.float64).reshape(3, 4)
            return tr
    raise RecError("calibration has no Tr line")


#: KITTI 00's velodyne -> left camera transform as 4x4.
KITTI00_TR = _tr_from_calib(KITTI00_CALIB)

FRAME_PERIOD = 0.1  # s, 10 Hz
MOUNT_HEIGHT = 1.73  # m, KITTI's Velodyne above the road

# --------------------------------------------------------------------------------------------
# Beam models


@dataclass(frozen=True)
class BeamModel:
    """A spinning LiDAR: per-laser elevation (degrees, top first) and vertical origin offset
    (metres), azimuth steps per revolution, range limits, noise and dropout."""

    name: str
    elevations: tuple[float, ...]
    azimuth_steps: int
    vertical_offsets: tuple[float, ...] = ()
    max_range: float = 120.0
    min_range: float = 0.9
    range_sigma: float = 0.02
    dropout: float = 0.01
    ego_occluder: bool = True
    half_step_every: int = 0
    description: str = field(default="", compare=False)

    @property
    def beams(self) -> int:
        return len(self.elevations)

    @property
    def rays(self) -> int:
        return self.beams * self.azimuth_steps

    def azimuths(self) -> np.ndarray:
        """Firing azimuths (radians, counter-clockwise from ahead). With ``half_step_every`` = n,
        every n-th step is half as long (KITTI's HDL-64E: six 0.18 deg steps, then 0.09 deg)."""
        A = self.azimuth_steps
        n = self.half_step_every
        if n <= 1:
            return np.arange(A) * (2 * np.pi / A)
        steps = np.ones(A)
        steps[n - 1::n] = 0.5
        pos = np.concatenate([[0.0], np.cumsum(steps[:-1])])
        return pos * (2 * np.pi / steps.sum())

    def offsets(self) -> np.ndarray:
        if self.vertical_offsets:
            return np.asarray(self.vertical_offsets, dtype=np.float64)
        return np.zeros(self.beams)


def _hdl64e_table() -> tuple[tuple[float, ...], tuple[float, ...]]:
    # Upper block: 32 lasers +1.93 .. -8.63 deg (~1/3 deg); lower block: 32 lasers -8.9 .. -24.7
    # (~1/2 deg). The laser origins sit above the sensor origin (upper ~0.2 m, lower 0.1..0 m),
    # so close returns appear higher than the laser's own elevation, as in KITTI's calibrated
    # clouds. Upper-block figures are fitted to KITTI 00 rings (z against horizontal range).
    upper = np.linspace(1.93, -8.63, 32)
    lower = np.linspace(-8.9, -24.7, 32)
    elev = np.concatenate([upper, lower])
    offs = np.concatenate([np.linspace(0.212, 0.182, 32), np.linspace(0.10, 0.0, 32)])
    return tuple(np.round(elev, 4).tolist()), tuple(np.round(offs, 4).tolist())


_E64, _O64 = _hdl64e_table()
#: Velodyne HDL-64E S2 as in KITTI: 2156 firings per turn at 10 Hz (0.167 deg on average).
HDL64E = BeamModel(
    "hdl64e", _E64, 2156, _O64, max_range=120.0, half_step_every=7, description="Velodyne HDL-64E S2 (KITTI), 64 beams, non-uniform"
)


def _uniform(sensor: Sensor, az: int, name: str, max_range: float) -> BeamModel:
    # beams at row centres of the preset's image, so each ring maps to its own row
    H = sensor.height
    step = sensor.fov / H
    elev = tuple(float(sensor.fov_up - (i + 0.5) * step) for i in range(H))
    return BeamModel(name, elev, az, max_range=max_range, description=f"{sensor.description}, uniform beams")


def beam_model(sensor: "str | Sensor | BeamModel") -> BeamModel:
    """The beam model for a sensor preset name (``kitti-hdl64`` and ``hdl64`` give the HDL-64E)."""
    if isinstance(sensor, BeamModel):
        return sensor
    if isinstance(sensor, str) and sensor.strip().lower() in ("hdl64e", "hdl-64e", "kitti", "kitti-hdl64", "hdl64"):
        return HDL64E
    s = get_sensor(sensor)
    if s.name in ("kitti-hdl64", "hdl64"):
        return HDL64E
    az = {"hdl32": 2048, "os1-32": 1024, "os1-64": 1024, "os1-128": 1024, "vlp16": 1800}.get(s.name)
    if az is None:
        raise SensorError(f"no beam model for sensor {s.name!r}")
    return _uniform(s, az, s.name, 120.0 if s.name.startswith("os1") or s.name == "hdl32" else 100.0)


# --------------------------------------------------------------------------------------------
# Materials: albedo range, extra dropout, foliage-like penetration (m)

MATERIALS: dict[str, tuple[int, float, float, float, float]] = {
    # name: (id, albedo lo, albedo hi, dropout, penetration)
    "road": (0, 0.16, 0.26, 0.0, 0.0),
    "sidewalk": (1, 0.25, 0.38, 0.0, 0.0),
    "curb": (2, 0.30, 0.42, 0.0, 0.0),
    "facade": (3, 0.25, 0.55, 0.0, 0.0),
    "glass": (4, 0.05, 0.15, 0.3, 0.0),
    "paint": (5, 0.04, 0.60, 0.02, 0.0),
    "carglass": (6, 0.05, 0.10, 0.25, 0.0),
    "tire": (7, 0.02, 0.05, 0.3, 0.0),
    "metal": (8, 0.30, 0.50, 0.0, 0.0),
    "sign": (9, 0.85, 0.99, 0.0, 0.0),
    "bark": (10, 0.20, 0.32, 0.0, 0.0),
    "foliage": (11, 0.30, 0.45, 0.12, 0.25),
    "grass": (12, 0.35, 0.50, 0.0, 0.03),
    "wall": (13, 0.28, 0.45, 0.0, 0.0),
    "roof": (14, 0.10, 0.25, 0.0, 0.0),
    "person": (15, 0.20, 0.40, 0.0, 0.0),
}
_MAT_DROP = np.zeros(len(MATERIALS), dtype=np.float32)
_MAT_PEN = np.zeros(len(MATERIALS), dtype=np.float32)
for _n, (_i, _lo, _hi, _d, _p) in MATERIALS.items():
    _MAT_DROP[_i], _MAT_PEN[_i] = _d, _p
# leaves scatter returns around the crown surface (m, random, along the normal)
_MAT_ROUGH = np.zeros(len(MATERIALS), dtype=np.float32)
_MAT_ROUGH[11] = 0.04
# ground unevenness (m, RMS): a fixed smooth bump field over the world (0.6-3 m
# wavelengths), the same in every scan, so rings wave gently instead of jittering
_MAT_BUMP = np.zeros(len(MATERIALS), dtype=np.float32)
_MAT_BUMP[[0, 1, 12]] = (0.02, 0.022, 0.03)
_bump_rng = np.random.default_rng(20240)
_BUMP_ANG = _bump_rng.uniform(0, 2 * np.pi, 6)
_BUMP_K = 2 * np.pi / _bump_rng.uniform(0.6, 3.0, 6)
_BUMP_KX = (_BUMP_K * np.cos(_BUMP_ANG)).astype(np.float64)
_BUMP_KY = (_BUMP_K * np.sin(_BUMP_ANG)).astype(np.float64)
_BUMP_PH = _bump_rng.uniform(0, 2 * np.pi, 6)
del _bump_rng


def _bumps(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The unit-RMS ground bump field at world (x, y)."""
    f = np.zeros(len(x))
    for kx, ky, ph in zip(_BUMP_KX, _BUMP_KY, _BUMP_PH):
        f += np.sin(kx * x + ky * y + ph)
    return f / math.sqrt(len(_BUMP_KX) / 2)


def _mid(name: str) -> int:
    return MATERIALS[name][0]


# --------------------------------------------------------------------------------------------
# Mesh primitives (numpy vertices / triangles)


class _MeshBuilder:
    """Collects triangles with a material id and an albedo per triangle."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.V: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.M: list[np.ndarray] = []
        self.A: list[np.ndarray] = []
        self.nv = 0

    def albedo(self, mat: str) -> float:
        _, lo, hi, _, _ = MATERIALS[mat]
        return float(self.rng.uniform(lo, hi))

    def add(self, V: np.ndarray, F: np.ndarray, mat, albedo=None) -> None:
        """``mat`` is a name or a per-triangle id array; ``albedo`` a float or per-triangle array."""
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        if isinstance(mat, str):
            m = np.full(len(F), _mid(mat), dtype=np.uint8)
            a = np.full(len(F), self.albedo(mat) if albedo is None else albedo, dtype=np.float32)
        else:
            m = np.asarray(mat, dtype=np.uint8)
            a = np.asarray(albedo, dtype=np.float32)
        self.V.append(V)
        self.F.append(F + self.nv)
        self.M.append(m)
        self.A.append(a)
        self.nv += len(V)

    def arrays(self):
        return (
            np.concatenate(self.V).astype(np.float32),
            np.concatenate(self.F).astype(np.uint32),
            np.concatenate(self.M),
            np.concatenate(self.A),
        )


# faces of a unit box: -x, +x, -y, +y, -z, +z (two triangles each)
_BOX_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
_BOX_F = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
    dtype=np.int64,
)


def _frame_box(o, u, lo, hi) -> np.ndarray:
    """Vertices of a box given in a local frame: origin ``o`` (x, y, z), unit ``u`` (2D) along
    the local x axis; ``lo``/``hi`` are local (x, y, z) extents (local y = left of u)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    loc = lo + _BOX_V * (hi - lo)
    ux, uy = u
    x = o[0] + loc[:, 0] * ux - loc[:, 1] * uy
    y = o[1] + loc[:, 0] * uy + loc[:, 1] * ux
    return np.stack([x, y, o[2] + loc[:, 2]], axis=1)


def _cylinder(c, r, z0, z1, n=8):
    a = np.arange(n) * 2 * np.pi / n
    ring = np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], 1)
    V = np.concatenate([np.c_[ring, np.full(n, z0)], np.c_[ring, np.full(n, z1)], [[c[0], c[1], z1]]])
    i = np.arange(n)
    j = (i + 1) % n
    side = np.concatenate([np.stack([i, j, j + n], 1), np.stack([i, j + n, i + n], 1)])
    top = np.stack([i + n, j + n, np.full(n, 2 * n)], 1)
    return V, np.concatenate([side, top])


def _icosphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5**0.5) / 2
    V = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    F = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    V = [np.array(v, float) / np.linalg.norm(v) for v in V]
    for _ in range(subdiv):
        cache: dict = {}
        nf = []

        def mid(a, b):
            k = (min(a, b), max(a, b))
            if k not in cache:
                m = V[a] + V[b]
                V.append(m / np.linalg.norm(m))
                cache[k] = len(V) - 1
            return cache[k]

        for a, b, c in F:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        F = nf
    return np.array(V), np.array(F, dtype=np.int64)


_ICO = {k: _icosphere(k) for k in (1, 2)}


def _blob(rng, c, radii, subdiv=2, rough=0.22):
    """Irregular closed blob (tree crown, bush): a noisy ellipsoid."""
    V, F = _ICO[subdiv]
    d = rng.normal(size=(3, 3))
    ph = rng.uniform(0, 2 * np.pi, 3)
    f = rng.uniform(1.5, 3.5, 3)
    s = 1 + 0.5 * rough * np.sin(V @ d.T * f + ph).sum(1) / 1.5 + rough * rng.uniform(-0.5, 0.5, len(V))
    P = V * s[:, None] * np.asarray(radii, float) + np.asarray(c, float)
    return P, F


def _superquadric(c, axes, eps, u, subdiv=2):
    """A rounded box (superellipsoid): ``axes`` semi-axes along (u, left of u, z)."""
    V, F = _ICO[subdiv]
    P = np.sign(V) * np.abs(V) ** np.asarray(eps, float) * np.asarray(axes, float)
    ux, uy = u
    X = c[0] + P[:, 0] * ux - P[:, 1] * uy
    Y = c[1] + P[:, 0] * uy + P[:, 1] * ux
    return np.stack([X, Y, c[2] + P[:, 2]], 1), F


# --------------------------------------------------------------------------------------------
# Layout


@dataclass(frozen=True)
class Terrain:
    """Smooth ground height h(x, y): three long-wavelength waves (slopes up to a few percent)."""

    amp: tuple[float, float, float]
    wave: tuple[tuple[float, float], ...]  # wave vectors (rad/m)
    phase: tuple[float, float, float]

    def height(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        h = np.zeros(np.broadcast(x, y).shape)
        for a, (kx, ky), p in zip(self.amp, self.wave, self.phase):
            h = h + a * np.sin(kx * x + ky * y + p)
        return h

    def gradient(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        gx = np.zeros(np.broadcast(x, y).shape)
        gy = np.zeros_like(gx)
        for a, (kx, ky), p in zip(self.amp, self.wave, self.phase):
            c = a * np.cos(kx * x + ky * y + p)
            gx = gx + c * kx
            gy = gy + c * ky
        return gx, gy


@dataclass(frozen=True)
class CityLayout:
    """A closed grid of streets. ``xs``/``ys`` are street centre lines; blocks lie between them
    and an outer ring of blocks closes the city. ``road_half`` is centre line to curb."""

    seed: int
    xs: tuple[float, ...]
    ys: tuple[float, ...]
    road_half: float
    lane_offset: float
    ring_depth: float
    terrain: Terrain

    @classmethod
    def generate(cls, seed: int) -> "CityLayout":
        rng = np.random.default_rng([int(seed), 0])
        # first block small so that even a short drive closes a loop around it
        px = [rng.uniform(38.0, 42.0)] + list(rng.uniform(50.0, 78.0, 2))
        py = [rng.uniform(38.0, 42.0)] + list(rng.uniform(50.0, 78.0, 2))
        xs = tuple(np.round(np.concatenate([[0.0], np.cumsum(px)]), 3).tolist())
        ys = tuple(np.round(np.concatenate([[0.0], np.cumsum(py)]), 3).tolist())
        amp = tuple(rng.uniform([0.6, 0.4, 0.2], [2.0, 1.2, 0.5]).tolist())
        waves = []
        for lam in (rng.uniform(280, 420), rng.uniform(160, 260), rng.uniform(60, 110)):
            a = rng.uniform(0, 2 * np.pi)
            k = 2 * np.pi / lam
            waves.append((k * math.cos(a), k * math.sin(a)))
        terrain = Terrain(amp, tuple(waves), tuple(rng.uniform(0, 2 * np.pi, 3).tolist()))
        return cls(int(seed), xs, ys, float(rng.uniform(5.8, 6.6)), float(rng.uniform(1.1, 1.35)),
                   float(rng.uniform(24.0, 34.0)), terrain)

    camber: float = 0.02  # road cross slope from the crown down to the curbs

    def road_height(self, x, y):
        """Road surface: terrain, lowered away from the nearest street centre line (camber)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        dx = np.min(np.abs(x[..., None] - np.asarray(self.xs)), axis=-1)
        dy = np.min(np.abs(y[..., None] - np.asarray(self.ys)), axis=-1)
        d = np.minimum(np.minimum(dx, dy), self.road_half)
        return self.terrain.height(x, y) - self.camber * d

    @property
    def extent(self) -> tuple[float, float, float, float]:
        m = self.road_half + self.ring_depth + 15.0
        return (self.xs[0] - m, self.xs[-1] + m, self.ys[0] - m, self.ys[-1] + m)

    def node(self, i: int, j: int) -> np.ndarray:
        return np.array([self.xs[i], self.ys[j]])

    def blocks(self) -> list[tuple[tuple[float, float, float, float], tuple[bool, bool, bool, bool], bool]]:
        """Block rectangles (x0, x1, y0, y1) with the sides that face a street (-x, +x, -y, +y)
        and whether the block is part of the outer ring."""
        hw = self.road_half
        D = self.ring_depth
        xs, ys = self.xs, self.ys
        out = []
        for i in range(len(xs) - 1):
            for j in range(len(ys) - 1):
                out.append(((xs[i] + hw, xs[i + 1] - hw, ys[j] + hw, ys[j + 1] - hw), (True, True, True, True), False))
        x0, x1, y0, y1 = xs[0] - hw, xs[-1] + hw, ys[0] - hw, ys[-1] + hw
        out.append(((x0 - D, x0, y0 - D, y1 + D), (False, True, False, False), True))
        out.append(((x1, x1 + D, y0 - D, y1 + D), (True, False, False, False), True))
        out.append(((x0, x1, y0 - D, y0), (False, False, False, True), True))
        out.append(((x0, x1, y1, y1 + D), (False, False, True, False), True))
        return out


# --------------------------------------------------------------------------------------------
# Scene


@dataclass
class Scene:
    """A built city: the raycasting scene plus per-triangle material and albedo."""

    layout: CityLayout
    raycaster: object  # open3d.t.geometry.RaycastingScene
    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    albedo: np.ndarray
    build_seconds: float = 0.0

    @property
    def n_triangles(self) -> int:
        return int(len(self.triangles))

    def to_legacy_mesh(self):
        """The scene as an ``open3d.geometry.TriangleMesh`` (for viewing)."""
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
            o3d.utility.Vector3iVector(self.triangles.astype(np.int32)),
        )
        m.compute_triangle_normals()
        return m

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance of world points to the nearest surface."""
        import open3d as o3d

        q = o3d.core.Tensor(np.ascontiguousarray(points[:, :3], dtype=np.float32))
        return self.raycaster.compute_distance(q).numpy()


def _build_ground(b: _MeshBuilder, lay: CityLayout, res: float = 1.0) -> None:
    x0, x1, y0, y1 = lay.extent
    nx = int(math.ceil((x1 - x0) / res)) + 1
    ny = int(math.ceil((y1 - y0) / res)) + 1
    gx, gy = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, ny), indexing="ij")
    z = lay.road_height(gx, gy)
    V = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1)
    F = _grid_faces(nx, ny)
    b.add(V, F, "road")


def _grid_faces(nx: int, ny: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    return np.concatenate([np.stack([a, a + ny, a + ny + 1], 1), np.stack([a, a + ny + 1, a + 1], 1)])


def _build_slab(b: _MeshBuilder, lay: CityLayout, rect, curb_h: float, mat: str, rough: float = 0.0, res=2.0):
    """A raised block surface following the terrain, with vertical curb faces."""
    x0, x1, y0, y1 = rect
    nx = max(2, int(math.ceil((x1 - x0) / res)) + 1)
    ny = max(2, int(math.ceil((y1 - y0) / res)) + 1)
    gx, gy = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, ny), indexing="ij")
    z = lay.terrain.height(gx, gy) + curb_h
    if rough:
        z = z + b.rng.uniform(-rough, rough, z.shape)
    V = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1)
    b.add(V, _grid_faces(nx, ny), mat)
    # curb: boundary ring of the grid, dropped to below the road
    ring = [(i, 0) for i in range(nx)] + [(nx - 1, j) for j in range(1, ny)]
    ring += [(i, ny - 1) for i in range(nx - 2, -1, -1)] + [(0, j) for j in range(ny - 2, 0, -1)]
    idx = np.array([i * ny + j for i, j in ring])
    top = V[idx]
    bot = top.copy()
    bot[:, 2] = lay.terrain.height(top[:, 0], top[:, 1]) - 0.1 - lay.camber * lay.road_half
    n = len(idx)
    Vc = np.concatenate([top, bot])
    k = np.arange(n)
    m = (k + 1) % n
    Fc = np.concatenate([np.stack([k, m, m + n], 1), np.stack([k, m + n, k + n], 1)])
    b.add(Vc, Fc, "curb")


def _ground_z(lay: CityLayout, pts) -> float:
    pts = np.asarray(pts, float).reshape(-1, 2)
    return float(lay.terrain.height(pts[:, 0], pts[:, 1]).min())


def _building(b: _MeshBuilder, a, u, width, depth, height, base, style, rng):
    """A building whose street façade starts at ``a`` along ``u`` (2D unit), extending ``depth``
    into the block (to the left of u). Windows and doors are
    recesses: the core box is set back and a skin of spandrels and piers covers the rest."""
    o = np.array([a[0], a[1], base])
    bot = -0.6
    rec = rng.uniform(0.12, 0.35)
    fac_alb = b.albedo("facade")
    # core box (its front face shows through the openings as glass)
    V = _frame_box(o, u, (0, rec, bot), (width, depth, height))
    mats = np.full(12, _mid("facade"), np.uint8)
    mats[4:6] = _mid("glass")  # local -y face = street side
    mats[10:12] = _mid("roof")
    alb = np.full(12, fac_alb, np.float32)
    alb[4:6] = b.albedo("glass")
    alb[10:12] = b.albedo("roof")
    b.add(V, _BOX_F, mats, alb)
    if style == "plain" or width < 3.0:
        b.add(_frame_box(o, u, (0, 0, bot), (width, rec, height)), _BOX_F, "facade", fac_alb)
        return
    fh = rng.uniform(2.8, 3.5)
    gf = rng.uniform(3.0, 4.2) if style == "urban" else fh
    ww = rng.uniform(0.9, 1.7)
    wh = rng.uniform(1.2, 1.8)
    sill = rng.uniform(0.7, 1.0)
    pitch = ww + rng.uniform(0.9, 2.4)
    nwin = max(1, int((width - 1.0) // pitch))
    margin = (width - nwin * pitch) / 2
    starts = margin + (pitch - ww) / 2 + pitch * np.arange(nwin)

    def piers(z0, z1, openings):
        """Skin between ``z0`` and ``z1`` with (start, width) openings left as recesses."""
        edges = [0.0]
        for s, w in sorted(openings):
            if s > edges[-1] and s + w < width:
                edges += [s, s + w]
        edges.append(width)
        for k in range(0, len(edges), 2):
            if edges[k + 1] - edges[k] > 1e-3:
                b.add(_frame_box(o, u, (edges[k], 0, z0), (edges[k + 1], rec, z1)), _BOX_F, "facade", fac_alb)

    def band(z0, z1):
        if z1 > z0:
            b.add(_frame_box(o, u, (0, 0, z0), (width, rec, z1)), _BOX_F, "facade", fac_alb)

    wins = [(s, ww) for s in starts]
    if style == "urban":  # plinth, shop windows and doors, then a band
        sw = rng.uniform(2.0, 4.0)
        n_shop = max(1, int(width // (sw + 1.5)))
        s0 = (width - n_shop * (sw + 1.5)) / 2 + 0.75
        band(bot, 0.4)
        piers(0.4, gf - 0.5, [(s0 + (sw + 1.5) * k, sw) for k in range(n_shop)])
        band(gf - 0.5, gf)
    else:  # a door and ground-floor windows
        door = (float(rng.uniform(0.3, 0.7) * width), 1.1)
        others = [w for w in wins if abs(w[0] - door[0]) > ww + 1.2]
        piers(bot, sill, [door])
        piers(sill, 2.2, [door] + others)
        band(2.2, gf)
    z = gf
    floor = 0
    while True:
        zs = gf + floor * fh + sill
        if zs + wh > height - 0.5:
            break
        band(z, zs)
        piers(zs, zs + wh, wins)
        if rng.random() < 0.12:  # a balcony slab
            a0 = rng.uniform(0, max(0.1, width - 3))
            b.add(_frame_box(o, u, (a0, -1.2, zs - 0.25), (min(width, a0 + 3), 0, zs - 0.05)), _BOX_F, "wall")
        z = zs + wh
        floor += 1
    band(z, height)


def _tree(b: _MeshBuilder, rng, x, y, z, scale=1.0, base=None):
    h0 = (rng.uniform(1.5, 3.0) if base is None else base) * scale
    r = rng.uniform(0.12, 0.28) * scale
    V, F = _cylinder((x, y), r, z - 0.3, z + h0 + 0.5, n=7)
    b.add(V, F, "bark")
    R = rng.uniform(1.5, 3.4) * scale
    for k in range(int(rng.integers(1, 4))):
        c = (x + rng.normal(0, 0.4 * R), y + rng.normal(0, 0.4 * R), z + h0 + R * rng.uniform(0.7, 1.2) + k * 0.4 * R)
        P, Fb = _blob(rng, c, (R * rng.uniform(0.7, 1.0), R * rng.uniform(0.7, 1.0), R * rng.uniform(0.6, 1.0)),
                      2, rough=0.3)
        b.add(P, Fb, "foliage")


def _bush(b: _MeshBuilder, rng, x, y, z, length=None, yaw=0.0):
    L = rng.uniform(0.8, 2.4) if length is None else length
    Wd = rng.uniform(0.6, 1.6)
    H = rng.uniform(0.6, 2.0) if length is None else rng.uniform(1.0, 2.2)
    P, F = _blob(rng, (0, 0, 0), (L / 2, Wd / 2, H / 2), 1, rough=0.3)
    c, s = math.cos(yaw), math.sin(yaw)
    P = np.c_[x + P[:, 0] * c - P[:, 1] * s, y + P[:, 0] * s + P[:, 1] * c, z + H / 2 - 0.1 + P[:, 2]]
    b.add(P, F, "foliage")


def _car(b: _MeshBuilder, rng, c, u, z):
    """A parked car: rounded body and cabin (superellipsoids) and four wheels."""
    van = rng.random() > 0.85
    L = rng.uniform(4.8, 5.5) if van else rng.uniform(3.8, 4.9)
    W = rng.uniform(1.7, 1.95)
    hb = rng.uniform(1.0, 1.2) if van else rng.uniform(0.85, 1.0)
    hr = hb + (rng.uniform(0.7, 0.9) if van else rng.uniform(0.45, 0.6))
    # a third of parked cars are black or dark grey: weak returns, often none
    paint = float(rng.uniform(0.02, 0.08)) if rng.random() < 0.35 else b.albedo("paint")
    # dark underbody between the wheels (rays below the body line find no return)
    b.add(_frame_box((c[0], c[1], z), u, (-L / 2 + 0.3, -W / 2 + 0.1, 0.12), (L / 2 - 0.3, W / 2 - 0.1, 0.4)), _BOX_F, "tire")
    V, F = _superquadric((c[0], c[1], z + (0.3 + hb) / 2), (L / 2, W / 2, (hb - 0.3) / 2), (0.35, 0.3, 0.5), u)
    b.add(V, F, "paint", paint)
    off = -0.1 * L if not van else -0.05 * L
    cl = (0.5 if not van else 0.75) * L
    cz = hb - 0.05
    cc = (c[0] + u[0] * off, c[1] + u[1] * off, cz)
    V, F = _superquadric(cc, (cl / 2, W / 2 - 0.08, hr - cz), (0.45, 0.35, 0.4), u)
    roof = V[F].mean(1)[:, 2] > cz + 0.8 * (hr - cz)
    mats = np.where(roof, _mid("paint"), _mid("carglass")).astype(np.uint8)
    alb = np.where(roof, paint, b.albedo("carglass")).astype(np.float32)
    b.add(V, F, mats, alb)
    for sx in (-1, 1):
        for sy in (-1, 1):
            wx = c[0] + u[0] * sx * (L / 2 - 0.8) - u[1] * sy * (W / 2 - 0.12)
            wy = c[1] + u[1] * sx * (L / 2 - 0.8) + u[0] * sy * (W / 2 - 0.12)
            b.add(_frame_box((wx, wy, z), u, (-0.32, -0.11, -0.05), (0.32, 0.11, 0.62)), _BOX_F, "tire")


def _pole(b: _MeshBuilder, rng, x, y, z, toward):
    kind = rng.random()
    if kind < 0.6:  # street lamp
        h = rng.uniform(5.0, 8.5)
        V, F = _cylinder((x, y), rng.uniform(0.07, 0.13), z - 0.3, z + h, n=8)
        b.add(V, F, "metal")
        arm = rng.uniform(0.8, 2.0)
        Va = _frame_box((x, y, z + h - 0.2), toward, (0, -0.05, 0), (arm, 0.05, 0.1))
        b.add(Va, _BOX_F, "metal")
        Vl = _frame_box((x, y, z + h - 0.35), toward, (arm - 0.3, -0.18, 0), (arm + 0.3, 0.18, 0.2))
        b.add(Vl, _BOX_F, "metal")
    elif kind < 0.9:  # sign post
        h = rng.uniform(2.2, 3.0)
        V, F = _cylinder((x, y), 0.04, z - 0.3, z + h, n=6)
        b.add(V, F, "metal")
        side = np.array([-toward[1], toward[0]])
        Vs = _frame_box((x - side[0] * 0.3, y - side[1] * 0.3, z + h - 0.6), side, (0, -0.02, 0), (0.6, 0.0, 0.6))
        b.add(Vs, _BOX_F, "sign")
    else:  # bollard / utility box
        Vb = _frame_box((x, y, z), toward, (-0.3, -0.25, -0.2), (0.3, 0.25, rng.uniform(0.9, 1.5)))
        b.add(Vb, _BOX_F, "metal")


def _fence(b: _MeshBuilder, rng, a, u, length, z_of, kind):
    """A fence, wall or hedge along ``length`` metres from ``a`` in direction ``u``."""
    if length < 0.5:
        return
    if kind == "wall":
        h = rng.uniform(0.8, 2.2)
        z = z_of(a + u * length / 2)
        b.add(_frame_box((a[0], a[1], z - 0.4), u, (0, -0.12, 0), (length, 0.12, h + 0.4)), _BOX_F, "wall")
    elif kind == "hedge":
        s = 0.0
        while s < length - 0.3:
            seg = min(length - s, rng.uniform(2.0, 4.0))
            p = a + u * (s + seg / 2)
            _bush(b, rng, p[0], p[1], z_of(p), length=seg * 1.15, yaw=math.atan2(u[1], u[0]))
            s += seg
    else:  # picket / rail fence
        h = rng.uniform(0.9, 1.6)
        z = z_of(a + u * length / 2)
        gap = rng.uniform(0.08, 0.2)
        alb = b.albedo("wall")
        for s in np.arange(0.0, length, 2.4):
            b.add(_frame_box((a[0], a[1], z - 0.3), u, (s, -0.05, 0), (s + 0.1, 0.05, h + 0.35)), _BOX_F, "wall", alb)
        for zr in (0.25 * h, 0.8 * h):
            b.add(_frame_box((a[0], a[1], z + zr), u, (0, -0.02, 0), (length, 0.02, 0.07)), _BOX_F, "wall", alb)
        if rng.random() < 0.6:
            n = int(length // (0.05 + gap))
            ss = np.arange(n) * (0.05 + gap)
            Vs = [_frame_box((a[0], a[1], z + 0.1), u, (s, 0.02, 0), (s + 0.05, 0.04, h)) for s in ss]
            if Vs:
                V = np.concatenate(Vs)
                F = np.concatenate([_BOX_F + 8 * k for k in range(len(Vs))])
                b.add(V, F, "wall", alb)


def _side_frame(rect, side):
    """Start point, unit along the side (block on the left) and the length of a block side."""
    x0, x1, y0, y1 = rect
    if side == 0:  # -x side, walk -y (block to the left = +x)
        return np.array([x0, y1]), np.array([0.0, -1.0]), y1 - y0
    if side == 1:  # +x side, walk +y
        return np.array([x1, y0]), np.array([0.0, 1.0]), y1 - y0
    if side == 2:  # -y side, walk +x
        return np.array([x0, y0]), np.array([1.0, 0.0]), x1 - x0
    return np.array([x1, y1]), np.array([-1.0, 0.0]), x1 - x0


def _build_block(b: _MeshBuilder, lay: CityLayout, rect, faces, ring: bool, rng):
    x0, x1, y0, y1 = rect
    curb = rng.uniform(0.1, 0.16)
    k = rng.random()
    if ring:
        kind = "urban" if k < 0.15 else "residential"
    else:
        kind = "urban" if k < 0.08 else ("park" if k < 0.2 else "residential")
    _build_slab(b, lay, rect, curb, "grass" if kind == "park" else "sidewalk", rough=0.04 if kind == "park" else 0.0)

    def zs(p):  # sidewalk top
        p = np.asarray(p, float)
        return float(lay.terrain.height(p[0], p[1])) + curb

    sw = rng.uniform(2.4, 3.6)
    inner = min(x1 - x0, y1 - y0)
    for side in range(4):
        if not faces[side]:
            continue
        a, u, L = _side_frame(rect, side)
        n_in = np.array([-u[1], u[0]])
        # street furniture on the sidewalk
        lined = rng.random() < (0.85 if kind != "urban" else 0.4)
        if lined:
            for s in np.arange(rng.uniform(3, 8), L - 3, rng.uniform(5, 9)):
                p = a + u * s + n_in * rng.uniform(0.8, 1.3)
                _tree(b, rng, p[0], p[1], zs(p), scale=rng.uniform(0.8, 1.4), base=rng.uniform(2.5, 4.0))
        for s in np.arange(rng.uniform(4, 15), L - 3, rng.uniform(18, 35)):
            p = a + u * s + n_in * 0.45
            _pole(b, rng, p[0], p[1], zs(p), -n_in)
        for _ in range(int(rng.poisson(0.6))):
            p = a + u * rng.uniform(2, L - 2) + n_in * rng.uniform(1.0, sw - 0.4)
            Vp = _frame_box((p[0], p[1], zs(p)), u, (-0.22, -0.2, 0), (0.22, 0.2, rng.uniform(1.55, 1.9)))
            b.add(Vp, _BOX_F, "person")
        # parked cars on the road beside the curb
        if rng.random() < 0.8:
            s = rng.uniform(8.0, 12.0)
            while s < L - 8.0:
                clen = 4.6
                p = a + u * (s + clen / 2) - n_in * rng.uniform(1.0, 1.15)
                if rng.random() < 0.85:
                    _car(b, rng, p, u if rng.random() < 0.8 else -u, float(lay.road_height(p[0], p[1])))
                s += clen + (rng.uniform(0.6, 3.0) if rng.random() < 0.8 else rng.uniform(5, 14))
        # frontage
        if kind == "park":
            fk = ["hedge", "fence", "none"][int(rng.integers(0, 3))]
            if fk != "none":
                _fence(b, rng, a + u * 1.0 + n_in * (sw - 0.3), u, L - 2.0, zs, fk)
            for _ in range(int(rng.integers(3, 8))):
                p = a + u * rng.uniform(3, L - 3) + n_in * rng.uniform(sw + 2, max(sw + 2.5, inner / 2 - 2))
                (_tree if rng.random() < 0.6 else _bush)(b, rng, p[0], p[1], zs(p))
            continue
        s = 0.0 if kind == "urban" else rng.uniform(0.5, 3.0)
        while s < L - 2.0:
            if kind == "urban":
                w = min(L - s, rng.uniform(8.0, 24.0))
                setback = sw + (0.0 if rng.random() < 0.7 else rng.uniform(0.3, 1.5))
                depth = min(rng.uniform(9.0, 15.0), inner / 2 - setback - 0.5) if not ring else lay.ring_depth - setback
                hgt = rng.uniform(9.0, 21.0)
                gapw = 0.0 if rng.random() < 0.8 else rng.uniform(3.0, 7.0)
                style = "urban" if rng.random() < 0.85 else "plain"
            else:
                w = min(L - s - 1.0, rng.uniform(8.0, 15.0))
                setback = sw + rng.uniform(4.0, 11.0)
                room = (lay.ring_depth - 1.0) if ring else inner / 2 - 0.5
                depth = min(rng.uniform(8.0, 12.0), room - setback)
                hgt = rng.uniform(6.0, 11.0)
                gapw = rng.uniform(3.0, 9.0)
                style = "house"
            if w > 2.5 and depth > 3.0:
                p = a + u * s + n_in * setback
                foot = [p, p + u * w, p + n_in * depth, p + u * w + n_in * depth]
                base = _ground_z(lay, foot) + curb
                _building(b, p, u, w, depth, hgt, base, style, rng)
                if kind == "residential":
                    fk = ["fence", "hedge", "wall", "none"][int(rng.choice(4, p=[0.2, 0.6, 0.07, 0.13]))]
                    if fk != "none":
                        _fence(b, rng, a + u * (s - 0.5) + n_in * (sw - 0.2), u, w + 1.0, zs, fk)
                    for _ in range(int(rng.integers(3, 11))):
                        q = a + u * rng.uniform(s - gapw / 2, s + w + gapw / 2) + n_in * rng.uniform(sw + 0.5, setback - 0.5)
                        _bush(b, rng, q[0], q[1], zs(q))
                    for _ in range(int(rng.random() < 0.9) + int(rng.random() < 0.6) + int(rng.random() < 0.3)):
                        q = a + u * (s + rng.uniform(-0.2, 1.2) * w) + n_in * rng.uniform(sw + 1.0, setback + 4)
                        _tree(b, rng, q[0], q[1], zs(q), scale=rng.uniform(0.7, 1.7))
                elif gapw > 0 and rng.random() < 0.5:
                    _fence(b, rng, a + u * (s + w) + n_in * (setback + 0.5), u, gapw, zs, "wall")
            s += w + gapw
    # a few courtyard trees (seen through gaps)
    if not ring:
        for _ in range(int(rng.integers(1, 6))):
            p = np.array([rng.uniform(x0 + 12, x1 - 12), rng.uniform(y0 + 12, y1 - 12)])
            if x1 - x0 > 26 and y1 - y0 > 26:
                _tree(b, rng, p[0], p[1], zs(p), scale=rng.uniform(1.0, 2.0))


def _build_tree_belt(b: _MeshBuilder, lay: CityLayout) -> None:
    """Tall trees around the town, closing the horizon above the outer blocks."""
    rng = b.rng
    x0, x1, y0, y1 = lay.extent
    m = 7.0
    x0, x1, y0, y1 = x0 + m, x1 - m, y0 + m, y1 - m
    for a, c in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        a, c = np.asarray(a), np.asarray(c)
        L = float(np.linalg.norm(c - a))
        for s in np.arange(rng.uniform(0, 6), L, rng.uniform(6, 9)):
            p = a + (c - a) * (s / L) + rng.normal(0, 1.5, 2)
            _tree(b, rng, p[0], p[1], float(lay.terrain.height(p[0], p[1])), scale=rng.uniform(1.4, 2.4))


def build_scene(seed: int = 0, layout: CityLayout | None = None) -> Scene:
    """Build the city for ``seed`` as one triangle mesh inside a ``RaycastingScene``."""
    import time

    import open3d as o3d

    t0 = time.perf_counter()
    lay = layout or CityLayout.generate(seed)
    b = _MeshBuilder(np.random.default_rng([int(lay.seed), 1]))
    _build_ground(b, lay)
    for rect, faces, ring in lay.blocks():
        _build_block(b, lay, rect, faces, ring, b.rng)
    _build_tree_belt(b, lay)
    V, F, M, A = b.arrays()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(V)
    mesh.triangle.indices = o3d.core.Tensor(F)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    # the BVH is built lazily on the first query: do it now so build time is counted here
    rc.cast_rays(o3d.core.Tensor(np.array([[0, 0, 100, 0, 0, -1]], dtype=np.float32)))
    return Scene(lay, rc, V, F, M, A, build_seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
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


def _rot_log(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Axis and angle of a rotation matrix."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(w) / 2
    c = (np.trace(R) - 1) / 2
    ang = math.atan2(s, c)
    if s < 1e-12:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return w / (2 * s), ang


def _rot_exp(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotations about one unit axis by many angles (Rodrigues), (n, 3, 3)."""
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


# --------------------------------------------------------------------------------------------
# Scans


class Simulator:
    """Raycasts scans of a :class:`Scene` with a :class:`BeamModel`.

    Per ray: first hit (``t_hit``), Gaussian range noise, foliage penetration, a return test on
    the received signal (albedo × cos(incidence)^0.5 / range²) with a soft threshold so dark,
    far or grazing surfaces drop out, per-material dropout (glass), random dropout, the ego
    car's roof blocking the lowest beams, and no return beyond ``max_range`` or into the sky.
    Points come out ring by ring (top ring first), each ring counter-clockwise from straight
    ahead, like KITTI's clouds.
    """

    def __init__(self, scene: Scene, beams: "BeamModel | str" = HDL64E, nthreads: int = 0):
        self.scene = scene
        self.beams = beam_model(beams)
        self.nthreads = int(nthreads)
        bm = self.beams
        el = np.radians(np.asarray(bm.elevations, float))
        A = bm.azimuth_steps
        az = bm.azimuths()
        ce = np.cos(el)[:, None]
        d = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(np.sin(el)[:, None], (len(el), A))], -1)
        o = np.zeros_like(d)
        o[..., 2] = bm.offsets()[:, None]
        d = d.reshape(-1, 3)
        o = o.reshape(-1, 3)
        col = np.broadcast_to(np.arange(A)[None], (len(el), A)).reshape(-1)
        keep = ~self._ego_blocked(o, d) if bm.ego_occluder else np.ones(len(d), bool)
        self._d = np.ascontiguousarray(d[keep])
        self._o = np.ascontiguousarray(o[keep])
        self._col = col[keep]
        # the head spins clockwise, from the rear through the front (the frame's time) to the rear
        phi = np.angle(np.exp(1j * az))
        phi[np.isclose(phi, -np.pi)] = np.pi
        self._s = -phi / (2 * np.pi)  # fraction of a frame period relative to the frame time
        if np.any(self._o[:, :2]):
            raise RecError("laser origins may only be offset vertically")
        self._dc = [np.ascontiguousarray(self._d[:, k], dtype=np.float32) for k in range(3)]
        self._oz = np.ascontiguousarray(self._o[:, 2], dtype=np.float32)
        self._rays = np.empty((len(self._d), 6), dtype=np.float32)

    @staticmethod
    def _ego_blocked(o: np.ndarray, d: np.ndarray, roof: float = -0.32,
                     front: float = 0.79, back: float = 1.0, side: float = 0.72) -> np.ndarray:
        """Rays that hit the ego car's roof: a plane ``roof`` m below the sensor origin with a
        half-elliptic footprint (``front``/``back`` and ``side`` semi-axes, metres). Fitted to
        the empty lowest rings ahead of and behind KITTI's car."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (roof - o[:, 2]) / d[:, 2]
        x = o[:, 0] + t * d[:, 0]
        y = o[:, 1] + t * d[:, 1]
        a = np.where(x > 0, front, back)
        return (t > 0) & ((x / a) ** 2 + (y / side) ** 2 < 1.0)

    def _sweep_poses(self, pose, before, after):
        """Per-column sensor poses during the sweep (R: A x 3 x 3, t: A x 3), interpolated
        from ``pose`` towards the neighbouring frames' poses."""
        pose = np.asarray(pose, float)
        if after is None:
            after = pose @ np.linalg.inv(np.linalg.inv(before) @ pose)
        if before is None:
            before = pose @ np.linalg.inv(np.linalg.inv(pose) @ after)
        s = self._s
        R0 = pose[:3, :3]
        Rs = np.empty((len(s), 3, 3))
        ts = np.empty((len(s), 3))
        for other, m in ((after, s >= 0), (before, s < 0)):
            f = np.abs(s[m])
            axis, ang = _rot_log(R0.T @ np.asarray(other)[:3, :3])
            Rs[m] = R0 @ _rot_exp(axis, f * ang)
            ts[m] = pose[:3, 3] + f[:, None] * (np.asarray(other)[:3, 3] - pose[:3, 3])
        return Rs, ts

    def scan(self, pose: np.ndarray, rng: np.random.Generator, before: np.ndarray | None = None,
             after: np.ndarray | None = None) -> np.ndarray:
        """One scan at ``pose`` (T_world_velo) as (N, 4) float32 x, y, z, reflectance.

        With the poses of the frames ``before`` and/or ``after``, every column is fired from the
        sensor's pose at its own time (the head turns once per frame) and the points are then
        de-skewed into ``pose``, as in KITTI's scans; without them the sensor stands still.
        """
        import open3d as o3d

        bm = self.beams
        R = np.asarray(pose[:3, :3], float)
        t = np.asarray(pose[:3, 3], float)
        rays = self._rays
        D, oz = self._dc, self._oz
        ow, dw = [], []
        # column arithmetic on contiguous float32 arrays (no BLAS: a threaded BLAS next to
        # open3d's thread pool is far slower here)
        if before is not None or after is not None:
            Rs, ts = self._sweep_poses(pose, before, after)
            Rs = Rs.astype(np.float32)
            ts = ts.astype(np.float32)
            col = self._col
            for k in range(3):
                r0, r1, r2 = Rs[:, k, 0][col], Rs[:, k, 1][col], Rs[:, k, 2][col]
                dw.append(r0 * D[0] + r1 * D[1] + r2 * D[2])
                ow.append(r2 * oz + ts[:, k][col])
        else:
            R32 = R.astype(np.float32)
            for k in range(3):
                dw.append(D[0] * R32[k, 0] + D[1] * R32[k, 1] + D[2] * R32[k, 2])
                ow.append(oz * R32[k, 2] + np.float32(t[k]))
        for k in range(3):
            rays[:, k] = ow[k]
            rays[:, 3 + k] = dw[k]
        ans = self.scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        th = ans["t_hit"].numpy()
        hit = np.flatnonzero(th <= bm.max_range)
        th = th[hit].astype(np.float64)
        prim = ans["primitive_ids"].numpy()[hit]
        nrm_all = ans["primitive_normals"].numpy()
        nrm = [nrm_all[:, k][hit] for k in range(3)]
        dwh = [dw[k][hit] for k in range(3)]
        cosi = np.abs(nrm[0] * dwh[0] + nrm[1] * dwh[1] + nrm[2] * dwh[2])
        mat = self.scene.material[prim]
        alb = self.scene.albedo[prim]
        n = len(hit)
        u = rng.random((3, n), dtype=np.float32)
        g = rng.standard_normal(n, dtype=np.float32)
        g2 = rng.standard_normal(n, dtype=np.float32)
        pen = _MAT_PEN[mat]
        r = th + bm.range_sigma * g - pen * np.log(np.maximum(u[0], 1e-6)) * (pen > 0)
        # received signal against a soft detection threshold (80 % albedo seen at 120 m)
        sig = alb * np.sqrt(np.maximum(cosi, 1e-3)) / np.maximum(r, 0.5) ** 2
        thr = 0.8 / 120.0**2
        p_det = 1.0 / (1.0 + (thr / np.maximum(sig, 1e-12)) ** 3)
        p_ret = p_det * (1.0 - _MAT_DROP[mat]) * (1.0 - bm.dropout)
        ok = (u[1] < p_ret) & (r >= bm.min_range) & (r <= bm.max_range)
        sel = hit[ok]
        r = r[ok]
        # world hit (plus leaf scatter along the normal), ground bumps, then the frame of ``pose``
        mk = mat[ok]
        rough = _MAT_ROUGH[mk] * g2[ok]
        w = [ow[k][sel] + dwh[k][ok] * r + nrm[k][ok] * rough for k in range(3)]
        gi = np.flatnonzero(_MAT_BUMP[mk] > 0)
        w[2][gi] += _MAT_BUMP[mk[gi]] * _bumps(w[0][gi], w[1][gi])
        for k in range(3):
            w[k] -= t[k]
        pts = np.empty((len(sel), 4), dtype=np.float32)
        for k in range(3):
            pts[:, k] = w[0] * R[0, k] + w[1] * R[1, k] + w[2] * R[2, k]
        # reflectance: albedo and incidence; weak returns (near the threshold) read as 0
        inten = 1.6 * alb[ok] * (0.5 + 0.5 * cosi[ok]) * (1.0 + 0.3 * (u[2][ok] - 0.5))
        inten[(sig[ok] < 3.0 * thr) | (u[2][ok] < 0.04)] = 0.0
        pts[:, 3] = np.round(np.clip(inten, 0.0, 1.0), 2)
        return pts


# --------------------------------------------------------------------------------------------
# Writing a sequence


@dataclass
class SimResult:
    out: str
    sequence: str
    trajectory: Trajectory
    summary: dict
    points: list[int]
    build_seconds: float
    scan_seconds: float
    triangles: int


def _fmt_rows(M: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in M)


def _atomic_write(path: str, data: bytes) -> None:
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def check_target(out: str, sequence: str, force: bool) -> bool:
    """Whether ``out`` already holds ``sequence``; raises unless ``force``."""
    seq_dir = os.path.join(out, "sequences", sequence)
    velo = os.path.join(seq_dir, "velodyne")
    taken = os.path.exists(os.path.join(out, "poses", f"{sequence}.txt")) or (
        os.path.isdir(velo) and any(f.endswith(".bin") for f in os.listdir(velo)))
    if taken and not force:
        raise RecError(f"{seq_dir} already holds a sequence (use -f to overwrite)")
    return taken


def write_sequence(out: str, n_scans: int = 200, seed: int = 0, sensor: "str | Sensor | BeamModel" = "kitti-hdl64",
                   sequence: str = "00", force: bool = False, nthreads: int = 0, min_gap: float = 30.0,
                   progress: Callable[[int], None] | None = None, scene: Scene | None = None) -> SimResult:
    """Simulate ``n_scans`` scans of seed ``seed``'s city and write them in the KITTI layout.

    ``scene`` may pass an already built ``build_scene(seed)`` to skip rebuilding it.
    """
    import time

    if n_scans < 1:
        raise RecError("need at least one scan")
    beams = beam_model(sensor)
    seq_dir = os.path.join(out, "sequences", sequence)
    velo = os.path.join(seq_dir, "velodyne")
    pose_path = os.path.join(out, "poses", f"{sequence}.txt")
    if check_target(out, sequence, force):
        for f in os.listdir(velo) if os.path.isdir(velo) else []:
            if f.endswith(".bin"):
                os.remove(os.path.join(velo, f))
    os.makedirs(velo, exist_ok=True)
    os.makedirs(os.path.dirname(pose_path), exist_ok=True)
    if scene is None:
        scene = build_scene(seed)
    elif scene.layout.seed != int(seed):
        raise RecError(f"scene was built for seed {scene.layout.seed}, not {seed}")
    traj = plan_trajectory(scene.layout, n_scans, seed)
    sim = Simulator(scene, beams, nthreads=nthreads)
    counts = []
    t0 = time.perf_counter()
    P = traj.poses
    for i, T in enumerate(P):
        before = P[i - 1] if i > 0 else None
        after = P[i + 1] if i + 1 < len(P) else None
        if before is None and after is None:
            after = T  # a single frame: standing still
        pts = sim.scan(T, np.random.default_rng([int(seed), 3, i]), before, after)
        _atomic_write(os.path.join(velo, f"{i:06d}.bin"), pts.astype("<f4").tobytes())
        counts.append(len(pts))
        if progress is not None:
            progress(1)
    scan_s = time.perf_counter() - t0
    inv_tr = np.linalg.inv(KITTI00_TR)
    cam = np.einsum("nij,jk->nik", traj.poses, inv_tr)[:, :3, :].reshape(-1, 12)
    _atomic_write(pose_path, _fmt_rows(cam).encode())
    _atomic_write(os.path.join(seq_dir, "calib.txt"), KITTI00_CALIB.encode())
    _atomic_write(os.path.join(seq_dir, "times.txt"), "".join(f"{t:.6e}\n" for t in traj.times).encode())
    summ = loop_summary(traj.positions, traj.headings, traj.times, min_gap=min_gap)
    return SimResult(out, sequence, traj, summ, counts, scene.build_seconds, scan_s, scene.n_triangles)
