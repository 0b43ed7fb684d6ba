"""Stream objects that keep state across frames: the fitted sensor (encoding) and the codecs (decoding)."""

from __future__ import annotations

from ..cloud import Cloud
from ..sensor import Sensor
from .decode import decompress
from .encode import as_cloud, encode_frame
from .options import CompressOptions

__all__ = ["Encoder", "Decoder"]


class Encoder:
    """Compress a stream of scans from one sensor: ``enc.compress(scan)`` per frame.

    With ``sensor="auto"`` the sensor is fitted on the first frame that fits one and reused for
    the frames after it, so a stream pays for one fit; :meth:`reset` forgets it (a new sensor).
    ``sensor`` says which sensor the stream is using. Options as :func:`reccodec.compress`.
    """

    def __init__(self, options: CompressOptions | None = None, **kw):
        self.options = CompressOptions.build(options, **kw)
        self.sensor: Sensor | None = None  # fitted on the first frame (sensor auto)
        self.frames = 0

    def reset(self) -> None:
        self.sensor = None

    def compress(self, cloud, *, intensity=None, attrs=None, source=None, meta=None, return_info=False):
        opts = self.options if self.sensor is None else self.options.replace(sensor=self.sensor)
        data, info = encode_frame(as_cloud(cloud, intensity, attrs), opts, source=source, meta=meta)
        if self.sensor is None and _is_auto(self.options.sensor) and info.stats.input > info.stats.nonfinite:
            if info.choice != "no sensor fits the cloud":
                self.sensor = info.sensor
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
