"""Multi-frame `.rec` archives: frames, then an index block and a 24-byte footer (docs/FORMAT.md).

:class:`RecFile` is the one reader for every `.rec` file. It opens index-first (the footer and
the index only; a single-frame file is its own one-entry index), falls back to walking the
frames when the index is damaged or missing (``recover=True``), and validates a frame's header
or whole frame only when asked. :class:`ArchiveWriter` streams frames and writes the index.
"""

from __future__ import annotations

import os
from typing import BinaryIO, Iterator

import msgpack
import numpy as np

from ..errors import ChecksumError, ContainerError, RecError, VersionError, one_line
from .frame import (
    CRC, FLAG_ARCHIVE_MEMBER, FOOTER, FOOTER_MAGIC, INDEX_MAGIC, INDEX_PREFIX, MAJOR, MAX_INDEX, MINOR, Frame,
    FrameInfo, canonical, crc, open_binary, pack_frame, read_frame_header, unpack_frame,
)

__all__ = ["RecFile", "ArchiveWriter", "walk_frames", "is_archive", "entry_for", "kept_points", "MIN_FRAME"]

MIN_FRAME = 28  # prefix + header CRC + frame CRC


def kept_points(header: dict) -> int | None:
    """The points a frame decodes to: ``stats.kept``, or ``points`` for a ``points`` small
    stream (which leaves out stats that say nothing); None when the header does not say."""
    st = header.get("stats")
    if isinstance(st, dict):
        return st["kept"] if isinstance(st.get("kept"), int) else None
    params = header.get("codec_params")
    if header.get("codec") == "points" and isinstance(params, dict) and params.get("small") is True:
        return int(header["points"]) if isinstance(header.get("points"), int) else None
    return None


def entry_for(header: dict, header_length: int, length: int) -> dict:
    """The index entry of a frame (without ``offset``), from its header."""
    e = {"length": int(length), "header_length": int(header_length), "codec": header["codec"],
         "points": int(header["points"])}
    kept = kept_points(header)
    if kept is not None:
        e["kept"] = kept
    lat = header.get("latent")
    if isinstance(lat, dict):
        e["latent_in"] = "payload" if lat.get("in_payload") else "header"
    meta = header.get("meta") if isinstance(header.get("meta"), dict) else {}
    for k in ("frame", "timestamp", "stamp_ns", "frame_id", "topic", "pose"):
        if meta.get(k) is not None:
            e[k] = meta[k]
    src = header.get("source") if isinstance(header.get("source"), dict) else {}
    if isinstance(src.get("name"), str):
        e["name"] = src["name"]
    return e


class ArchiveWriter:
    """Stream frames into a multi-frame archive; ``close()`` writes the index and footer.

    Memory does not grow with the frame count beyond one small index entry per frame.
    ``entries``/``offset`` continue a recovered prefix (``--resume``).
    """

    def __init__(self, f: BinaryIO, meta: dict | None = None, entries: list[dict] | None = None, offset: int = 0):
        self._f = f
        self._entries: list[dict] = list(entries or [])
        self._offset = int(offset)
        self._meta = meta or {}

    def add(self, header: dict, payload: bytes, entry: dict | None = None) -> int:
        data = pack_frame(header, payload, FLAG_ARCHIVE_MEMBER)
        self._f.write(data)
        e = {"offset": self._offset, "length": len(data)}
        e.update(entry or {})
        self._entries.append(e)
        self._offset += len(data)
        return len(self._entries) - 1

    def add_packed(self, data: bytes, entry: dict) -> int:
        """Append an already packed archive-member frame."""
        self._f.write(data)
        self._entries.append(dict(entry, offset=self._offset, length=len(data)))
        self._offset += len(data)
        return len(self._entries) - 1

    def __len__(self) -> int:
        return len(self._entries)

    def close(self) -> None:
        body = msgpack.packb(canonical({"frames": self._entries, "meta": self._meta}), use_bin_type=True)
        block = INDEX_PREFIX.pack(INDEX_MAGIC, len(body)) + body
        block += CRC.pack(crc(block))
        self._f.write(block)
        self._f.write(FOOTER.pack(self._offset, len(block), MAJOR, MINOR, 0, FOOTER_MAGIC))


