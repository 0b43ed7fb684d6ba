"""Frames on the wire (docs/PROTOCOL.md): whole `.rec` frames and header-only frames.

A *header-only* frame is the first part of a frame, the bytes before its payload
(``prefix | header | header_crc``): it carries the latent descriptor and is checked by the
header CRC alone. A frame's *content hash* is SHA-256 of its header bytes followed by its
payload, so it does not depend on the prefix flags; a header-only upload names the hash of
the frame it was cut from, and the payload that follows later must match it.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass

import numpy as np

from .. import container
from ..container import frame as fmt
from ..errors import CodecError, ContainerError, RecError, SensorError, one_line

__all__ = ["Upload", "Rejected", "parse_upload", "check_decodes", "stub_bytes", "content_hash", "split_frame",
           "member_frame", "frame_latent", "model_of", "PREFIX_SIZE"]

PREFIX_SIZE = 20
_PREFIX = struct.Struct("<4sBBHIQ")


class Rejected(RecError):
    """An upload the peer refuses; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, reason: str):
        super().__init__(reason)
        self.status = status


@dataclass
class Upload:
    """A verified upload: a whole frame, or only its header (``payload is None``)."""

    header: dict
    raw_header: bytes  # the msgpack header bytes as sent
    flags: int
    payload_length: int
    payload: bytes | None
    hash: str  # hex SHA-256 of raw_header + payload
    latent: tuple | None = None  # (model, C×W latent) once checked by parse_upload(check_latent=True)

    @property
    def header_only(self) -> bool:
        return self.payload is None

    def frame(self) -> bytes:
        """The whole frame as the archive stores it (archive-member flag set)."""
        return member_frame(self.raw_header, self.payload, self.flags)

    def stub(self) -> bytes:
        return stub_bytes(self.raw_header, self.payload_length, self.flags | container.FLAG_ARCHIVE_MEMBER)


def content_hash(raw_header: bytes, payload: bytes) -> str:
    h = hashlib.sha256(raw_header)
    h.update(payload)
    return h.hexdigest()


def stub_bytes(raw_header: bytes, payload_length: int, flags: int) -> bytes:
    prefix = _PREFIX.pack(container.MAGIC, container.MAJOR, container.MINOR, flags, len(raw_header), payload_length)
    return prefix + raw_header + struct.pack("<I", fmt.crc(prefix, raw_header))


def member_frame(raw_header: bytes, payload: bytes, flags: int) -> bytes:
    """Frame bytes with the archive-member flag set; the header bytes are kept as they are."""
    body = stub_bytes(raw_header, len(payload), flags | container.FLAG_ARCHIVE_MEMBER) + bytes(payload)
    return body + struct.pack("<I", fmt.crc(body))


def split_frame(data: bytes) -> tuple[dict, bytes, int, int, int]:
    """Check a frame's prefix and header: (header, raw header, flags, payload offset, payload length)."""
    if len(data) < PREFIX_SIZE + 4:
        raise Rejected(400, f"not a .rec frame ({len(data)} bytes)")
    try:
        _, minor, flags, hlen, plen = fmt.check_prefix(data[:PREFIX_SIZE], 0)
    except ContainerError as exc:
        raise Rejected(400, _plain(exc)) from None
    hend = PREFIX_SIZE + hlen
    if len(data) < hend + 4:
        raise Rejected(400, f"truncated frame header ({len(data)} bytes, the header needs {hend + 4})")
    raw = bytes(data[PREFIX_SIZE:hend])
    if struct.unpack_from("<I", data, hend)[0] != fmt.crc(data[:PREFIX_SIZE], raw):
        raise Rejected(400, "header checksum mismatch")
    try:
        header = container.unpack_header(raw)
    except ContainerError as exc:
        raise Rejected(400, _plain(exc)) from None
    return header, raw, flags, hend + 4, plen


def parse_upload(data: bytes, claimed_hash: str | None = None, need_hash: bool = True,
                 check_latent: bool = True) -> Upload:
    """Verify an uploaded whole frame, or header-only frame (then ``claimed_hash`` is required,
    unless ``need_hash`` is False: a query)."""
    header, raw, flags, poff, plen = split_frame(data)
    flags &= ~container.FLAG_ARCHIVE_MEMBER
    if len(data) == poff and not need_hash and not claimed_hash:
        claimed_hash = "0" * 64
    if len(data) == poff:
        if not claimed_hash:
            raise Rejected(400, "a header-only frame needs the X-Rec-Hash of its whole frame")
        h = _hash_header(claimed_hash)
        if isinstance(header.get("latent"), dict) and header["latent"].get("in_payload"):
            raise Rejected(422, "this frame keeps its latent in the payload; send the whole frame")
        up = Upload(header, raw, flags, plen, None, h)
    else:
        end = poff + plen + 4
        if len(data) != end:
            raise Rejected(400, f"frame length disagrees with its prefix ({len(data)} bytes, expected {end})")
        if struct.unpack_from("<I", data, end - 4)[0] != fmt.crc(memoryview(data)[: end - 4]):
            raise Rejected(400, "frame checksum mismatch")
        payload = bytes(data[poff : end - 4])
        up = Upload(header, raw, flags, plen, payload, content_hash(raw, payload))
        if claimed_hash and _hash_header(claimed_hash) != up.hash:
            raise Rejected(409, "X-Rec-Hash does not match the frame")
    _check_header(header)
    if check_latent:
        up.latent = frame_latent(up)
    return up


