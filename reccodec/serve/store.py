"""The peer's map: a durable, append-only `.rec` archive plus a journal of header-only frames.

Archive ``map.rec``: frames, then (when the map is idle) the index block and footer of
docs/FORMAT.md, so at rest it is an ordinary archive. An append first cuts the index off,
writes the frames where it stood and ``fdatasync``\\ s before anything is acknowledged;
the index is written again once appends pause. A crash therefore leaves whole acknowledged
frames, at worst followed by a torn frame or a torn index: on open the frames are walked from
byte 0 (every CRC checked), the torn tail is cut and the index rewritten.

Journal ``map.rec.headers``: header-only frames, each ``prefix | header | header_crc``
followed by the 32-byte content hash and a CRC-32 of the record; walked and cut the same way.
A header-only frame whose whole frame has since arrived is kept in the journal and ignored.

Reopen index ``map.rec.idx`` (+ ``map.rec.idx.latents``, :mod:`.index`): a cache of what
registering every frame computes (hashes, offsets, entries, descriptors); replayed on open
when it agrees with the archive, rebuilt from it otherwise.
"""

from __future__ import annotations

import fcntl
import os
import struct
import tempfile
import threading
from array import array
from dataclasses import dataclass, field

import msgpack
import numpy as np

from .. import container
from ..container import entry_for
from ..container import frame as fmt
from ..errors import RecError
from ..search.place import header_place, place_int8
from . import index as _idx
from ..search.retrieve import Entry
from .frames import PREFIX_SIZE, Rejected, Upload, content_hash, frame_latent, split_frame
from .livedb import LiveLatentDB, LivePlaceDB

__all__ = ["MapStore", "Record", "Plan", "JOURNAL_SUFFIX"]

JOURNAL_SUFFIX = ".headers"
LOCK_SUFFIX = ".lock"
_CRC = struct.Struct("<I")


def header_meta(header: dict) -> tuple[str | None, np.ndarray | None, float | None, str]:
    """(source name, 4×4 pose, timestamp, codec) of a frame header, each None (codec "") when absent or invalid."""
    meta = header.get("meta") if isinstance(header.get("meta"), dict) else {}
    src = header.get("source") if isinstance(header.get("source"), dict) else {}
    name = src.get("name") if isinstance(src.get("name"), str) else None
    pose = meta.get("pose")
    try:
        p = np.asarray(pose, dtype=np.float64).reshape(4, 4) if pose is not None else None
        pose = p if p is not None and np.isfinite(p).all() else None
    except (TypeError, ValueError):
        pose = None
    ts = meta.get("timestamp")
    ts = float(ts) if isinstance(ts, (int, float)) and np.isfinite(ts) else None
    return name, pose, ts, str(header.get("codec", ""))


class Record:
    """One frame the map knows, a view of the store's columns: whole (``index`` is its archive
    position) or header-only. Name, pose, timestamp and codec are read from its stored header."""

    __slots__ = ("_store", "rid", "_meta")

    def __init__(self, store: "MapStore", rid: int):
        self._store, self.rid, self._meta = store, rid, None

    @property
    def hash(self) -> str:
        return bytes(self._store._hash[32 * self.rid : 32 * self.rid + 32]).hex()

    @property
    def index(self) -> int | None:
        i = self._store._index[self.rid]
        return None if i < 0 else i

    @property
    def journal(self) -> bool:
        return bool(self._store._journal[self.rid])

    @property
    def offset(self) -> int:
        return self._store._offset[self.rid]

    @property
    def pos(self) -> int:
        return self._store._pos[self.rid]

    @property
    def place_pos(self) -> int:
        """Position in the place-only index (a frame without a latent), -1 otherwise."""
        return self._store._ppos[self.rid]

    def meta(self) -> tuple:
        if self._meta is None:
            self._meta = header_meta(self._store.header_of(self))
        return self._meta

    @property
    def name(self) -> str | None:
        return self.meta()[0]

    @property
    def pose(self) -> np.ndarray | None:
        return self.meta()[1]

    @property
    def timestamp(self) -> float | None:
        return self.meta()[2]

    @property
    def codec(self) -> str:
        return self.meta()[3]

    def summary(self) -> dict:
        name, pose, ts, codec = self.meta()
        i = self.index
        return {"index": i, "hash": self.hash, "payload": i is not None, "name": name,
                "pose": None if pose is None else [float(v) for v in pose.ravel()],
                "timestamp": ts, "codec": codec}


