"""Reading latents from `.rec` files: frame headers only, except ``recnet`` payloads (the payload
*is* the latent); geometry is decoded only for a query's extra yaw rolls (:func:`decode_range`)."""

from __future__ import annotations

import numpy as np

from ..errors import CodecError, RecError
from .entries import frame_entry
from .types import Entry

__all__ = ["read_frames", "read_rec_latents", "decode_range"]


def read_frames(rf, frames, entries, lats, models, skipped) -> None:
    """Latents of ``frames`` of an open RecFile: headers only, except recnet payloads (the latent)."""
    from ..codecs.recnet.engine import load_model
    from ..codecs.recnet.pack import unpack_latent

    memo: dict = {}
    for i in frames:
        info = rf.frames[i]
        h = info.header
        label = f"{rf.path}#{i}" if rf.archive else rf.path
        lat = h.get("latent")
        mod = h.get("model")
        if not isinstance(lat, dict):
            skipped.append((label, "no latent descriptor (written with --no-latent or without a RecNet model)"))
            continue
        if not isinstance(mod, dict) or not isinstance(mod.get("id"), str) or not isinstance(mod.get("sha256"), str):
            skipped.append((label, "latent without a model id"))
            continue
        try:
            key = (mod["id"], mod["sha256"])
            m = memo.get(key)
            if m is None:
                m = memo[key] = load_model(*key)  # lists the weights directory: once per file
            if lat.get("in_payload") is True:
                fr = rf.read_frame(i)  # the payload is the packed latent
                z = unpack_latent(h.get("codec_params", {}), fr.payload)
            else:
                z = unpack_latent(lat, lat.get("data", b""))
        except RecError as exc:
            skipped.append((label, str(exc).splitlines()[0] if str(exc) else type(exc).__name__))
            continue
        if z.shape != (m.net.latent_shape[0], m.net.latent_shape[2]):
            skipped.append((label, "latent shape does not match its model"))
            continue
        entries.append(frame_entry(rf, i))
        lats.append(z)
        models.append(m)


def read_rec_latents(path) -> tuple[list[Entry], list[np.ndarray], list, list[tuple[str, str]]]:
    """(entries, latents, models, skipped) of every frame of one `.rec` file or archive."""
    from ..container import RecFile

    entries, lats, models, skipped = [], [], [], []
    with RecFile.open(path) as rf:
        read_frames(rf, range(len(rf)), entries, lats, models, skipped)
    return entries, lats, models, skipped


def decode_range(frame, model) -> np.ndarray:
    """The frame's range image in the model's geometry (decodes the payload)."""
    from ..codecs import codec_class
    from ..codecs.base import ImageCodec
    from ..projection import project
    from ..sensor import Sensor

    h = frame.header
    sens = Sensor.from_dict(h["sensor"])
    if not model.matches(sens):
        raise CodecError("the frame's sensor does not match the RecNet model")
    dec = codec_class(h["codec"]).for_header(h)
    params = h.get("codec_params", {})
    if isinstance(dec, ImageCodec):
        return np.asarray(dec.decode_image(params, frame.payload, sens), dtype=np.float32)
    return project(dec.decode(params, frame.payload, sens).xyz, sens).range
