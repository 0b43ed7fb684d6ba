"""Sensor side of the simulator: per-laser beam models (:class:`BeamModel`) and the raycasting
:class:`Simulator` (noise, dropouts, ego occlusion, rolling shutter)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import RecError, SensorError
from ..sensor import HDL64E_TABLE, Sensor, get_sensor
from ..sensor.presets import ALIASES, PATTERN_SPECS
from .scene import Scene, MAT_BUMP, MAT_DROP, MAT_PEN, MAT_ROUGH, ground_bumps
from .trajectory import rot_exp, rot_log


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


#: Velodyne HDL-64E S2 as in KITTI: the preset's laser table (fitted to KITTI 00), 2156 firings
#: per turn at 10 Hz (0.167 deg on average).
HDL64E = BeamModel(
    "hdl64e", HDL64E_TABLE.elevations, 2156, HDL64E_TABLE.offsets, max_range=120.0, half_step_every=7,
    description="Velodyne HDL-64E S2 (KITTI), 64 beams, non-uniform",
)


@dataclass(frozen=True)
class PatternModel:
    """A solid-state LiDAR with a non-repetitive scan pattern (:data:`~reccodec.sensor.presets.PATTERN_SPECS`):
    ``rays`` per frame along a Risley-prism ``rosette`` over ``fov`` (horizontal, vertical
    degrees) about the forward (x) axis. Each frame starts where the pattern stands at a time
    drawn from the scan's generator, so no two frames share their rays. ``slots``: the time
    steps of the frame's rolling shutter."""

    name: str
    fov: tuple[float, float]
    rays: int
    rate_hz: float = 10.0
    prism_hz: tuple[float, float] = (121.57, -77.73)
    pattern: str = "rosette"
    max_range: float = 190.0
    min_range: float = 1.0
    range_sigma: float = 0.02
    dropout: float = 0.01
    ego_occluder: bool = False
    slots: int = 200
    description: str = field(default="", compare=False)

    @property
    def beams(self) -> int:
        return 0

    def directions(self, start: float) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (rays × 3) of a frame starting ``start`` seconds into the pattern,
        and each ray's time slot."""
        if self.pattern != "rosette":
            raise SensorError(f"unknown scan pattern {self.pattern!r}")
        n = int(self.rays)
        t = start + np.arange(n) / (n * self.rate_hz)
        w1, w2 = (2 * np.pi * f for f in self.prism_hz)
        # two prisms of equal deflection: the sum of two turning unit vectors spans radius 2
        u = 0.5 * (np.cos(w1 * t) + np.cos(w2 * t))
        v = 0.5 * (np.sin(w1 * t) + np.sin(w2 * t))
        az = np.radians(0.5 * self.fov[0]) * u
        el = np.radians(0.5 * self.fov[1]) * v
        ce = np.cos(el)
        d = np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], 1)
        slot = np.minimum((np.arange(n) * self.slots) // n, self.slots - 1)
        return d, slot


def pattern_model(name: str) -> PatternModel | None:
    """The :class:`PatternModel` of a solid-state preset name, or None."""
    key = ALIASES.get(name.strip().lower(), name.strip().lower())
    for spec in PATTERN_SPECS:
        if spec["name"] == key:
            return PatternModel(spec["name"], tuple(spec["fov"]), int(spec["rays"]), float(spec["rate_hz"]),
                                tuple(spec["prism_hz"]), spec["pattern"], float(spec["max_range"]),
                                float(spec["min_range"]), description=spec["description"])
    return None


def _from_table(sensor: Sensor, max_range: float) -> BeamModel:
    # the preset's laser table: published Velodyne angles; Ouster beams at the image's row centres
    t = sensor.lasers
    return BeamModel(sensor.name, t.elevations, t.columns, t.offsets or (), max_range=max_range,
                     description=f"{sensor.description}, {len(t)} beams")


def beam_model(sensor: "str | Sensor | BeamModel | PatternModel") -> "BeamModel | PatternModel":
    """The beam model for a sensor preset name (``kitti-hdl64`` and ``hdl64`` give the HDL-64E;
    ``livox-avia`` and ``livox-mid40`` a solid-state :class:`PatternModel`)."""
    if isinstance(sensor, (BeamModel, PatternModel)):
        return sensor
    if isinstance(sensor, str) and pattern_model(sensor) is not None:
        return pattern_model(sensor)
    if isinstance(sensor, str) and sensor.strip().lower() in ("hdl64e", "hdl-64e", "kitti", "kitti-hdl64", "hdl64"):
        return HDL64E
    s = get_sensor(sensor)
    if s.name in ("kitti-hdl64", "hdl64"):
        return HDL64E
    if s.lasers is None:
        raise SensorError(f"no beam model for sensor {s.name!r}")
    return _from_table(s, 120.0 if s.name.startswith("os1") or s.name == "hdl32" else 100.0)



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

    def __init__(self, scene: Scene, beams: "BeamModel | PatternModel | str" = HDL64E, nthreads: int = 0):
        self.scene = scene
        self.beams = beam_model(beams)
        self.nthreads = int(nthreads)
        bm = self.beams
        if isinstance(bm, PatternModel):
            # the head does not spin: a frame's rays sweep the pattern over its period, slot by slot
            self._s = (np.arange(bm.slots) + 0.5) / bm.slots - 0.5
            return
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
        self._set_rays(d[keep], o[keep], col[keep])
        # the head spins clockwise, from the rear through the front (the frame's time) to the rear
        phi = np.angle(np.exp(1j * az))
        phi[np.isclose(phi, -np.pi)] = np.pi
        self._s = -phi / (2 * np.pi)  # fraction of a frame period relative to the frame time

    def _set_rays(self, d: np.ndarray, o: np.ndarray, col: np.ndarray) -> None:
        """The rays to cast: directions, origins (sensor frame) and each ray's column (time step)."""
        self._d = np.ascontiguousarray(d)
        self._o = np.ascontiguousarray(o)
        self._col = col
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
            axis, ang = rot_log(R0.T @ np.asarray(other)[:3, :3])
            Rs[m] = R0 @ rot_exp(axis, f * ang)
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
        if isinstance(bm, PatternModel):
            # a non-repetitive pattern: each frame starts where the prisms stand at a drawn time
            d, slot = bm.directions(float(rng.uniform(0.0, 3600.0)))
            self._set_rays(d, np.zeros_like(d), slot)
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
        pen = MAT_PEN[mat]
        r = th + bm.range_sigma * g - pen * np.log(np.maximum(u[0], 1e-6)) * (pen > 0)
        # received signal against a soft detection threshold (80 % albedo seen at 120 m)
        sig = alb * np.sqrt(np.maximum(cosi, 1e-3)) / np.maximum(r, 0.5) ** 2
        thr = 0.8 / 120.0**2
        p_det = 1.0 / (1.0 + (thr / np.maximum(sig, 1e-12)) ** 3)
        p_ret = p_det * (1.0 - MAT_DROP[mat]) * (1.0 - bm.dropout)
        ok = (u[1] < p_ret) & (r >= bm.min_range) & (r <= bm.max_range)
        sel = hit[ok]
        r = r[ok]
        # world hit (plus leaf scatter along the normal), ground bumps, then the frame of ``pose``
        mk = mat[ok]
        rough = MAT_ROUGH[mk] * g2[ok]
        w = [ow[k][sel] + dwh[k][ok] * r + nrm[k][ok] * rough for k in range(3)]
        gi = np.flatnonzero(MAT_BUMP[mk] > 0)
        w[2][gi] += MAT_BUMP[mk[gi]] * ground_bumps(w[0][gi], w[1][gi])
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
