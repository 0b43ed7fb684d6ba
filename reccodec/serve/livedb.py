"""A latent database that grows frame by frame, for the peer.

:class:`LiveLatentDB` scores exactly like :class:`reccodec.search.database.LatentDB` (the coarse
pass on large maps, the pooled-latent or learned-descriptor prefilter, then the tail
ĉ = T(β_query, β_map) of Sec. III-D on the best candidates) but ``add`` costs O(1) and the process holds no per-entry
descriptors:

- the full latents and the prefilter descriptors (both float16, the precision they are
  computed at) and the place codes (int8) go to an unlinked scratch file next to the map, read
  back by ``pread`` for the candidates that need them, so they cost page cache, not process
  memory (the place codes' ring sums, R int16 per entry, stay in memory);
- the coarse descriptors (C float16 values per entry) go to a second scratch file, read in
  blocks of 2,048 rows into reused buffers by each coarse pass (only their norms, one float32
  per entry, stay in memory);
- running sums give the database-wide standardisation of all three;
- the entries (where each latent came from) may be built on demand by the caller's
  ``entry_of(position)``, so the map's own records are the only per-frame memory.

The prefilter is computed in float32 from those descriptors, so it is exact (the in-memory
:class:`LatentDB` reaches the same values through its int8 rows and exact rescoring at the cut).

:class:`LivePlaceDB` is the peer's index of frames without a latent (sensors without a RecNet
model): their place codes (int8, 1.2 kB) in an unlinked scratch file, their ring sums (R int16)
in memory, searched as :class:`reccodec.search.fused.PlaceDB` does (ring-key prefilter, then
the Scan Context similarity of the candidates).
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from ..search.database import LatentDB
from ..search.fused import place_rank
from ..search.descriptors import CoarseIndex, running_stats, to_half, to_single
from ..search.place import STEP, place_int8, ring_sums
from ..search.scancontext import RINGS, SECTORS
from ..search.types import Entry, Match, candidate_positions, pose_distance
from ..threads import search_threads

__all__ = ["LiveLatentDB", "LivePlaceDB"]

_READ = 256  # descriptors read and scored per chunk (reused buffers: 6 MiB)
_PLACE_BYTES = RINGS * SECTORS


class _Rows:
    """``db.latents[idx]`` for the tail: the candidates' latents (float16), read from the scratch file."""

    def __init__(self, db: "LiveLatentDB"):
        self._db = db

    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self._db), *self._db._lat_shape)

    def __len__(self) -> int:
        return len(self._db)

    def __getitem__(self, idx) -> np.ndarray:
        return self._db._read_latents(np.atleast_1d(np.asarray(idx, dtype=np.int64)))


class _SpilledCoarse(CoarseIndex):
    """:class:`CoarseIndex` whose rows live in an unlinked scratch file (in memory: one cached
    float32 norm per entry)."""

    def __init__(self, dim: int, spill_dir: str | None):
        super().__init__(dim)
        self._rows = None
        self._file = tempfile.TemporaryFile(prefix="reccodec-coarse-", dir=spill_dir)
        self._raw = np.empty((self.BLOCK, dim), np.float16)

    def _store(self, rows: np.ndarray) -> None:
        os.pwrite(self._file.fileno(), np.ascontiguousarray(rows, np.float16).tobytes(), self._n * self._dim * 2)

    def _block(self, s: int, k: int) -> np.ndarray:
        out = self._raw[:k]
        nb = k * self._dim * 2
        if os.preadv(self._file.fileno(), [memoryview(out).cast("B")], s * self._dim * 2) != nb:
            raise OSError("short read from the coarse scratch file")
        return out

    @property
    def nbytes(self) -> int:
        return 0 if self._norm is None else self._norm.nbytes

    def close(self) -> None:
        self._file.close()


