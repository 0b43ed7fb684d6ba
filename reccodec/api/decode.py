"""Decode `.rec` frames (the library's one decoding family; the container below only reads bytes).

decompress: verified frame (:mod:`reccodec.container`: CRCs) → codec → :class:`~reccodec.Cloud`
(image codecs unproject at pixel centres, the inverse of eq. 1), with the frame's header.
"""

from __future__ import annotations

from .. import container
from ..cloud import Cloud
from ..codecs import codec_class
from ..errors import ContainerError, SensorError
from ..sensor import Sensor
from ..threads import blas_one_thread

__all__ = ["decompress", "verify", "as_frame"]


def as_frame(data) -> container.Frame:
    """A verified frame from the bytes of a single-frame `.rec`, or a Frame as it is."""
    if isinstance(data, container.Frame):
        return data
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"decompress takes the bytes of a .rec (or a Frame), not {type(data).__name__}")
    frame, end = container.unpack_frame(bytes(data), 0)
    if end != len(data):
        if frame.flags & container.FLAG_ARCHIVE_MEMBER:
            raise ContainerError("an archive holds several frames: open it with reccodec.open(path)")
        raise ContainerError(f"trailing bytes after the frame ({len(data) - end} bytes after byte {end})")
    return frame


def _decoder(frame: container.Frame):
    """(codec, codec_params, sensor) of a verified frame."""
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
def decompress(data) -> Cloud:
    """The :class:`~reccodec.Cloud` of a single-frame `.rec` (its bytes) or of a Frame: points,
    intensity and the attributes the codec keeps, the sensor, and ``header`` (codec, stamp, pose)."""
    frame = as_frame(data)
    dec, params, sens = _decoder(frame)
    cloud = dec.decode(params, frame.payload, sens)
    cloud.sensor = sens
    cloud.header = frame.header
    return cloud


def verify(data) -> None:
    """Raise a RecError unless the frame decodes; cheaper than :func:`decompress` (an image codec
    stops at the range image)."""
    frame = as_frame(data)
    dec, params, sens = _decoder(frame)
    dec.verify(params, frame.payload, sens)
