"""The ``range`` codec: error-bounded range-image coding.

Projection (eq. 1) → uniform quantization with step 2(e − δ) (:mod:`reccodec.codecs.range.quantize`) →
lossless predictive coding of the integer image (:mod:`reccodec.codecs.range.predictive`). Every decoded
pixel's range lies within ``max_error`` of the projected range.
"""

from __future__ import annotations

import numpy as np

from . import predictive
from ...errors import CodecError
from ...projection import RangeImage
from .quantize import dequantize_range, quantize_range, range_step
from ...sensor import Sensor
from .. import register_codec
from ..base import ImageCodec

DEFAULT_MAX_ERROR = 0.01


@register_codec("range")
class RangeCodec(ImageCodec):
    options = ("max_error", "level")

    def __init__(self, max_error: float = DEFAULT_MAX_ERROR, level: int = 3):
        self.max_error = float(max_error)
        self.step = range_step(self.max_error)
        self.level = int(level)

    def encode_image(self, image: RangeImage) -> tuple[dict, bytes]:
        q = quantize_range(image.range, self.step)
        payload = predictive.encode_image(q, level=self.level)
        return {"max_error": self.max_error, "step": self.step}, payload

    def decode_image(self, params: dict, payload: bytes, sensor: Sensor) -> np.ndarray:
        try:
            step = float(params["step"])
        except (KeyError, TypeError, ValueError):
            raise CodecError("corrupt range-codec parameters") from None
        if not (0 < step < 100):
            raise CodecError("corrupt range-codec parameters (step)")
        q = predictive.decode_image(payload, sensor.shape)
        return dequantize_range(q, step)
