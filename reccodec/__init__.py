"""reccodec: a LiDAR point-cloud codec (RecNet and error-bounded range coding) with searchable `.rec` files.

Stages, one module each: :mod:`reccodec.projection` (eq. 1), :mod:`reccodec.quantize`,
:mod:`reccodec.pack`, :mod:`reccodec.container`, :mod:`reccodec.codecs` (registry), and
:mod:`reccodec.api` (compress / decompress). Heavy dependencies load lazily.
"""

__version__ = "0.1.0"

from .errors import RecError  # noqa: F401
