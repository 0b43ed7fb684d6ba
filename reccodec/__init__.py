"""reccodec: a LiDAR point-cloud codec (RecNet and error-bounded coding) with searchable `.rec` files.

The library, as zstd's::

    import reccodec
    data = reccodec.compress(points)          # bytes of a .rec (points: every point within 1 cm)
    cloud = reccodec.decompress(data)         # a reccodec.Cloud: xyz, intensity, fields, sensor, codec, stamp
    with reccodec.open("drive.rec") as a:     # an archive: frames, poses, search, merge
        best = a.search(0, k=5)

The names load on first use, so ``import reccodec`` stays light (no torch, no open3d). The
package tree follows the pipeline (docs/ARCHITECTURE.md): :mod:`reccodec.sensor`,
:mod:`reccodec.projection` (eq. 1), :mod:`reccodec.codecs`, :mod:`reccodec.container`,
:mod:`reccodec.api` (the entry points), :mod:`reccodec.batch`, :mod:`reccodec.search`,
:mod:`reccodec.learn`, :mod:`reccodec.sim` and :mod:`reccodec.eval`.
"""

__version__ = "0.2.0"

from .errors import RecError  # noqa: F401

__all__ = ["compress", "decompress", "verify", "open", "read_points", "write_points", "Encoder", "Decoder",
           "Cloud", "Archive", "CompressOptions", "CompressInfo", "RecError", "__version__"]


def __getattr__(name: str):
    if name in ("compress", "decompress", "verify", "CompressOptions", "CompressInfo"):
        from . import api

        return getattr(api, name)
    if name in ("open", "Archive"):
        from .api.archive import Archive, open_archive

        return open_archive if name == "open" else Archive
    if name in ("Encoder", "Decoder"):
        from .api import stream

        return getattr(stream, name)
    if name in ("read_points", "write_points"):
        from . import formats

        return getattr(formats, name)
    if name == "Cloud":
        from .cloud import Cloud

        return Cloud
    raise AttributeError(f"module 'reccodec' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
