"""The :class:`Sensor`: vertical field of view and range-image resolution (eq. 1 of the paper),
optionally with the per-laser table of :mod:`reccodec.sensor.lasers`; and :data:`PRESETS`, the
sensors of :mod:`.presets`' data."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..errors import SensorError
from .lasers import LaserTable
from .presets import PRESET_SPECS

__all__ = ["Sensor", "PRESETS", "PROJECTION_LASERS"]

#: ``projection`` value of a sensor whose range-image rows are its lasers.
PROJECTION_LASERS = "lasers"


@dataclass(frozen=True)
class Sensor:
    """A spinning LiDAR as seen by the projection.

    ``fov_up`` and ``fov_down`` are the elevations (degrees) of the image's top and bottom
    edges; ``fov_down`` is negative below the horizon. ``height`` × ``width`` is the range-image
    size. ``max_range`` (metres) drops farther returns when set. ``lasers`` is the per-laser
    table where known. With ``laser_rows`` the image has one row per laser and points go to the
    nearest laser (a fitted sensor); otherwise rows are uniform in elevation by eq. (1), as
    for every preset.
    """

    name: str
    fov_up: float
    fov_down: float
    height: int
    width: int
    max_range: float | None = None
    description: str = field(default="", compare=False)
    lasers: LaserTable | None = None
    laser_rows: bool = False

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
        if self.laser_rows and (self.lasers is None or len(self.lasers) != int(self.height) or not self.lasers.ordered):
            raise SensorError("a sensor with one row per laser needs a laser table of `height` lasers, top first")

    @property
    def fov(self) -> float:
        """Total vertical field of view f = |f_up| + |f_down| in degrees (for f_down < 0 < f_up)."""
        return self.fov_up - self.fov_down

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.height), int(self.width))

    @property
    def projection(self) -> str:
        return PROJECTION_LASERS if self.laser_rows else "uniform"

    def to_dict(self, lasers: bool = False) -> dict:
        """The form stored in a `.rec` header (see docs/FORMAT.md).

        The laser table is written when the projection needs it (``laser_rows``) or when asked
        for (``lasers=True``, for codecs that code ring by ring); a preset's header is unchanged.
        """
        d = {
            "name": self.name,
            "fov_up": float(self.fov_up),
            "fov_down": float(self.fov_down),
            "height": int(self.height),
            "width": int(self.width),
        }
        if self.max_range is not None:
            d["max_range"] = float(self.max_range)
        if self.laser_rows:
            d["projection"] = PROJECTION_LASERS
        if self.lasers is not None and (self.laser_rows or lasers):
            d["lasers"] = self.lasers.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Sensor":
        """Inverse of :meth:`to_dict`; unknown keys are ignored. A preset's name and geometry
        without a table get the preset's table back."""
        if not isinstance(d, dict):
            raise SensorError("bad sensor description (not a map)")
        try:
            table = d.get("lasers")
            proj = d.get("projection", "uniform")
            if proj not in ("uniform", PROJECTION_LASERS):
                raise SensorError(f"unknown sensor projection {proj!r}")
            s = cls(
                name=str(d.get("name", "custom")),
                fov_up=float(d["fov_up"]),
                fov_down=float(d["fov_down"]),
                height=int(d["height"]),
                width=int(d["width"]),
                max_range=None if d.get("max_range") is None else float(d["max_range"]),
                lasers=None if table is None else LaserTable.from_dict(table),
                laser_rows=proj == PROJECTION_LASERS,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SensorError(f"bad sensor description: {exc}") from None
        if s.lasers is None and not s.laser_rows:
            p = PRESETS.get(s.name)
            if p is not None and p.geometry == s.geometry:
                return p
        return s

    @property
    def geometry(self) -> tuple:
        """What the projection depends on (the shipped models compare this)."""
        rows = self.lasers if self.laser_rows else None
        return (self.fov_up, self.fov_down, int(self.height), int(self.width), self.max_range, rows)

    def summary(self) -> str:
        mr = f", max range {self.max_range:g} m" if self.max_range else ""
        rows = " (a row per laser)" if self.laser_rows else ""
        return f"{self.name}: {self.fov_up:+.2f}/{self.fov_down:+.2f} deg, {self.height}x{self.width}{rows}{mr}"


#: The sensor presets, keyed by stable names (their data: :mod:`.presets`).
PRESETS: dict[str, Sensor] = {spec["name"]: Sensor(**spec) for spec in PRESET_SPECS}