class _HashTable:
    """Content hash → record id: open addressing on the hash's first 8 bytes (load ≤ ½, ~24
    bytes per record), the full 32 bytes compared in the store's hash column. Built in bulk
    (numpy, a probing round per step) on reopen and when it grows."""

    def __init__(self, hashes: bytearray):
        self._hashes = hashes
        self._keys = array("Q", bytes(8 * 64))
        self._vals = array("i", [-1]) * 64
        self._n = 0

    def _slot(self, h: bytes) -> tuple[int, int]:
        key = int.from_bytes(h[:8], "little")
        mask = len(self._keys) - 1
        i = key & mask
        keys, vals, hs = self._keys, self._vals, self._hashes
        while True:
            v = vals[i]
            if v < 0 or (keys[i] == key and hs[32 * v : 32 * v + 32] == h):
                return i, v
            i = (i + 1) & mask

    def get(self, h: bytes) -> int:
        return self._slot(h)[1]

    def build(self, size: int = 64) -> None:
        """Every record of the hash column (distinct hashes, else ValueError), in a table of at
        least ``size`` slots: linear probing in rounds, each placing, per free slot, the first
        record that reaches it and moving the others one slot on."""
        n = len(self._hashes) // 32
        while size < 2 * n:
            size *= 2
        keys = np.frombuffer(self._hashes, np.uint64, 4 * n).reshape(n, 4)[:, 0].copy()
        if len(np.unique(keys)) != n and len(np.unique(np.frombuffer(bytes(self._hashes), "V32"))) != n:
            raise ValueError("a content hash listed twice")
        mask = np.uint64(size - 1)
        tk, tv = np.zeros(size, np.uint64), np.full(size, -1, np.int32)
        pending, slot = np.arange(n), (keys & mask).astype(np.int64)
        while len(pending):
            s = slot[pending]
            free = tv[s] < 0
            taken, first = np.unique(s[free], return_index=True)
            won = pending[free][first]
            tv[taken], tk[taken] = won, keys[won]
            placed = np.zeros(n, bool)
            placed[won] = True
            pending = pending[~placed[pending]]
            slot[pending] = (slot[pending] + 1) & (size - 1)
        self._keys, self._vals, self._n = array("Q", tk.tobytes()), array("i", tv.tobytes()), n

    def add(self, h: bytes, rid: int) -> None:
        """Record ``rid`` (whose hash ``h`` the column already holds at ``rid``)."""
        if 2 * (self._n + 1) > len(self._keys):
            self.build(2 * len(self._keys))  # ``rid`` included
        i, v = self._slot(h)
        if v < 0:
            self._keys[i], self._vals[i] = int.from_bytes(h[:8], "little"), rid
            self._n += 1


class _View:
    """A read-only sequence of records (or a mapping hash → record) over the store's columns."""

    def __init__(self, n, get, keys=None):
        self._n, self._get, self._keys = n, get, keys

    def __len__(self) -> int:
        return self._n()

    def __getitem__(self, i):
        if self._keys is not None:  # by hash
            rec = self.get(i)
            if rec is None:
                raise KeyError(i)
            return rec
        if not 0 <= i < self._n():
            raise IndexError(i)
        return self._get(i)

    def get(self, key, default=None):
        rec = self._get(key)
        return default if rec is None else rec

    def __contains__(self, key) -> bool:
        return self.get(key) is not None

    def __iter__(self):
        if self._keys is not None:
            return iter(self._keys())
        return (self._get(i) for i in range(self._n()))


@dataclass
class Plan:
    """What one batch of uploads will write (made and applied on the event loop, written off it)."""

    ups: list
    actions: list = field(default_factory=list)  # per upload: (dup | same | frame | header, upload)
    frames: list = field(default_factory=list)  # (upload, bytes)
    headers: list = field(default_factory=list)  # (upload, journal record bytes)


