"""The ``range`` codec: error-bounded range-image coding (quantizer + context-modelled entropy coder)."""

from .codec import DEFAULT_MAX_ERROR, RangeCodec

__all__ = ["RangeCodec", "DEFAULT_MAX_ERROR"]
