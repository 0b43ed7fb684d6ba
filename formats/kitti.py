"""KITTI Velodyne ``.bin``: little-endian float32 x, y, z, reflectance per point."""

from __future__ import annotations

import os

import numpy as np

from reccodec.errors import FormatError

from .cloud import PointCloud
from .registry import register_format

_DT = np.dtype("<f4")


@register_format("bin", suffixes=(".bin",))
class KittiBin:
    """Plain float32 x4 records, no header."""

    def read(self, path: str) -> PointCloud:
        size = os.path.getsize(path)
        if size % 16:
            raise FormatError(f"{path}: size {size} is not a multiple of 16 bytes (float32 x4)")
        a = np.fromfile(path, dtype=_DT)
        if a.size * 4 != size:
            raise FormatError(f"{path}: short read ({a.size * 4} of {size} bytes)")
        a = a.reshape(-1, 4)
        xyz = np.empty((len(a), 3), dtype=np.float32)
        for j in range(3):  # column copies beat one strided (N,3) copy
            xyz[:, j] = a[:, j]
        return PointCloud(xyz, np.ascontiguousarray(a[:, 3]))

    def write(self, f, cloud: PointCloud, path: str) -> None:
        a = np.zeros((len(cloud), 4), dtype=_DT)
        a[:, :3] = cloud.xyz
        if cloud.intensity is not None:
            a[:, 3] = cloud.intensity
        f.write(a.tobytes())
