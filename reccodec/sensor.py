"""Sensor model: vertical field of view and range-image resolution (eq. 1 of the paper).

A :class:`Sensor` fixes how a scan is projected to an H×W range image. Presets are keyed by
stable names; ``auto`` estimates the field of view and the row count from a cloud's elevations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import SensorError

__all__ = ["Sensor", "PRESETS", "get_sensor", "estimate_sensor", "preset_names"]


@dataclass(frozen=True)
class Sensor:
    """A spinning LiDAR as seen by the projection.

    ``fov_up`` and ``fov_down`` are the elevations (degrees) of the image's top and bottom
    edges; ``fov_down`` is negative below the horizon. ``height`` × ``width`` is the range-image
    size. ``max_range`` (metres) drops farther returns when set.
    """

    name: str
    fov_up: float
    fov_down: float
    height: int
    width: int
    max_range: float | None = None
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fov_up) and math.isfinite(self.fov_down)):
            raise SensorError("sensor field of view must be finite")
        if self.fov_up <= self.fov_down:
            raise SensorError(f"sensor fov_up ({self.fov_up}) must exceed fov_down ({self.fov_down})")
        if not (-90.0 <= self.fov_down and self.fov_up <= 90.0):
            raise SensorError("sensor field of view must lie within [-90, 90] degrees")
        if not (1 <= int(self.height) <= 4096 and 1 <= int(self.width) <= 65536):
            raise SensorError(f"bad sensor resolution {self.height}x{self.width}")
        if self.max_range is not None and not (self.max_range > 0 and math.isfinite(self.max_range)):
            raise SensorError("sensor max_range must be positive")

    @property
    def fov(self) -> float:
        """Total vertical field of view f = |f_up| + |f_down| in degrees (for f_down < 0 < f_up)."""
        return self.fov_up - self.fov_down

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.height), int(self.width))

    def to_dict(self) -> dict:
        """The form stored in a `.rec` header (see docs/FORMAT.md)."""
        d = {
            "name": self.name,
            "fov_up": float(self.fov_up),
            "fov_down": float(self.fov_down),
            "height": int(self.height),
            "width": int(self.width),
        }
        if self.max_range is not None:
            d["max_range"] = float(self.max_range)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Sensor":
        try:
            return cls(
                name=str(d.get("name", "custom")),
                fov_up=float(d["fov_up"]),
                fov_down=float(d["fov_down"]),
                height=int(d["height"]),
                width=int(d["width"]),
                max_range=None if d.get("max_range") is None else float(d["max_range"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SensorError(f"bad sensor description: {exc}") from None

    def summary(self) -> str:
        mr = f", max range {self.max_range:g} m" if self.max_range else ""
        return f"{self.name}: {self.fov_up:+.2f}/{self.fov_down:+.2f} deg, {self.height}x{self.width}{mr}"


PRESETS: dict[str, Sensor] = {
    s.name: s
    for s in [
        # The OverlapNet / RecNet convention for KITTI's Velodyne HDL-64E.
        Sensor("kitti-hdl64", 3.0, -25.0, 64, 900, description="Velodyne HDL-64E, KITTI, 64x900 (paper)"),
        # Same sensor at close to its native azimuth resolution (~0.17 deg at 10 Hz).
        Sensor("hdl64", 3.0, -25.0, 64, 2048, description="Velodyne HDL-64E, full resolution 64x2048"),
        Sensor("hdl32", 10.67, -30.67, 32, 1024, description="Velodyne HDL-32E"),
        # The paper's LTU variant (Ouster OS1-32 at 32x450).
        Sensor("os1-32", 16.6, -16.6, 32, 450, description="Ouster OS1-32 (paper's LTU variant)"),
        Sensor("os1-64", 16.6, -16.6, 64, 1024, description="Ouster OS1-64"),
        Sensor("os1-128", 22.5, -22.5, 128, 1024, description="Ouster OS1-128"),
        Sensor("vlp16", 15.0, -15.0, 16, 1800, description="Velodyne VLP-16 (Puck)"),
    ]
}

_ALIASES = {"kitti": "kitti-hdl64", "hdl64e": "hdl64", "hdl-64e": "hdl64", "hdl32e": "hdl32", "vlp-16": "vlp16"}


def preset_names() -> list[str]:
    return list(PRESETS)


def get_sensor(spec: "str | Sensor | dict", points: np.ndarray | None = None) -> Sensor:
    """Resolve a preset name, ``auto`` (needs ``points``), a dict, or a ``Sensor``."""
    if isinstance(spec, Sensor):
        return spec
    if isinstance(spec, dict):
        return Sensor.from_dict(spec)
    name = str(spec).strip().lower()
    name = _ALIASES.get(name, name)
    if name == "auto":
        if points is None:
            raise SensorError("--sensor auto needs a point cloud to estimate from")
        return estimate_sensor(points)
    if name in PRESETS:
        return PRESETS[name]
    raise SensorError(f"unknown sensor {spec!r}; choose one of: auto, {', '.join(PRESETS)}")


_STANDARD_ROWS = (16, 32, 64, 128)


def estimate_sensor(points: np.ndarray) -> Sensor:
    """Estimate the vertical FOV and the beam count from the elevation distribution.

    Rings of a spinning LiDAR are counted within narrow azimuth slices; the count is
    snapped to the nearest standard beam count (16/32/64/128), and the FOV spans the 0.05 % to
    99.95 % elevation quantiles padded by half a beam spacing. The width is that of the preset
    with the same row count (the learned model's resolution where there is one).
    """
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    r = np.linalg.norm(xyz, axis=1)
    xyz, r = xyz[r > 1e-3], r[r > 1e-3]
    if len(r) < 100:
        raise SensorError("--sensor auto needs at least 100 valid points to estimate a sensor")
    elev = np.degrees(np.arcsin(np.clip(xyz[:, 2] / r, -1.0, 1.0)))
    lo, hi = np.quantile(elev, [0.0005, 0.9995])
    rows = _count_rings(xyz, elev)
    rows = min(_STANDARD_ROWS, key=lambda n: abs(math.log(n / max(rows, 1))))
    pad = 0.5 * (hi - lo) / max(rows - 1, 1)
    fov_up, fov_down = round(float(hi + pad), 2), round(float(lo - pad), 2)
    width = {16: 1800, 32: 1024, 64: 900, 128: 1024}[rows]
    match = _closest_preset(fov_up, fov_down, rows)
    desc = f"estimated {rows} rings from elevations {lo:+.2f}..{hi:+.2f} deg"
    if match is not None:
        desc += f"; matches preset {match.name}"
        return Sensor(match.name, match.fov_up, match.fov_down, match.height, match.width, description=desc)
    return Sensor("auto", fov_up, fov_down, rows, width, description=desc)


def _count_rings(xyz: np.ndarray, elev: np.ndarray) -> int:
    """Count rings as distinct elevations inside narrow azimuth slices.

    Within a 0.5-degree slice each ring contributes points of almost one elevation, and
    neighbouring rings are at least ~0.3 degrees apart; a gap over 0.2 degrees starts a new
    ring. The 95th percentile over slices is robust to rings that see only sky.
    """
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    sl = np.floor((az + 180.0) / 0.5).astype(np.int64)
    order = np.lexsort((elev, sl))
    s, e = sl[order], elev[order]
    new = np.ones(len(e), dtype=bool)
    new[1:] = (s[1:] != s[:-1]) | (np.diff(e) > 0.2)
    counts = np.bincount(s, weights=new)
    counts = counts[counts > 0]
    return int(round(float(np.percentile(counts, 95))))


def _closest_preset(fov_up: float, fov_down: float, rows: int) -> Sensor | None:
    """The preset with this row count whose FOV holds the estimate (1-degree slack) and of
    which the estimate covers at least 70 % (rings that saw only sky or nothing shrink it)."""
    best = None
    for s in PRESETS.values():
        if s.height != rows or s.name == "hdl64":
            continue
        if fov_up > s.fov_up + 1.0 or fov_down < s.fov_down - 1.0:
            continue
        if min(fov_up, s.fov_up) - max(fov_down, s.fov_down) < 0.7 * s.fov:
            continue
        err = abs(s.fov_up - fov_up) + abs(s.fov_down - fov_down)
        if best is None or err < best[0]:
            best = (err, s)
    return None if best is None else best[1]
