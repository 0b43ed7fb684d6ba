"""The ``points`` codec: every finite input point back once, within ``max_error`` (Euclidean), with intensity.

Points are assigned to the lasers of a table (the sensor's :class:`~reccodec.sensor.LaserTable`,
:mod:`.ring`) and coded ring by
ring in azimuth order (:mod:`.geometry`): column steps on the azimuth grid, ranges predicted
from the previous point of the ring (contexts from the ring above at the same azimuth),
elevation and azimuth offsets as tangential distances scaled by the decoded range. Points no
laser takes go through a uniform-grid fallback (:mod:`.fallback`); points the grid cannot hold
within the bound (float32 rounding far from the origin) are stored raw. Intensity is integer
coded, lossless on a detected grid or as a palette (:mod:`.intensity`). Ring points and intensity are entropy
coded by an adaptive binary range coder (:mod:`.core`: a compiled core with a pure-Python
reference); the fallback grid by static token tables and ANS (:mod:`.coder`). A cloud of a few
distinct cells (one point, copies of one point) may go as the small stream instead
(:mod:`.small`), and ``max_error=0`` as the lossless stream (:mod:`.lossless`). Byte layout:
docs/FORMAT.md.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from ...cloud import Cloud
from ...errors import CodecError
from ...projection import ProjectionStats
from ...sensor import LaserTable, Sensor
from .. import register_codec
from ..base import Codec
from ...threads import codec_threads
from . import lossless, small
from .payload import DEFAULT_LEVEL, FIXED_TABLE_MAX, check_level, decode as decode_payload, encode as encode_payload, fit_table
from .ring import table_for

__all__ = ["PointsCodec", "table_for", "fit_table", "DEFAULT_MAX_ERROR", "MAX_ERROR_LIMIT", "DEFAULT_LEVEL",
           "FIXED_TABLE_MAX"]

DEFAULT_MAX_ERROR = 0.01
MAX_ERROR_LIMIT = 10.0  # metres; coarser bounds are not a point cloud any more
MIN_ERROR = 1e-5
#: zstd level of the lossless coder's byte-plane fallback, per points level
LOSSLESS_ZSTD = (None, 3, 3, 6, 9, 12, 15, 17, 19, 19)


@register_codec("points")
class PointsCodec(Codec):
    options = ("max_error", "intensity_bits", "no_intensity", "table", "level")
    needs_sensor = False

    def __init__(self, max_error: float = DEFAULT_MAX_ERROR, intensity_bits: int | None = None,
                 no_intensity: bool = False, table=None, level: int | None = None):
        try:
            e = float(max_error)
        except (TypeError, ValueError):
            raise CodecError(f"--max-error must be a number of metres, got {max_error!r}") from None
        if not math.isfinite(e) or e < 0:
            raise CodecError(f"--max-error must be 0 (lossless) or a positive number of metres, got {max_error}")
        if e != 0 and not MIN_ERROR <= e <= MAX_ERROR_LIMIT:
            raise CodecError(f"--max-error must be 0 (lossless) or lie in [{MIN_ERROR:g}, {MAX_ERROR_LIMIT:g}] m, "
                             f"got {max_error}")
        self.max_error = e
        if intensity_bits is not None:
            if isinstance(intensity_bits, bool) or int(intensity_bits) != intensity_bits or not 1 <= int(intensity_bits) <= 16:
                raise CodecError(f"--intensity-bits must be an integer 1..16, got {intensity_bits}")
            intensity_bits = int(intensity_bits)
        self.intensity_bits = intensity_bits
        self.keep_intensity = not no_intensity
        self.table = None if table is None else LaserTable.coerce(table, ordered=False)
        self.level = DEFAULT_LEVEL if level is None else check_level(level)

    def encode(self, cloud: Cloud) -> tuple[dict, bytes]:
        if self.max_error == 0:
            return self._encode_lossless(cloud)
        xyz = cloud.xyz
        table = self.table if self.table is not None else table_for(cloud, cloud.sensor)
        inten = cloud.intensity if self.keep_intensity else None
        payload, st = encode_payload(xyz, inten, self.max_error, table, cloud.attrs.get("ring"),
                                     intensity_bits=self.intensity_bits, level=self.level, threads=codec_threads(),
                                     fixed=self.table is not None, keep_azimuth=self.want_azimuth)
        # a stream codes its later frames against this frame's refitted table
        self.stream_options = {"table": st["table"]} if "table" in st else {}
        self.azimuth = st["azimuth"]
        self.stats = ProjectionStats(input=len(xyz), kept=len(xyz))
        params = {"max_error": self.max_error, "level": self.level, "rest": st["rest"], "ring_coded": st["ring_coded"], "fallback": st["fallback"],
                  "raw": st["raw"], "lasers": st["lasers"], "intensity": inten is not None}
        if st["intensity_lossy"]:  # --intensity-bits on values off a grid of that many levels
            params["intensity_bits"] = self.intensity_bits
        self.omit_stats = False
        # a few distinct cells: the small stream where it is smaller, unless the cloud has a ring
        # field that its ring-coded points give back (the small stream carries none)
        keep_rings = cloud.attrs.get("ring") is not None and st["ring_coded"]
        tiny = small.encode(xyz, inten, self.max_error) if small.candidate(xyz) and not keep_rings else None
        if tiny is not None:
            tparams = {"max_error": self.max_error, "intensity": inten is not None, "small": True}
            if len(tiny) + len(msgpack.packb(tparams)) <= len(payload) + len(msgpack.packb(params)):
                self.stream_options, self.azimuth, self.omit_stats = {}, None, True
                return tparams, tiny
        return params, payload

    def _encode_lossless(self, cloud: Cloud) -> tuple[dict, bytes]:
        """``--max-error 0``: the cloud's float32 xyz, intensity and every numeric field bit for
        bit, in input order (:mod:`.lossless`)."""
        xyz = np.asarray(cloud.xyz)
        fields = {}
        if cloud.intensity is not None and self.keep_intensity:
            fields["intensity"] = np.asarray(cloud.intensity)
        for k, v in (cloud.attrs or {}).items():
            if k != "intensity" and isinstance(k, str) and np.asarray(v).dtype.kind in "biufcmM":
                fields[f"attr:{k}"] = np.asarray(v)
        payload = lossless.encode(xyz.astype(np.float32, copy=False), fields, level=LOSSLESS_ZSTD[self.level])
        self.azimuth = None
        self.stats = ProjectionStats(input=len(xyz), kept=len(xyz))
        return {"max_error": 0.0, "level": self.level, "lossless": True, "intensity": "intensity" in fields}, payload

    def decode(self, params: dict, payload: bytes, sensor: Sensor) -> Cloud:
        if bytes(payload[:3]) == small.MAGIC:
            try:
                xyz, inten = small.decode(payload)
            except small.SmallError as exc:
                raise CodecError(f"corrupt small points payload: {exc}") from None
            return Cloud(xyz, inten, {}, sensor)
        if bytes(payload[:4]) == lossless.MAGIC:
            try:
                xyz, fields = lossless.decode(payload)
            except lossless.LosslessError as exc:
                raise CodecError(f"corrupt lossless points payload: {exc}") from None
            inten = fields.pop("intensity", None)
            attrs = {k[5:]: v for k, v in fields.items() if k.startswith("attr:")}
            return Cloud(xyz, inten, attrs, sensor)
        xyz, inten, info = decode_payload(payload, threads=codec_threads())
        attrs = {}
        if "ring" in info:
            attrs["ring"] = info["ring"].astype(np.int16, copy=False)
        return Cloud(xyz, inten, attrs, sensor)