def _hash_header(claimed: str) -> str:
    """An X-Rec-Hash value as 64 lowercase hex digits; 400 when it is not one."""
    h = claimed.strip().lower()
    if len(h) != 64 or any(c not in "0123456789abcdef" for c in h):
        raise Rejected(400, "X-Rec-Hash must be 64 hex digits (SHA-256)")
    return h


def _check_header(h: dict) -> None:
    from ..codecs import codec_class
    from ..sensor import Sensor

    try:
        codec_class(h["codec"])
    except CodecError:
        raise Rejected(422, f"unknown codec {h['codec']!r}") from None
    try:
        Sensor.from_dict(h["sensor"])
    except (SensorError, KeyError, TypeError, ValueError):
        raise Rejected(400, "corrupt header (sensor)") from None
    if "codec_params" in h and not isinstance(h["codec_params"], dict):
        raise Rejected(400, "corrupt header (codec_params)")
    _check_meta(h.get("meta"))
    if "latent" in h or "model" in h or h["codec"] == "recnet":
        model_of(h)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_meta(meta) -> None:
    """``meta`` is a map; its pose 16 finite numbers (4×4, row-major) and its timestamp a finite number."""
    if meta is None:
        return
    if not isinstance(meta, dict):
        raise Rejected(400, "corrupt header (meta is not a map)")
    pose = meta.get("pose")
    if pose is not None and not (isinstance(pose, (list, tuple)) and len(pose) == 16 and all(map(_finite, pose))):
        raise Rejected(400, "corrupt header (meta.pose must be 16 finite numbers, a 4x4 matrix row by row)")
    ts = meta.get("timestamp")
    if ts is not None and not _finite(ts):
        raise Rejected(400, "corrupt header (meta.timestamp must be a finite number of seconds)")


def model_of(h: dict):
    """The shipped model a header names; 422 when it names none or an unknown one."""
    from ..codecs.recnet.engine import load_model

    mod = h.get("model")
    if not isinstance(mod, dict) or not isinstance(mod.get("id"), str) or not isinstance(mod.get("sha256"), str):
        raise Rejected(422, "the frame carries a latent but no model id")
    try:
        return load_model(mod["id"], mod["sha256"])
    except RecError:
        raise Rejected(422, f"unknown model {mod['id']} {mod['sha256'][:12]}") from None


def frame_latent(up_or_header, payload: bytes | None = None):
    """(model, C×W float32 latent) of a verified upload or header, or None without a latent."""
    from ..codecs.recnet.pack import unpack_latent

    if isinstance(up_or_header, Upload):
        if up_or_header.latent is not None:
            return up_or_header.latent
        h, payload = up_or_header.header, up_or_header.payload
    else:
        h = up_or_header
    lat = h.get("latent")
    if not isinstance(lat, dict):
        return None
    m = model_of(h)
    try:
        if lat.get("in_payload") is True:
            if payload is None:
                return None
            z = unpack_latent(h.get("codec_params", {}), payload)
        else:
            z = unpack_latent(lat, lat.get("data", b""))
    except RecError as exc:
        raise Rejected(422, f"corrupt latent ({_plain(exc)})") from None
    if z.shape != (m.net.latent_shape[0], m.net.latent_shape[2]):
        raise Rejected(422, "latent shape does not match its model")
    return m, np.asarray(z, dtype=np.float32)


def _plain(exc: BaseException) -> str:
    return one_line(exc).replace(" in frame at byte 0", "").replace(" at byte 0", "")



def check_decodes(frame: container.Frame) -> None:
    """Check that a whole frame's payload decodes, so every stored frame passes ``reccodec test``."""
    from ..api import verify

    try:
        verify(frame)
    except RecError as exc:
        raise Rejected(422, f"payload does not decode ({_plain(exc)})") from None
    except (ValueError, TypeError, IndexError, MemoryError) as exc:
        raise Rejected(422, f"payload does not decode ({type(exc).__name__})") from None
