"""ASPRS ``.las`` / ``.laz`` through the optional ``laspy`` package (``.laz`` also needs lazrs or laszip).

LAS stores integer coordinates: writing quantizes xyz to ``las_scale`` (default 0.1 mm).
Intensity that is not whole numbers in 0..65535 is kept exactly in a float32 extra
dimension ``reflectance`` (the standard uint16 field gets a scaled copy); readers prefer it.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from reccodec.errors import FormatError

from .cloud import PointCloud
from .registry import register_format

_EXTRA = "reflectance"
_I32 = 2**31 - 1


def _laspy(path: str, verb: str):
    try:
        import laspy
    except ImportError:
        suffix = os.path.splitext(path)[1].lower() or ".las"
        raise FormatError(f"{path}: {verb} {suffix} needs the optional laspy package (pip install laspy)") from None
    return laspy


def _backend_error(path: str, verb: str, e: Exception) -> FormatError:
    msg = str(e)
    if "lazbackend" in msg.lower() or "laz backend" in msg.lower():
        return FormatError(f"{path}: {verb} .laz needs a LAZ backend (pip install 'laspy[lazrs]')")
    return FormatError(f"{path}: not a valid LAS file ({msg})")


def _check_header(path: str) -> None:
    """Cheap sanity check so corrupt headers fail fast (laspy can loop over bogus VLR counts)."""
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(227)
    if len(head) < 227 or head[:4] != b"LASF":
        raise FormatError(f"{path}: not a LAS file (missing 'LASF' signature or short header)")
    major, minor = head[24], head[25]
    header_size, point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
    if major != 1 or header_size < 227 or not header_size <= point_offset <= size:
        raise FormatError(f"{path}: corrupt LAS header (version {major}, header {header_size}, data at {point_offset})")
    if n_vlrs * 54 > point_offset - header_size:
        raise FormatError(f"{path}: corrupt LAS header ({n_vlrs} VLRs do not fit before the point data)")
    if minor >= 4 and header_size >= 247:
        with open(path, "rb") as fh:
            fh.seek(235)
            evlr_start, n_evlrs = struct.unpack("<QI", fh.read(12))
        if n_evlrs and (evlr_start > size or n_evlrs * 60 > size - evlr_start):
            raise FormatError(f"{path}: corrupt LAS header ({n_evlrs} EVLRs do not fit in the file)")


@register_format("las", suffixes=(".las", ".laz"), options={"las_scale": None})
class Las:
    """LAS/LAZ reader/writer; write option ``las_scale`` (coordinate resolution in metres)."""

    def read(self, path: str) -> PointCloud:
        laspy = _laspy(path, "reading")
        _check_header(path)
        try:
            las = laspy.read(path)
        except laspy.errors.LaspyException as e:
            raise _backend_error(path, "reading", e) from None
        xyz = np.empty((len(las.points), 3), dtype=np.float32)
        xyz[:, 0] = las.x
        xyz[:, 1] = las.y
        xyz[:, 2] = las.z
        extra = list(las.point_format.extra_dimension_names)
        if _EXTRA in extra and np.asarray(las[_EXTRA]).dtype.kind == "f" and np.asarray(las[_EXTRA]).ndim == 1:
            inten = np.array(las[_EXTRA], dtype=np.float32)
        else:
            inten = np.array(las.intensity, dtype=np.float32)
        return PointCloud(xyz, inten)

    def write(self, f, cloud: PointCloud, path: str, las_scale: float = 1e-4) -> None:
        laspy = _laspy(path, "writing")
        try:
            scale = float(las_scale)
        except (TypeError, ValueError):
            raise FormatError(f"{path}: las_scale must be a number, got {las_scale!r}") from None
        if not (np.isfinite(scale) and scale > 0):
            raise FormatError(f"{path}: las_scale must be a positive number, got {las_scale!r}")
        xyz = cloud.xyz.astype(np.float64)
        if not np.isfinite(xyz).all():
            raise FormatError(f"{path}: LAS cannot store non-finite coordinates; drop them first")
        lo = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
        hi = xyz.max(axis=0) if len(xyz) else np.zeros(3)
        if ((hi - lo) / scale).max() > _I32:
            raise FormatError(f"{path}: point extent too large for las_scale={scale}; use a larger las_scale")

        header = laspy.LasHeader(point_format=0, version="1.2")
        inten = cloud.intensity
        exact = inten is None or bool(
            np.all((inten >= 0) & (inten <= 65535) & (np.round(inten) == inten))
        )
        if not exact:
            header.add_extra_dim(laspy.ExtraBytesParams(name=_EXTRA, type=np.float32))
        header.scales = np.array([scale] * 3)
        header.offsets = lo
        las = laspy.LasData(header)
        las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if inten is not None:
            if exact:
                las.intensity = inten.astype(np.uint16)
            else:
                v = np.nan_to_num(inten, nan=0.0, posinf=65535.0, neginf=0.0)
                if len(v) and v.min() >= 0 and v.max() <= 1:
                    v = v * 65535.0
                las.intensity = np.clip(np.round(v), 0, 65535).astype(np.uint16)
                las[_EXTRA] = inten
        compress = os.path.splitext(path)[1].lower() == ".laz"
        try:
            las.write(f, do_compress=compress)
        except laspy.errors.LaspyException as e:
            raise _backend_error(path, "writing", e) from None
