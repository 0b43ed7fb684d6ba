"""Codec registry keyed by stable ids (CompressAI-style ``@register_codec``).

Built-in codecs are imported on first use, so ``import reccodec`` stays light.
"""

from __future__ import annotations

import importlib

from ..errors import CodecError
from .base import Codec

__all__ = ["Codec", "register_codec", "get_codec", "codec_class", "codec_ids"]

_REGISTRY: dict[str, type[Codec]] = {}
_BUILTIN = {"range": "reccodec.codecs.range", "recnet": "reccodec.codecs.recnet", "points": "reccodec.codecs.points"}


def register_codec(codec_id: str):
    def deco(cls: type[Codec]) -> type[Codec]:
        if codec_id in _REGISTRY and _REGISTRY[codec_id] is not cls:
            raise ValueError(f"codec id {codec_id!r} is already registered")
        cls.codec_id = codec_id
        _REGISTRY[codec_id] = cls
        return cls

    return deco


def codec_ids() -> list[str]:
    return sorted(set(_REGISTRY) | set(_BUILTIN))


def codec_class(codec_id: str) -> type[Codec]:
    if codec_id not in _REGISTRY and codec_id in _BUILTIN:
        importlib.import_module(_BUILTIN[codec_id])
    try:
        return _REGISTRY[codec_id]
    except KeyError:
        raise CodecError(f"unknown codec {codec_id!r}; known: {', '.join(codec_ids())}") from None


def get_codec(codec_id: str, **options) -> Codec:
    """Instantiate a codec; options it does not take are ignored when None, rejected otherwise."""
    cls = codec_class(codec_id)
    given = {k: v for k, v in options.items() if v is not None}
    unknown = sorted(set(given) - set(cls.options))
    if unknown:
        flags = ", ".join("--" + k.replace("_", "-") for k in unknown)
        raise CodecError(f"codec {codec_id!r} does not take {flags}")
    return cls(**given)
