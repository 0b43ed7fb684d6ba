"""The peer's reopen index: ``map.rec.idx`` (records) and ``map.rec.idx.latents`` (latent rows).

A private cache next to the map, never part of the ``.rec`` format: reopening replays it
instead of walking, decoding and describing every frame of the archive.

``map.rec.idx`` is ``MAGIC`` then append-only records, each ``u32 length | u8 kind | body |
u32 CRC-32`` (the CRC over length, kind and body), one per event of the store, in order:

- ``N`` a new record: journal flag, searchable kind (0 none, 1 latent, 2 place only), byte
  offset (archive or journal), frame length (0 for a header-only frame), content hash, then
  for an archive frame its packed index entry; for a latent frame the model's sha256, whether
  it has a place code, its prefilter descriptor (float16), ring sums (int16) and coarse row
  (float16, empty for a learned descriptor tail); for a place-only frame its place code (int8);
- ``U`` a header-only record whose whole frame arrived: archive offset, length, hash, entry;
- ``S`` a seal, written when the map is closed: the archive's and the journal's size and
  modification time (ns) then.

``map.rec.idx.latents`` is the latent database's row file (latent, descriptor, place code
per row, fixed size), kept instead of an unlinked scratch file.

The index lags the archive (it is written when appends pause, after the row file is
``fdatasync``\\ ed, so it never lists a row the row file lacks) and is never trusted beyond
it: on open the records are read up to the first bad CRC (the torn tail is cut), the first
and last frames they list are read back from the archive and their content hashes compared,
the row file's length and last descriptor checked. Unless the index ends in a seal that
matches both files as they are (a clean close, nothing changed since), every listed frame's
CRC is checked too (a read of the archive, no decoding). Anything amiss and both files are
rebuilt from the archive. Frames after the indexed ones are walked as without an index.
"""

from __future__ import annotations

import mmap
import os
import struct

from ..container import frame as fmt
from .frames import Rejected, model_of

__all__ = ["MAGIC", "IDX_SUFFIX", "ROWS_SUFFIX", "new_record", "upgrade_record", "read_records", "replay", "Bad"]

MAGIC = b"RECIDX\x00\x01"
IDX_SUFFIX = ".idx"
ROWS_SUFFIX = ".idx.latents"
_HEAD = struct.Struct("<IB")
_CRC = struct.Struct("<I")
_NEW = struct.Struct("<BBqq32s")  # journal, searchable kind, offset, length, hash
_UPG = struct.Struct("<qq32s")
_U32 = struct.Struct("<I")
_SEAL = struct.Struct("<qqqq")


class Bad(Exception):
    """The index disagrees with the map: rebuild it."""


def _record(kind: bytes, body: bytes) -> bytes:
    head = _HEAD.pack(len(body), kind[0])
    return head + body + _CRC.pack(fmt.crc(head + body))


def new_record(journal: bool, offset: int, length: int, h: bytes, entry: bytes | None, search: tuple | None) -> bytes:
    """``search``: None (not searchable), ("latent", sha, has_place, desc, rkeys, coarse) or ("place", code)."""
    kind = 0 if search is None else (1 if search[0] == "latent" else 2)
    parts = [_NEW.pack(journal, kind, offset, length, h)]
    if entry is not None:
        parts += [_U32.pack(len(entry)), entry]
    if kind == 1:
        _, sha, has_place, desc, rkeys, coarse = search
        parts += [bytes.fromhex(sha), bytes([has_place]), _U32.pack(len(desc)), desc, _U32.pack(len(rkeys)), rkeys,
                  _U32.pack(len(coarse)), coarse]
    elif kind == 2:
        parts += [_U32.pack(len(search[1])), search[1]]
    return _record(b"N", b"".join(parts))


def upgrade_record(offset: int, length: int, h: bytes, entry: bytes) -> bytes:
    return _record(b"U", _UPG.pack(offset, length, h) + _U32.pack(len(entry)) + entry)


def seal_record(fd: int, jfd: int) -> bytes:
    a, j = os.fstat(fd), os.fstat(jfd)
    return _record(b"S", _SEAL.pack(a.st_size, a.st_mtime_ns, j.st_size, j.st_mtime_ns))


def _sealed(recs: list, fd: int, jfd: int) -> bool:
    a, j = os.fstat(fd), os.fstat(jfd)
    return bool(recs) and recs[-1][0] == "S" and recs[-1][1] == (a.st_size, a.st_mtime_ns, j.st_size, j.st_mtime_ns)


def _crcs_ok(fd: int, group: list) -> bool:
    """Whether every listed record (offset, length, hash) ends in the CRC-32 of its bytes."""
    crc = fmt.crc
    for off, length, _ in group:
        data = os.pread(fd, length, off)
        if len(data) != length or _CRC.unpack_from(data, length - 4)[0] != crc(memoryview(data)[:-4]):
            return False
    return True


def _blob(mv, at: int) -> tuple[bytes, int]:
    n = _U32.unpack_from(mv, at)[0]
    return bytes(mv[at + 4 : at + 4 + n]), at + 4 + n


