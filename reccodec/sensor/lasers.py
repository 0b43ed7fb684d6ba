"""Per-laser table of a spinning LiDAR: elevations, vertical origin offsets, azimuth step, tilt.

A laser k fires along elevation ``e_k`` from an origin ``o_k`` metres above the sensor origin,
so a return at horizontal range ρ and height z belongs to it when ``atan2(z − o_k, ρ) ≈ e_k``
(the *apparent* elevation of a near return is higher than ``e_k`` when ``o_k > 0``). This is
how MPEG G-PCC's predictive geometry describes a spinning LiDAR. ``tilt`` (roll, pitch in
degrees) is the rotation ``R = R_y(pitch)·R_x(roll)`` that takes the cloud's frame to the
sensor's, for sensors mounted tilted on the vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import SensorError

__all__ = ["LaserTable", "Assignment", "tilt_matrix", "rotate"]

MAX_LASERS = 1024


def tilt_matrix(tilt: "tuple[float, float] | None") -> np.ndarray:
    """R = R_y(pitch)·R_x(roll) (cloud frame → sensor frame) for ``tilt`` = (roll, pitch) degrees."""
    if tilt is None:
        return np.eye(3)
    a, b = math.radians(tilt[0]), math.radians(tilt[1])
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    return ry @ rx


def rotate(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``p @ R.T`` for an N×3 array, column by column (no BLAS call: fast and thread-free)."""
    p = np.asarray(p, dtype=np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    out = np.empty((len(p), 3))
    for i in range(3):
        out[:, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z
    return out


@dataclass
class Assignment:
    """Nearest laser per point: ``row`` (index into the table, top first; −1 outside the fan),
    ``residual`` (degrees, apparent elevation minus the laser's), ``range`` (metres from the
    laser's origin) and ``xyz`` in the sensor frame (tilt removed)."""

    row: np.ndarray
    residual: np.ndarray
    range: np.ndarray
    xyz: np.ndarray


@dataclass(frozen=True)
class LaserTable:
    """Lasers sorted top first: ``elevations`` (degrees), ``offsets`` (metres, or None for a
    common origin), ``azimuth_step`` (degrees per firing) and optional ``tilt``."""

    elevations: tuple[float, ...]
    offsets: tuple[float, ...] | None = None
    azimuth_step: float = 0.2
    tilt: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        e = np.asarray(self.elevations, dtype=np.float64)
        if e.ndim != 1 or not (1 <= len(e) <= MAX_LASERS):
            raise SensorError(f"a laser table needs 1..{MAX_LASERS} elevations")
        if not np.all(np.isfinite(e)) or np.any(np.abs(e) >= 90.0):
            raise SensorError("laser elevations must be finite and within (-90, 90) degrees")
        if np.any(np.diff(e) >= 0):
            raise SensorError("laser elevations must be distinct and sorted top first")
        if self.offsets is not None:
            o = np.asarray(self.offsets, dtype=np.float64)
            if o.shape != e.shape or not np.all(np.isfinite(o)) or np.any(np.abs(o) > 10.0):
                raise SensorError("laser offsets must be one finite value (|o| <= 10 m) per laser")
        if not (math.isfinite(self.azimuth_step) and 0.001 <= self.azimuth_step <= 10.0):
            raise SensorError("laser azimuth step must lie in [0.001, 10] degrees")
        if self.tilt is not None and not (len(self.tilt) == 2 and all(math.isfinite(t) and abs(t) <= 45 for t in self.tilt)):
            raise SensorError("laser tilt must be two finite angles within 45 degrees")

    def __len__(self) -> int:
        return len(self.elevations)

    @property
    def lasers(self) -> int:
        return len(self.elevations)

    @property
    def edges(self) -> tuple[float, float]:
        """(top, bottom) edges of the fan: half a neighbour spacing beyond the outer lasers."""
        e = self.elevations
        if len(e) == 1:
            return e[0] + 0.5, e[0] - 0.5
        return e[0] + 0.5 * (e[0] - e[1]), e[-1] - 0.5 * (e[-2] - e[-1])

    @property
    def columns(self) -> int:
        """Firings per revolution, 360 / azimuth step."""
        return max(1, int(round(360.0 / self.azimuth_step)))

    def offset_array(self) -> np.ndarray:
        if self.offsets is None:
            return np.zeros(len(self.elevations))
        return np.asarray(self.offsets, dtype=np.float64)

    def to_dict(self) -> dict:
        d = {"elevations": [float(v) for v in self.elevations], "azimuth_step": float(self.azimuth_step)}
        if self.offsets is not None:
            d["offsets"] = [float(v) for v in self.offsets]
        if self.tilt is not None:
            d["tilt"] = [float(v) for v in self.tilt]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "LaserTable":
        if not isinstance(d, dict):
            raise SensorError("bad laser table (not a map)")
        try:
            offs = d.get("offsets")
            tilt = d.get("tilt")
            return cls(
                elevations=tuple(float(v) for v in d["elevations"]),
                offsets=None if offs is None else tuple(float(v) for v in offs),
                azimuth_step=float(d.get("azimuth_step", 0.2)),
                tilt=None if tilt is None else (float(tilt[0]), float(tilt[1])),
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SensorError(f"bad laser table: {exc}") from None

    def with_tilt(self, tilt) -> "LaserTable":
        return LaserTable(self.elevations, self.offsets, self.azimuth_step, tilt)

    def assign(self, xyz: np.ndarray, iterations: int = 2) -> Assignment:
        """Nearest laser for every point of an N×3 array by apparent elevation (offsets applied).

        A point belongs to the laser whose elevation is nearest to ``atan2(z − o_k, ρ)``; points
        beyond the fan's :attr:`edges` (or non-finite) get row −1.
        """
        p = np.asarray(xyz, dtype=np.float64)[:, :3]
        if self.tilt is not None:
            p = rotate(p, tilt_matrix(self.tilt))
        rho = np.hypot(p[:, 0], p[:, 1])
        z = p[:, 2]
        e = np.asarray(self.elevations, dtype=np.float64)
        asc = e[::-1]
        mids = 0.5 * (asc[1:] + asc[:-1])
        offs = self.offset_array()
        n = len(e)
        with np.errstate(invalid="ignore"):
            el = np.degrees(np.arctan2(z, rho))
            k = n - 1 - np.searchsorted(mids, el)
            for _ in range(iterations if self.offsets is not None else 0):
                el = np.degrees(np.arctan2(z - offs[k], rho))
                k = n - 1 - np.searchsorted(mids, el)
            el = np.degrees(np.arctan2(z - offs[k], rho))
            top, bottom = self.edges
            ok = np.isfinite(el) & (el < top) & (el >= bottom)
        k = np.where(ok, k, -1)
        res = np.where(ok, el - e[np.clip(k, 0, n - 1)], np.nan)
        rng = np.hypot(rho, z - offs[np.clip(k, 0, n - 1)])
        return Assignment(k.astype(np.int64), res, rng, p)

    def spacing(self) -> np.ndarray:
        """Per laser, the smaller gap to a neighbour (degrees)."""
        e = np.asarray(self.elevations, dtype=np.float64)
        if len(e) == 1:
            return np.ones(1)
        g = -np.diff(e)
        return np.minimum(np.r_[g[0], g], np.r_[g, g[-1]])
