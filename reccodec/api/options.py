"""What a caller asks of :func:`reccodec.compress`: one value the CLI, archives, bags and the peer build."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

__all__ = ["CompressOptions", "CODEC_OPTION_NAMES"]

#: The options that belong to a codec (each codec takes some of them, see ``Codec.options``).
CODEC_OPTION_NAMES = ("max_error", "level", "rate", "latent_bits", "model", "intensity_bits", "no_intensity", "table")


@dataclass(frozen=True)
class CompressOptions:
    """How to compress a cloud.

    ``codec``: ``auto`` (``points``: every point back within ``max_error``, with intensity;
    another codec only when an option only it takes is given), ``points``, ``range`` or
    ``recnet``. ``sensor``: a preset name, a :class:`~reccodec.sensor.Sensor` (or its dict), or
    ``auto`` to fit one. ``max_error``: metres (None: the codec's default, 1 cm). ``latent``:
    embed the place-recognition descriptors (the RecNet latent where a model fits, and the place
    code). The other fields are codec options: ``level`` (range: coder effort 0..9; recnet with
    ``latent_bits``: zstd level), ``rate`` / ``latent_bits`` / ``model`` (recnet),
    ``intensity_bits`` / ``no_intensity`` / ``table`` (points).
    """

    codec: str = "auto"
    sensor: object = "auto"
    max_error: float | None = None
    level: int | None = None
    rate: int | None = None
    latent_bits: int | None = None
    model: str | None = None
    intensity_bits: int | None = None
    no_intensity: bool = False
    table: object | None = None
    latent: bool = True

    def codec_options(self) -> dict:
        """The codec options that were given (None and False left out)."""
        out = {}
        for k in CODEC_OPTION_NAMES:
            v = getattr(self, k)
            if v is not None and v is not False:
                out[k] = v
        return out

    def replace(self, **changes) -> "CompressOptions":
        return replace(self, **changes)

    @classmethod
    def build(cls, options: "CompressOptions | None" = None, **kw) -> "CompressOptions":
        """``options`` (or the defaults) with the keyword arguments that are not None applied;
        an unknown keyword is a TypeError naming it."""
        base = options if options is not None else cls()
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(kw) - names)
        if unknown:
            raise TypeError(f"unknown compress option{'s' if len(unknown) > 1 else ''}: {', '.join(unknown)}")
        given = {k: v for k, v in kw.items() if v is not None}
        return replace(base, **given) if given else base
