"""Point-cloud file formats (installed as ``reccodec.formats``).

``read_points`` / ``write_points`` dispatch on the file suffix (or an explicit format name)
through the ``FORMATS`` registry: KITTI ``.bin``, ``.pcd``, ``.ply``, ``.npy`` and
``.las``/``.laz`` (optional laspy). Every bad input raises :class:`reccodec.errors.FormatError`.
"""

from .cloud import PointCloud
from .registry import FORMATS, format_for_path, read_points, register_format, write_points

from . import kitti, las, npy, pcd, ply  # noqa: E402,F401  (register the formats)

__all__ = ["PointCloud", "FORMATS", "format_for_path", "read_points", "write_points", "register_format"]
