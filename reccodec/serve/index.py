"""The peer's reopen index: ``map.rec.idx`` (records) and ``map.rec.idx.latents`` (latent rows).

A private cache next to the map, never part of the ``.rec`` format: reopening replays it
instead of walking, decoding and describing every frame of the archive.

``map.rec.idx`` is ``MAGIC`` then append-only records, each ``u32 length | u8 kind | body |
u32 CRC-32`` (the CRC over length, kind and body):

- ``B`` a block, written each time appends pause (and every second while they go on), of the
  store's events since the last one, in order, as columns: ``u32 count``, ``u32`` the length
  of the running sums at the end, then ``count`` fixed-size rows (:data:`ROW`: event kind
  (``N`` a new record, ``U`` a header-only record whose whole frame arrived), journal flag,
  searchable kind (0 none, 1 latent, 2 place only), whether a latent frame has a place code,
  byte offset (archive or journal), frame length, content hash, and the lengths of the row's
  packed index entry, descriptor (or place code), ring sums and coarse row), then the
  concatenated packed index entries (archive frames), model sha256s, prefilter descriptors
  (float16), ring sums (int16), coarse rows (float16, none for a learned descriptor tail) of
  the latent frames, and the place codes (int8) of the place-only frames, then the latent
  database's running sums (float64) after the block's last latent frame, if it has one (so a
  reopen adopts them instead of summing every descriptor again);
- ``S`` a seal, written when the map is closed: the archive's and the journal's size and
  modification time (ns) then.

Reading is a few ``numpy`` views per block, whatever the number of frames. An index of another
layout (another ``MAGIC``) is not read: it is rebuilt.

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

import numpy as np

from ..container import frame as fmt
from .frames import Rejected, model_of

__all__ = ["MAGIC", "IDX_SUFFIX", "ROWS_SUFFIX", "ROW", "Pending", "new_record", "upgrade_record",
           "read_records", "replay", "abandon_index", "Bad"]

MAGIC = b"RECIDX\x00\x03"
IDX_SUFFIX = ".idx"
ROWS_SUFFIX = ".idx.latents"
_HEAD = struct.Struct("<IB")
_CRC = struct.Struct("<I")
_U32 = struct.Struct("<I")
_SEAL = struct.Struct("<qqqq")
ROW = np.dtype([("kind", "u1"), ("journal", "u1"), ("sk", "u1"), ("has_place", "u1"), ("offset", "<i8"),
                ("length", "<i8"), ("hash", "u1", (32,)), ("elen", "<u4"), ("dlen", "<u4"), ("rlen", "<u4"),
                ("clen", "<u4")])
_N, _U = ord("N"), ord("U")
_BLOBS = ("entries", "shas", "desc", "rkeys", "coarse", "places")


class Bad(Exception):
    """The index disagrees with the map: rebuild it."""


def _record(kind: bytes, body: bytes) -> bytes:
    head = _HEAD.pack(len(body), kind[0])
    return head + body + _CRC.pack(fmt.crc(head + body))


_ROW = struct.Struct("<BBBBqq32sIIII")  # a ROW, packed


class Pending:
    """The events not yet written, as a block's columns (no object per event)."""

    def __init__(self):
        self.n, self.rows, self.blobs, self.sums = 0, bytearray(), {k: bytearray() for k in _BLOBS}, b""

    def encode(self) -> bytes:
        """One ``B`` record of the events, in order."""
        head = [_U32.pack(self.n), _U32.pack(len(self.sums)), self.rows]
        return _record(b"B", b"".join(head + [self.blobs[k] for k in _BLOBS] + [self.sums]))


def new_record(buf: Pending, journal: bool, offset: int, length: int, h: bytes, entry: bytes | None,
               search: tuple | None) -> None:
    """Add a new record to ``buf``. ``search``: None (not searchable), ("latent", sha, has_place,
    desc, rkeys, coarse, running sums) or ("place", code)."""
    entry = entry or b""
    bl = buf.blobs
    bl["entries"] += entry
    sk = has_place = dlen = rlen = clen = 0
    if search is not None and search[0] == "latent":
        _, sha, has_place, desc, rkeys, coarse, buf.sums = search
        sk, has_place, dlen, rlen, clen = 1, bool(has_place), len(desc), len(rkeys), len(coarse)
        bl["shas"] += bytes.fromhex(sha)
        bl["desc"] += desc
        bl["rkeys"] += rkeys
        bl["coarse"] += coarse
    elif search is not None:
        sk, dlen = 2, len(search[1])
        bl["places"] += search[1]
    buf.rows += _ROW.pack(_N, journal, sk, has_place, offset, length, h, len(entry), dlen, rlen, clen)
    buf.n += 1


def upgrade_record(buf: Pending, offset: int, length: int, h: bytes, entry: bytes) -> None:
    """Add to ``buf``: the header-only record of hash ``h`` is now the whole frame at ``offset``."""
    buf.blobs["entries"] += entry
    buf.rows += _ROW.pack(_U, 0, 0, 0, offset, length, h, len(entry), 0, 0, 0)
    buf.n += 1


