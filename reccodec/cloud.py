"""The point cloud value every stage passes around: readers return it, codecs encode and decode it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Cloud", "stamp_seconds"]


def stamp_seconds(meta: dict) -> float | None:
    """Acquisition time in seconds of a frame's meta (or an archive index entry): ``stamp_ns``
    (exact integer nanoseconds, as bags record it) first, else ``timestamp``; None when neither."""
    ns = meta.get("stamp_ns")
    if isinstance(ns, int) and not isinstance(ns, bool):
        return ns * 1e-9
    t = meta.get("timestamp")
    return float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) else None


@dataclass
class Cloud:
    """Points ``xyz`` (N×3 float32), optional ``intensity`` (N float32), other per-point
    attributes in ``attrs`` (``ring``, ``time``, …; each of length N) and the ``sensor``
    the cloud was (or will be) projected with, when known; ``ignored`` names the fields of
    the input file that its reader did not keep (``rgb``, ``time``, …).

    Arrays are coerced to C-contiguous (no copy when they already are); shapes are checked
    by the writers and codecs, not here.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)
    sensor: object | None = None
    ignored: tuple = field(default=(), compare=False)  # fields of the input file a reader left out
    header: dict | None = field(default=None, compare=False, repr=False)  # the `.rec` header it was decoded from

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float32)
        if self.intensity is not None:
            self.intensity = np.ascontiguousarray(self.intensity, dtype=np.float32)
        self.attrs = {k: np.ascontiguousarray(v) for k, v in (self.attrs or {}).items()}

    def __len__(self) -> int:
        return int(self.xyz.shape[0]) if self.xyz.ndim else 0

    @property
    def fields(self) -> dict:
        """The per-point fields besides xyz: ``intensity`` (when kept) and every attribute."""
        out = {} if self.intensity is None else {"intensity": self.intensity}
        out.update(self.attrs)
        return out

    @property
    def codec(self) -> str | None:
        """The codec of the `.rec` frame this cloud was decoded from."""
        return None if self.header is None else self.header.get("codec")

    def _meta(self) -> dict:
        m = (self.header or {}).get("meta")
        return m if isinstance(m, dict) else {}

    @property
    def stamp(self) -> float | None:
        """Acquisition time in seconds of the frame's meta (:func:`stamp_seconds`), when known."""
        return stamp_seconds(self._meta())

    @property
    def pose(self) -> np.ndarray | None:
        """The frame's 4×4 pose (T_world_sensor), when it has one."""
        p = self._meta().get("pose")
        try:
            return None if p is None else np.asarray(p, dtype=np.float64).reshape(4, 4)
        except (TypeError, ValueError):
            return None

    def select(self, keep: np.ndarray) -> "Cloud":
        """The points (and their attributes) where the boolean mask or index array ``keep`` says."""
        return Cloud(self.xyz[keep], None if self.intensity is None else self.intensity[keep],
                     {k: v[keep] for k, v in self.attrs.items()}, self.sensor, header=self.header)
