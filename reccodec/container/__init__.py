"""The `.rec` container, version 1.0 (byte layout in docs/FORMAT.md).

A file is one or more *frames* (:mod:`.frame`). A single-scan file is exactly one frame; a
multi-frame archive (:mod:`.archive`) is frames followed by an *index block* and a fixed
24-byte *footer* that ends in a magic, so a reader can seek from the end and reach frame i
without reading the others. :class:`RecFile` reads both.
"""

from .archive import MIN_FRAME, ArchiveWriter, RecFile, entry_for, is_archive, walk_frames
from .frame import (
    FLAG_ARCHIVE_MEMBER, FLAG_LATENT, FLAGS_RESERVED, FLAGS_UNUSED, FOOTER_MAGIC, INDEX_MAGIC, MAGIC, MAJOR,
    MAX_HEADER, MINOR, REQUIRED_KEYS, Frame, FrameInfo, is_rec, open_binary, pack_frame, pack_header,
    read_frame_header, unpack_frame, unpack_header,
)

__all__ = [
    "MAGIC", "INDEX_MAGIC", "FOOTER_MAGIC", "MAJOR", "MINOR", "MAX_HEADER", "REQUIRED_KEYS",
    "FLAG_ARCHIVE_MEMBER", "FLAG_LATENT", "FLAGS_RESERVED", "FLAGS_UNUSED", "MIN_FRAME",
    "Frame", "FrameInfo", "pack_frame", "unpack_frame", "pack_header", "unpack_header",
    "read_frame_header", "RecFile", "ArchiveWriter", "walk_frames", "is_archive", "entry_for",
    "is_rec", "open_binary",
]
