"""The ``recnet`` codec: the learned RecNet pipeline of the paper.

projection (eq. 1) → encoder → latent β (256×64) → per-channel quantization and ANS coding
with the model's latent prior (:mod:`reccodec.codecs.recnet.prior`, default), or with ``--latent-bits`` float16
(byte shuffle) / per-channel 8/6/4-bit integers (column deltas) → zstd. Decoding runs the
transposed-conv decoder and keeps pixels whose validity logit passes the threshold (the prior's
calibrated per-row thresholds; 0 for frames without a prior). The payload *is* the latent, so
place recognition reads it directly.
"""

from __future__ import annotations

import numpy as np

from .engine import available_models, load_model, model_for_sensor
from ...errors import CodecError
from .pack import pack_latent, unpack_latent
from .prior import RATES, pack_prior_latent, params_prior, prior_for_model
from ...projection import RangeImage
from .quantize import LATENT_BITS
from ...sensor import Sensor
from .. import register_codec
from ..base import ImageCodec


# Default: the latent prior (factorized entropy model) at rate 3, Δ = σ/2 per channel; with
# --latent-bits the latent is packed as before (float16 or per-channel integers + zstd).
DEFAULT_RATE = 3
DEFAULT_LATENT_BITS = 8  # when the model has no prior


# The paper's Table II pair (L_MSE only, L_MSE + L_∂; same data and budget), when installed on
# the model path: ``reccodec bench --codecs recnet-loss`` compares them (docs/MODEL_CARD.md).
TABLE2_MODELS = {"mse": "recnet-kitti-t2-mse", "mse_grad": "recnet-kitti-t2-grad"}


def loss_variants() -> dict | None:
    """The bench's Table II hook: codec options of the two loss variants, or None unless both are installed."""
    have = {mid for mid, _, _ in available_models()}
    if not set(TABLE2_MODELS.values()) <= have:
        return None
    return {k: {"model": mid, "latent_bits": 8} for k, mid in TABLE2_MODELS.items()}


@register_codec("recnet")
class RecNetCodec(ImageCodec):
    options = ("latent_bits", "rate", "level", "model")

    def __init__(self, latent_bits: int | None = None, rate: int | None = None, level: int | None = None, model=None):
        """``model``: a model id (default: the shipped model that fits the sensor) or a loaded model."""
        if latent_bits is not None and rate is not None:
            raise CodecError("--latent-bits and --rate cannot be combined (--rate codes the latent with the prior)")
        self.latent_bits = None if latent_bits is None else int(latent_bits)
        if self.latent_bits is not None and self.latent_bits not in LATENT_BITS:
            raise CodecError(f"--latent-bits must be one of {', '.join(map(str, LATENT_BITS))}, got {latent_bits}")
        self.rate = None if rate is None else int(rate)
        if self.rate is not None and self.rate not in RATES:
            raise CodecError(f"--rate must be one of {', '.join(map(str, RATES))}, got {rate}")
        self.level_given = level is not None
        self.level = 19 if level is None else int(level)
        if not 1 <= self.level <= 22:
            raise CodecError(f"--level must lie in 1..22 (zstd, for --latent-bits packing), got {level}")
        if model is not None and not isinstance(model, str) and not hasattr(model, "encode"):
            raise CodecError(f"model must be a RecNet model id, got {model!r}")
        self.model_id = model if isinstance(model, str) else None
        self.model = None if isinstance(model, str) else model
        self._empty = False

    def encode_image(self, image: RangeImage) -> tuple[dict, bytes]:
        if self.model_id is None:
            self.model = model_for_sensor(image.sensor)
        else:
            self.model = load_model(self.model_id)
            if not self.model.matches(image.sensor):
                raise CodecError(f"RecNet model {self.model_id} was not trained for sensor {image.sensor.name}")
        self._empty = not image.mask.any()
        if self._empty:
            return {"empty": True}, b""  # nothing to rebuild: never let the decoder invent points
        latent = self.model.encode(image.range)
        prior = prior_for_model(self.model) if self.latent_bits is None else None
        if prior is not None:
            if self.level_given:
                raise CodecError("--level sets the zstd level of --latent-bits packing; the latent prior has none")
            return pack_prior_latent(latent, prior, self.rate or DEFAULT_RATE)
        if self.rate is not None:
            raise CodecError(f"RecNet model {self.model.id} has no latent prior installed; use --latent-bits")
        return pack_latent(latent, self.latent_bits or DEFAULT_LATENT_BITS, self.level)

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
        thr = None
        if params.get("coding") == "prior":
            prior = params_prior(params)
            if prior.model_sha256 != self.model.sha256:
                raise CodecError("recnet frame's latent prior belongs to another model")
            thr = prior.valid_logit  # calibrated per-row validity thresholds
        return self.model.decode(latent, thr)