class _EntryView:
    """``entries`` built on demand by ``entry_of(position)``: nothing held per entry."""

    def __init__(self, entry_of):
        self._of, self._n = entry_of, 0

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> Entry:
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return self._of(i % self._n)

    def __iter__(self):
        return (self._of(i) for i in range(self._n))

    def append(self, _entry) -> None:
        self._n += 1


class LiveLatentDB(LatentDB):
    """LatentDB with O(1) appends. ``spill_dir``: where the scratch files go (default: the
    system's temporary directory); they are unlinked at once and rebuilt on each open.
    ``entry_of(position)``: build entries on demand instead of holding the ones given to ``add``."""

    def __init__(self, model, spill_dir: str | None = None, entry_of=None, rows_path: str | None = None):
        super().__init__(model)
        if entry_of is not None:
            self.entries = _EntryView(entry_of)
        c, _, w = model.net.latent_shape
        self._lat_shape = (c, w)
        self._lat_bytes = c * w * 2
        if rows_path is None:
            self._file = tempfile.TemporaryFile(prefix="reccodec-latents-", dir=spill_dir)
        else:  # a kept row file (the peer's reopen index): rows are adopted by ``load``
            self._file = open(os.open(rows_path, os.O_RDWR | os.O_CREAT, 0o644), "r+b", buffering=0)
        self._fd = self._file.fileno()
        self.last = None  # (descriptor, ring sums, coarse row, running sums) bytes of the latest ``add``
        self._dim = self.describe(np.zeros((1, c, w), np.float32)).shape[1]
        self._desc_bytes = self._dim * 2
        # scratch row: latent, descriptor (float16), place code (int8)
        self._row_bytes = self._lat_bytes + self._desc_bytes + _PLACE_BYTES
        self._rkeys = np.zeros((64, RINGS), np.int16)  # ring sums of the place codes
        self._all_places = True
        self._coarse = _SpilledCoarse(c, spill_dir)
        self._sum = np.zeros(self._dim, np.float64)
        self._sq = np.zeros(self._dim, np.float64)
        self._dirty = True
        self._bufs = None

    def close(self) -> None:
        self._file.close()
        self._coarse.close()

    def add(self, latent: np.ndarray, entry: Entry | None = None, place: np.ndarray | None = None) -> int:
        """Append one latent (C×W) and its place-code heights (R×S, m; None: none); as
        :meth:`LatentDB.add`, the latent is stored at float16 precision."""
        z = np.asarray(latent, dtype=np.float32).astype(np.float16)
        n = len(self.entries)
        d = self.describe(z[None].astype(np.float32))[0]  # float16 values
        code = np.zeros((RINGS, SECTORS), np.int8) if place is None else place_int8(place)
        os.pwrite(self._fd, z.tobytes() + to_half(d).tobytes() + code.tobytes(), n * self._row_bytes)
        self._all_places &= place is not None
        if n >= len(self._rkeys):
            self._rkeys = np.concatenate([self._rkeys, np.zeros_like(self._rkeys)])
        self._rkeys[n] = ring_sums(code)
        coarse = b""
        if not self.learned:  # a learned descriptor needs no coarse pass
            self._coarse.add(z[None])
            coarse = to_half(self._coarse.describe(z[None])).tobytes()
        self._sum += d
        self._sq += np.square(d, dtype=np.float64)
        self.last = (to_half(d).tobytes(), self._rkeys[n].tobytes(), coarse, self._sums())
        self.entries.append(entry or Entry(f"#{n}", n))  # an entry view only counts it
        self._dirty = True
        return n

    def sync(self) -> None:
        os.fdatasync(self._fd)

    def _sums(self) -> bytes:
        """The running sums (descriptors', then the coarse rows' when there is a coarse pass), float64."""
        parts = [self._sum, self._sq] if self.learned else [self._sum, self._sq, self._coarse._sum, self._coarse._sq]
        return np.concatenate(parts).tobytes()

    def load(self, desc: bytes, rkeys: bytes, coarse: bytes, all_places: bool, sums: bytes = b"") -> None:
        """Adopt the first n rows of the kept row file (an empty database only), given their
        descriptors, ring sums and coarse rows as ``add`` made them (``last``). The running
        sums are ``sums`` (as ``last`` gave them after the n-th row) when given, else rebuilt
        in ``add``'s order; the standardisation is bit-identical either way."""
        d = np.frombuffer(desc, np.float16).reshape(-1, self._dim)
        n = len(d)
        if os.fstat(self._fd).st_size < n * self._row_bytes:
            raise ValueError("the latent row file is shorter than the index")
        if n and os.pread(self._fd, self._desc_bytes, (n - 1) * self._row_bytes + self._lat_bytes) != d[-1].tobytes():
            raise ValueError("the latent row file disagrees with the index")
        os.ftruncate(self._fd, n * self._row_bytes)
        self._rkeys = np.zeros((max(64, 1 << max(n - 1, 0).bit_length()), RINGS), np.int16)
        self._rkeys[:n] = np.frombuffer(rkeys, np.int16).reshape(n, RINGS)
        self._all_places = all_places
        c = self._coarse
        given = np.frombuffer(sums, np.float64) if n else np.zeros(0)
        if len(given) != 2 * self._dim + (0 if self.learned else 2 * c._dim):
            given = None
        if given is not None:
            self._sum, self._sq = given[: self._dim].copy(), given[self._dim : 2 * self._dim].copy()
        else:
            self._sum, self._sq = _sequential_sums(d, self._sum, self._sq)
        if not self.learned and n:
            rows = np.frombuffer(coarse, np.float16).reshape(n, -1)
            c._store(rows)
            c._n = n
            if given is not None:
                c._sum, c._sq = given[2 * self._dim : 2 * self._dim + c._dim].copy(), given[2 * self._dim + c._dim :].copy()
            else:
                c._sum, c._sq = _sequential_sums(rows, c._sum, c._sq)
            c._norm = None
        self.entries._n = n
        self._dirty = True

    def _read_latents(self, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx), *self._lat_shape), np.float16)
        for k, i in enumerate(idx):
            buf = os.pread(self._fd, self._lat_bytes, int(i) * self._row_bytes)
            out[k] = np.frombuffer(buf, np.float16).reshape(self._lat_shape)
        return out

    @property
    def has_places(self) -> bool:
        return self._all_places and len(self.entries) > 0

    def _ring_keys(self) -> np.ndarray:
        return self._rkeys[: len(self.entries)]

    def _place_rows(self, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx), RINGS, SECTORS), np.int8)
        off = self._lat_bytes + self._desc_bytes
        for k, i in enumerate(np.asarray(idx, dtype=np.int64).tolist()):
            buf = os.pread(self._fd, _PLACE_BYTES, i * self._row_bytes + off)
            if len(buf) != _PLACE_BYTES:
                raise OSError("short read from the latent scratch file")
            out[k] = np.frombuffer(buf, np.int8).reshape(RINGS, SECTORS)
        return out

    def _buffers(self, k: int):
        """Reused read (float16) and work (float32) buffers for a chunk of ``k`` ≤ ``_READ``
        descriptors: fresh ones would page-fault on every query. Searches of one database run
        one at a time (the peer runs them on its event loop)."""
        if self._bufs is None:
            import torch

            shape = (_READ, self._dim)
            self._bufs = np.empty(shape, np.float16), torch.empty(shape, dtype=torch.float32)
        return self._bufs[0][:k], self._bufs[1][:k]

    def _read_descriptors(self, idx, out: np.ndarray) -> np.ndarray:
        """float16 pooled descriptors of entries ``idx`` into ``out`` (len(idx)×D), from the
        scratch file (one thread: a second one fights torch's spinning workers for the cores)."""
        nb, preadv, fd = self._dim * 2, os.preadv, self._fd
        mv = memoryview(out).cast("B")
        offs = (np.asarray(idx, dtype=np.int64) * self._row_bytes + self._lat_bytes).tolist()
        for k, o in enumerate(offs):
            if preadv(fd, [mv[k * nb : (k + 1) * nb]], o) != nb:
                raise OSError("short read from the latent scratch file")
        return out

    def raw_descriptors(self, idx) -> np.ndarray:
        """float32 pooled descriptors of entries ``idx``, read from the scratch file."""
        idx = np.asarray(idx, dtype=np.int64)
        return to_single(self._read_descriptors(idx, np.empty((len(idx), self._dim), np.float16)))

    def exact_prefilter(self, query, idx) -> tuple[np.ndarray, np.ndarray]:
        """The float32 prefilter of entries ``idx`` (len(idx), len(idx)×R), standardised in place."""
        self._finalize()
        qd = self._standardize(query.descriptors(self))
        idx = np.asarray(idx, dtype=np.int64)
        per = np.empty((len(idx), len(qd)), np.float32)
        for s in range(0, len(idx), _READ):
            per[s : s + _READ] = self._chunk_prefilter(qd, idx[s : s + _READ])
        return (per.max(axis=1) if len(per) else np.zeros(0, np.float32)), per

    def _chunk_prefilter(self, qd: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """len(idx)×R cosines of the standardised descriptors of entries ``idx`` to unit rows ``qd``."""
        import torch

        raw, u = self._buffers(len(idx))
        self._read_descriptors(idx, raw)
        with search_threads(), torch.inference_mode():
            u.copy_(torch.from_numpy(raw))
            torch.addcmul(self._shift, u, self._isd, out=u)  # (u − μ)/σ
            norm = torch.linalg.vector_norm(u, dim=1).clamp_min_(1e-12)
            return ((u @ torch.from_numpy(qd).T) / norm[:, None]).numpy()

    def _finalize(self) -> None:
        """Standardisation (mean, std over the database, as LatentDB), when stale."""
        n = len(self.entries)
        if not self._dirty or n == 0:
            return
        import torch

        if self.learned:
            self._mu, self._sd = self._unit_stats(self._dim)
        else:
            self._mu, self._sd = running_stats(self._sum, self._sq, n)
        isd = (1.0 / self._sd).astype(np.float32)
        self._isd, self._shift = torch.from_numpy(isd), torch.from_numpy(-self._mu * isd)
        self._dirty = False

    @property
    def latents(self) -> _Rows:
        return _Rows(self)

    def prefilter(self, query, candidates=None) -> tuple[np.ndarray, np.ndarray]:
        """Cosine of standardised pooled descriptors, max over rolls (as LatentDB.prefilter),
        from the float32 descriptors of ``candidates`` (default: every entry; others are NaN)."""
        n = len(self)
        idx = candidate_positions(candidates, n)
        per = np.full((n, len(query.latents)), np.nan, np.float32)
        per[idx] = self.exact_prefilter(query, idx)[1]
        with np.errstate(invalid="ignore"):
            best = np.max(per, axis=1) if per.shape[1] > 1 else per[:, 0]
        return best, per

    def prefilter_error(self, query) -> np.ndarray:
        """The prefilter is exact here."""
        return np.zeros(len(self))

    def _refine(self, query, cand: np.ndarray, k: int, pf: np.ndarray, per: np.ndarray) -> np.ndarray:
        """The ``k`` best of ``cand`` by the (exact) prefilter."""
        return cand[np.argpartition(-pf[cand], k - 1)[:k]]

    def memory_bytes(self) -> int:
        """Bytes held in memory per entry for search: the coarse rows' cached norms (4 per entry)."""
        return self._coarse.nbytes


def _sequential_sums(rows: np.ndarray, total: np.ndarray, sq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``total`` and ``sq`` plus the float64 sums of ``rows`` (and their squares) added row by
    row, in order, as appends do (a cumulative sum, in chunks)."""
    total, sq = total.copy(), sq.copy()
    buf = np.empty((4097, rows.shape[1]), np.float64, order="F")  # column-major: each column's sum runs contiguously
    for s in range(0, len(rows), 4096):
        k = min(4096, len(rows) - s)
        for acc in (total, sq):
            buf[0] = acc
            buf[1 : k + 1] = rows[s : s + k]
            if acc is sq:
                np.square(buf[1 : k + 1], out=buf[1 : k + 1])
            acc[:] = np.cumsum(buf[: k + 1], axis=0)[-1]
    return total, sq


class LivePlaceDB:
    """Place codes of the frames without a latent, appended one by one: the codes (int8 R×S)
    in an unlinked scratch file, read back by ``pread`` for the ring-key candidates; in memory
    only their ring sums (R int16, 40 bytes an entry). ``entry_of(position)`` builds the entries."""

    def __init__(self, spill_dir: str | None = None, entry_of=None):
        self.entries = _EntryView(entry_of or (lambda i: Entry(f"#{i}", i)))
        self._file = tempfile.TemporaryFile(prefix="reccodec-places-", dir=spill_dir)
        self._fd = self._file.fileno()
        self._rkeys = np.zeros((64, RINGS), np.int16)

    def __len__(self) -> int:
        return len(self.entries)

    def close(self) -> None:
        self._file.close()

    def add(self, place: np.ndarray) -> int:
        """Append one place code (R×S heights, m); returns its position."""
        code = place_int8(place)
        n = len(self.entries)
        os.pwrite(self._fd, code.tobytes(), n * _PLACE_BYTES)
        if n >= len(self._rkeys):
            self._rkeys = np.concatenate([self._rkeys, np.zeros_like(self._rkeys)])
        self._rkeys[n] = ring_sums(code)
        self.entries.append(None)
        return n

    def load(self, codes: bytes) -> None:
        """Append many place codes (int8 R×S each, as stored) at once."""
        c = np.frombuffer(codes, np.int8).reshape(-1, RINGS, SECTORS)
        n, k = len(self.entries), len(c)
        os.pwrite(self._fd, codes, n * _PLACE_BYTES)
        if n + k > len(self._rkeys):
            grown = np.zeros((max(2 * len(self._rkeys), 1 << (n + k - 1).bit_length()), RINGS), np.int16)
            grown[:n] = self._rkeys[:n]
            self._rkeys = grown
        self._rkeys[n : n + k] = ring_sums(c)
        self.entries._n += k

    def ring_keys(self) -> np.ndarray:
        return self._rkeys[: len(self.entries)]

    def place_rows(self, idx) -> np.ndarray:
        """int8 place codes of entries ``idx``, read from the scratch file."""
        out = np.empty((len(idx), RINGS, SECTORS), np.int8)
        for k, i in enumerate(np.asarray(idx, dtype=np.int64).tolist()):
            buf = os.pread(self._fd, _PLACE_BYTES, i * _PLACE_BYTES)
            if len(buf) != _PLACE_BYTES:
                raise OSError("short read from the place scratch file")
            out[k] = np.frombuffer(buf, np.int8).reshape(RINGS, SECTORS)
        return out

    def place_of(self, i: int) -> np.ndarray:
        """Place-code heights (m) of entry ``i``."""
        return self.place_rows([int(i)])[0].astype(np.float32) * np.float32(STEP)

    def search(self, query, k: int = 5, candidates=None) -> list[Match]:
        """The ``k`` best entries by place code (``query.place``, heights in m), among
        ``candidates`` (a boolean mask or positions; default all)."""
        idx, score, yaw = place_rank(self.ring_keys(), self.place_rows, query.place, k, candidates)
        out = []
        for i, sc, y in zip(idx.tolist(), score.tolist(), yaw.tolist()):
            e = self.entries[i]
            out.append(Match(i, sc, y, e, distance_m=pose_distance(e, query.pose)))
        return out

    def memory_bytes(self) -> int:
        """Bytes held in memory for search: the ring sums (2·R per entry, capacity doubled)."""
        return self._rkeys.nbytes
