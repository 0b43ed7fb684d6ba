"""A latent database that grows frame by frame, for the peer.

:class:`LiveLatentDB` scores exactly like :class:`reccodec.retrieve.LatentDB` (the pooled-latent
prefilter, then the tail ĉ = T(β_query, β_map) of Sec. III-D on the best candidates) but
``add`` costs O(1): the prefilter descriptors live in fixed-size blocks with running sums for
their standardisation, and the full latents are not held at all; the tail reads the few
candidates' latents back through ``loader`` (from the frame headers on disk).
"""

from __future__ import annotations

import numpy as np

from ..search.retrieve import Entry, LatentDB, pooled_descriptor

__all__ = ["LiveLatentDB"]

_BLOCK = 1024


class _Rows:
    """``db.latents[idx]`` for the tail: the candidates' latents, read on demand (float16)."""

    def __init__(self, db: "LiveLatentDB"):
        self._db = db

    @property
    def shape(self) -> tuple[int, int, int]:
        c, _, w = self._db.model.net.latent_shape
        return len(self._db), c, w

    def __len__(self) -> int:
        return len(self._db)

    def __getitem__(self, idx) -> np.ndarray:
        idx = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        return np.stack([self._db._loader(int(i)) for i in idx]).astype(np.float16)


class LiveLatentDB(LatentDB):
    """LatentDB with O(1) appends; ``loader(i)`` returns entry i's latent (C×W)."""

    def __init__(self, model, loader):
        super().__init__(model)
        self._loader = loader
        c, _, w = model.net.latent_shape
        self._dim = pooled_descriptor(np.zeros((1, c, w), np.float32)).shape[1]
        self._blocks: list[np.ndarray] = []
        self._sum = np.zeros(self._dim, np.float64)
        self._sq = np.zeros(self._dim, np.float64)
        self._norm: np.ndarray | None = None
        self._dirty = True

    def add(self, latent: np.ndarray, entry: Entry | None = None) -> int:
        """Append one latent (C×W); as :meth:`LatentDB.add`, stored at float16 precision."""
        z = np.asarray(latent, dtype=np.float32).astype(np.float16)
        d = pooled_descriptor(z[None].astype(np.float32))[0]
        n = len(self.entries)
        if n % _BLOCK == 0:
            self._blocks.append(np.zeros((_BLOCK, self._dim), np.float32))
        self._blocks[-1][n % _BLOCK] = d
        self._sum += d
        self._sq += np.square(d, dtype=np.float64)
        self.entries.append(entry or Entry(f"#{n}", n))
        self._dirty = True
        return n

    def _rows(self):
        n = len(self.entries)
        for b, blk in enumerate(self._blocks):
            yield b * _BLOCK, blk[: max(0, min(_BLOCK, n - b * _BLOCK))]

    def _finalize(self) -> None:
        """Standardisation (mean, std over the database, as LatentDB) and row norms, when stale."""
        n = len(self.entries)
        if not self._dirty or n == 0:
            return
        mu = self._sum / n
        sd = np.sqrt(np.maximum(self._sq / n - mu * mu, 0.0))
        top = float(sd.max())
        sd = np.where(sd > 1e-6 * max(top, 1e-12), sd, max(top, 1.0))
        self._mu, self._sd = mu.astype(np.float32), sd.astype(np.float32)
        norm = np.empty(n, np.float32)
        for s, rows in self._rows():
            u = (rows - self._mu) / self._sd
            norm[s : s + len(rows)] = np.sqrt(np.einsum("ij,ij->i", u, u))
        self._norm = np.maximum(norm, 1e-12)
        self._dirty = False

    @property
    def latents(self) -> _Rows:
        return _Rows(self)

    def prefilter(self, query, candidates=None) -> tuple[np.ndarray, np.ndarray]:
        """Cosine of standardised pooled descriptors, max over rolls (as LatentDB.prefilter)."""
        self._finalize()
        n = len(self)
        qd = self._standardize(pooled_descriptor(query.latents))  # R×D, unit rows
        qs = (qd / self._sd).T  # D×R
        off = self._mu @ qs  # R
        per = np.full((n, len(qd)), np.nan, np.float32)
        if candidates is None:
            for s, rows in self._rows():
                per[s : s + len(rows)] = (rows @ qs - off) / self._norm[s : s + len(rows), None]
        else:
            cand = np.asarray(candidates)
            cand = np.flatnonzero(cand) if cand.dtype == bool else cand.astype(np.int64)
            rows = np.stack([self._blocks[i // _BLOCK][i % _BLOCK] for i in cand]) if len(cand) else \
                np.zeros((0, self._dim), np.float32)
            per[cand] = (rows @ qs - off) / self._norm[cand, None]
        with np.errstate(invalid="ignore"):
            best = np.max(per, axis=1) if len(qd) > 1 else per[:, 0]
        return best, per

    def memory_bytes(self) -> int:
        """Bytes of descriptors held for search (allocated blocks are zero pages until used)."""
        return len(self.entries) * self._dim * 4
