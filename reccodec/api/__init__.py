"""The library's front door: :func:`compress` a cloud into `.rec` bytes, :func:`decompress` them
back into a :class:`~reccodec.Cloud`, :func:`verify` a frame without decoding it all.

``reccodec.compress`` / ``reccodec.decompress`` / ``reccodec.open`` / ``reccodec.Encoder`` are
these, loaded on first use (docs/ARCHITECTURE.md). Archives and streams live in
:mod:`.archive` and :mod:`.stream`; they sit above :mod:`reccodec.batch`, which this module's
encoding and decoding serve.
"""

from .decode import decompress, verify
from .encode import DEFAULT_CODEC, DESCRIPTOR_RATE, CompressInfo, choose_codec, compress, encode_frame, latent_descriptor
from .options import CompressOptions

__all__ = ["compress", "decompress", "verify", "CompressOptions", "CompressInfo", "choose_codec", "encode_frame",
           "latent_descriptor", "DEFAULT_CODEC", "DESCRIPTOR_RATE"]