def seal_record(fd: int, jfd: int) -> bytes:
    a, j = os.fstat(fd), os.fstat(jfd)
    return _record(b"S", _SEAL.pack(a.st_size, a.st_mtime_ns, j.st_size, j.st_mtime_ns))


def abandon_index(self) -> None:
    """After a failed append to the reopen index of ``self`` (a MapStore), whose events are then
    lost to it: empty it, so the next open rebuilds it, and append nothing more."""
    with self._idx_lock:
        fd, self._idxfd = self._idxfd, None
        if fd is not None:
            try:
                os.ftruncate(fd, 0)
                os.fsync(fd)
            finally:
                os.close(fd)


def _blob_sizes(rows: np.ndarray) -> list[int]:
    lat, pl = rows["sk"] == 1, rows["sk"] == 2
    return [int(rows["elen"].sum()), 32 * int(lat.sum()), int(rows["dlen"][lat].sum()), int(rows["rlen"][lat].sum()),
            int(rows["clen"][lat].sum()), int(rows["dlen"][pl].sum())]


def read_records(fd: int):
    """(rows, blobs, seal, good end): the events of an index file's valid blocks (memory-mapped)
    as one :data:`ROW` array and the concatenated blobs by name (and under "sums" the last
    running sums a block gave, b"" when none did); ``seal`` the last record's
    sizes and times when it is a seal, else None. Raises :class:`Bad` when the file is not an
    index of this layout."""
    size = os.fstat(fd).st_size
    if size < len(MAGIC):
        raise Bad("empty index")
    mm = mmap.mmap(fd, size, prot=mmap.PROT_READ)
    mv = memoryview(mm)
    try:
        if bytes(mv[: len(MAGIC)]) != MAGIC:
            raise Bad("not an index file of this layout")
        rows, blobs, seal, off, sums = [], {k: [] for k in _BLOBS}, None, len(MAGIC), b""
        crc = fmt.crc
        while off + _HEAD.size + 4 <= size:
            n, kind = _HEAD.unpack_from(mv, off)
            end = off + _HEAD.size + n
            if end + 4 > size or _CRC.unpack_from(mv, end)[0] != crc(mv[off:end]):
                break
            b = off + _HEAD.size
            if kind == ord("B"):
                count, slen = _U32.unpack_from(mv, b)[0], _U32.unpack_from(mv, b + 4)[0]
                at = b + 8 + count * ROW.itemsize
                if at + slen > end:
                    raise Bad("a block shorter than its rows")
                r = np.frombuffer(mm, ROW, count, b + 8).copy()
                sizes = _blob_sizes(r)
                if at + sum(sizes) + slen != end or not np.isin(r["kind"], (_N, _U)).all():
                    raise Bad("a block that disagrees with its rows")
                for k, s in zip(_BLOBS, sizes):
                    blobs[k].append(bytes(mv[at : at + s]))
                    at += s
                if slen:
                    sums = bytes(mv[at : at + slen])
                rows.append(r)
                seal = None
            elif kind == ord("S"):
                seal = _SEAL.unpack_from(mv, b)
            else:
                break
            off = end + 4
    finally:
        mv.release()
        mm.close()
    rows = np.concatenate(rows) if rows else np.zeros(0, ROW)
    return rows, dict({k: b"".join(v) for k, v in blobs.items()}, sums=sums), seal, off


def _crcs_ok(fd: int, offs: np.ndarray, lens: np.ndarray) -> bool:
    """Whether every listed record (offset, length) ends in the CRC-32 of its bytes."""
    crc = fmt.crc
    for off, length in zip(offs.tolist(), lens.tolist()):
        data = os.pread(fd, length, off)
        if len(data) != length or _CRC.unpack_from(data, length - 4)[0] != crc(memoryview(data)[:-4]):
            return False
    return True


def replay(self, read_stored, read_journal) -> bool:
    """Register in ``self`` (a MapStore) the records the reopen index lists, when it agrees with
    the archive and the journal (raises :class:`Bad` once registering began). False: no usable index."""
    try:
        rows, blobs, seal, end = read_records(self._idxfd)
    except Bad:
        return False
    a, j = os.fstat(self._fd), os.fstat(self._jfd)
    sealed = len(rows) > 0 and seal == (a.st_size, a.st_mtime_ns, j.st_size, j.st_mtime_ns)
    is_new = rows["kind"] == _N
    heads = is_new & (rows["journal"] == 1)
    frames = ~heads
    try:  # the first and last frames (and journal record) listed are read back and compared
        for fd, sz, read, sel in ((self._fd, a.st_size, read_stored, frames), (self._jfd, j.st_size, read_journal, heads)):
            idx = np.flatnonzero(sel)
            for i in {int(idx[0]), int(idx[-1])} if len(idx) else ():
                up, n = read(fd, int(rows["offset"][i]), sz)
                if n != int(rows["length"][i]) or bytes.fromhex(up.hash) != rows["hash"][i].tobytes():
                    return False
    except Rejected:
        return False
    if not sealed and not all(_crcs_ok(fd, rows["offset"][sel], rows["length"][sel])
                              for fd, sel in ((self._fd, frames), (self._jfd, heads))):
        return False
    self.recovered["index_sealed"] = sealed
    if end < os.fstat(self._idxfd).st_size:
        self._log(f"{self.idx_path}: cut a torn tail of {os.fstat(self._idxfd).st_size - end:,} bytes")
        os.ftruncate(self._idxfd, end)
    self._idx_end = end
    try:
        _register_listed(self, rows, blobs)
    except (ValueError, OSError, Rejected, KeyError) as exc:
        raise Bad(f"does not agree with the map ({exc})") from None
    self.recovered["index"] = "used"
    return True


