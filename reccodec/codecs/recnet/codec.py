"""The ``recnet`` codec: the learned RecNet pipeline of the paper.

projection (eq. 1) → encoder → latent β (256×64) → float16 (byte shuffle) or per-channel
8/6/4-bit integers (column deltas) → zstd. Decoding runs the transposed-conv decoder and keeps
pixels whose validity logit is positive. The payload *is* the latent, so place recognition reads it directly.
"""

from __future__ import annotations

import numpy as np

from .engine import load_model, model_for_sensor
from ...errors import CodecError
from .pack import pack_latent, unpack_latent
from ...projection import RangeImage
from .quantize import LATENT_BITS
from ...sensor import Sensor
from .. import register_codec
from ..base import ImageCodec


# 8-bit per-channel latents decode indistinguishably from float16 at well under half the size.
DEFAULT_LATENT_BITS = 8


@register_codec("recnet")
class RecNetCodec(ImageCodec):
    options = ("latent_bits", "level")

    def __init__(self, latent_bits: int = DEFAULT_LATENT_BITS, level: int = 19, model=None):
        self.latent_bits = int(latent_bits)
        if self.latent_bits not in LATENT_BITS:
            raise CodecError(f"--latent-bits must be one of {', '.join(map(str, LATENT_BITS))}, got {latent_bits}")
        self.level = int(level)
        self.model = model
        self._empty = False

    def encode_image(self, image: RangeImage) -> tuple[dict, bytes]:
        self.model = model_for_sensor(image.sensor)
        self._empty = not image.mask.any()
        if self._empty:
            return {"empty": True}, b""  # nothing to rebuild: never let the decoder invent points
        latent = self.model.encode(image.range)
        params, payload = pack_latent(latent, self.latent_bits, self.level)
        return params, payload

    def header_extras(self) -> dict:
        extras = {"model": {"id": self.model.id, "sha256": self.model.sha256}}
        if not self._empty:
            extras["latent"] = {"in_payload": True}
        return extras

    @classmethod
    def for_header(cls, header: dict) -> "RecNetCodec":
        m = header.get("model")
        if not isinstance(m, dict) or not isinstance(m.get("id"), str) or not isinstance(m.get("sha256"), str):
            raise CodecError("recnet frame without a model id and sha256")
        return cls(model=load_model(m["id"], m["sha256"]))

    def decode_image(self, params: dict, payload: bytes, sensor: Sensor) -> np.ndarray:
        if not self.model.matches(sensor):
            raise CodecError("recnet frame's sensor does not match its model")
        if params.get("empty") is True:
            if payload:
                raise CodecError("corrupt recnet frame (empty frame with a payload)")
            return np.zeros(sensor.shape, dtype=np.float32)
        latent = unpack_latent(params, payload)
        if latent.shape != self.model.latent_shape:
            raise CodecError("corrupt latent (shape does not match the model)")
        return self.model.decode(latent)
