"""Spherical projection of a scan to a range image, eq. (1) of the paper, and its inverse.

    u = ½·[1 − atan2(y, x)/π]·W
    v = [1 − (asin(z/r) − f_down)/f]·H,   f = f_up − f_down

``f_down`` is the (negative) elevation of the bottom edge, so ``asin(z/r) − f_down`` is the
paper's "pitch + |f_down|" (the OverlapNet convention for KITTI, +3/−25 deg at 64×900).
A fitted sensor with one row per laser (``Sensor.laser_rows``) replaces the row of eq. (1) by
the nearest laser's (apparent elevation with the laser's vertical offset, tilt removed) and
stores the range from that laser's origin; its inverse fires each row from its laser.
Where several points fall in one pixel the nearest wins (the vertex map). Points dropped on the
way are counted in :class:`ProjectionStats`, never lost silently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sensor import Sensor, tilt_matrix
from .sensor.lasers import rotate

__all__ = ["ProjectionStats", "RangeImage", "project", "unproject", "pixel_directions"]


@dataclass
class ProjectionStats:
    """How many input points went where."""

    input: int = 0
    nonfinite: int = 0
    zero_range: int = 0
    out_of_fov: int = 0
    beyond_max_range: int = 0
    occluded: int = 0  # lost to a nearer point in the same pixel
    kept: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @property
    def dropped(self) -> int:
        return self.nonfinite + self.zero_range + self.out_of_fov + self.beyond_max_range


@dataclass
class RangeImage:
    """``range`` is H×W float32 metres with 0 meaning no return; ``index`` holds the winning
    input point per pixel (−1 where empty), so attributes such as intensity can follow."""

    range: np.ndarray
    index: np.ndarray
    sensor: Sensor
    stats: ProjectionStats

    @property
    def mask(self) -> np.ndarray:
        return self.range > 0


def project(points: np.ndarray, sensor: Sensor, azimuth: np.ndarray | None = None) -> RangeImage:
    """Project an N×3 (or N×≥3) array to ``sensor``'s range image by eq. (1). ``azimuth``:
    atan2(y, x) of every point when the caller has it (the points coder's, to 1e-15 rad), used
    for the columns of eq. (1) instead of computing it again."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return _project(points, sensor, azimuth)


def _project(points: np.ndarray, sensor: Sensor, azimuth=None) -> RangeImage:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError("points must be an N×3 array")
    H, W = sensor.shape
    stats = ProjectionStats(input=int(pts.shape[0]))
    # float32 keeps the hot path within budget; ranges are exact to ~1e-7 relative
    ft = np.float64 if pts.dtype == np.float64 else np.float32
    x = np.ascontiguousarray(pts[:, 0], dtype=ft)
    y = np.ascontiguousarray(pts[:, 1], dtype=ft)
    z = np.ascontiguousarray(pts[:, 2], dtype=ft)
    r = np.sqrt(x * x + y * y + z * z)

    finite = np.isfinite(r)
    stats.nonfinite = int(np.count_nonzero(~finite))
    nonzero = r > 1e-6
    stats.zero_range = int(np.count_nonzero(finite & ~nonzero))
    ok = finite & nonzero
    if sensor.max_range is not None:
        far = ok & (r > sensor.max_range)
        stats.beyond_max_range = int(np.count_nonzero(far))
        ok &= ~far

    if sensor.laser_rows:
        a = sensor.lasers.assign(np.stack([x, y, z], axis=1))
        inside = a.row >= 0
        v = np.maximum(a.row, 0).astype(np.int32)
        yaw = np.arctan2(a.xyz[:, 1], a.xyz[:, 0]).astype(ft)
        r = np.where(ok, a.range, r).astype(ft)
    else:
        yaw = np.arctan2(y, x) if azimuth is None else np.asarray(azimuth).astype(ft)
        pitch = np.arcsin(np.clip(z / r, -1.0, 1.0))
        vf = (ft(1.0) - (pitch - ft(np.radians(sensor.fov_down))) / ft(np.radians(sensor.fov))) * ft(H)
        inside = (vf >= 0.0) & (vf < H)  # NaN compares False
        v = np.clip(vf, 0, H - 1).astype(np.int32)
    stats.out_of_fov = int(np.count_nonzero(ok & ~inside))
    ok &= inside

    # every point gets a pixel; dropped points go to a spare bin at H*W (no gathers needed)
    u = (ft(0.5) * (ft(1.0) - yaw / ft(np.pi)) * ft(W)).astype(np.int32)
    np.clip(u, 0, W - 1, out=u)  # yaw = −π lands on u = W
    pix = v * np.int32(W) + u
    pix[~ok] = H * W

    best = np.full(H * W + 1, np.inf, dtype=ft)
    np.minimum.at(best, pix, r)
    win = np.flatnonzero(r == best[pix])
    win = win[pix[win] < H * W]
    index = np.full(H * W, -1, dtype=np.int64)
    index[pix[win]] = win  # exact ties: the later point wins, deterministically
    img = best[: H * W].astype(np.float32)
    img[index < 0] = 0.0
    # float32 may round a tiny range to 0; keep such pixels marked valid
    img[(img == 0) & (index >= 0)] = np.float32(1e-6)
    stats.kept = int(np.count_nonzero(index >= 0))
    stats.occluded = int(np.count_nonzero(ok)) - stats.kept
    return RangeImage(img.reshape(H, W), index.reshape(H, W), sensor, stats)


def pixel_directions(sensor: Sensor) -> np.ndarray:
    """Unit ray through every pixel centre, H×W×3 (the inverse of eq. (1) at r = 1; with a row
    per laser, along the laser's elevation, in the sensor's frame)."""
    H, W = sensor.shape
    u = np.arange(W, dtype=np.float64) + 0.5
    v = np.arange(H, dtype=np.float64) + 0.5
    yaw = (1.0 - 2.0 * u / W) * np.pi
    if sensor.laser_rows:
        pitch = np.radians(np.asarray(sensor.lasers.elevations, dtype=np.float64))
    else:
        pitch = (1.0 - v / H) * np.radians(sensor.fov) + np.radians(sensor.fov_down)
    cp = np.cos(pitch)[:, None]
    d = np.empty((H, W, 3))
    d[..., 0] = cp * np.cos(yaw)[None, :]
    d[..., 1] = cp * np.sin(yaw)[None, :]
    d[..., 2] = np.sin(pitch)[:, None]
    return d


_DIR_CACHE: dict[tuple, np.ndarray] = {}


def unproject(range_image: np.ndarray, sensor: Sensor, dtype=np.float32) -> np.ndarray:
    """Points at pixel centres for every pixel with range > 0, in row-major pixel order."""
    key = sensor.geometry
    dirs = _DIR_CACHE.get(key)
    if dirs is None:
        if len(_DIR_CACHE) > 64:
            _DIR_CACHE.clear()
        dirs = _DIR_CACHE.setdefault(key, pixel_directions(sensor))
    img = np.asarray(range_image, dtype=np.float64)
    if img.shape != sensor.shape:
        raise ValueError(f"range image {img.shape} does not match sensor {sensor.shape}")
    m = img > 0
    pts = dirs[m] * img[m][:, None]
    if sensor.laser_rows:
        t = sensor.lasers
        if t.offsets is not None:
            pts[:, 2] += np.broadcast_to(t.offset_array()[:, None], img.shape)[m]
        if t.tilt is not None:
            pts = rotate(pts, tilt_matrix(t.tilt).T)  # sensor frame back to the cloud's: R^T
    return pts.astype(dtype)