class MapStore:
    """The map archive, its journal, the content-hash set and the live latent database."""

    def __init__(self, path: str, log=None):
        self.path = os.path.abspath(os.fspath(path))
        self.journal_path = self.path + JOURNAL_SUFFIX
        self._log = log or (lambda msg: None)
        # per-record columns (a record id per frame the map knows, whole or header-only)
        self._hash = bytearray()  # 32 bytes each
        self._index = array("i")  # archive position, -1 while header-only
        self._journal = bytearray()  # 1 while the record lives in the journal
        self._offset = array("q")  # byte offset in the archive or the journal
        self._pos = array("i")  # latent-database position, -1 when not searchable
        self._ppos = array("i")  # place-only index position (no latent), -1 otherwise
        self._table = _HashTable(self._hash)
        # per archive frame
        self._frame_rid = array("i")
        self._offsets = array("q")
        self._lengths = array("q")
        self._ix = None  # scratch file of the packed index entries, in frame order
        self._ix_end = 0
        self.db: LiveLatentDB | None = None
        self.model = None
        self.wanted: set[str] = set()
        self._by_pos = array("i")  # record id by latent-database position
        self.places: LivePlaceDB | None = None  # frames without a latent, by their place codes
        self._by_ppos = array("i")  # record id by place-only position
        self.records = _View(lambda: len(self._index), lambda rid: Record(self, rid))
        self.frames = _View(lambda: len(self._frame_rid), lambda i: Record(self, self._frame_rid[i]))
        self.by_hash = _View(lambda: len(self._index), self._lookup,
                             keys=lambda: (bytes(self._hash[i : i + 32]).hex() for i in range(0, len(self._hash), 32)))
        self.frames_end = 0
        self._size = 0
        self._indexed = False
        self._jend = 0
        self._fd = self._jfd = self._lockfd = self._idxfd = None
        self.idx_path = self.path + _idx.IDX_SUFFIX
        self._idx_buf, self._idx_end, self._idx_lock = _idx.Pending(), 0, threading.Lock()
        self.recovered = {"frames": 0, "headers": 0, "dropped_bytes": 0, "unsearchable": 0, "index": "none"}

    def _rid(self, h: str) -> int:
        """Record id of a (valid, hex) content hash, -1 when the map does not know it."""
        return self._table.get(bytes.fromhex(h))

    def _lookup(self, h: str) -> Record | None:
        try:
            raw = bytes.fromhex(h)
        except (TypeError, ValueError):
            return None
        if len(raw) != 32:
            return None
        rid = self._table.get(raw)
        return None if rid < 0 else Record(self, rid)

    # ------------------------------------------------------------------ open / recover
    def open(self) -> "MapStore":
        try:
            return self._open(True)
        except _idx.Bad as exc:
            self._log(f"{self.idx_path}: {exc}; rebuilding it from the map")
            self.close()
            self.__init__(self.path, self._log)
            return self._open(False)

    def _open(self, use_index: bool) -> "MapStore":
        d = os.path.dirname(self.path)
        if not os.path.isdir(d):
            raise RecError(f"{os.path.dirname(self.path)}: no such directory")
        if os.path.isdir(self.path):
            raise RecError(f"{self.path}: is a directory")
        self._lockfd = os.open(self.path + LOCK_SUFFIX, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lockfd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._lockfd)
            self._lockfd = None
            raise RecError(f"{self.path}: another reccodec serve holds this map") from None
        try:
            created = not os.path.exists(self.path)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            self._ix = tempfile.TemporaryFile(prefix="reccodec-index-", dir=d)
            self._jfd = os.open(self.journal_path, os.O_RDWR | os.O_CREAT, 0o644)
            self._idxfd = os.open(self.idx_path, os.O_RDWR | os.O_CREAT, 0o644)
            if created:
                _fsync_dir(d)
            if not (use_index and _idx.replay(self, _read_stored, _read_journal)):
                os.ftruncate(self._idxfd, 0)
                _pwrite_all(self._idxfd, _idx.MAGIC, 0)
                self._idx_end = len(_idx.MAGIC)
                if os.path.exists(self.path + _idx.ROWS_SUFFIX):
                    os.truncate(self.path + _idx.ROWS_SUFFIX, 0)
                self.recovered["index"] = "rebuilt"
            self._recover_archive(self.frames_end)
            self._recover_journal(self._jend)
            if self.frames and not self._indexed:
                self.write_index()
            self.flush_index()
        except BaseException:
            self.close()
            raise
        return self

    def _new_db(self, m) -> LiveLatentDB:
        return LiveLatentDB(m, spill_dir=os.path.dirname(self.path) or None, entry_of=self._entry_of,
                            rows_path=self.path + _idx.ROWS_SUFFIX)

    def _new_places(self) -> LivePlaceDB:
        if self.places is None:
            self.places = LivePlaceDB(spill_dir=os.path.dirname(self.path) or None,
                                      entry_of=lambda p: self._record_entry(Record(self, self._by_ppos[p])))
        return self.places

    def flush_index(self) -> None:
        """Append the reopen index's pending records (after the latent rows they list are durable)."""
        with self._idx_lock:
            events, self._idx_buf = self._idx_buf, _idx.Pending()
            if not events.n or self._idxfd is None:
                return
            if self.db is not None:
                self.db.sync()
            data = events.encode()
            _pwrite_all(self._idxfd, data, self._idx_end)
            self._idx_end += len(data)

    def _index_record(self, add, *event) -> None:
        with self._idx_lock:
            add(self._idx_buf, *event)

    def _recover_archive(self, start: int = 0) -> None:
        size = os.fstat(self._fd).st_size
        off = start
        problem = None
        while off < size:
            try:
                up, length = _read_stored(self._fd, off, size)
            except Rejected as exc:
                problem = str(exc)
                break
            self._register_frame(up, off, length)
            off += length
        self.frames_end = self._size = size
        self.recovered["frames"] = len(self.frames)  # listed by the index or walked
        if off < size:
            listed = _index_frames(self._fd, size)
            if listed is not None and listed[0] == off and listed[1] == len(self.frames):
                self._indexed = True
                self._size = size
            else:
                if listed is not None and listed[1] > len(self.frames):
                    raise RecError(f"{self.path}: frame {len(self.frames)} (byte {off}) is damaged ({problem}) but the "
                                   f"index lists {listed[1]} frames; not truncating (check it with reccodec test)")
                head = _pread(self._fd, 0, 4)
                if off == 0 and head != container.MAGIC[: len(head)]:
                    raise RecError(f"{self.path}: not a .rec archive (left untouched)")
                self.recovered["dropped_bytes"] = size - off
                self._log(f"{self.path}: cut a torn tail of {size - off:,} bytes after {len(self.frames)} frames")
                os.ftruncate(self._fd, off)
                os.fsync(self._fd)
                self._size = off
        self.frames_end = off

    def _recover_journal(self, start: int = 0) -> None:
        size = os.fstat(self._jfd).st_size
        off = start
        while off < size:
            try:
                up, length = _read_journal(self._jfd, off, size)
            except Rejected:
                break
            if self._rid(up.hash) < 0:
                self._register_header(up, off, length)
                self.recovered["headers"] += 1
            off += length
        if off < size:
            self._log(f"{self.journal_path}: cut a torn tail of {size - off:,} bytes")
            os.ftruncate(self._jfd, off)
            os.fsync(self._jfd)
        self._jend = off

    def close(self) -> None:
        if self._idxfd is not None:
            try:
                self.flush_index()
                if self._fd is not None and self._jfd is not None and self._idx_end:
                    _pwrite_all(self._idxfd, _idx.seal_record(self._fd, self._jfd), self._idx_end)
            finally:
                os.close(self._idxfd)
                self._idxfd = None
        if self.db is not None:
            self.db.close()
        if self.places is not None:
            self.places.close()
        if self._ix is not None:
            self._ix.close()
            self._ix = None
        for name in ("_fd", "_jfd", "_lockfd"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)

    def __enter__(self) -> "MapStore":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.flush()
        self.close()

    # ------------------------------------------------------------------ in-memory registration
    def _searchable(self, up: Upload, rid: int):
        """Index a frame for search; what the reopen index keeps of it (None: not searchable)."""
        try:
            got = frame_latent(up)
        except Rejected:
            got = None
        if got is None:
            return self._place_only(up, rid)
        m, z = got
        if self.db is None:
            self.model = m
            self.db = self._new_db(m)
        elif m.sha256 != self.model.sha256:
            self.recovered["unsearchable"] += 1
            return None
        place = header_place(up.header)
        self._pos[rid] = self.db.add(z, place=place)
        self._by_pos.append(rid)
        return ("latent", m.sha256, place is not None, *self.db.last)

    def _place_only(self, up: Upload, rid: int):
        """Index a frame without a latent by its place code (when it has one)."""
        place = header_place(up.header)
        if place is None:
            self.recovered["unsearchable"] += 1
            return None
        self._ppos[rid] = self._new_places().add(place)
        self._by_ppos.append(rid)
        return ("place", place_int8(place).tobytes())

    def place_record_at(self, pos: int) -> Record:
        return Record(self, self._by_ppos[pos])

    @property
    def searchable(self) -> int:
        """Frames any search ranks: with a latent, or by place code alone."""
        return (0 if self.db is None else len(self.db)) + (0 if self.places is None else len(self.places))

    def search(self, q, k: int, prefilter: int, exclude: Record | None = None) -> list[tuple[Record, object, str]]:
        """Rank every searchable frame against query ``q``: (record, match, by) best first.

        Frames with a latent: by the latent database's score (the fused latent + place score
        when the query and the map carry place codes, "latent+place"; the latent tail alone
        otherwise, "latent"), or by place code alone when the query has no latent ("place").
        Frames without a latent: by place code ("place"). Both scores are ĉ in [0, 1] (calibrated
        as exp(−d / 10 m)); the two lists are merged by score. ``exclude``: a record left out."""
        out = []
        db, pl = self.db, self.places
        has_latent = q.latents is not None and len(q.latents) > 0
        if db is not None and len(db):
            mask = None
            if exclude is not None and exclude.pos >= 0:
                mask = np.ones(len(db), bool)
                mask[exclude.pos] = False
            if has_latent and self.model is not None:
                fused = db.learned and q.place is not None and db.has_places
                by = "latent+place" if fused else "latent"
                if mask is None or mask.any():
                    out += [(self.record_at(m.index), m, by) for m in db.search(q, k=k, prefilter=prefilter,
                                                                                candidates=mask)]
            elif q.place is not None and db.has_places:
                from ..search.fused import place_rank
                from ..search.types import Match, pose_distance

                idx, score, yaw = place_rank(db._ring_keys(), db._place_rows, q.place, k, mask)
                for i, sc, y in zip(idx.tolist(), score.tolist(), yaw.tolist()):
                    e = db.entries[i]
                    out.append((self.record_at(i), Match(i, sc, y, e, distance_m=pose_distance(e, q.pose)), "place"))
        if pl is not None and len(pl) and q.place is not None:
            mask = None
            if exclude is not None and exclude.place_pos >= 0:
                mask = np.ones(len(pl), bool)
                mask[exclude.place_pos] = False
            out += [(self.place_record_at(m.index), m, "place") for m in pl.search(q, k=k, candidates=mask)]
        out.sort(key=lambda r: -r[1].score)  # stable: ties keep the latent frames first
        return out[: max(0, int(k))]

    def _record_entry(self, rec: Record) -> Entry:
        _, pose, ts, codec = rec.meta()
        i = rec.index
        return Entry(self.path, -1 if i is None else i, pose, ts, codec, True)

    def _entry_of(self, pos: int) -> Entry:
        return self._record_entry(self.record_at(pos))

    def record_at(self, pos: int) -> Record:
        return Record(self, self._by_pos[pos])

    def _new_record(self, up: Upload, index: int, journal: bool, offset: int, length: int, entry) -> int:
        rid = len(self._index)
        raw = bytes.fromhex(up.hash)
        self._hash += raw
        self._index.append(index)
        self._journal.append(journal)
        self._offset.append(offset)
        self._pos.append(-1)
        self._ppos.append(-1)
        self._table.add(raw, rid)
        search = self._searchable(up, rid)
        self._index_record(_idx.new_record, journal, offset, length, raw, entry, search)
        return rid

    def _register_frame(self, up: Upload, offset: int, length: int) -> int:
        rid = self._rid(up.hash)
        k = len(self._frame_rid)
        e = entry_for(up.header, len(up.raw_header), length)
        e.update(offset=offset, sha256=up.hash)
        packed = msgpack.packb(fmt.canonical(e), use_bin_type=True)
        if rid >= 0 and self._index[rid] < 0:  # header-only frame upgraded
            self._index[rid], self._journal[rid], self._offset[rid] = k, False, offset
            self.wanted.discard(up.hash)
            self._index_record(_idx.upgrade_record, offset, length, bytes.fromhex(up.hash), packed)
        else:
            rid = self._new_record(up, k, False, offset, length, packed)
        self._frame_rid.append(rid)
        self._offsets.append(offset)
        self._lengths.append(length)
        _pwrite_all(self._ix.fileno(), packed, self._ix_end)
        self._ix_end += len(packed)
        return rid

    def _register_header(self, up: Upload, offset: int, length: int) -> int:
        return self._new_record(up, -1, True, offset, length, None)

    def _stored_header(self, rid: int) -> tuple[dict, int, int, int]:
        """(header, file descriptor, payload offset, payload length) of record ``rid`` as stored."""
        fd, off = (self._jfd if self._journal[rid] else self._fd), self._offset[rid]
        hlen, plen = struct.unpack_from("<IQ", _pread(fd, off, PREFIX_SIZE), 8)
        header = split_frame(_pread(fd, off, PREFIX_SIZE + hlen + 4))[0]
        return header, fd, off + PREFIX_SIZE + hlen + 4, plen

    def _latent(self, pos: int) -> np.ndarray:
        header, fd, poff, plen = self._stored_header(self._by_pos[pos])
        payload = None
        if isinstance(header.get("latent"), dict) and header["latent"].get("in_payload"):
            payload = _pread(fd, poff, plen)
        return frame_latent(header, payload)[1]

    # ------------------------------------------------------------------ model policy
    def check_model(self, up: Upload) -> None:
        """422 when a latent frame was made by another model than the map's."""
        if self.model is None or not isinstance(up.header.get("latent"), dict):
            return
        mod = up.header.get("model") or {}
        if mod.get("sha256") != self.model.sha256:
            raise Rejected(422, f"made with model {mod.get('id')} {str(mod.get('sha256'))[:12]}; this map uses "
                                f"{self.model.id} {self.model.sha256[:12]}")

    # ------------------------------------------------------------------ appending
    def plan(self, ups: list[Upload]) -> Plan:
        """Decide each upload's fate: duplicate, new whole frame (or upgrade), new header-only frame."""
        p = Plan(ups)
        seen: dict[str, bool] = {}  # hash -> a whole frame is planned
        for up in ups:
            rid = self._rid(up.hash)
            have_whole = seen.get(up.hash, rid >= 0 and self._index[rid] >= 0)
            have_any = up.hash in seen or rid >= 0
            if have_whole or (have_any and up.header_only):
                p.actions.append(("same" if up.hash in seen else "dup", up))
                continue
            seen[up.hash] = not up.header_only
            if up.header_only:
                body = up.stub() + bytes.fromhex(up.hash)
                p.headers.append((up, body + _CRC.pack(fmt.crc(body))))
                p.actions.append(("header", up))
            else:
                p.frames.append((up, up.frame()))
                p.actions.append(("frame", up))
        return p

    def write(self, p: Plan) -> None:
        """Write a plan's frames and journal records and make them durable (no memory changes)."""
        if p.frames:
            if self._size != self.frames_end:  # cut the index (or a failed write) off first
                os.ftruncate(self._fd, self.frames_end)
                self._size = self.frames_end
                self._indexed = False
            data = b"".join(b for _, b in p.frames)
            try:
                _pwrite_all(self._fd, data, self.frames_end)
                os.fdatasync(self._fd)
            except BaseException:
                self._size = -1  # unknown: cut back before the next write
                raise
            self._size = self.frames_end + len(data)
        if p.headers:
            data = b"".join(b for _, b in p.headers)
            os.ftruncate(self._jfd, self._jend)
            _pwrite_all(self._jfd, data, self._jend)
            os.fdatasync(self._jfd)

    def apply(self, p: Plan) -> list[dict]:
        """Register what :meth:`write` made durable, in upload order; one reply per upload."""
        frames, headers = iter(p.frames), iter(p.headers)
        out = []
        for kind, up in p.actions:
            if kind == "frame":
                data = next(frames)[1]
                rid = self._register_frame(up, self.frames_end, len(data))
                self.frames_end += len(data)
            elif kind == "header":
                data = next(headers)[1]
                rid = self._register_header(up, self._jend, len(data))
                self._jend += len(data)
            else:
                rid = self._rid(up.hash)
            i = self._index[rid]
            out.append({"index": None if i < 0 else i, "hash": up.hash, "duplicate": kind in ("dup", "same"),
                        "payload": i >= 0})
        return out

    def add(self, up: Upload) -> dict:
        """Plan, write and apply one upload (the synchronous path)."""
        self.check_model(up)
        p = self.plan([up])
        self.write(p)
        return self.apply(p)[0]

    # ------------------------------------------------------------------ index
    def index_stale(self) -> bool:
        return bool(self._frame_rid) and not self._indexed

    def index_snapshot(self) -> tuple[int, int, int]:
        """A snapshot of the frames registered now, for :meth:`write_index` (which may run on
        another thread while frames are appended): (frames end, frame count, index entries' bytes)."""
        return self.frames_end, len(self._frame_rid), self._ix_end

    def _index_bytes(self, n: int, ix_end: int) -> bytes:
        """Index block of the first ``n`` frames (their packed entries from the scratch file)."""
        pk = msgpack.Packer(use_bin_type=True)
        body = (pk.pack_map_header(2) + pk.pack("frames") + pk.pack_array_header(n)
                + _pread(self._ix.fileno(), 0, ix_end) + pk.pack("meta") + pk.pack({"writer": "reccodec serve"}))
        block = fmt.INDEX_PREFIX.pack(container.INDEX_MAGIC, len(body)) + body
        block += _CRC.pack(fmt.crc(block))
        return block

    def write_index(self, snapshot: tuple[int, int, int] | None = None) -> None:
        """Write the index and footer after the frames (the archive is then complete at rest)."""
        end, n, ix_end = snapshot or self.index_snapshot()
        self.flush_index()
        if end != self.frames_end or n != len(self._frame_rid):
            return  # frames arrived meanwhile; the next pause writes it
        block = self._index_bytes(n, ix_end)
        foot = fmt.FOOTER.pack(end, len(block), container.MAJOR, container.MINOR, 0, container.FOOTER_MAGIC)
        os.ftruncate(self._fd, end)
        _pwrite_all(self._fd, block + foot, end)
        os.fsync(self._fd)
        self._size = end + len(block) + len(foot)
        self._indexed = True

    def flush(self) -> None:
        if self._fd is not None and self.index_stale():
            self.write_index()
        self.flush_index()

    # ------------------------------------------------------------------ reading
    def frame_bytes(self, i: int) -> bytes:
        return _pread(self._fd, self._offsets[i], self._lengths[i])

    def header_bytes(self, i: int) -> bytes:
        """Frame i's header-only form (prefix, header, header CRC)."""
        head = _pread(self._fd, self._offsets[i], PREFIX_SIZE)
        hlen = struct.unpack_from("<I", head, 8)[0]
        return _pread(self._fd, self._offsets[i], PREFIX_SIZE + hlen + 4)

    def header_of(self, rec: Record) -> dict:
        return self._stored_header(rec.rid)[0]

    def status(self) -> dict:
        return {
            "frames": len(self._frame_rid), "headers_only": len(self._index) - len(self._frame_rid),
            "searchable": self.searchable,
            "searchable_place_only": 0 if self.places is None else len(self.places),
            "model": None if self.model is None else {"id": self.model.id, "sha256": self.model.sha256},
            "bytes": int(self._size if self._size >= 0 else os.fstat(self._fd).st_size),
            "frames_bytes": int(self.frames_end), "indexed": self._indexed, "wanted": len(self.wanted),
            "path": self.path,
        }


