"""Compress a point cloud into `.rec` bytes (the library's encoding entry point).

compress: drop non-finite points → sensor (preset or fitted) → codec (an image codec projects
by eq. 1 of the paper) → latent descriptor (the RecNet latent, the paper's place-recognition
descriptor) and place code → `.rec` frame (:mod:`reccodec.container`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import container
from ..cloud import Cloud
from ..codecs import codec_class, codec_ids, get_codec
from ..codecs.base import ImageCodec
from ..errors import CodecError, InputError, SensorError
from ..numeric import finite_rows
from ..projection import ProjectionStats, project
from ..sensor import Sensor, get_sensor
from ..threads import blas_one_thread, codec_threads
from .options import CompressOptions

__all__ = ["CompressInfo", "compress", "encode_frame", "as_cloud", "latent_descriptor", "choose_codec", "DEFAULT_CODEC",
           "AUTO_ORDER", "DESCRIPTOR_RATE"]

#: ``auto`` picks the first of :data:`AUTO_ORDER` that takes every option given.
DEFAULT_CODEC = "auto"
#: ``points`` first: every point back within the bound, with intensity, for any cloud, so that
#: odometry and mapping work on what comes back; ``range`` and ``recnet`` only when asked for
#: by an option only they take (``--level``; ``--rate``, ``--latent-bits``, ``--model``).
AUTO_ORDER = ("points", "range", "recnet")
DESCRIPTOR_BITS = 6  # latent precision of the descriptor when the model has no latent prior
DESCRIPTOR_RATE = 3  # latent-prior rate of the descriptor embedded in non-recnet frames
REPROJECT_MIN_ROWS = 64  # sensors this tall get a re-projected latent (16 and 32 rows measured not to retrieve)


@dataclass
class CompressInfo:
    """What :func:`compress` chose and measured: the frame's ``header`` (codec, sensor, counts,
    descriptors), the ``sensor`` used, drop counts in ``stats``, for ``auto``, ``choice``
    (why that codec), and ``stream_options``: codec options a stream passes to its later frames
    (``points``: the laser table it refitted)."""

    header: dict
    sensor: Sensor
    stats: ProjectionStats
    choice: str | None = None
    size: int = 0
    stream_options: dict = field(default_factory=dict)

    @property
    def codec(self) -> str:
        return self.header["codec"]


def choose_codec(sensor: Sensor, **codec_options) -> tuple[str, str]:
    """The codec ``auto`` picks for ``sensor`` and why: the first of :data:`AUTO_ORDER` that
    takes every option given (``recnet`` also needs a model that fits the sensor)."""
    from ..codecs.recnet.engine import model_for_sensor

    given = {k for k, v in codec_options.items() if v is not None and v is not False}
    for cid in AUTO_ORDER:
        if cid not in codec_ids() or not given <= set(codec_class(cid).options):
            continue
        if cid == "recnet":
            try:
                model = model_for_sensor(sensor) if "model" not in given else None
            except CodecError as exc:
                raise CodecError(f"{_flags(given)} asks for recnet, but {exc}") from None
            return cid, f"{_flags(given)} given" + (f" (model {model.id} fits sensor {sensor.name})" if model else "")
        if cid == AUTO_ORDER[0]:
            return cid, "every point back within the bound, with intensity"
        return cid, f"{_flags(given)} given"
    raise CodecError(f"no codec takes {_flags(given)} together")


def _flags(names) -> str:
    return ", ".join("--" + k.replace("_", "-") for k in sorted(names))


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


def as_cloud(obj, intensity=None, attrs=None) -> Cloud:
    """A Cloud from a Cloud, an N×3 (or N×4: x, y, z, intensity) array, or a point file path."""
    import os

    if isinstance(obj, (str, os.PathLike)):
        from ..formats import read_points

        obj = read_points(obj)
    if isinstance(obj, Cloud):
        inten = obj.intensity if intensity is None else intensity
        return Cloud(obj.xyz, inten, dict(obj.attrs, **(attrs or {})), obj.sensor)
    a = np.asarray(obj)
    if a.ndim == 2 and a.shape[1] == 4 and intensity is None:
        intensity = a[:, 3]
    pts = _as_xyz(a)
    n = len(pts)
    inten = None if intensity is None else _per_point("intensity", intensity, n)
    return Cloud(pts, inten, {k: _per_point(k, v, n) for k, v in (attrs or {}).items()})


def compress(cloud, *, codec: str | None = None, max_error: float | None = None, level: int | None = None,
             intensity=None, sensor=None, latent: bool | None = None, options: CompressOptions | None = None,
             attrs: dict | None = None, source: dict | None = None, meta: dict | None = None,
             return_info: bool = False, **codec_options):
    """Compress one cloud into the bytes of a `.rec` file.

    ``cloud``: a :class:`~reccodec.Cloud`, an N×3 array (N×4: the fourth column is intensity),
    or a point file's path. ``intensity``/``attrs``: per-point values (``ring`` helps the sensor
    fit). The options (``codec``, ``max_error``, ``level``, ``sensor``, ``latent``, and codec
    options such as ``rate`` or ``intensity_bits``) are those of :class:`CompressOptions`;
    given, they override ``options``. ``codec="auto"`` (the default) is ``points``: every finite
    point back within ``max_error`` (default 1 cm), with its intensity.

    Returns the bytes, or ``(bytes, CompressInfo)`` with ``return_info``. The same input and
    options always give the same bytes.
    """
    opts = CompressOptions.build(options, codec=codec, max_error=max_error, level=level, sensor=sensor,
                                 latent=latent, **codec_options)
    data, info = encode_frame(as_cloud(cloud, intensity, attrs), opts, source=source, meta=meta)
    return (data, info) if return_info else data


@blas_one_thread()
def encode_frame(cloud: Cloud, opts: CompressOptions, source: dict | None = None,
                 meta: dict | None = None) -> tuple[bytes, CompressInfo]:
    """One `.rec` frame of ``cloud`` under ``opts``: ``(bytes, CompressInfo)``.

    Non-finite points, and points the codec cannot place, are dropped and counted in
    ``info.stats``. An empty cloud gives a valid frame with no points. With ``opts.latent``, the
    header carries the place-recognition descriptors whatever the codec: the RecNet latent
    (when a shipped model fits the sensor) and the place code (every sensor).
    """
    pts, inten, extra = cloud.xyz, cloud.intensity, dict(cloud.attrs)
    n = len(pts)
    finite = finite_rows(pts)
    n_nonfinite = int(np.count_nonzero(~finite))
    if n_nonfinite:
        pts = pts[finite]
        inten = None if inten is None else inten[finite]
        extra = {k: v[finite] for k, v in extra.items()}
    codec, sensor = str(opts.codec).strip().lower(), opts.sensor
    codec_options = opts.codec_options()
    auto_sensor = isinstance(sensor, str) and sensor.strip().lower() == "auto"
    if auto_sensor and len(pts) == 0:
        sensor = "kitti-hdl64"  # nothing to estimate from; the frame is empty anyway
    choice = None
    try:
        sens = get_sensor(sensor, points=pts, ring=extra.get("ring"))
    except SensorError:
        # a cloud no sensor fits (tiny, degenerate) still codes with a codec that needs none
        cid = choose_codec(get_sensor("kitti-hdl64"), **codec_options)[0] if codec == "auto" else codec
        if not auto_sensor or cid not in codec_ids() or codec_class(cid).needs_sensor:
            raise
        sens, codec, choice = get_sensor("kitti-hdl64"), cid, "no sensor fits the cloud"
    if codec == "auto":
        codec, choice = choose_codec(sens, **codec_options)
    enc = get_codec(codec, **codec_options)
    want = bool(opts.latent and len(pts))
    # a codec that projects no image: its descriptors need only the points, and with -T > 1
    # they are computed beside the payload (the same bytes: the same azimuths either way)
    pointwise = not isinstance(enc, ImageCodec)
    pool = desc = None
    if want and pointwise and codec_threads() > 1:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(1)
        desc = pool.submit(_descriptors, None, pts, sens, None, True)
    enc.want_azimuth = want and desc is None  # the descriptors below read the codec's azimuths
    try:
        params, payload = enc.encode(Cloud(pts, inten, extra, sens))
        if desc is not None:
            desc = desc.result()
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
    stats = enc.stats if enc.stats is not None else ProjectionStats(input=len(pts), kept=len(pts))
    stats.input += n_nonfinite
    stats.nonfinite += n_nonfinite
    header = {
        "codec": enc.codec_id,
        "codec_params": params,
        "sensor": sens.to_dict(),
        "points": int(n),
    }
    if not (enc.omit_stats and n_nonfinite == 0):
        header["stats"] = stats.to_dict()
    if source:
        header["source"] = dict(source)
    if meta:
        header["meta"] = dict(meta)
    header.update(enc.header_extras())
    if want:
        if desc is None:
            desc = _descriptors(enc.image, pts, sens, enc.azimuth, pointwise, "latent" not in header)
        header.update({k: v for k, v in desc.items() if k not in ("latent", "model") or "latent" not in header})
    elif opts.latent and "latent" not in header and enc.image is not None:
        header.update(latent_descriptor(enc.image, pts, sens))
    data = container.pack_frame(header, payload)
    return data, CompressInfo(header, sens, stats, choice, len(data), dict(enc.stream_options))


def _descriptors(image, pts, sens, azimuth, pointwise: bool, latent: bool = True) -> dict:
    """Header keys of the descriptors: the latent (:func:`latent_descriptor`, unless ``latent``
    is false) and the place code. A codec without a range image (``pointwise``) gets them from
    the deterministic azimuths of the points coder (its own, or computed here), an image codec
    from its image and numpy's atan2."""
    from ..search.place import place_header

    if pointwise and azimuth is None:
        from ..codecs.points.path import azimuth as point_azimuth

        azimuth = point_azimuth(pts)
    out = latent_descriptor(image, pts, sens, azimuth) if latent else {}
    out.update(place_header(pts, azimuth))
    return out


