"""The point cloud value every stage passes around: readers return it, codecs encode and decode it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Cloud"]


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

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float32)
        if self.intensity is not None:
            self.intensity = np.ascontiguousarray(self.intensity, dtype=np.float32)
        self.attrs = {k: np.ascontiguousarray(v) for k, v in (self.attrs or {}).items()}

    def __len__(self) -> int:
        return int(self.xyz.shape[0]) if self.xyz.ndim else 0

    def select(self, keep: np.ndarray) -> "Cloud":
        """The points (and their attributes) where the boolean mask or index array ``keep`` says."""
        return Cloud(self.xyz[keep], None if self.intensity is None else self.intensity[keep],
                     {k: v[keep] for k, v in self.attrs.items()}, self.sensor)