# ---------------------------------------------------------------------- file helpers
def _pread(fd: int, offset: int, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = os.pread(fd, n - len(out), offset + len(out))
        if not chunk:
            break
        out += chunk
    return bytes(out)


def _pwrite_all(fd: int, data: bytes, offset: int) -> None:
    mv = memoryview(data)
    while mv:
        k = os.pwrite(fd, mv, offset)
        mv, offset = mv[k:], offset + k


def _fsync_dir(d: str) -> None:
    fd = os.open(d or ".", os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _read_stored(fd: int, off: int, size: int) -> tuple[Upload, int]:
    """The whole frame at ``off`` (every CRC checked) as an Upload, and its length."""
    head = _pread(fd, off, PREFIX_SIZE)
    if len(head) < PREFIX_SIZE or head[:4] != container.MAGIC:
        raise Rejected(400, f"no frame at byte {off}")
    hlen, plen = struct.unpack_from("<IQ", head, 8)
    length = PREFIX_SIZE + hlen + 4 + plen + 4
    if hlen > container.MAX_HEADER or off + length > size:
        raise Rejected(400, f"truncated frame at byte {off}")
    data = _pread(fd, off, length)
    header, raw, flags, poff, plen = split_frame(data)
    if struct.unpack_from("<I", data, length - 4)[0] != fmt.crc(memoryview(data)[: length - 4]):
        raise Rejected(400, f"frame checksum mismatch at byte {off}")
    payload = data[poff : poff + plen]
    return Upload(header, raw, flags, plen, payload, content_hash(raw, payload)), length


def _read_journal(fd: int, off: int, size: int) -> tuple[Upload, int]:
    head = _pread(fd, off, PREFIX_SIZE)
    if len(head) < PREFIX_SIZE or head[:4] != container.MAGIC:
        raise Rejected(400, "bad journal record")
    hlen, plen = struct.unpack_from("<IQ", head, 8)
    length = PREFIX_SIZE + hlen + 4 + 32 + 4
    if hlen > container.MAX_HEADER or off + length > size:
        raise Rejected(400, "torn journal record")
    data = _pread(fd, off, length)
    if _CRC.unpack_from(data, length - 4)[0] != fmt.crc(data[: length - 4]):
        raise Rejected(400, "journal record checksum mismatch")
    stub = data[: length - 36]
    header, raw, flags, _, plen = split_frame(stub)
    return Upload(header, raw, flags, plen, None, data[length - 36 : length - 4].hex()), length


def _index_frames(fd: int, size: int) -> tuple[int, int] | None:
    """(index offset, frame count) when the file ends in a valid index block and footer."""
    foot = _pread(fd, size - fmt.FOOTER.size, fmt.FOOTER.size) if size >= fmt.FOOTER.size else b""
    if len(foot) != fmt.FOOTER.size:
        return None
    idx_off, idx_len, major, _minor, fflags, magic = fmt.FOOTER.unpack(foot)
    if magic != container.FOOTER_MAGIC or idx_off + idx_len != size - len(foot) or idx_len < 8:
        return None
    block = _pread(fd, idx_off, idx_len)
    if _CRC.unpack(block[-4:])[0] != fmt.crc(block[:-4]) or block[:4] != container.INDEX_MAGIC:
        return None
    try:  # the frame count alone: the entries are not decoded
        u = msgpack.Unpacker(raw=False, max_buffer_size=len(block))
        u.feed(memoryview(block)[8:-4])
        for _ in range(u.read_map_header()):
            if u.unpack() == "frames":
                return idx_off, u.read_array_header()
            u.skip()
    except Exception:
        pass
    return None