def latent_descriptor(image, points=None, sensor=None, azimuth=None) -> dict:
    """Header keys ``latent`` and ``model`` for a range image, or {}: the latent coded with the
    model's latent prior at rate 3 (as recnet payloads), or 6-bit + zstd without a prior.
    ``image`` may be None, given ``points`` and their ``sensor``: the scan is then projected
    only when a model serves the sensor; ``azimuth`` (atan2(y, x) of ``points``, when the codec
    computed it) saves the projection that work.

    A sensor no model was trained for but with at least ``REPROJECT_MIN_ROWS`` rows gets the
    latent of ``points`` re-projected into the grid of the model with the most rows up to its
    own (the measured case: an OS1-128 in the HDL-64E grid retrieves like an HDL-64E scan)."""
    from ..codecs.recnet.engine import model_for_sensor, reprojection_model
    from ..codecs.recnet.pack import pack_latent
    from ..codecs.recnet.prior import pack_prior_latent, prior_for_model

    sensor = image.sensor if image is not None else sensor
    try:
        model = model_for_sensor(sensor)
    except CodecError:
        model = reprojection_model(sensor, REPROJECT_MIN_ROWS) if points is not None else None
        if model is None:
            return {}  # no model for this sensor: the frame simply has no latent (its place code serves)
        image = None  # the scan goes into the model's grid
    if image is None:
        image = project(points, model.sensor, azimuth)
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