def read_records(fd: int):
    """(records, good end): the valid records of an index file (memory-mapped), each a tuple
    ("N", journal, offset, length, hash, entry, search) or ("U", offset, length, hash, entry)
    with bytes fields. Raises :class:`Bad` when the file is not an index."""
    size = os.fstat(fd).st_size
    if size < len(MAGIC):
        raise Bad("empty index")
    mm = mmap.mmap(fd, size, prot=mmap.PROT_READ)
    mv = memoryview(mm)
    if bytes(mv[: len(MAGIC)]) != MAGIC:
        raise Bad("not an index file")
    out, off = [], len(MAGIC)
    crc = fmt.crc
    while off + _HEAD.size + 4 <= size:
        n, kind = _HEAD.unpack_from(mv, off)
        end = off + _HEAD.size + n
        if end + 4 > size or _CRC.unpack_from(mv, end)[0] != crc(mv[off:end]):
            break
        b = off + _HEAD.size
        if kind == ord("N"):
            journal, sk, o, ln, h = _NEW.unpack_from(mv, b)
            at = b + _NEW.size
            entry = None
            if not journal:
                entry, at = _blob(mv, at)
            search = None
            if sk == 1:
                sha, has_place = mv[at : at + 32].hex(), mv[at + 32]
                desc, at = _blob(mv, at + 33)
                rkeys, at = _blob(mv, at)
                coarse, at = _blob(mv, at)
                search = ("latent", sha, has_place, desc, rkeys, coarse)
            elif sk == 2:
                search = ("place", _blob(mv, at)[0])
            out.append(("N", bool(journal), o, ln, h, entry, search))
        elif kind == ord("U"):
            o, ln, h = _UPG.unpack_from(mv, b)
            out.append(("U", o, ln, h, _blob(mv, b + _UPG.size)[0]))
        elif kind == ord("S"):
            out.append(("S", _SEAL.unpack_from(mv, b)))
        else:
            break
        off = end + 4
    mv.release()
    mm.close()
    return out, off


def replay(self, read_stored, read_journal) -> bool:
    """Register in ``self`` (a MapStore) the records the reopen index lists, when it agrees with
    the archive and the journal (raises :class:`Bad` once registering began). False: no usable index."""
    try:
        recs, end = read_records(self._idxfd)
    except Bad:
        return False
    sealed = _sealed(recs, self._fd, self._jfd)
    recs = [r for r in recs if r[0] != "S"]
    frames = [(r[2], r[3], r[4]) if r[0] == "N" else r[1:4] for r in recs if r[0] == "U" or not r[1]]
    heads = [(r[2], r[3], r[4]) for r in recs if r[0] == "N" and r[1]]
    size, jsize = os.fstat(self._fd).st_size, os.fstat(self._jfd).st_size
    try:  # the first and last frames (and journal record) listed are read back and compared
        for fd, sz, read, group in ((self._fd, size, read_stored, frames), (self._jfd, jsize, read_journal, heads)):
            for off, length, h in {group[0], group[-1]} if group else ():
                up, n = read(fd, off, sz)
                if n != length or bytes.fromhex(up.hash) != h:
                    return False
    except Rejected:
        return False
    if not sealed and not (_crcs_ok(self._fd, frames) and _crcs_ok(self._jfd, heads)):
        return False
    self.recovered["index_sealed"] = sealed
    if end < os.fstat(self._idxfd).st_size:
        self._log(f"{self.idx_path}: cut a torn tail of {os.fstat(self._idxfd).st_size - end:,} bytes")
        os.ftruncate(self._idxfd, end)
    self._idx_end = end
    self._replaying = True
    try:
        _register_listed(self, recs)
    except (ValueError, OSError, Rejected, KeyError) as exc:
        raise Bad(f"does not agree with the map ({exc})") from None
    finally:
        self._replaying = False
    self.recovered["index"] = "used"
    return True


def _register_listed(self, recs: list) -> None:
    lat = ([], [], [])
    places, entries, all_places = [], [], True
    for r in recs:
        if r[0] == "U":
            _, off, length, h, entry = r
            rid = self._table.get(h)
            if rid < 0:
                raise KeyError("an upgrade of an unknown record")
            self._index[rid], self._journal[rid], self._offset[rid] = len(self._frame_rid), False, off
        else:
            _, journal, off, length, h, entry, search = r
            rid = len(self._index)
            self._hash += h
            self._index.append(-1 if journal else len(self._frame_rid))
            self._journal.append(journal)
            self._offset.append(off)
            self._pos.append(-1)
            self._ppos.append(-1)
            self._table.add(h, rid)
            if journal:
                self._jend = max(self._jend, off + length)
            if search is not None and search[0] == "latent":
                if self.db is None:
                    self.model = model_of(self._stored_header(rid)[0])
                    self.db = self._new_db(self.model)
                if search[1] != self.model.sha256:
                    search = None
                else:
                    self._pos[rid] = len(self._by_pos)
                    self._by_pos.append(rid)
                    all_places &= bool(search[2])
                    for acc, v in zip(lat, search[3:]):
                        acc.append(v)
            elif search is not None:
                self._ppos[rid] = len(self._by_ppos)
                self._by_ppos.append(rid)
                places.append(search[1])
            if search is None:
                self.recovered["unsearchable"] += 1
            if journal:
                continue
        self._frame_rid.append(rid)
        self._offsets.append(off)
        self._lengths.append(length)
        entries.append(entry)
        self.frames_end = max(self.frames_end, off + length)
    self.recovered["headers"] = sum(self._journal)
    if self.db is not None:
        self.db.load(*(b"".join(v) for v in lat), all_places)
    if places:
        self._new_places().load(b"".join(places))
    data = b"".join(entries)
    if os.pwrite(self._ix.fileno(), data, 0) != len(data):
        raise OSError("short write to the index scratch file")
    self._ix_end = len(data)
