"""The codec interface: a range image in, header parameters and payload bytes out."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from ..projection import RangeImage
from ..sensor import Sensor


class Codec(ABC):
    """A stable ``codec_id`` names the codec in `.rec` headers; it never changes once released.

    ``options`` lists the keyword options the codec accepts (CLI flags such as ``max_error``).
    """

    codec_id: ClassVar[str] = ""
    options: ClassVar[tuple[str, ...]] = ()

    @abstractmethod
    def compress(self, image: RangeImage) -> tuple[dict, bytes]:
        """Return (codec_params for the header, payload bytes)."""

    @abstractmethod
    def decompress(self, params: dict, payload: bytes, sensor: Sensor) -> np.ndarray:
        """Return the decoded H×W float32 range image (0 = no return)."""

    @classmethod
    def for_header(cls, header: dict) -> "Codec":
        """A decoder for a frame with this header (a learned codec checks its model here)."""
        return cls()

    def header_extras(self) -> dict:
        """Extra header keys (for example a model id and hash)."""
        return {}
