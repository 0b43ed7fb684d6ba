"""The ``recnet`` codec: the paper's learned pipeline (numpy inference engine + latent packing)."""

from .codec import DEFAULT_LATENT_BITS, RecNetCodec

__all__ = ["RecNetCodec", "DEFAULT_LATENT_BITS"]
