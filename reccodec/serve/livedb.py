"""A latent database that grows frame by frame, for the peer.

:class:`LiveLatentDB` scores exactly like :class:`reccodec.search.retrieve.LatentDB` (the pooled
latent prefilter, then the tail ĉ = T(β_query, β_map) of Sec. III-D on the best candidates) but
``add`` costs O(1) and little memory:

- the prefilter descriptors live in blocks of ``_BLOCK`` rows; a full block is stored as int8
  with a per-column offset and step of its own (4 bytes per value → 1), the open block as
  float32; running sums give the database-wide standardisation;
- the full latents (float16, the precision the tail scores at) and the float32 descriptors go
  to an unlinked scratch file next to the map, read back by ``pread`` for the few candidates
  that need them, so they cost page cache, not process memory.

The int8 prefilter is only used to pick candidates: entries within its error bound of the cut
are rescored exactly from their latents, so the reranked set and its prefilter values are the
float32 ones (see :meth:`LatentDB.score`).
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from ..search.retrieve import Entry, LatentDB, _int_mm, pooled_descriptor, search_threads

__all__ = ["LiveLatentDB"]

_BLOCK = 256
_SIGMAS = 8.0  # error margin of the int8 prefilter, in standard deviations of its rounding error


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


class LiveLatentDB(LatentDB):
    """LatentDB with O(1) appends. ``spill_dir``: where the latents' scratch file goes (default:
    the system's temporary directory); the file is unlinked at once and rebuilt on each open."""

    def __init__(self, model, loader=None, spill_dir: str | None = None):
        super().__init__(model)
        self._loader = loader  # kept for callers that read a latent by position
        c, _, w = model.net.latent_shape
        self._lat_shape = (c, w)
        self._lat_bytes = c * w * 2
        self._file = tempfile.TemporaryFile(prefix="reccodec-latents-", dir=spill_dir)
        self._fd = self._file.fileno()
        self._dim = pooled_descriptor(np.zeros((1, c, w), np.float32)).shape[1]
        self._row_bytes = self._lat_bytes + self._dim * 4  # scratch row: latent, then descriptor
        self._q8: list[np.ndarray] = []  # full blocks: int8 _BLOCK×D
        self._off: list[np.ndarray] = []  # per block: column offsets (D,)
        self._step: list[np.ndarray] = []  # per block: column steps (D,)
        self._open = np.zeros((_BLOCK, self._dim), np.float32)  # the block being filled
        self._sum = np.zeros(self._dim, np.float64)
        self._sq = np.zeros(self._dim, np.float64)
        self._norm: np.ndarray | None = None
        self._stack: tuple[np.ndarray, np.ndarray] | None = None
        self._dirty = True

    def close(self) -> None:
        self._file.close()

    def add(self, latent: np.ndarray, entry: Entry | None = None) -> int:
        """Append one latent (C×W); as :meth:`LatentDB.add`, stored at float16 precision."""
        z = np.asarray(latent, dtype=np.float32).astype(np.float16)
        n = len(self.entries)
        d = pooled_descriptor(z[None].astype(np.float32))[0]
        os.pwrite(self._fd, z.tobytes() + d.tobytes(), n * self._row_bytes)
        self._open[n % _BLOCK] = d
        if n % _BLOCK == _BLOCK - 1:
            self._seal()
        self._sum += d
        self._sq += np.square(d, dtype=np.float64)
        self.entries.append(entry or Entry(f"#{n}", n))
        self._dirty = True
        return n

    def _seal(self) -> None:
        """Quantise the full open block: x ≈ off + step · q per column, q ∈ [−127, 127]."""
        x = self._open
        lo, hi = x.min(axis=0), x.max(axis=0)
        off = (lo + hi) / 2
        step = np.maximum((hi - lo) / 254.0, 1e-30).astype(np.float32)
        self._q8.append(np.clip(np.rint((x - off) / step), -127, 127).astype(np.int8))
        self._off.append(off.astype(np.float32))
        self._step.append(step)
        self._open = np.zeros_like(x)

    def _read_latents(self, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx), *self._lat_shape), np.float16)
        for k, i in enumerate(idx):
            buf = os.pread(self._fd, self._lat_bytes, int(i) * self._row_bytes)
            out[k] = np.frombuffer(buf, np.float16).reshape(self._lat_shape)
        return out

    def raw_descriptors(self, idx) -> np.ndarray:
        """float32 pooled descriptors of entries ``idx``, read from the scratch file."""
        idx = np.asarray(idx, dtype=np.int64)
        out = np.empty((len(idx), self._dim), np.float32)
        for k, i in enumerate(idx):
            out[k] = np.frombuffer(os.pread(self._fd, self._dim * 4, int(i) * self._row_bytes + self._lat_bytes),
                                   np.float32)
        return out

    def _blocks(self):
        """(start, rows float32 | None, int8 rows | None, offset, step) of every block in use."""
        n = len(self.entries)
        for b, q in enumerate(self._q8):
            yield b * _BLOCK, None, q, self._off[b], self._step[b]
        s = len(self._q8) * _BLOCK
        if n > s:
            yield s, self._open[: n - s], None, None, None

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
        for s, rows, q, off, step in self._blocks():
            x = rows if q is None else off + step * q.astype(np.float32)
            u = (x - self._mu) / self._sd
            norm[s : s + len(x)] = np.sqrt(np.einsum("ij,ij->i", u, u))
        self._norm = np.maximum(norm, 1e-12)
        self._dirty = False

    @property
    def latents(self) -> _Rows:
        return _Rows(self)

    def _weights(self, query) -> tuple[np.ndarray, np.ndarray]:
        """Query weights w (R×D) and offsets (R): cosine_i = (x_i · w − off) / norm_i."""
        qd = self._standardize(pooled_descriptor(query.latents))  # R×D, unit rows
        w = (qd / self._sd).astype(np.float64)
        return w, w @ self._mu

    def _stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """Column offsets and steps of the full blocks, nb×D each (cached until the next seal)."""
        if self._stack is None or len(self._stack[0]) != len(self._q8):
            D = self._dim
            self._stack = (np.stack(self._off) if self._off else np.zeros((0, D), np.float32),
                           np.stack(self._step) if self._step else np.zeros((0, D), np.float32))
        return self._stack

    def prefilter(self, query, candidates=None) -> tuple[np.ndarray, np.ndarray]:
        """Cosine of standardised pooled descriptors, max over rolls (as LatentDB.prefilter),
        from the int8 blocks; within :meth:`prefilter_error` of the float32 value."""
        self._finalize()
        n = len(self)
        w, off = self._weights(query)
        R = len(w)
        per = np.empty((n, R), np.float32)
        offs, steps = self._stacked()
        nb = len(offs)
        with search_threads():
            if nb:
                import torch

                ws = torch.from_numpy(w.astype(np.float32))[None] * torch.from_numpy(steps)[:, None, :]  # nb×R×D
                sc = ws.abs().amax(dim=2).clamp_min(1e-30) / 127.0  # nb×R
                u = ws / sc[:, :, None]
                hi = torch.round(u)
                lo = torch.round((u - hi) * 254.0).clamp_(-127, 127)
                qw = torch.zeros((nb, self._dim, 2 * R + (-(2 * R) % 8)), dtype=torch.int8)
                qw[:, :, :R] = hi.transpose(1, 2).to(torch.int8)
                qw[:, :, R : 2 * R] = lo.transpose(1, 2).to(torch.int8)
                qw, sc = qw.numpy(), sc.numpy().astype(np.float64)
                base = (offs.astype(np.float64) @ w.T) - off[None, :]  # nb×R
                for b in range(nb):
                    acc = _int_mm(self._q8[b], qw[b])
                    dots = (acc[:, :R] + acc[:, R : 2 * R] / 254.0) * sc[b] + base[b]
                    per[b * _BLOCK : (b + 1) * _BLOCK] = dots / self._norm[b * _BLOCK : (b + 1) * _BLOCK, None]
            s0 = nb * _BLOCK
            if n > s0:
                dots = self._open[: n - s0].astype(np.float64) @ w.T - off
                per[s0:] = dots / self._norm[s0:, None]
        if candidates is not None:
            keep = np.zeros(n, bool)
            keep[np.asarray(candidates)] = True
            per[~keep] = np.nan
        with np.errstate(invalid="ignore"):
            best = np.max(per, axis=1) if R > 1 else per[:, 0]
        return best, per

    def prefilter_error(self, query) -> np.ndarray:
        """Per-entry bound (``_SIGMAS`` σ) of |int8 prefilter − float32 prefilter|: rounding a
        value to a step Δ adds Δ²/12 to the variance of a dot product; the query weights of a
        block are split to ~15 bits (their rounding bounded through |code| ≤ 127)."""
        self._finalize()
        n = len(self)
        w, _ = self._weights(query)
        _, steps = self._stacked()
        err = np.full(n, 1e-6)  # float rounding of either formulation
        if len(steps):
            sig = np.sqrt((steps.astype(np.float64) ** 2) @ (w**2).T / 12.0)  # nb×R
            sig += np.abs(w).max(axis=1)[None, :] * steps.max(axis=1)[:, None] / 254.0 * np.sqrt(self._dim)
            blk = np.repeat(_SIGMAS * sig.max(axis=1), _BLOCK)[: len(self._q8) * _BLOCK]
            err[: len(blk)] += blk / self._norm[: len(blk)]
        return err

    def memory_bytes(self) -> int:
        """Bytes of descriptors held for search: int8 blocks with their column scales, and the open block."""
        return sum(q.nbytes + o.nbytes + t.nbytes for q, o, t in zip(self._q8, self._off, self._step)) + \
            self._open.nbytes
