"""NumPy ``.npy``: an (N,3)/(N,4) float array, or a structured array with x, y, z[, intensity][, ring]."""

from __future__ import annotations

import numpy as np

from reccodec.errors import FormatError

from .cloud import PointCloud
from .registry import RING_NAMES, pick_field, register_format


@register_format("npy", suffixes=(".npy",))
class Npy:
    """Plain arrays: column 3, if any, is intensity. Written as float32 (N,4) or (N,3)."""

    def read(self, path: str) -> PointCloud:
        try:
            a = np.load(path, allow_pickle=False)
        except ValueError as e:
            raise FormatError(f"{path}: not a valid .npy array ({e})") from None
        if not isinstance(a, np.ndarray):
            raise FormatError(f"{path}: expected a .npy array, got a .npz archive")
        if a.dtype.names:
            names = list(a.dtype.names)
            a = a.reshape(-1)
            cols = [pick_field(names, (c,)) for c in ("x", "y", "z")]
            if None in cols:
                raise FormatError(f"{path}: structured .npy needs x, y, z fields (has {', '.join(names)})")
            for c in cols:
                if a.dtype[c].shape or a.dtype[c].kind not in "fiu":
                    raise FormatError(f"{path}: structured .npy field {c!r} is not a numeric scalar")
            xyz = np.empty((len(a), 3), dtype=np.float32)
            for j, c in enumerate(cols):
                xyz[:, j] = a[c]
            ic = pick_field(names)
            inten = None
            if ic is not None:
                if a.dtype[ic].shape or a.dtype[ic].kind not in "fiub":
                    raise FormatError(f"{path}: structured .npy field {ic!r} is not a numeric scalar")
                inten = a[ic].astype(np.float32)
            rc = pick_field(names, RING_NAMES)
            attrs = {}
            if rc is not None and not a.dtype[rc].shape and a.dtype[rc].kind in "fiu":
                attrs["ring"] = np.array(a[rc])
            used = set(cols) | {ic} | ({rc} if "ring" in attrs else set())
            return PointCloud(xyz, inten, attrs, ignored=tuple(n for n in names if n not in used))
        if a.ndim != 2 or a.shape[1] not in (3, 4) or a.dtype.kind not in "fiu":
            raise FormatError(f"{path}: expected a numeric (N,3) or (N,4) array, got {a.dtype} {a.shape}")
        xyz = np.ascontiguousarray(a[:, :3], dtype=np.float32)
        inten = np.ascontiguousarray(a[:, 3], dtype=np.float32) if a.shape[1] == 4 else None
        return PointCloud(xyz, inten)

    def write(self, f, cloud: PointCloud, path: str) -> None:
        if cloud.intensity is None:
            a = cloud.xyz
        else:
            a = np.empty((len(cloud), 4), dtype=np.float32)
            a[:, :3] = cloud.xyz
            a[:, 3] = cloud.intensity
        np.save(f, np.ascontiguousarray(a, dtype="<f4"), allow_pickle=False)