def walk_frames(f: BinaryIO, size: int, start: int = 0) -> Iterator[tuple[int, Frame, int]]:
    """Fully verified frames from ``start`` on, as (offset, frame, header length); stops at the
    first byte that does not begin a valid frame (an index block, a torn tail, garbage)."""
    off = start
    while off + MIN_FRAME <= size:
        try:
            info = read_frame_header(f, off, size)
            f.seek(off)
            data = f.read(info.length)
            frame, end = unpack_frame(data, 0)
        except ContainerError:
            return
        yield off, frame, info.header_length
        off += end


def _has_footer(f: BinaryIO, size: int) -> bool:
    if size < FOOTER.size + MIN_FRAME:
        return False
    f.seek(size - 4)
    return f.read(4) == FOOTER_MAGIC


def _read_index(f: BinaryIO, size: int) -> tuple[list[dict], dict]:
    """Entries and meta from the footer and index block alone (no frame is read)."""
    f.seek(size - FOOTER.size)
    idx_off, idx_len, major, _minor, fflags, magic = FOOTER.unpack(f.read(FOOTER.size))
    if magic != FOOTER_MAGIC:
        raise ContainerError("trailing data after frame (no archive footer)")
    if major != MAJOR:
        raise VersionError(f"unsupported .rec archive major version {major}")
    if fflags & 0xFFFF:
        raise ContainerError(f"reserved footer flag bits set (0x{fflags:04x})")
    if idx_off + idx_len != size - FOOTER.size or idx_len < INDEX_PREFIX.size + 4 or idx_len > MAX_INDEX:
        raise ContainerError("corrupt archive footer (index offset/length)")
    f.seek(idx_off)
    block = f.read(idx_len)
    imagic, mlen = INDEX_PREFIX.unpack(block[: INDEX_PREFIX.size])
    if imagic != INDEX_MAGIC or INDEX_PREFIX.size + mlen + 4 != idx_len:
        raise ContainerError("corrupt archive index block")
    if CRC.unpack(block[-4:])[0] != crc(block[:-4]):
        raise ChecksumError("archive index checksum mismatch")
    try:
        index = msgpack.unpackb(block[INDEX_PREFIX.size : -4], raw=False, strict_map_key=True)
        entries = [dict(e, offset=int(e["offset"]), length=int(e["length"])) for e in index["frames"]]
        meta = index.get("meta") or {}
        if not isinstance(meta, dict):
            raise TypeError("meta")
    except Exception as exc:
        raise ContainerError(f"corrupt archive index ({type(exc).__name__})") from None
    expect = 0
    for i, e in enumerate(entries):
        if e["offset"] != expect or e["length"] < MIN_FRAME:
            raise ContainerError(f"archive index entry {i} does not follow frame {i - 1}")
        expect += e["length"]
    if expect != idx_off or not entries:
        raise ContainerError("archive index does not cover the frames")
    return entries, meta


class TrailingBytesError(ContainerError):
    """A single-scan `.rec` (its frame not marked as an archive member) followed by bytes that are not its."""


