"""The codec interface: a :class:`~reccodec.cloud.Cloud` in, header parameters and payload bytes out.

:class:`ImageCodec` is the shared projection step of the range-image codecs (``range``,
``recnet``): it projects by eq. (1) on encode and unprojects at pixel centres on decode, so a
subclass only codes an H×W range image.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from ..cloud import Cloud
from ..projection import ProjectionStats, RangeImage, project, unproject
from ..sensor import Sensor

__all__ = ["Codec", "ImageCodec"]


class Codec(ABC):
    """A stable ``codec_id`` names the codec in `.rec` headers; it never changes once released.

    ``options`` lists the keyword options the codec accepts (CLI flags such as ``max_error``).
    After :meth:`encode`, ``stats`` counts where the input points went (recorded in the
    header), and ``image`` holds the range image when the codec projected one, so the latent
    descriptor can reuse it.
    """

    codec_id: ClassVar[str] = ""
    options: ClassVar[tuple[str, ...]] = ()
    needs_sensor: ClassVar[bool] = True  # False: codes any cloud, so --sensor auto may fall back to a preset

    stats: ProjectionStats | None = None
    image: RangeImage | None = None
    #: after :meth:`encode`, atan2(y, x) of every input point when the codec computed it (the
    #: place code and the latent's projection reuse it); None otherwise
    azimuth: np.ndarray | None = None
    #: before :meth:`encode`: whether the caller will read :attr:`azimuth` (False lets a codec
    #: free them early)
    want_azimuth: bool = True
    #: after :meth:`encode`, codec options for the later frames of a stream (``points``: the
    #: laser table it refitted on this frame); empty when there is nothing to carry
    stream_options: dict = {}
    #: after :meth:`encode`, True when the header may leave out ``stats`` (they say nothing that
    #: ``points`` does not: every input point kept, none non-finite)
    omit_stats: bool = False

    @abstractmethod
    def encode(self, cloud: Cloud) -> tuple[dict, bytes]:
        """Return (codec_params for the header, payload bytes). ``cloud.sensor`` is set and
        ``cloud.xyz`` holds only finite points."""

    @abstractmethod
    def decode(self, params: dict, payload: bytes, sensor: Sensor) -> Cloud:
        """Rebuild the cloud of a frame."""

    def verify(self, params: dict, payload: bytes, sensor: Sensor) -> None:
        """Raise a RecError unless the payload decodes (by default: decode it)."""
        self.decode(params, payload, sensor)

    @classmethod
    def for_header(cls, header: dict) -> "Codec":
        """A decoder for a frame with this header (a learned codec checks its model here)."""
        return cls()

    def header_extras(self) -> dict:
        """Extra header keys (for example a model id and hash)."""
        return {}


class ImageCodec(Codec):
    """A codec of the eq. (1) range image: one point per pixel, no attributes."""

    def encode(self, cloud: Cloud) -> tuple[dict, bytes]:
        self.image = project(cloud.xyz, cloud.sensor)
        self.stats = self.image.stats
        return self.encode_image(self.image)

    def decode(self, params: dict, payload: bytes, sensor: Sensor) -> Cloud:
        return Cloud(unproject(self._image(params, payload, sensor), sensor), sensor=sensor)

    def verify(self, params: dict, payload: bytes, sensor: Sensor) -> None:
        self._image(params, payload, sensor)  # the points follow from the image by eq. (1)

    def _image(self, params: dict, payload: bytes, sensor: Sensor) -> np.ndarray:
        img = self.decode_image(params, payload, sensor)
        if img.shape != sensor.shape:
            from ..errors import CodecError

            raise CodecError("decoded image does not match the sensor resolution")
        return img

    @abstractmethod
    def encode_image(self, image: RangeImage) -> tuple[dict, bytes]:
        """Return (codec_params, payload) for a projected range image."""

    @abstractmethod
    def decode_image(self, params: dict, payload: bytes, sensor: Sensor) -> np.ndarray:
        """Return the decoded H×W float32 range image (0 = no return)."""
