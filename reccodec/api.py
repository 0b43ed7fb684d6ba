"""Compress a point cloud into `.rec` bytes and back (the library entry points).

compress:   drop non-finite points → project (eq. 1) → codec → `.rec` frame
decompress: verify frame → codec → inverse projection at pixel centres
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import container
from .codecs import codec_class, get_codec
from .errors import CodecError, ContainerError, InputError, SensorError
from .projection import ProjectionStats, project, unproject
from .sensor import Sensor, get_sensor

__all__ = ["CompressResult", "compress", "decompress", "decode_frame", "DEFAULT_CODEC"]

DEFAULT_CODEC = "recnet"
DESCRIPTOR_BITS = 6  # latent precision embedded in non-recnet frames for place recognition


@dataclass
class CompressResult:
    data: bytes
    header: dict
    sensor: Sensor
    stats: ProjectionStats


def _as_xyz(xyz) -> np.ndarray:
    a = np.asarray(xyz)
    if a.ndim != 2 or a.shape[1] < 3:
        raise InputError(f"points must be an N×3 array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float32)
    return a[:, :3]


def compress(
    xyz,
    *,
    codec: str = DEFAULT_CODEC,
    sensor: "str | Sensor | dict" = "auto",
    source: dict | None = None,
    meta: dict | None = None,
    latent: bool = True,
    **codec_options,
) -> CompressResult:
    """Encode an N×3 cloud as one `.rec` frame.

    Non-finite points and points the projection cannot place are dropped and counted in
    ``result.stats``. An empty cloud gives a valid frame with no points. With ``latent``, the
    header carries the RecNet latent descriptor for place recognition whatever the codec
    (when a shipped model fits the sensor), so retrieval never decodes geometry.
    """
    pts = _as_xyz(xyz)
    finite = np.isfinite(pts).all(axis=1)
    n_nonfinite = int(np.count_nonzero(~finite))
    if n_nonfinite:
        pts = pts[finite]
    if isinstance(sensor, str) and sensor.strip().lower() == "auto" and len(pts) == 0:
        sensor = "kitti-hdl64"  # nothing to estimate from; the frame is empty anyway
    sens = get_sensor(sensor, points=pts)
    enc = get_codec(codec, **codec_options)
    image = project(pts, sens)
    image.stats.input += n_nonfinite
    image.stats.nonfinite += n_nonfinite
    params, payload = enc.compress(image)
    header = {
        "codec": enc.codec_id,
        "codec_params": params,
        "sensor": sens.to_dict(),
        "points": int(len(finite)),
        "stats": image.stats.to_dict(),
    }
    if source:
        header["source"] = dict(source)
    if meta:
        header["meta"] = dict(meta)
    header.update(enc.header_extras())
    if latent and "latent" not in header:
        header.update(latent_descriptor(image))
    data = container.pack_frame(header, payload)
    return CompressResult(data, header, sens, image.stats)


def latent_descriptor(image) -> dict:
    """Header keys ``latent`` (6-bit latent, zstd) and ``model`` for a range image, or {}."""
    from .encode import model_for_sensor
    from .pack import pack_latent

    if not image.mask.any():
        return {}  # an empty scan has nothing to recognise
    try:
        model = model_for_sensor(image.sensor)
    except CodecError:
        return {}  # no model for this sensor: the frame simply has no descriptor
    params, blob = pack_latent(model.encode(image.range), DESCRIPTOR_BITS)
    return {"latent": dict(params, encoding="zstd", data=blob), "model": {"id": model.id, "sha256": model.sha256}}


def decode_frame(frame: container.Frame) -> np.ndarray:
    """Decoded N×3 float32 points of a verified frame."""
    header = frame.header
    try:
        sens = Sensor.from_dict(header["sensor"])
    except SensorError as exc:
        raise ContainerError(f"corrupt header ({exc})") from None
    params = header.get("codec_params", {})
    if not isinstance(params, dict):
        raise ContainerError("corrupt header (codec_params)")
    dec = codec_class(header["codec"]).for_header(header)
    img = dec.decompress(params, frame.payload, sens)
    if img.shape != sens.shape:
        raise CodecError("decoded image does not match the sensor resolution")
    return unproject(img, sens)


def decompress(data: bytes) -> tuple[np.ndarray, dict]:
    """Decode a single-frame `.rec` from bytes; returns (points N×3 float32, header)."""
    frame, end = container.unpack_frame(data, 0)
    if end != len(data):
        raise ContainerError("trailing data after frame (use RecFile for archives)")
    return decode_frame(frame), frame.header