class RecFile:
    """A `.rec` file (one frame or an archive) opened for random access.

    Opening reads the footer and the index (or, for a single frame, its prefix and header);
    frame i is then one seek and one read. ``recover=True`` opens a file whose index is
    unreadable or missing (a partial archive) by walking its frames; ``problem`` then says why.
    ``archive`` is True for multi-frame files, ``indexed`` when the index was read.
    """

    def __init__(self, path: str, f: BinaryIO, size: int, entries: list[dict], meta: dict,
                 indexed: bool, archive: bool, problem: str | None = None):
        self.path, self._f, self.size = path, f, size
        self.entries, self.meta, self.indexed, self.archive, self.problem = entries, meta, indexed, archive, problem
        self._infos: dict[int, FrameInfo] = {}

    @classmethod
    def open(cls, path: str | os.PathLike, recover: bool = False) -> "RecFile":
        path = os.fspath(path)
        f = open_binary(path)
        try:
            return cls._open(path, f, recover)
        except BaseException:
            f.close()
            raise

    @classmethod
    def _open(cls, path: str, f: BinaryIO, recover: bool) -> "RecFile":
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise ContainerError("empty file (not a .rec)")
        try:
            if _has_footer(f, size):
                entries, meta = _read_index(f, size)
                return cls(path, f, size, entries, meta, indexed=True, archive=True)
            first = read_frame_header(f, 0, size)
            if first.end == size:
                e = entry_for(first.header, first.header_length, first.length)
                e["offset"] = 0
                rf = cls(path, f, size, [e], {}, indexed=False, archive=False)
                rf._infos[0] = first
                return rf
            if not first.flags & FLAG_ARCHIVE_MEMBER:
                # a single-scan file, not an archive: what follows its frame is not a frame
                raise TrailingBytesError(f"trailing bytes after the frame ({size - first.end} bytes after byte {first.end})")
            if size - first.end < FOOTER.size or not recover:
                raise ContainerError(f"trailing data after frame (byte {first.end})")
            raise ContainerError("archive without an index (interrupted write?)")
        except ContainerError as exc:
            if not recover or isinstance(exc, TrailingBytesError):
                raise
            found = []
            for off, frame, hlen in walk_frames(f, size):
                e = entry_for(frame.header, hlen, MIN_FRAME + hlen + len(frame.payload))
                e["offset"] = off
                found.append(e)
            if not found:
                raise
            return cls(path, f, size, found, {}, indexed=False, archive=True, problem=one_line(exc))

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> "RecFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def index(self) -> dict | None:
        return {"frames": self.entries, "meta": self.meta} if self.indexed else None

    def info(self, i: int) -> FrameInfo:
        """Frame i's prefix and header, checked by the header CRC and against the index."""
        if i not in self._infos:
            e = self.entries[i]
            info = read_frame_header(self._f, e["offset"], self.size)
            if info.length != e["length"]:
                raise ContainerError(f"archive index entry {i} disagrees with its frame")
            self._infos[i] = info
        return self._infos[i]

    @property
    def frames(self) -> list[FrameInfo]:
        """Every frame's :class:`FrameInfo` (reads and validates all headers)."""
        return [self.info(i) for i in range(len(self.entries))]

    def read_header(self, i: int) -> dict:
        """Frame i's header (latent descriptor included), checked by the header CRC only."""
        return self.info(i).header

    def read_frame(self, i: int) -> Frame:
        """Frame i, fully verified; nothing else is read."""
        e = self.entries[i]
        self._f.seek(e["offset"])
        data = self._f.read(e["length"])
        if len(data) != e["length"]:
            raise ContainerError(f"frame {i}: truncated" if self.archive else "truncated frame")
        try:
            frame, end = unpack_frame(data, 0)
        except ContainerError as exc:
            if not self.archive:
                raise
            msg = one_line(exc).replace(" in frame at byte 0", "").replace(" at byte 0", "")
            raise type(exc)(f"frame {i} (byte {e['offset']}): {msg}") from None
        if end != len(data):
            raise ContainerError(f"frame {i}: length disagrees with the index")
        return frame

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self.entries)):
            yield self.read_frame(i)

    def pose(self, i: int) -> np.ndarray | None:
        p = self.entries[i].get("pose")
        return None if p is None else np.asarray(p, dtype=np.float64).reshape(4, 4)

    def check(self, i: int) -> str:
        """``ok`` or why frame i fails its checks (CRCs and structure)."""
        try:
            self.read_frame(i)
            return "ok"
        except ContainerError as exc:
            return one_line(exc)


def is_archive(path: str) -> bool:
    """True for a multi-frame `.rec` (footer present, or frames running past the first)."""
    if path == "-" or not os.path.isfile(path):
        return False
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            if _has_footer(f, size):
                return True
            first = read_frame_header(f, 0, size)
            return first.end < size and bool(first.flags & FLAG_ARCHIVE_MEMBER)
    except (OSError, ContainerError):
        return False
