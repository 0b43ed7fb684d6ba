"""The laser table a spinning LiDAR is coded against (as in G-PCC's predictive geometry).

Per laser: an elevation (degrees) and a vertical offset of its origin (metres); one nominal
azimuth step (degrees) for the whole head. Tables travel in the ``points`` payload, so any
table decodes: one from a sensor preset, one fitted to the cloud, or one given by the user.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import CodecError

MAX_LASERS = 1024


@dataclass(frozen=True)
class LaserTable:
    elevations: tuple[float, ...]
    offsets: tuple[float, ...] | None = None
    azimuth_step: float = 0.1

    def __post_init__(self):
        el = tuple(float(v) for v in self.elevations)
        if not 1 <= len(el) <= MAX_LASERS or not all(math.isfinite(v) and -90.0 < v < 90.0 for v in el):
            raise CodecError("laser table needs 1..1024 finite elevations within (-90, 90) degrees")
        object.__setattr__(self, "elevations", el)
        if self.offsets is not None:
            off = tuple(float(v) for v in self.offsets)
            if len(off) != len(el) or not all(math.isfinite(v) and abs(v) < 10.0 for v in off):
                raise CodecError("laser offsets must match the elevations and lie within ±10 m")
            object.__setattr__(self, "offsets", off if any(off) else None)
        step = float(self.azimuth_step)
        if not (math.isfinite(step) and 0.001 <= step <= 10.0):
            raise CodecError("laser azimuth step must lie in [0.001, 10] degrees")
        object.__setattr__(self, "azimuth_step", step)

    def __len__(self) -> int:
        return len(self.elevations)

    @property
    def offsets_or_zero(self) -> np.ndarray:
        return np.zeros(len(self)) if self.offsets is None else np.asarray(self.offsets, dtype=np.float64)

    def to_dict(self) -> dict:
        d = {"elevations": list(self.elevations), "azimuth_step": self.azimuth_step}
        if self.offsets is not None:
            d["offsets"] = list(self.offsets)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "LaserTable":
        try:
            return cls(tuple(d["elevations"]), None if d.get("offsets") is None else tuple(d["offsets"]), float(d["azimuth_step"]))
        except CodecError:
            raise
        except Exception:
            raise CodecError("bad laser table") from None

    @classmethod
    def coerce(cls, obj) -> "LaserTable":
        """A table from a LaserTable, a dict, or any object with ``elevations``, ``offsets``, ``azimuth_step``."""
        if isinstance(obj, cls):
            return obj
        if isinstance(obj, dict):
            return cls.from_dict(obj)
        try:
            return cls(tuple(obj.elevations), getattr(obj, "offsets", None), float(obj.azimuth_step))
        except CodecError:
            raise
        except Exception:
            raise CodecError(f"not a laser table: {type(obj).__name__}") from None


def _preset_table(name: str) -> LaserTable | None:
    from ...sim import beam_model

    try:
        bm = beam_model(name)
    except Exception:
        return None
    return LaserTable(tuple(bm.elevations), tuple(bm.vertical_offsets) or None, 360.0 / bm.azimuth_steps)


def cluster_table(xyz: np.ndarray, max_lasers: int = 256) -> LaserTable | None:
    """Elevation clustering: peaks of the elevation histogram (0.02 degree bins) as lasers."""
    if len(xyz) < 64:
        return None
    p = np.asarray(xyz, dtype=np.float64)
    sub = p[:: max(1, len(p) // 50000)]
    el = np.degrees(np.arctan2(sub[:, 2], np.hypot(sub[:, 0], sub[:, 1])))
    lo, hi = np.percentile(el, [0.1, 99.9])
    if not hi > lo:
        return None
    nb = int(min(max((hi - lo) / 0.02, 8), 20000))
    h, edges = np.histogram(el, bins=nb, range=(lo, hi))
    hs = np.convolve(h, np.ones(3), "same")
    pk = np.flatnonzero((hs[1:-1] > hs[:-2]) & (hs[1:-1] >= hs[2:]) & (hs[1:-1] >= max(3, 0.1 * hs.mean()))) + 1
    if len(pk) < 2 or len(pk) > max_lasers:
        return None
    elev = (edges[pk] + edges[pk + 1]) / 2
    return LaserTable(tuple(np.sort(elev)[::-1].tolist()), None, 0.1)


def table_for(cloud, sensor=None) -> LaserTable | None:
    """The laser table to code ``cloud`` with: the sensor's own table, a preset's, or a clustering.

    ``cloud`` is a Cloud or an N×3 array; ``sensor`` a Sensor, preset name or None. None means
    no table fits, and every point goes through the general fallback.
    """
    xyz = getattr(cloud, "xyz", cloud)
    for obj in (sensor, getattr(sensor, "lasers", None)):
        if obj is not None and hasattr(obj, "elevations"):
            return LaserTable.coerce(obj)
    name = getattr(sensor, "name", sensor)
    if isinstance(name, str) and name.strip().lower() != "auto":
        t = _preset_table(name)
        if t is not None:
            return t
    return cluster_table(xyz)
