"""Compress a point cloud into `.rec` bytes and back (the library entry points).

compress:   drop non-finite points → sensor (preset or fitted) → codec (an image codec projects
            by eq. 1) → latent descriptor → `.rec` frame
decompress: verify frame → codec → :class:`~reccodec.cloud.Cloud` (image codecs unproject at
            pixel centres)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import container
from .codecs import codec_class, codec_ids, get_codec
from .errors import CodecError, ContainerError, InputError, SensorError
from .numeric import finite_rows
from .cloud import Cloud
from .projection import ProjectionStats, project
from .sensor import Sensor, get_sensor
from .threads import blas_one_thread

__all__ = ["CompressResult", "compress", "decompress", "decompress_cloud", "decode_frame", "decode_frame_cloud", "verify_frame",
           "latent_descriptor", "choose_codec", "DEFAULT_CODEC", "AUTO_FALLBACK"]

#: ``auto`` picks ``recnet`` where a shipped model fits the sensor, else :data:`AUTO_FALLBACK`.
DEFAULT_CODEC = "auto"
#: The codec ``auto`` falls back to: every point back, any sensor (``range`` until it is registered).
AUTO_FALLBACK = "points"
DESCRIPTOR_BITS = 6  # latent precision of the descriptor when the model has no latent prior
DESCRIPTOR_RATE = 3  # latent-prior rate of the descriptor embedded in non-recnet frames
REPROJECT_MIN_ROWS = 64  # sensors this tall get a re-projected latent (16 and 32 rows measured not to retrieve)


@dataclass
class CompressResult:
    data: bytes
    header: dict
    sensor: Sensor
    stats: ProjectionStats
    choice: str | None = None  # why ``auto`` picked the codec it did


def choose_codec(sensor: Sensor, **codec_options) -> tuple[str, str]:
    """The codec ``auto`` picks for ``sensor``, and why: ``recnet`` where a shipped model fits
    the sensor (and no option only another codec takes was given), else :data:`AUTO_FALLBACK`
    (``range`` while that codec is not registered)."""
    from .codecs import codec_ids
    from .codecs.recnet.engine import model_for_sensor

    fallback = AUTO_FALLBACK if AUTO_FALLBACK in codec_ids() else "range"
    given = {k for k, v in codec_options.items() if v is not None}
    try:
        model = model_for_sensor(sensor)
    except CodecError:
        return fallback, f"no shipped RecNet model for sensor {sensor.name}"
    extra = sorted(given - set(codec_class("recnet").options))
    if extra:
        flags = ", ".join("--" + k.replace("_", "-") for k in extra)
        return fallback, f"{flags} given (model {model.id} fits sensor {sensor.name})"
    return "recnet", f"model {model.id} fits sensor {sensor.name}"


def _as_xyz(xyz) -> np.ndarray:
    a = np.asarray(xyz)
    if a.ndim != 2 or a.shape[1] < 3:
        raise InputError(f"points must be an N×3 array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float32)
    return a[:, :3]


def _per_point(name: str, v, n: int) -> np.ndarray:
    a = np.asarray(v)
    if a.ndim != 1 or len(a) != n:
        raise InputError(f"{name} must have one value per point ({n}), got shape {a.shape}")
    return a


@blas_one_thread()
def compress(
    xyz,
    *,
    codec: str = DEFAULT_CODEC,
    sensor: "str | Sensor | dict" = "auto",
    source: dict | None = None,
    meta: dict | None = None,
    latent: bool = True,
    intensity=None,
    attrs: dict | None = None,
    **codec_options,
) -> CompressResult:
    """Encode an N×3 cloud (with optional per-point ``intensity`` and ``attrs`` such as
    ``ring``, which ``sensor="auto"`` fits the laser table from) as one `.rec` frame.
    ``codec="auto"`` (the default) picks one by :func:`choose_codec`.

    Non-finite points, and points the codec cannot place, are dropped and counted in
    ``result.stats``. An empty cloud gives a valid frame with no points. With ``latent``, the
    header carries the place-recognition descriptors whatever the codec: the RecNet latent
    (when a shipped model fits the sensor) and the place code (:mod:`reccodec.search.place`,
    every sensor), so retrieval never decodes geometry.
    """
    if isinstance(xyz, Cloud):
        cloud_in = xyz
        xyz, intensity = cloud_in.xyz, cloud_in.intensity if intensity is None else intensity
        attrs = dict(cloud_in.attrs, **(attrs or {}))
    pts = _as_xyz(xyz)
    n = len(pts)
    inten = None if intensity is None else _per_point("intensity", intensity, n)
    extra = {k: _per_point(k, v, n) for k, v in (attrs or {}).items()}
    finite = finite_rows(pts)
    n_nonfinite = int(np.count_nonzero(~finite))
    if n_nonfinite:
        pts = pts[finite]
        inten = None if inten is None else inten[finite]
        extra = {k: v[finite] for k, v in extra.items()}
    if isinstance(sensor, str) and sensor.strip().lower() == "auto" and len(pts) == 0:
        sensor = "kitti-hdl64"  # nothing to estimate from; the frame is empty anyway
    choice = None
    try:
        sens = get_sensor(sensor, points=pts, ring=extra.get("ring"))
    except SensorError:
        # a cloud no sensor fits (tiny, degenerate) still codes with a codec that needs none
        cid = AUTO_FALLBACK if str(codec).strip().lower() == "auto" else codec
        if not (isinstance(sensor, str) and sensor.strip().lower() == "auto") or cid not in codec_ids() \
                or codec_class(cid).needs_sensor:
            raise
        sens, codec, choice = get_sensor("kitti-hdl64"), cid, "no sensor fits the cloud"
    if str(codec).strip().lower() == "auto":
        codec, choice = choose_codec(sens, **codec_options)
    enc = get_codec(codec, **codec_options)
    cloud = Cloud(pts, inten, extra, sens)
    params, payload = enc.encode(cloud)
    stats = enc.stats if enc.stats is not None else ProjectionStats(input=len(pts), kept=len(pts))
    stats.input += n_nonfinite
    stats.nonfinite += n_nonfinite
    header = {
        "codec": enc.codec_id,
        "codec_params": params,
        "sensor": sens.to_dict(),
        "points": int(n),
        "stats": stats.to_dict(),
    }
    if source:
        header["source"] = dict(source)
    if meta:
        header["meta"] = dict(meta)
    header.update(enc.header_extras())
    if latent and "latent" not in header and (enc.image is not None or len(pts)):
        header.update(latent_descriptor(enc.image, pts, sens))
    if latent and len(pts):
        from .search.place import place_header

        header.update(place_header(pts))
    data = container.pack_frame(header, payload)
    return CompressResult(data, header, sens, stats, choice)


def latent_descriptor(image, points=None, sensor=None) -> dict:
    """Header keys ``latent`` and ``model`` for a range image, or {}: the latent coded with the
    model's latent prior at rate 3 (as recnet payloads), or 6-bit + zstd without a prior.
    ``image`` may be None, given ``points`` and their ``sensor``: the scan is then projected
    only when a model serves the sensor.

    A sensor no model was trained for but with at least ``REPROJECT_MIN_ROWS`` rows gets the
    latent of ``points`` re-projected into the grid of the model with the most rows up to its
    own (the measured case: an OS1-128 in the HDL-64E grid retrieves like an HDL-64E scan)."""
    from .codecs.recnet.engine import model_for_sensor, reprojection_model
    from .codecs.recnet.pack import pack_latent
    from .codecs.recnet.prior import pack_prior_latent, prior_for_model

    sensor = image.sensor if image is not None else sensor
    try:
        model = model_for_sensor(sensor)
    except CodecError:
        model = reprojection_model(sensor, REPROJECT_MIN_ROWS) if points is not None else None
        if model is None:
            return {}  # no model for this sensor: the frame simply has no latent (its place code serves)
        image = None  # the scan goes into the model's grid
    if image is None:
        image = project(points, model.sensor)
    if not image.mask.any():
        return {}  # an empty scan has nothing to recognise
    z = model.encode(image.range)
    prior = prior_for_model(model)
    if prior is not None:
        params, blob = pack_prior_latent(z, prior, DESCRIPTOR_RATE)
        latent = dict(params, encoding="ans", data=blob)
    else:
        params, blob = pack_latent(z, DESCRIPTOR_BITS)
        latent = dict(params, encoding="zstd", data=blob)
    return {"latent": latent, "model": {"id": model.id, "sha256": model.sha256}}


def _frame_codec(frame: container.Frame):
    """(decoder, codec_params, sensor) of a verified frame."""
    header = frame.header
    try:
        sens = Sensor.from_dict(header["sensor"])
    except SensorError as exc:
        raise ContainerError(f"corrupt header ({exc})") from None
    params = header.get("codec_params", {})
    if not isinstance(params, dict):
        raise ContainerError("corrupt header (codec_params)")
    return codec_class(header["codec"]).for_header(header), params, sens


@blas_one_thread()
def decode_frame_cloud(frame: container.Frame) -> Cloud:
    """The decoded :class:`Cloud` of a verified frame (attributes the codec keeps included)."""
    dec, params, sens = _frame_codec(frame)
    cloud = dec.decode(params, frame.payload, sens)
    cloud.sensor = sens
    return cloud


def verify_frame(frame: container.Frame) -> None:
    """Raise a RecError unless a verified frame's payload decodes (cheaper than decoding it:
    an image codec stops at the range image)."""
    dec, params, sens = _frame_codec(frame)
    dec.verify(params, frame.payload, sens)


def decode_frame(frame: container.Frame) -> np.ndarray:
    """Decoded N×3 float32 points of a verified frame."""
    return decode_frame_cloud(frame).xyz


def _single(data: bytes) -> container.Frame:
    frame, end = container.unpack_frame(data, 0)
    if end != len(data):
        raise ContainerError("trailing data after frame (use RecFile for archives)")
    return frame


def decompress(data: bytes) -> tuple[np.ndarray, dict]:
    """Decode a single-frame `.rec` from bytes; returns (points N×3 float32, header)."""
    frame = _single(data)
    return decode_frame(frame), frame.header


def decompress_cloud(data: bytes) -> tuple[Cloud, dict]:
    """Decode a single-frame `.rec` from bytes; returns (:class:`Cloud`, header)."""
    frame = _single(data)
    return decode_frame_cloud(frame), frame.header
