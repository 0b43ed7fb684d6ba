"""reccodec: a LiDAR point-cloud codec (RecNet and error-bounded coding) with searchable `.rec` files.

The package tree follows the pipeline (docs/ARCHITECTURE.md): :mod:`reccodec.sensor` and
:mod:`reccodec.projection` (eq. 1), :mod:`reccodec.codecs` (registry; ``range``, ``recnet``),
:mod:`reccodec.container` (`.rec` frames and archives), :mod:`reccodec.api` (compress /
decompress), :mod:`reccodec.batch` (whole drives), :mod:`reccodec.search` (place recognition),
:mod:`reccodec.learn`, :mod:`reccodec.sim` and :mod:`reccodec.eval`. Heavy dependencies load lazily.
"""

__version__ = "0.1.0"

from .errors import RecError  # noqa: F401