def _pick(blob: bytes, lens: np.ndarray, keep: np.ndarray) -> bytes:
    """The parts of ``blob`` (concatenated, of lengths ``lens``) where ``keep``."""
    if keep.all():
        return blob
    ends = np.cumsum(lens).tolist()
    return b"".join(blob[e - n : e] for e, n, k in zip(ends, lens.tolist(), keep.tolist()) if k)


def _register_listed(self, rows: np.ndarray, blobs: dict) -> None:
    """The store's columns, hash table, latent and place databases from the index's events
    (an empty store), column by column."""
    is_new = rows["kind"] == _N
    new = rows[is_new]
    n = len(new)
    hashes = new["hash"].tobytes()
    self._hash += hashes
    self._table.build()
    rid_of = np.cumsum(is_new) - 1  # the record id each N event creates
    fr = np.flatnonzero(~(is_new & (rows["journal"] == 1)))  # frame events, in archive order
    frame_rid = rid_of[fr].astype(np.int64)
    for k in np.flatnonzero(rows["kind"][fr] == _U).tolist():  # header-only records whose frame arrived
        rid = self._table.get(rows["hash"][fr[k]].tobytes())
        if rid < 0 or rid >= rid_of[fr[k]] + 1:
            raise KeyError("an upgrade of an unknown record")
        frame_rid[k] = rid
    if len(np.unique(frame_rid)) != len(frame_rid):
        raise ValueError("a record listed as two frames")
    journal = new["journal"].astype(np.uint8)
    if (journal[frame_rid[rows["kind"][fr] == _U]] == 0).any():
        raise ValueError("an upgrade of a whole frame")
    index = np.full(n, -1, np.int32)
    index[frame_rid] = np.arange(len(fr), dtype=np.int32)
    journal[frame_rid] = 0
    offset = new["offset"].copy()
    offset[frame_rid] = rows["offset"][fr]
    self._index.frombytes(index.tobytes())
    self._journal += journal.tobytes()
    self._offset.frombytes(offset.astype(np.int64).tobytes())
    jn = new["journal"] == 1
    if jn.any():
        self._jend = max(self._jend, int((new["offset"][jn] + new["length"][jn]).max()))
    pos, ppos = np.full(n, -1, np.int32), np.full(n, -1, np.int32)
    lat, pl = new["sk"] == 1, new["sk"] == 2
    unsearchable = int((new["sk"] == 0).sum())
    self._frame_rid.frombytes(frame_rid.astype(np.int32).tobytes())
    self._offsets.frombytes(rows["offset"][fr].astype(np.int64).tobytes())
    self._lengths.frombytes(rows["length"][fr].astype(np.int64).tobytes())
    if len(fr):
        self.frames_end = max(self.frames_end, int((rows["offset"][fr] + rows["length"][fr]).max()))
    if lat.any():
        rl = np.flatnonzero(lat)
        self.model = model_of(self._stored_header(int(rl[0]))[0])
        self.db = self._new_db(self.model)
        ok = (np.frombuffer(blobs["shas"], np.uint8).reshape(-1, 32)
              == np.frombuffer(bytes.fromhex(self.model.sha256), np.uint8)).all(axis=1)
        unsearchable += int((~ok).sum())
        pos[rl[ok]] = np.arange(int(ok.sum()), dtype=np.int32)
        self._by_pos.frombytes(rl[ok].astype(np.int32).tobytes())
        got = [_pick(blobs[k], new[c][lat], ok) for k, c in (("desc", "dlen"), ("rkeys", "rlen"), ("coarse", "clen"))]
        self.db.load(*got, bool(new["has_place"][rl[ok]].all()), blobs["sums"] if ok.all() else b"")
    if pl.any():
        rp = np.flatnonzero(pl)
        ppos[rp] = np.arange(len(rp), dtype=np.int32)
        self._by_ppos.frombytes(rp.astype(np.int32).tobytes())
        self._new_places().load(blobs["places"])
    self._pos.frombytes(pos.tobytes())
    self._ppos.frombytes(ppos.tobytes())
    self.recovered["unsearchable"] += unsearchable
    self.recovered["headers"] = int(journal.sum())
    data = blobs["entries"]
    if os.pwrite(self._ix.fileno(), data, 0) != len(data):
        raise OSError("short write to the index scratch file")
    self._ix_end = len(data)
