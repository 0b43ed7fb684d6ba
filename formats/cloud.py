"""The in-memory point cloud every reader returns and every writer takes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PointCloud:
    """Points as an (N,3) float32 array plus optional (N,) float32 intensity.

    Arrays are coerced to C-contiguous float32 (no copy when they already are);
    shapes are checked by the writers, not here.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float32)
        if self.intensity is not None:
            self.intensity = np.ascontiguousarray(self.intensity, dtype=np.float32)

    def __len__(self) -> int:
        return int(self.xyz.shape[0]) if self.xyz.ndim else 0
