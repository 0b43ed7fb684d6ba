"""One `.rec` frame, container version 1.0 (byte layout in docs/FORMAT.md).

Frame::

    magic "\\x89REC" | major u8 | minor u8 | flags u16 | header_len u32 | payload_len u64
    header (msgpack map) | header_crc u32 | payload | frame_crc u32

``header_crc`` covers every byte before it, so headers (and the latent descriptor they carry)
can be trusted without reading the payload; ``frame_crc`` covers the whole frame.
All integers are little-endian; CRCs are CRC-32 (ISO-HDLC, as zlib.crc32).
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import BinaryIO, Iterator

import msgpack

from ..errors import ChecksumError, ContainerError, VersionError

__all__ = [
    "MAGIC", "INDEX_MAGIC", "FOOTER_MAGIC", "MAJOR", "MINOR",
    "FLAG_ARCHIVE_MEMBER", "FLAG_LATENT", "FLAGS_RESERVED",
    "Frame", "FrameInfo", "pack_frame", "unpack_frame", "pack_header", "unpack_header",
    "read_frame_header", "is_rec", "open_binary", "crc", "canonical", "check_prefix", "PREFIX", "CRC", "FOOTER",
    "INDEX_PREFIX",
]

MAGIC = b"\x89REC"
INDEX_MAGIC = b"\x89RCI"
FOOTER_MAGIC = b"\x89RCF"
MAJOR, MINOR = 1, 0

FLAG_ARCHIVE_MEMBER = 1 << 0  # the frame belongs to a multi-frame archive
FLAG_LATENT = 1 << 1  # the header carries a latent descriptor
FLAGS_UNUSED = 0x00FC  # bits 2-7: writers set 0, readers ignore
FLAGS_RESERVED = 0xFF00  # bits 8-15: must be 0, readers reject

PREFIX = struct.Struct("<4sBBHIQ")  # a frame's prefix: magic, major, minor, flags, header and payload lengths (20 bytes)
CRC = struct.Struct("<I")  # a stored CRC-32 (:func:`crc`)
FOOTER = struct.Struct("<QQBBH4s")  # an archive's footer: index offset and length, version, flags, magic (24 bytes)
INDEX_PREFIX = struct.Struct("<4sI")  # an archive index block's magic and msgpack length

MAX_HEADER = 64 << 20
MAX_INDEX = 1 << 30
REQUIRED_KEYS = ("codec", "sensor", "points")


def crc(*parts: bytes) -> int:
    """CRC-32 of the concatenated ``parts`` (unsigned), as every `.rec` checksum is computed."""
    c = 0
    for p in parts:
        c = zlib.crc32(p, c)
    return c & 0xFFFFFFFF


def canonical(obj):
    """Sort map keys recursively so equal headers give equal bytes."""
    if isinstance(obj, dict):
        return {str(k): canonical(obj[k]) for k in sorted(obj, key=str)}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    return obj


def pack_header(header: dict) -> bytes:
    for key in REQUIRED_KEYS:
        if key not in header:
            raise ContainerError(f"header lacks required key {key!r}")
    try:
        return msgpack.packb(canonical(header), use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ContainerError(f"header cannot be encoded: {exc}") from None


def unpack_header(raw: bytes) -> dict:
    try:
        header = msgpack.unpackb(raw, raw=False, strict_map_key=True, max_bin_len=MAX_HEADER)
    except Exception as exc:  # msgpack raises several unrelated types
        raise ContainerError(f"corrupt header ({type(exc).__name__})") from None
    if not isinstance(header, dict):
        raise ContainerError("corrupt header (not a map)")
    for key in REQUIRED_KEYS:
        if key not in header:
            raise ContainerError(f"header lacks required key {key!r}")
    if not isinstance(header["codec"], str) or not isinstance(header["sensor"], dict):
        raise ContainerError("corrupt header (bad codec or sensor)")
    if not isinstance(header["points"], int) or header["points"] < 0:
        raise ContainerError("corrupt header (bad point count)")
    return header


@dataclass
class Frame:
    header: dict
    payload: bytes
    flags: int = 0


@dataclass
class FrameInfo:
    """Where a frame lies in a file, read from its prefix and header only."""

    offset: int
    header: dict
    flags: int
    version: tuple[int, int]
    header_length: int
    payload_offset: int
    payload_length: int
    header_crc_ok: bool = True

    @property
    def end(self) -> int:
        return self.payload_offset + self.payload_length + 4

    @property
    def length(self) -> int:
        return self.end - self.offset


def pack_frame(header: dict, payload: bytes, flags: int = 0) -> bytes:
    """Serialise one frame. ``flags`` may only use the defined bits."""
    if flags & (FLAGS_RESERVED | FLAGS_UNUSED):
        raise ContainerError(f"flags 0x{flags:04x} use undefined bits")
    if "latent" in header:
        flags |= FLAG_LATENT
    hdr = pack_header(header)
    if len(hdr) > MAX_HEADER:
        raise ContainerError("header too large")
    prefix = PREFIX.pack(MAGIC, MAJOR, MINOR, flags, len(hdr), len(payload))
    hcrc = CRC.pack(crc(prefix, hdr))
    body = prefix + hdr + hcrc + bytes(payload)
    return body + CRC.pack(crc(body))


def check_prefix(prefix: bytes, offset: int) -> tuple[int, int, int, int, int]:
    """(major, minor, flags, header length, payload length) of the frame prefix read at byte
    ``offset``; :class:`ContainerError` / :class:`VersionError` when it is not a frame this reader takes."""
    if len(prefix) < PREFIX.size:
        raise ContainerError(f"truncated frame at byte {offset}")
    magic, major, minor, flags, hlen, plen = PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise ContainerError(f"not a .rec frame at byte {offset} (bad magic)")
    if major != MAJOR:
        raise VersionError(f"unsupported .rec major version {major} (this reader knows {MAJOR})")
    if flags & FLAGS_RESERVED:
        raise ContainerError(f"reserved flag bits set (0x{flags:04x}) at byte {offset}")
    if hlen > MAX_HEADER:
        raise ContainerError(f"corrupt frame at byte {offset} (header length {hlen})")
    return major, minor, flags, hlen, plen


def read_frame_header(f: BinaryIO, offset: int, file_size: int) -> FrameInfo:
    """Read and verify a frame's prefix and header without touching its payload."""
    f.seek(offset)
    prefix = f.read(PREFIX.size)
    major, minor, flags, hlen, plen = check_prefix(prefix, offset)
    end = offset + PREFIX.size + hlen + 4 + plen + 4
    if end > file_size:
        raise ContainerError(f"truncated frame at byte {offset} (needs {end} bytes, file has {file_size})")
    raw = f.read(hlen)
    hcrc = f.read(4)
    if len(raw) != hlen or len(hcrc) != 4:
        raise ContainerError(f"truncated frame header at byte {offset}")
    if CRC.unpack(hcrc)[0] != crc(prefix, raw):
        raise ChecksumError(f"header checksum mismatch in frame at byte {offset}")
    header = unpack_header(raw)
    return FrameInfo(offset, header, flags, (major, minor), hlen, offset + PREFIX.size + hlen + 4, plen)


def unpack_frame(buf: bytes, offset: int = 0) -> tuple[Frame, int]:
    """Parse and fully verify the frame at ``offset`` of ``buf``; returns (frame, end offset)."""
    buf = bytes(buf)
    info = read_frame_header(io.BytesIO(buf), offset, len(buf))  # BytesIO shares bytes, no copy
    mv = memoryview(buf)
    payload = bytes(mv[info.payload_offset : info.payload_offset + info.payload_length])
    crc_at = info.payload_offset + info.payload_length
    stored = CRC.unpack(mv[crc_at : crc_at + 4])[0]
    if stored != crc(mv[offset:crc_at]):
        raise ChecksumError(f"frame checksum mismatch in frame at byte {offset}")
    return Frame(info.header, payload, info.flags), info.end


def open_binary(path: str | os.PathLike) -> BinaryIO:
    """Open a file for reading; a missing file, a folder or an OS error is one clear line."""
    path = os.fspath(path)
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise ContainerError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ContainerError(f"{path}: is a directory") from None
    except OSError as exc:
        raise ContainerError(f"{path}: {exc.strerror}") from None


def is_rec(head: bytes) -> bool:
    return head[:4] == MAGIC
