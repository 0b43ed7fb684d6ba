"""Procedural street scenes: materials, mesh primitives, the block layout and :func:`build_scene`
(one open3d triangle mesh inside a ``RaycastingScene``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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
#: Per material id (index): the extra dropout probability of a return (glass, tyres).
MAT_DROP = np.zeros(len(MATERIALS), dtype=np.float32)
#: Per material id: how far (m, mean) a ray penetrates before it returns (foliage, grass).
MAT_PEN = np.zeros(len(MATERIALS), dtype=np.float32)
for _n, (_i, _lo, _hi, _d, _p) in MATERIALS.items():
    MAT_DROP[_i], MAT_PEN[_i] = _d, _p
#: Per material id: random scatter of returns along the surface normal (m; leaves around a crown).
MAT_ROUGH = np.zeros(len(MATERIALS), dtype=np.float32)
MAT_ROUGH[11] = 0.04
#: Per material id: ground unevenness (m, RMS), scaling :func:`ground_bumps`, a fixed smooth
#: bump field over the world (0.6-3 m wavelengths), the same in every scan, so rings wave gently
#: instead of jittering.
MAT_BUMP = np.zeros(len(MATERIALS), dtype=np.float32)
MAT_BUMP[[0, 1, 12]] = (0.02, 0.022, 0.03)
_bump_rng = np.random.default_rng(20240)
_BUMP_ANG = _bump_rng.uniform(0, 2 * np.pi, 6)
_BUMP_K = 2 * np.pi / _bump_rng.uniform(0.6, 3.0, 6)
_BUMP_KX = (_BUMP_K * np.cos(_BUMP_ANG)).astype(np.float64)
_BUMP_KY = (_BUMP_K * np.sin(_BUMP_ANG)).astype(np.float64)
_BUMP_PH = _bump_rng.uniform(0, 2 * np.pi, 6)
del _bump_rng


def ground_bumps(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The unit-RMS ground bump field at world (x, y)."""
    f = np.zeros(len(x))
    for kx, ky, ph in zip(_BUMP_KX, _BUMP_KY, _BUMP_PH):
        f += np.sin(kx * x + ky * y + ph)
    return f / math.sqrt(len(_BUMP_KX) / 2)


def _mid(name: str) -> int:
    return MATERIALS[name][0]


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
