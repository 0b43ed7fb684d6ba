"""The in-memory point cloud every reader returns and every writer takes: :class:`reccodec.cloud.Cloud`.

``PointCloud(xyz, intensity)`` is the readers' and writers' name for it.
"""

from ..cloud import Cloud

PointCloud = Cloud

__all__ = ["PointCloud", "Cloud"]
