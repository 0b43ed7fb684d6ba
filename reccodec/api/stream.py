"""Stream objects that keep state across frames: the fitted sensor (encoding) and the codecs (decoding)."""

from __future__ import annotations

from ..cloud import Cloud
from ..sensor import Sensor, needs_refit, ring_share
from .decode import decompress
from .encode import as_cloud, encode_frame
from .options import CompressOptions

__all__ = ["Encoder", "Decoder"]


class Encoder:
    """Compress a stream of scans from one sensor: ``enc.compress(scan)`` per frame.

    With ``sensor="auto"`` the sensor is fitted on the first frame that fits one and reused for
    the frames after it, so a stream pays for one fit. Each later frame is checked first: the
    share of its far points on the sensor's rings (:func:`~reccodec.sensor.ring_share`, a
    fraction of a millisecond); a frame whose share falls well below the fitted frame's
    (:func:`~reccodec.sensor.needs_refit`: the sensor changed) gets a fit of its own, which the
    stream keeps, and ``refits`` lists it as ``{"frame": i, "sensor": name}`` where it gave
    another sensor. The codec's own state goes forward too (``points``: the laser table it
    refitted on the fitted frame, which the later frames code against as it is). :meth:`reset`
    forgets both. ``sensor`` says which sensor the stream is using. Options as
    :func:`reccodec.compress`.
    """

    def __init__(self, options: CompressOptions | None = None, **kw):
        self.options = CompressOptions.build(options, **kw)
        self.sensor: Sensor | None = None  # fitted on the first frame (sensor auto)
        self.fitted_share: float | None = None  # ring_share of the frame it was fitted on
        self.refits: list[dict] = []
        self.frames = 0
        self.carry: dict = {}  # the codec's stream options from the fitted frame

    def reset(self) -> None:
        self.sensor = None
        self.fitted_share = None
        self.carry = {}

    def compress(self, cloud, *, intensity=None, attrs=None, source=None, meta=None, return_info=False):
        c = as_cloud(cloud, intensity, attrs)
        auto = _is_auto(self.options.sensor)
        before = self.sensor
        if auto and before is not None and self.fitted_share is not None and len(c.xyz):
            if needs_refit(ring_share(before, c.xyz), self.fitted_share):
                self.sensor = None  # this frame fits its own
                self.carry = {}
        opts = self.options if self.sensor is None else self.options.replace(sensor=self.sensor)
        carry = {k: v for k, v in self.carry.items() if getattr(opts, k, None) is None}
        if carry:
            opts = opts.replace(**carry)
        data, info = encode_frame(c, opts, source=source, meta=meta)
        if info.stream_options:  # a fit of the codec's own (the first frame, or the carried table failed)
            self.carry = dict(info.stream_options)
        if self.sensor is None and auto:
            if info.stats.input > info.stats.nonfinite and info.choice != "no sensor fits the cloud":
                self.sensor = info.sensor
                self.fitted_share = ring_share(self.sensor, c.xyz)
                if before is not None and self.sensor.to_dict() != before.to_dict():
                    self.refits.append({"frame": self.frames, "sensor": self.sensor.name})
            else:
                self.sensor = before  # nothing to fit on: the stream's sensor stays
        self.frames += 1
        return (data, info) if return_info else data


class Decoder:
    """Decompress a stream of `.rec` frames: ``dec.decompress(data)`` per frame (codecs and
    models load once and stay loaded)."""

    def __init__(self):
        self.frames = 0

    def decompress(self, data) -> Cloud:
        cloud = decompress(data)
        self.frames += 1
        return cloud


def _is_auto(sensor) -> bool:
    return isinstance(sensor, str) and sensor.strip().lower() == "auto"
