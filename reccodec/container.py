"""The `.rec` container, version 1.0 (byte layout in docs/FORMAT.md).

A file is one or more *frames*. A single-scan file is exactly one frame; a multi-frame
archive is frames followed by an *index block* and a fixed 24-byte *footer* that ends in a
magic, so a reader can seek from the end and reach frame i without reading the others.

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

from .errors import ChecksumError, ContainerError, VersionError

__all__ = [
    "MAGIC", "INDEX_MAGIC", "FOOTER_MAGIC", "MAJOR", "MINOR",
    "FLAG_ARCHIVE_MEMBER", "FLAG_LATENT", "FLAGS_RESERVED",
    "Frame", "FrameInfo", "pack_frame", "unpack_frame", "pack_header", "unpack_header",
    "read_frame_header", "RecFile", "ArchiveWriter", "is_rec", "open_binary",
]

MAGIC = b"\x89REC"
INDEX_MAGIC = b"\x89RCI"
FOOTER_MAGIC = b"\x89RCF"
MAJOR, MINOR = 1, 0

FLAG_ARCHIVE_MEMBER = 1 << 0  # the frame belongs to a multi-frame archive
FLAG_LATENT = 1 << 1  # the header carries a latent descriptor
FLAGS_UNUSED = 0x00FC  # bits 2-7: writers set 0, readers ignore
FLAGS_RESERVED = 0xFF00  # bits 8-15: must be 0, readers reject

_PREFIX = struct.Struct("<4sBBHIQ")  # 20 bytes
_CRC = struct.Struct("<I")
_FOOTER = struct.Struct("<QQBBH4s")  # 24 bytes
_INDEX_PREFIX = struct.Struct("<4sI")

MAX_HEADER = 64 << 20
MAX_INDEX = 1 << 30
REQUIRED_KEYS = ("codec", "sensor", "points")


def _crc(*parts: bytes) -> int:
    c = 0
    for p in parts:
        c = zlib.crc32(p, c)
    return c & 0xFFFFFFFF


def _canonical(obj):
    """Sort map keys recursively so equal headers give equal bytes."""
    if isinstance(obj, dict):
        return {str(k): _canonical(obj[k]) for k in sorted(obj, key=str)}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    return obj


def pack_header(header: dict) -> bytes:
    for key in REQUIRED_KEYS:
        if key not in header:
            raise ContainerError(f"header lacks required key {key!r}")
    try:
        return msgpack.packb(_canonical(header), use_bin_type=True)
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
    prefix = _PREFIX.pack(MAGIC, MAJOR, MINOR, flags, len(hdr), len(payload))
    hcrc = _CRC.pack(_crc(prefix, hdr))
    body = prefix + hdr + hcrc + bytes(payload)
    return body + _CRC.pack(_crc(body))


def _check_prefix(prefix: bytes, offset: int) -> tuple[int, int, int, int, int]:
    if len(prefix) < _PREFIX.size:
        raise ContainerError(f"truncated frame at byte {offset}")
    magic, major, minor, flags, hlen, plen = _PREFIX.unpack(prefix)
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
    prefix = f.read(_PREFIX.size)
    major, minor, flags, hlen, plen = _check_prefix(prefix, offset)
    end = offset + _PREFIX.size + hlen + 4 + plen + 4
    if end > file_size:
        raise ContainerError(f"truncated frame at byte {offset} (needs {end} bytes, file has {file_size})")
    raw = f.read(hlen)
    hcrc = f.read(4)
    if len(raw) != hlen or len(hcrc) != 4:
        raise ContainerError(f"truncated frame header at byte {offset}")
    if _CRC.unpack(hcrc)[0] != _crc(prefix, raw):
        raise ChecksumError(f"header checksum mismatch in frame at byte {offset}")
    header = unpack_header(raw)
    return FrameInfo(offset, header, flags, (major, minor), hlen, offset + _PREFIX.size + hlen + 4, plen)


def unpack_frame(buf: bytes, offset: int = 0) -> tuple[Frame, int]:
    """Parse and fully verify the frame at ``offset`` of ``buf``; returns (frame, end offset)."""
    buf = bytes(buf)
    info = read_frame_header(io.BytesIO(buf), offset, len(buf))  # BytesIO shares bytes, no copy
    mv = memoryview(buf)
    payload = bytes(mv[info.payload_offset : info.payload_offset + info.payload_length])
    crc_at = info.payload_offset + info.payload_length
    stored = _CRC.unpack(mv[crc_at : crc_at + 4])[0]
    if stored != _crc(mv[offset:crc_at]):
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


@dataclass
class RecFile:
    """A `.rec` file opened for random access: a single frame or an indexed archive.

    Only prefixes, headers and the index are read on open; payloads are read on demand.
    """

    path: str
    size: int
    frames: list[FrameInfo]
    archive: bool
    index: dict | None = None
    _f: BinaryIO | None = field(default=None, repr=False)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "RecFile":
        path = os.fspath(path)
        f = open_binary(path)
        try:
            return cls._parse(path, f)
        except BaseException:
            f.close()
            raise

    @classmethod
    def _parse(cls, path: str, f: BinaryIO) -> "RecFile":
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise ContainerError("empty file (not a .rec)")
        first = read_frame_header(f, 0, size)
        if first.end == size:
            return cls(path, size, [first], archive=False, _f=f)
        if size - first.end < _FOOTER.size:
            raise ContainerError(f"trailing data after frame (byte {first.end})")
        index, frames = _read_index(f, size)
        if not frames or frames[0].offset != 0:
            raise ContainerError("archive index does not start at the first frame")
        return cls(path, size, frames, archive=True, index=index, _f=f)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> "RecFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.frames)

    def read_frame(self, i: int) -> Frame:
        """Read and verify frame ``i`` (its payload included)."""
        info = self.frames[i]
        self._f.seek(info.offset)
        data = self._f.read(info.length)
        if len(data) != info.length:
            raise ContainerError(f"truncated frame {i}")
        frame, _ = unpack_frame(data, 0)
        return frame

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self.frames)):
            yield self.read_frame(i)


def _read_index(f: BinaryIO, size: int) -> tuple[dict, list[FrameInfo]]:
    f.seek(size - _FOOTER.size)
    foot = f.read(_FOOTER.size)
    idx_off, idx_len, major, minor, fflags, magic = _FOOTER.unpack(foot)
    if magic != FOOTER_MAGIC:
        raise ContainerError("trailing data after frame (no archive footer)")
    if major != MAJOR:
        raise VersionError(f"unsupported .rec archive major version {major}")
    if fflags & 0xFFFF:
        raise ContainerError(f"reserved footer flag bits set (0x{fflags:04x})")
    if idx_off + idx_len != size - _FOOTER.size or idx_len < _INDEX_PREFIX.size + 4 or idx_len > MAX_INDEX:
        raise ContainerError("corrupt archive footer (index offset/length)")
    f.seek(idx_off)
    block = f.read(idx_len)
    imagic, mlen = _INDEX_PREFIX.unpack(block[: _INDEX_PREFIX.size])
    if imagic != INDEX_MAGIC or _INDEX_PREFIX.size + mlen + 4 != idx_len:
        raise ContainerError("corrupt archive index block")
    if _CRC.unpack(block[-4:])[0] != _crc(block[:-4]):
        raise ChecksumError("archive index checksum mismatch")
    try:
        index = msgpack.unpackb(block[_INDEX_PREFIX.size : -4], raw=False, strict_map_key=True)
        entries = index["frames"]
        offsets = [(int(e["offset"]), int(e["length"])) for e in entries]
    except Exception as exc:
        raise ContainerError(f"corrupt archive index ({type(exc).__name__})") from None
    frames: list[FrameInfo] = []
    expect = 0
    for i, (off, length) in enumerate(offsets):
        if off != expect:
            raise ContainerError(f"archive index entry {i} does not follow frame {i - 1}")
        info = read_frame_header(f, off, idx_off)
        if info.length != length:
            raise ContainerError(f"archive index entry {i} disagrees with its frame")
        frames.append(info)
        expect = info.end
    if expect != idx_off:
        raise ContainerError("archive index does not cover the frames")
    return index, frames


class ArchiveWriter:
    """Stream frames into a multi-frame archive; ``close()`` writes the index and footer.

    Memory does not grow with the frame count beyond one small index entry per frame.
    """

    def __init__(self, f: BinaryIO, meta: dict | None = None):
        self._f = f
        self._entries: list[dict] = []
        self._offset = 0
        self._meta = meta or {}

    def add(self, header: dict, payload: bytes, entry: dict | None = None) -> int:
        data = pack_frame(header, payload, FLAG_ARCHIVE_MEMBER)
        self._f.write(data)
        e = {"offset": self._offset, "length": len(data)}
        e.update(entry or {})
        self._entries.append(e)
        self._offset += len(data)
        return len(self._entries) - 1

    def close(self) -> None:
        body = msgpack.packb(_canonical({"frames": self._entries, "meta": self._meta}), use_bin_type=True)
        block = _INDEX_PREFIX.pack(INDEX_MAGIC, len(body)) + body
        block += _CRC.pack(_crc(block))
        self._f.write(block)
        self._f.write(_FOOTER.pack(self._offset, len(block), MAJOR, MINOR, 0, FOOTER_MAGIC))
